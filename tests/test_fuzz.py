"""Fuzz: ≥ 10,000 malformed or hostile messages on every key family of a running `deploy.local` (worker
queries, weights, latest-weights queries, rollouts, metrics, status). No process dies, every query gets exactly
one reply, the run stops in order with exit 0, and the refusals are counted where a user looks (the learner's
metrics and TensorBoard, bus/refused/<family>).

Well-formed messages that claim a role are believed (who may speak is access control, not parsing); what is sent
here is what decoding and checking must refuse: bytes that are not msgpack, wrong types and versions, missing,
extra and mistyped fields, 4-GB length claims, 100k-deep nesting, blobs over the size caps, and messages that
decode but must not be used (weights of other shapes or not finite, rollouts with indices out of range or NaN,
metrics with strings and infinities where numbers belong)."""

from __future__ import annotations

import dataclasses
import json
import signal
import threading
import time

import msgpack
import numpy as np
from zenoh.handlers import Callback

from common import protocol as P
from common.bus import free_endpoint, open_session
from common.codec import packb
from test_local import Launcher, gone

N_MESSAGES = 10_200


def generic(rng: np.random.Generator, good: dict) -> bytes:
    """A malformed variant of the message `good` (a wire dict with "type" and "v")."""
    kind = int(rng.integers(12))
    if kind == 0:
        return rng.bytes(int(rng.integers(0, 200)))
    if kind == 1:
        return b""
    if kind == 2:
        return packb(good)[: int(rng.integers(1, 40))]  # truncated
    if kind == 3:
        return packb({**good, "v": int(rng.integers(100, 1000))})  # another schema version
    if kind == 4:
        return packb({**good, "type": "no_such_type"})
    if kind == 5:
        d = dict(good)
        d.pop(sorted(k for k in good if k not in ("type", "v"))[int(rng.integers(len(good) - 2))])
        return packb(d)  # a field missing
    if kind == 6:
        return packb({**good, "surprise": 1})  # an unknown field
    if kind == 7:
        k = sorted(k for k in good if k not in ("type", "v"))[int(rng.integers(len(good) - 2))]
        return packb({**good, k: "a string where it should not be"})
    if kind == 8:
        return b"\xc6\xff\xff\xff\xff" + rng.bytes(16)  # bin32 claiming 4 GB
    if kind == 9:
        return b"\x91" * 100_000 + b"\xc0"  # 100k-deep nesting
    if kind == 10:
        return b"\xc6" + (2 << 20).to_bytes(4, "big") + bytes(2 << 20)  # a 2 MB blob
    return msgpack.packb([1, 2, 3])  # valid msgpack, not a map


def hostile(rng: np.random.Generator, family: str, segment: P.RolloutBatch, good: dict) -> bytes:
    """Well-formed on the wire but unusable: what the role-level checks must refuse (`segment`: a real one);
    for the query families, whose checks are all in decoding, a `generic` variant of `good`."""
    if family == "weights":
        state = {"pi.weight": np.full((3, 3), np.nan, np.float32)} if rng.random() < 0.5 else \
            {"not.a.parameter": np.zeros(2, np.float32)}
        return P.encode(P.Weights(int(rng.integers(0, 10**6)), state, int(rng.integers(1, 2**40))))
    if family == "rollouts":
        frames = dict(segment.frames)
        which = int(rng.integers(3))
        if which == 0:
            frames["local_idx"] = np.full_like(frames["local_idx"], 30000)
        elif which == 1:
            frames["next.reward"] = np.full_like(frames["next.reward"], np.nan)
        else:
            frames.pop("action")
        return P.encode(dataclasses.replace(segment, frames=frames, seq=int(rng.integers(0, 10**6))))
    if family in ("metrics", "status"):
        values = {"env_steps": "many", "window": float("inf"), "busy_fraction": "x", "updates": True,
                  "window_served": float("nan"), "success_rate": "high", "episodes": "lots"}
        role = ["worker", "actor", "launcher", "ledger"][int(rng.integers(4))]
        if family == "metrics":
            return P.encode(P.Metrics(role, "fz", float("nan"), values))
        return P.encode(P.Status(role, "fz", 0.0, "weird", values))
    return generic(rng, good)


def wire(msg) -> dict:
    return msgpack.unpackb(P.encode(msg), raw=False, ext_hook=lambda c, d: msgpack.ExtType(c, d))


def test_ten_thousand_malformed_messages_kill_nothing(tmp_path):
    endpoint = free_endpoint()
    run = Launcher(tmp_path, "--workers", "1", "--total-steps", "1000000", "--checkpoint-every", "1000",
                   "--endpoint", endpoint)
    rng = np.random.default_rng(0)
    try:
        run.wait_for(r"\[local\] upd +(\d+) ", 240, at_least=1)
        pids = run.pids()
        with open_session(endpoint) as bus:
            run_name = "run"
            first = []
            bus.subscriber(P.keys.rollouts(run_name), Callback(lambda s: first.append(s.payload.to_bytes())))
            deadline = time.monotonic() + 60
            while not first and time.monotonic() < deadline:
                time.sleep(0.1)
            assert first, "a real rollout to mutate"
            goods = {
                "worker": wire(P.FeasibilityRequest(1, _transition(), 0)),
                "rollouts": msgpack.unpackb(first[0], raw=False, ext_hook=_ext),
                "weights": wire(P.Weights(1, {"w": np.zeros(2, np.float32)}, 1)),
                "metrics": wire(P.Metrics("worker", "fz", 0.0, {"served": 1})),
                "status": wire(P.Status("worker", "fz", 0.0, "ready", {})),
            }
            goods["latest_weights"] = goods["weights"]
            segment = P.decode(first[0], expect=P.RolloutBatch)
            puts = {"weights": P.keys.weights(run_name), "rollouts": P.keys.rollouts(run_name, "fz"),
                    "metrics": P.keys.metrics(run_name, "worker", "fz"), "status": P.keys.status(run_name, "worker", "fz")}
            gets = {"worker": P.keys.worker(run_name, "w0"), "latest_weights": P.keys.latest_weights(run_name)}
            families = [*puts, *gets]
            replies: dict[int, list] = {}
            done = threading.Semaphore(64)  # at most 64 queries in flight
            sent = {f: 0 for f in families}
            for i in range(N_MESSAGES):
                family = families[i % len(families)]
                good = goods[family]
                payload = hostile(rng, family, segment, good) if rng.random() < 0.3 else generic(rng, good)
                sent[family] += 1
                if family in puts:
                    bus.put(puts[family], payload)
                    continue
                done.acquire()
                replies[i] = []
                bus.get(gets[family], Callback(replies[i].append, done.release), payload=payload, timeout=30.0)
            for _ in range(64):  # every query has ended
                assert done.acquire(timeout=60)
            ok = {f: 0 for f in gets}
            for i, rs in replies.items():
                family = families[i % len(families)]
                assert len(rs) == 1, (family, i, len(rs))
                r = rs[0]
                if family == "worker" and r.ok is not None:  # a string request id is a valid request
                    assert P.decode(r.ok.payload.to_bytes(), expect=P.FeasibilityReply).request_id == \
                        "a string where it should not be"
                elif family == "worker":
                    err = P.decode(r.err.payload.to_bytes(), expect=P.ErrorReply)
                    assert err.code == "malformed", err
                else:
                    assert P.decode(r.ok.payload.to_bytes(), expect=P.Weights).version >= 0
                ok[family] += 1
            assert sum(sent.values()) >= 10_000 and all(n > 1500 for n in sent.values()), sent
            assert ok == {f: sent[f] for f in gets}
        assert all(not gone(p) for p in pids.values()), "every process survived"
        since = len(run.lines)  # training goes on: two updates after the fuzz (the actors' counts reach them)
        last = int(run.wait_for(r"\[local\] upd +(\d+) ", 120, since=since).group(1))
        run.wait_for(r"\[local\] upd +(\d+) ", 240, at_least=last + 2, since=since)
        run.proc.send_signal(signal.SIGTERM)
        code = run.wait(300)
        assert code == 0, run.output
    finally:
        run.kill()
    summary = json.loads((tmp_path / "run" / "local_summary.json").read_text())
    assert summary["restarts"] == {"learner": 0, "actor": 0, "worker": 0}, summary["restarts"]
    assert all(c["exit_code"] == 0 for c in summary["children"].values()), summary["children"]
    learner = summary["learner"]
    assert learner["refused_rollouts"] > 1000 and learner["refused_metrics"] > 1000, learner
    assert summary["refused_by_launcher"]["metrics"] > 1000
    from learner.metrics import read_scalars

    tags = read_scalars(tmp_path / "run")
    for family in ("rollouts", "metrics", "weights", "worker"):
        assert f"bus/refused/{family}" in tags, sorted(t for t in tags if t.startswith("bus/"))


def _ext(code, data):
    return msgpack.ExtType(code, data)


def _transition() -> dict:
    """A well-formed transition of the wire (the worker would solve it) to build malformed variants from."""
    from common.robot import TRIPODS, Hexapod
    from common.transition import TransitionRequest

    robot, com = Hexapod(), np.array([0.6, 0.6, 0.12])
    z = np.zeros(3)
    req = TransitionRequest(com, z, com, z, robot.box_center_world(TRIPODS[0], com, z),
                            robot.box_center_world(TRIPODS[1], com, z), 0, 0.5)
    return P.FeasibilityRequest.of(1, req).transition
