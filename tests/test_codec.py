"""Codec and protocol: round trips of every message, and clear ProtocolErrors for bad input."""

from __future__ import annotations

import dataclasses
import struct

import msgpack
import numpy as np
import pytest
import torch

from common import protocol as P
from common.codec import ProtocolError, packb, unpackb
from common.transition import FeasibilityResult, Reason, Stage, TransitionRequest


def _transition(c: int = 0) -> TransitionRequest:
    rng = np.random.default_rng(c)
    return TransitionRequest(rng.random(3), np.zeros(3), rng.random(3), np.zeros(3), rng.random((3, 3)),
                             rng.random((3, 3)), c, 0.5)


# ----- codec ------------------------------------------------------------------------------------------------------
def test_codec_round_trip_nested():
    value = {
        "f64": np.arange(12.0).reshape(3, 4),
        "f32_t": np.arange(6, dtype=np.float32).reshape(2, 3).T,  # non-contiguous
        "i16": np.array([-3, 7], dtype=np.int16),
        "u8": np.zeros((2, 0, 3), dtype=np.uint8),  # empty
        "b": np.array([True, False]),
        "big_endian": np.arange(4, dtype=">i4"),
        "zero_d": np.array(2.5),
        "list": [1, 2.0, "x", None, True, b"raw", [np.ones(2)]],
        "np_scalar": np.float32(1.5),
        "nested": {"deeper": {"a": np.full(3, 7, dtype=np.int64)}},
    }
    out = unpackb(packb(value))
    for k in ("f64", "f32_t", "i16", "u8", "b", "zero_d"):
        np.testing.assert_array_equal(out[k], value[k])
        assert out[k].dtype == value[k].dtype and out[k].shape == value[k].shape
    np.testing.assert_array_equal(out["big_endian"], np.arange(4))
    assert out["big_endian"].dtype == np.int32 and out["big_endian"].dtype.isnative
    assert out["list"][:6] == [1, 2.0, "x", None, True, b"raw"]
    np.testing.assert_array_equal(out["list"][6][0], np.ones(2))
    assert out["np_scalar"] == 1.5 and isinstance(out["np_scalar"], float)
    np.testing.assert_array_equal(out["nested"]["deeper"]["a"], value["nested"]["deeper"]["a"])
    assert all(out[k].flags.writeable and out[k].flags.owndata for k in ("f64", "i16", "zero_d")), \
        "decoded arrays are writable and own their memory (no view of the received buffer)"
    before = value["f64"][0, 0]
    out["f64"][0, 0] = -1.0
    assert value["f64"][0, 0] == before


def test_codec_torch_tensors():
    state = {"w": torch.randn(4, 3), "b": torch.arange(5, dtype=torch.int64), "h": torch.ones(2, dtype=torch.float16)}
    buf = packb(state)
    as_np = unpackb(buf)
    assert isinstance(as_np["w"], np.ndarray) and as_np["w"].dtype == np.float32
    as_t = unpackb(buf, tensors="torch")
    for k, v in state.items():
        assert isinstance(as_t[k], torch.Tensor) and as_t[k].dtype == v.dtype
        assert torch.equal(as_t[k], v)
    as_t["w"].add_(1.0)  # writable, no warning about non-writable buffers


def test_codec_repeated_headers_still_checked(monkeypatch):
    """Leaf headers are cached on both sides (messages repeat a few shapes); a cached header must still be checked
    against its body, and shapes past the cache's size must still round-trip."""
    import common.codec as codec

    good = packb({"a": np.arange(3.0)})
    unpackb(good)  # header now cached
    leaf = msgpack.ExtType(1, _leaf_header("float64", [3]) + b"\x00" * 16)
    with pytest.raises(ProtocolError, match="needs 24 bytes, has 16"):
        unpackb(msgpack.packb({"a": leaf}))
    monkeypatch.setattr(codec, "_HEADS_MAX", 0)  # caches full: every header encoded and parsed afresh
    for n in range(1, 5):
        x = np.arange(n, dtype=np.int32).reshape(1, n)
        np.testing.assert_array_equal(unpackb(packb(x)), x)
    assert unpackb(good)["a"].tolist() == [0.0, 1.0, 2.0]


def _leaf_header(dtype: str, shape: list) -> bytes:
    head = msgpack.packb([dtype, shape])
    return struct.pack("<H", len(head)) + head


@pytest.mark.parametrize(
    "buf, match",
    [
        (b"\xc1", "not valid msgpack"),  # reserved byte
        (b"", "not valid msgpack"),
        (packb({"a": 1})[:-1], "not valid msgpack"),  # truncated
        (packb({"a": 1}) + b"\x00", "not valid msgpack"),  # trailing bytes
        (msgpack.packb(msgpack.ExtType(42, b"xx")), "unknown msgpack extension type 42"),
        (msgpack.packb(msgpack.ExtType(1, b"\x05")), "shorter than its header"),
        (msgpack.packb(msgpack.ExtType(1, _leaf_header("float64", [3]) + b"\x00" * 8)), "needs 24 bytes, has 8"),
        (msgpack.packb(msgpack.ExtType(1, _leaf_header("object", [1]) + b"\x00" * 8)), "bad array leaf header"),
        (msgpack.packb(msgpack.ExtType(1, _leaf_header("float64", [-1]))), "bad array leaf header"),
        (msgpack.packb({1: 2}), "not valid msgpack"),  # non-string map key
    ],
)
def test_codec_rejects_bad_bytes(buf, match):
    with pytest.raises(ProtocolError, match=match):
        unpackb(buf)


def test_codec_refuses_unencodable():
    with pytest.raises(ProtocolError, match="dtype object"):
        packb({"x": np.array([object()], dtype=object)})
    with pytest.raises(ProtocolError, match="cannot encode object of type set"):
        packb({"x": {1, 2}})
    with pytest.raises(ProtocolError, match="dtype <U1"):
        packb(np.array(["a"]))


# ----- protocol ---------------------------------------------------------------------------------------------------
def test_keys_are_namespaced_by_run():
    assert P.keys.worker("r1", "w0") == "hexapod/r1/worker/w0"
    assert P.keys.workers_liveliness("r1") == "hexapod/r1/alive/worker/*"
    assert P.keys.worker_id(P.keys.worker_liveliness("r1", "w-3")) == "w-3"
    assert P.keys.weights("r1") == "hexapod/r1/weights"
    assert P.keys.latest_weights("r1") == "hexapod/r1/weights/latest"
    assert P.keys.rollouts("r1") == "hexapod/r1/rollouts/*"
    assert P.keys.rollouts("r1", "a2") == "hexapod/r1/rollouts/a2"
    assert P.keys.metrics("r1", "worker", "w0") == "hexapod/r1/metrics/worker/w0"
    assert P.keys.metrics("r1") == "hexapod/r1/metrics/*/*"
    assert P.keys.status("r1", "learner", "0") == "hexapod/r1/status/learner/0"
    for bad in ("a/b", "*", "", "x y", "a$b"):
        with pytest.raises(ValueError):
            P.keys.worker("r1", bad)
        with pytest.raises(ValueError):
            P.keys.prefix(bad)


def _messages():
    T, F = 5, 2
    return [
        P.FeasibilityRequest.of(7, _transition(1), attempt=2),
        P.FeasibilityRequest.of(8, _transition(1), closed_form_tried=True),
        P.FeasibilityRequest.of("env3/step9", _transition(0)),
        P.FeasibilityReply.of(7, FeasibilityResult(True, Reason.OK, 0.017, 11, "Solve_Succeeded", Stage.NLP), "w0"),
        P.FeasibilityReply.of(8, FeasibilityResult(True, Reason.OK, 3e-4, 0, "certificate", Stage.CERTIFICATE, 0.02),
                              "w1"),
        P.FeasibilityReply.of(9, FeasibilityResult(False, Reason.DYNAMICS, 2e-5, 0, "friction bound",
                                                   Stage.REFUTATION), "w1"),
        P.ErrorReply(None, "malformed", "bad msgpack", "w1"),
        P.ErrorReply(3, "busy", "full", "w1"),
        P.Weights(12, {"pi.0.weight": torch.randn(8, 4), "pi.0.bias": np.zeros(8, dtype=np.float32)}),
        P.RolloutBatch("a0", 3, np.array([4, 4, 4, 5, 5]),
                       {"obs": np.random.rand(T, 10).astype(np.float32), "reward": np.zeros(T, dtype=np.float32),
                        "done": np.zeros(T, dtype=bool)},
                       {"piles": np.random.rand(F, 600, 3).astype(np.float32), "mask": np.ones((F, 600), dtype=bool)},
                       np.array([0, 0, 0, 1, 1], dtype=np.int16), {"env": "E1", "return": -3.0}),
        P.Metrics("worker", "w0", 1.7e9, {"served": 10, "solve_p50": 0.012, "busy_fraction": 0.9}),
        P.Status("worker", "w0", 1.7e9, "ready", {"served": 0}),
    ]


def _equal(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (np.ndarray, torch.Tensor)) or isinstance(b, (np.ndarray, torch.Tensor)):
        return np.array_equal(np.asarray(a), np.asarray(b))
    return a == b


@pytest.mark.parametrize("msg", _messages(), ids=lambda m: m.TYPE)
def test_message_round_trip(msg):
    out = P.decode(P.encode(msg))
    assert type(out) is type(msg)
    for name in msg.__dataclass_fields__:
        assert _equal(getattr(msg, name), getattr(out, name)), name


def test_request_and_result_survive_the_wire():
    req = _transition(1)
    back = P.decode(P.encode(P.FeasibilityRequest.of(5, req))).transition_request()
    for name in ("com0", "euler0", "com1", "euler1", "stance_feet", "swing_feet"):
        np.testing.assert_array_equal(getattr(back, name), getattr(req, name))
    assert back.stance_tripod == 1 and back.duration == 0.5 and back.leg_wrench is None  # massless legs
    legs = np.random.default_rng(3).normal(size=(10, 9))
    back = P.decode(P.encode(P.FeasibilityRequest.of(6, dataclasses.replace(req, leg_wrench=legs))))
    np.testing.assert_array_equal(back.transition_request().leg_wrench, legs)
    with pytest.raises(ProtocolError, match="leg_wrench"):
        bad = P.FeasibilityRequest.of(7, dataclasses.replace(req, leg_wrench=np.zeros((10, 8))))
        P.decode(P.encode(bad))
    res = FeasibilityResult(False, Reason.DYNAMICS, 0.041, 30, "Maximum_Iterations_Exceeded")
    out = P.decode(P.encode(P.FeasibilityReply.of(5, res, "w2"))).feasibility_result()
    assert out == FeasibilityResult(False, Reason.DYNAMICS, 0.041, 30, "Maximum_Iterations_Exceeded")


def test_weights_decode_to_torch():
    w = P.Weights(3, {"a": torch.randn(3, 2)})
    out = P.decode(P.encode(w), expect=P.Weights, tensors="torch")
    assert isinstance(out.state["a"], torch.Tensor) and torch.equal(out.state["a"], w.state["a"])


def _raw(d: dict) -> bytes:
    return packb(d)


def _req_dict(**change):
    d = {"type": "feas_req", "v": P.SCHEMA_VERSION, "request_id": 1, "attempt": 0, "closed_form_tried": False,
         "transition": P.FeasibilityRequest.of(1, _transition()).transition}
    d.update(change)
    return d


@pytest.mark.parametrize(
    "d, match",
    [
        ([1, 2], "message must be a map"),
        ({"v": P.SCHEMA_VERSION}, "unknown message type None"),
        ({"type": "nope", "v": 1}, "unknown message type 'nope'"),
        (_req_dict(v=99), f"schema version 99, this process speaks {P.SCHEMA_VERSION}"),
        ({k: v for k, v in _req_dict().items() if k != "attempt"}, "missing field 'attempt'"),
        (_req_dict(extra=1), r"unknown fields \['extra'\]"),
        (_req_dict(attempt=-1), "attempt: expected int >= 0"),
        (_req_dict(request_id=1.5), "request_id: expected int or str"),
        (_req_dict(transition={**_req_dict()["transition"], "com0": np.zeros(4)}),
         r"transition: com0: expected shape \(3,\), got \(4,\)"),
        (_req_dict(transition={**_req_dict()["transition"], "stance_feet": [[0.0] * 3] * 3}),
         "transition: stance_feet: expected array, got list"),
        (_req_dict(transition={**_req_dict()["transition"], "stance_tripod": 2}),
         "transition: stance_tripod: expected one of"),
        (_req_dict(transition={k: v for k, v in _req_dict()["transition"].items() if k != "duration"}),
         "transition: missing field 'duration'"),
        ({"type": "feas_rep", "v": P.SCHEMA_VERSION, "request_id": 1, "worker_id": "w",
          "result": {"feasible": True, "reason": "great", "solve_time": 0.0, "iterations": 0, "message": "",
                     "stage": "nlp", "margin": None}},
         "result: reason: expected one of"),
        ({"type": "error", "v": P.SCHEMA_VERSION, "request_id": 1, "code": "oops", "message": "", "worker_id": "w"},
         "code: expected one of"),
    ],
)
def test_decode_rejects_bad_messages(d, match):
    with pytest.raises(ProtocolError, match=match):
        P.decode(_raw(d))


def test_decode_expect_and_garbage():
    buf = P.encode(P.Status("actor", "a0", 0.0, "ready"))
    with pytest.raises(ProtocolError, match="expected feas_req, got status"):
        P.decode(buf, expect=P.FeasibilityRequest)
    assert isinstance(P.decode(buf, expect=(P.FeasibilityRequest, P.Status)), P.Status)
    with pytest.raises(ProtocolError, match="not valid msgpack"):
        P.decode(b"\x93garbage")


def test_rollout_consistency_is_checked_on_encode_and_decode():
    good = next(m for m in _messages() if isinstance(m, P.RolloutBatch))
    bad_index = P.RolloutBatch(good.actor_id, 0, good.policy_version, good.frames, good.fields,
                               np.array([0, 0, 0, 1, 2]))
    with pytest.raises(ProtocolError, match=r"field_index: out of \[0, 2\)"):
        P.encode(bad_index)
    bad_T = P.RolloutBatch(good.actor_id, 0, good.policy_version, {**good.frames, "x": np.zeros(4)},
                           good.fields, good.field_index)
    with pytest.raises(ProtocolError, match="frames.x: leading dim must be 5"):
        P.encode(bad_T)
    d = {"type": "rollout", "v": P.SCHEMA_VERSION, **{k: getattr(bad_index, k) for k in good.__dataclass_fields__}}
    with pytest.raises(ProtocolError, match="field_index"):
        P.decode(packb(d))
    with pytest.raises(ProtocolError, match="not a message type"):
        P.encode({"type": "status"})


def test_metric_names_are_declared_once_for_producers_and_readers():
    """Producers build their Metrics with `Metrics.of`, which refuses a name METRIC_NAMES does not declare for
    the role; every name the readers (learner, deploy.local, deploy.status) look up is declared for some role."""
    import os
    import re

    with pytest.raises(ValueError, match="env_step_s"):
        P.Metrics.of("actor", "a0", {"env_step_s": 1.0})  # a typo
    assert P.Metrics.of("actor", "a0", {"env_steps_s": 1.0, "dispatcher_retries": 2, "refused_weights": 0}).values
    assert P.Metrics.of("launcher", "local", {"restarts_worker": 1, "given_up": 0}).role == "launcher"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    read = set()
    for path in ("deploy/status.py", "deploy/local.py", "learner/learner.py"):
        with open(os.path.join(root, path)) as f:
            read |= set(re.findall(r"number\([\w.\[\]]+, [\"']([a-z_0-9]+)[\"']", f.read()))
    assert len(read) >= 15, read
    undeclared = [n for n in read if all(P.undeclared_metrics(role, {n: 0}) for role in P.METRIC_NAMES)]
    assert not undeclared, undeclared
