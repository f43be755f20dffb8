"""Fuzz: ≥ 10,000 malformed or hostile messages on every key family of a running `deploy.local` (worker
queries, weights, latest-weights queries, rollouts, metrics, status). No process dies, every query gets exactly
one reply, the run stops in order with exit 0, and the refusals are counted where a user looks (the learner's
metrics and TensorBoard, bus/refused/<family>).

The planner service's key (deploy.planner) is fuzzed on its own, in-process: garbage, requests over its size
cap, wrong schemas and types, and well-typed requests that make no sense must each get one immediate answer.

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


N_PLAN_MESSAGES = 2000
"""Malformed variants of a plan request sent to an in-process planner, one get at a time."""
PLAN_GET_TIMEOUT = 60.0
"""Seconds a get to the planner may take: a valid-looking request's budget is 0.2 s, but the first one loads
the flat-field policy (~5 s), which is not counted in the budget."""


def _grid(n: int = 7, spacing: float = 0.05, z: float = 0.0) -> np.ndarray:
    """An n × n grid of pile tops `spacing` apart (m), corner at the origin."""
    g = np.arange(n) * spacing
    return np.array([[x, y, z] for x in g for y in g])


def _plan_wire(**over) -> dict:
    """The wire dict of a well-typed plan request (numpy arrays as such), with `over` replacing fields. The
    default request is valid on the wire but starts outside its field, so the planner's verdict is invalid_start
    at once (no rollout), whatever a fuzz mutation leaves valid."""
    d = {"type": P.PlanRequest.TYPE, "v": P.SCHEMA_VERSION, "request_id": 1, "piles": _grid(), "bounds": None,
         "start": [5.0, 5.0], "target": [0.15, 0.15], "budget_s": 0.2, "search": True, "seed": 0}
    return {**d, **over}


def hostile_plans() -> dict[str, tuple[bytes, str]]:
    """name → (payload, the verdict it must get): "malformed" (an ErrorReply) or a PlanReply's invalid_* status.
    Wrong schema and types, over the caps, and well-typed requests that make no sense."""
    raw = lambda **over: packb(_plan_wire(**over))  # noqa: E731
    grid, nan = _grid(), float("nan")
    return {
        "not msgpack": (b"\xff\x00plan", "malformed"),
        "oversize": (raw(piles=np.zeros((12_000, 3))), "malformed"),  # ~288 kB, over the 256 KiB cap
        "2 MB blob": (b"\xc6" + (2 << 20).to_bytes(4, "big") + bytes(2 << 20), "malformed"),
        "3001 piles": (raw(piles=np.random.default_rng(0).uniform(-50, 50, (3001, 3))), "malformed"),
        "old schema": (packb({**_plan_wire(), "v": P.SCHEMA_VERSION - 1}), "malformed"),
        "a feasibility request": (P.encode(P.FeasibilityRequest(1, _transition(), 0)), "malformed"),
        "a plan reply": (P.encode(P.PlanReply(1, "invalid_field", "x", {}, None, "fz")), "malformed"),
        "piles as lists": (raw(piles=grid.tolist()), "malformed"),
        "piles (n, 2)": (raw(piles=grid[:, :2]), "malformed"),
        "piles of bools": (raw(piles=np.ones((49, 3), bool)), "malformed"),
        "start of three": (raw(start=[0.1, 0.1, 0.1]), "malformed"),
        "target as text": (raw(target="over there"), "malformed"),
        "negative budget": (raw(budget_s=-1.0), "malformed"),
        "zero budget": (raw(budget_s=0.0), "malformed"),
        "NaN budget": (raw(budget_s=nan), "malformed"),
        "endless budget": (raw(budget_s=1e9), "malformed"),
        "negative seed": (raw(seed=-1), "malformed"),
        "search as 1": (raw(search=1), "malformed"),
        "bool request id": (raw(request_id=True), "malformed"),
        "NaN piles": (raw(piles=np.full((50, 3), nan)), "invalid_field"),
        "3000 piles at one point": (raw(piles=np.full((3000, 3), 0.1)), "invalid_field"),
        "overlapping piles": (raw(piles=np.vstack([grid, grid[:1] + 0.001])), "invalid_field"),
        "five piles": (raw(piles=grid[:5]), "invalid_field"),
        "millimetres": (raw(piles=grid * 1e3), "invalid_field"),
        "NaN bounds": (raw(bounds=[nan] * 4), "invalid_field"),
        "inverted bounds": (raw(bounds=[1.0, 0.0, 1.0, 0.0]), "invalid_field"),
        "bounds without the piles": (raw(bounds=[0.0, 0.1, 0.0, 0.1]), "invalid_field"),
        "start outside the bounds": (raw(), "invalid_start"),
        "start NaN": (raw(start=[nan, 0.15]), "invalid_start"),
        "start infinite": (raw(start=[float("inf"), 0.15]), "invalid_start"),
        "target outside the bounds": (raw(start=[0.15, 0.15], target=[3.0, 0.15]), "invalid_target"),
        "target NaN": (raw(start=[0.15, 0.15], target=[0.15, nan]), "invalid_target"),
        "negative radius": (raw(start=[0.15, 0.15], target=[0.25, 0.15, -0.05]), "invalid_target"),
        "infinite radius": (raw(start=[0.15, 0.15], target=[0.25, 0.15, float("inf")]), "invalid_target"),
        "start in the target area": (raw(start=[0.15, 0.15], target=[0.15, 0.16]), "invalid_target"),
    }


def _plan_verdict(replies: list) -> str:
    """The one reply's verdict: an ErrorReply's code or a PlanReply's status (AssertionError for anything else:
    no reply, several, a Zenoh timeout, an undecodable answer)."""
    assert len(replies) == 1, f"{len(replies)} replies"
    r = replies[0]
    if r.ok is not None:
        rep = P.decode(r.ok.payload.to_bytes(), expect=P.PlanReply)
        assert rep.status in P.PLAN_STATUSES and rep.planner_id == "p0", rep
        return rep.status
    body = r.err.payload.to_bytes()
    assert body != b"Timeout", "the get timed out"
    return P.decode(body, expect=P.ErrorReply).code


def test_planner_answers_garbage_and_hostile_requests_and_still_plans(zenoh_hub, run_name):
    """An in-process planner (deploy.planner.PlannerServer) gets thousands of malformed plan requests and a
    catalogue of hostile ones (`hostile_plans`): every get ends at once with one answer, an ErrorReply
    "malformed" or a PlanReply with an invalid_* status (never "internal", never a timeout), the refusals are
    counted in its metrics, and afterwards it still plans a valid request."""
    from common.terrain import make_terrain
    from deploy.planner import PlannerServer
    from deploy.planner_client import PlannerClient
    from deploy.planning import INVALID, Planner

    rng = np.random.default_rng(1)
    key = P.keys.planner(run_name, "p0")
    with open_session(zenoh_hub) as serving, open_session(zenoh_hub) as bus:
        server = PlannerServer(serving, run_name, "p0", Planner()).start()
        try:
            deadline = time.monotonic() + 10
            while not bus.alive(P.keys.planner_liveliness(run_name)) and time.monotonic() < deadline:
                time.sleep(0.05)

            def ask(payload: bytes) -> str:
                """The verdict on `payload`, asked after the last one was answered: never "busy"."""
                return _plan_verdict(list(bus.get(key, payload=payload, timeout=PLAN_GET_TIMEOUT)))

            for name, (payload, expected) in hostile_plans().items():
                assert ask(payload) == expected, name
            good, verdicts = _plan_wire(), {}
            for _ in range(N_PLAN_MESSAGES):
                v = ask(generic(rng, good))
                verdicts[v] = verdicts.get(v, 0) + 1
            assert set(verdicts) <= {"malformed", "invalid_start"} and verdicts.get("malformed", 0) > 1500, verdicts
            refused = server.metrics().get("refused_planner", 0)
            assert refused >= verdicts["malformed"], (refused, verdicts)

            # Still planning: a small valid request on a 7 x 7 grid is answered (any status), and a client gets
            # a plan on a training field.
            small = P.PlanRequest(2, _grid(), None, [0.15, 0.15], [0.25, 0.15], 5.0)
            assert ask(P.encode(small)) in P.PLAN_STATUSES
            field = make_terrain("E1", 600, 0)
            with PlannerClient(bus, run_name) as client:
                rep = client.plan(P.PlanRequest(3, field.piles, list(field.bounds), [0.6, 0.6], [0.9, 0.6], 5.0))
            assert rep.status not in INVALID and json.loads(rep.plan)["status"] == rep.status, rep
        finally:
            server.stop()
