"""The feasibility pool over real Zenoh on loopback with the real TFM: dispatch, retries, errors, shutdown."""

from __future__ import annotations

import signal
import threading
import time

import pytest
import zenoh
from zenoh.handlers import Callback

from actors.dispatcher import Dispatcher
from bench.pool import make_requests
from common import protocol as P
from common.bus import open_session
from common.codec import packb
from feasibility_workers.tfm import TFM
from feasibility_workers.worker import Worker


@pytest.fixture(scope="module")
def tfm():
    return TFM()


@pytest.fixture(scope="module")
def requests():
    """200 requests: feet at box centres, target CoM within ±2.5 cm → a mix of feasible and kinematic rejects."""
    return make_requests(200, seed=1, scale=0.025)


@pytest.fixture(scope="module")
def expected(tfm, requests):
    """The verdict of an in-process TFM for each request (what the pool must return for that id)."""
    return [tfm.check(r) for r in requests]


def _check_all_once(results, expected, n):
    ids = [rid for rid, _ in results]
    assert sorted(ids) == list(range(n)), "every request answered exactly once"
    for rid, res in results:
        assert (res.feasible, res.reason) == (expected[rid].feasible, expected[rid].reason), (rid, res.message)


def _get_raw(bus, key, payload, timeout=10.0):
    """One raw get; returns its replies once it has ended."""
    replies, done = [], threading.Event()
    bus.get(key, Callback(replies.append, done.set), payload=payload, timeout=timeout)
    assert done.wait(timeout + 5)
    return replies


def test_two_workers_answer_every_request_once(bus, run_name, worker_procs, requests, expected):
    worker_procs("w0"), worker_procs("w1")
    with Dispatcher(bus, run_name) as d:
        assert d.wait_for_workers(2, timeout=60)
        for i, r in enumerate(requests):
            d.submit(i, r)
        results = d.wait_all(timeout=120)
        results += d.poll(0.3)  # nothing may arrive late
        st = d.stats()
    _check_all_once(results, expected, len(requests))
    assert {res.reason.value for _, res in results} >= {"ok", "kinematic_end"}, "a mix of verdicts"
    assert st["duplicates"] == 0 and st["gave_up"] == 0 and st["pending"] == 0
    for wid in ("w0", "w1"):
        assert st["workers"][wid]["answered"] >= 40, st  # both used, roughly evenly
    assert st["workers"]["w0"]["answered"] + st["workers"]["w1"]["answered"] == 200


def test_killed_worker_requests_are_redispatched(bus, run_name, worker_procs, requests, expected):
    w0, _ = worker_procs("w0"), worker_procs("w1")
    n = 120
    with Dispatcher(bus, run_name) as d:
        assert d.wait_for_workers(2, timeout=60)
        for i, r in enumerate(requests[:n]):
            d.submit(i, r)
        results = []
        while len(results) < 20 or d.workers["w0"].outstanding == 0:
            results += d.poll(0.001)
            assert len(results) < n - 10, "w0 never had a request in flight"
        in_flight_at_kill = d.workers["w0"].outstanding
        w0.send_signal(signal.SIGKILL)
        results += d.wait_all(timeout=60)
        results += d.poll(0.3)
        st = d.stats()
    assert w0.wait(5) == -signal.SIGKILL
    assert in_flight_at_kill >= 1
    _check_all_once(results, expected, n)
    # Requests whose get ended with 0 replies were lost with w0 (a reply already on its way when the kill landed
    # is not): each was re-sent once, at once (no timeout), and none delivered twice.
    assert 1 <= st["vanished"] <= in_flight_at_kill and st["workers"]["w0"]["failed"] == st["vanished"]
    assert st["retries"] == st["vanished"] and st["timeouts"] == 0, "re-sent at once, not after a timeout"
    assert st["duplicates"] == 0 and st["gave_up"] == 0
    assert st["workers"]["w0"]["alive"] is False
    assert st["workers"]["w1"]["alive"] is True


def test_malformed_request_gets_error_reply_and_worker_keeps_serving(bus, run_name, worker_procs, requests,
                                                                     expected):
    proc = worker_procs("w0")
    with Dispatcher(bus, run_name) as d:
        assert d.wait_for_workers(1, timeout=60)
    key = P.keys.worker(run_name, "w0")
    good = P.FeasibilityRequest.of(42, requests[0]).transition
    bad_payloads = {
        "garbage": b"\x93not msgpack at all",
        "wrong version": packb({"type": "feas_req", "v": 999, "request_id": 1, "attempt": 0, "transition": good}),
        "wrong type": P.encode(P.Status("actor", "a0", 0.0, "ready")),
        "bad shape": packb({"type": "feas_req", "v": P.SCHEMA_VERSION, "request_id": 7, "attempt": 0,
                            "closed_form_tried": False,
                            "transition": {**good, "stance_feet": good["stance_feet"][:2]}}),
        "empty": b"",
    }
    for what, payload in bad_payloads.items():
        replies = _get_raw(bus, key, payload)
        assert len(replies) == 1 and replies[0].err is not None, what
        err = P.decode(replies[0].err.payload.to_bytes(), expect=P.ErrorReply)
        assert err.code == "malformed" and err.worker_id == "w0", what
        assert err.message, what
    assert err.request_id is None
    shape_err = P.decode(_get_raw(bus, key, bad_payloads["bad shape"])[0].err.payload.to_bytes())
    assert shape_err.request_id == 7 and "stance_feet" in shape_err.message
    # ... and the same worker still answers a good request correctly.
    replies = _get_raw(bus, key, P.encode(P.FeasibilityRequest.of(42, requests[0])))
    assert len(replies) == 1 and replies[0].ok is not None
    rep = P.decode(replies[0].ok.payload.to_bytes(), expect=P.FeasibilityReply)
    assert rep.request_id == 42 and rep.feasibility_result().reason == expected[0].reason
    assert proc.poll() is None


def test_sigterm_shuts_down_cleanly(bus, run_name, worker_procs, requests, expected):
    """SIGTERM mid-stream: the worker withdraws its token, solves what it holds, exits 0; what reaches it after
    the token is gone is answered "busy" and re-sent to the other worker. Nothing is lost or answered twice."""
    w0, w1 = worker_procs("w0"), worker_procs("w1")
    n = 80
    with Dispatcher(bus, run_name) as d:
        assert d.wait_for_workers(2, timeout=60)
        for i, r in enumerate(requests[:n]):
            d.submit(i, r)
        results = []
        while len(results) < 10:
            results += d.poll(0.01)
        w0.send_signal(signal.SIGTERM)
        results += d.wait_all(timeout=60)
        assert w0.wait(15) == 0
        deadline = time.monotonic() + 5
        while d.live_workers() != ["w1"] and time.monotonic() < deadline:
            d.poll(0.05)
        assert d.live_workers() == ["w1"]
        st = d.stats()
        w1.send_signal(signal.SIGTERM)
        assert w1.wait(15) == 0
        while d.live_workers() and time.monotonic() < deadline + 5:
            d.poll(0.05)
        assert d.live_workers() == []
    _check_all_once(results, expected, n)
    assert st["duplicates"] == 0 and st["gave_up"] == 0 and st["timeouts"] == 0
    assert st["vanished"] == 0, "w0 answered what it held before its queryable went"


def test_batched_requests_are_answered_once_even_when_a_worker_leaves(bus, run_name, worker_procs, requests,
                                                                     expected):
    """dispatch_batch 4: gets carry FeasibilityBatch messages; every request gets its own verdict once, also
    across a SIGTERM'd worker (its held batches are solved, what reaches it later is re-sent)."""
    w0, _ = worker_procs("w0"), worker_procs("w1")
    n = 160
    with Dispatcher(bus, run_name, batch=4) as d:
        assert d.wait_for_workers(2, timeout=60)
        for i, r in enumerate(requests[:n]):
            d.submit(i, r)
        assert d.in_flight <= 2 * d.max_in_flight and d.pending == n  # 4 requests per get, not 1
        results = []
        while len(results) < 20:
            results += d.poll(0.01)
        w0.send_signal(signal.SIGTERM)
        results += d.wait_all(timeout=120)
        st = d.stats()
    assert w0.wait(15) == 0
    _check_all_once(results, expected, n)
    assert st["duplicates"] == 0 and st["gave_up"] == 0 and st["malformed"] == 0
    assert st["workers"]["w0"]["answered"] >= 4 and st["workers"]["w1"]["answered"] >= 4, st


def test_a_worker_started_mid_run_joins_the_pool(bus, run_name, worker_procs, requests, expected):
    """Elastic pool: a worker started while requests stream in gets requests within seconds of its token."""
    worker_procs("w0")
    with Dispatcher(bus, run_name) as d:
        assert d.wait_for_workers(1, timeout=60)
        results, n, joined_at = [], 0, None
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            while d.stats()["pending"] < 8:  # a steady stream, as actors make
                d.submit(n, requests[n % len(requests)])
                n += 1
            results += d.poll(0.01)
            if n == 40:
                worker_procs("w1")
            if joined_at is None and "w1" in d.live_workers():
                joined_at = time.monotonic()
            if joined_at is not None and d.stats()["workers"]["w1"]["answered"] >= 20:
                break
        results += d.wait_all(timeout=60)
        st = d.stats()
    assert joined_at is not None, "w1's token never appeared"
    assert st["workers"]["w1"]["answered"] >= 20, st
    assert time.monotonic() - joined_at < 30
    ids = sorted(rid for rid, _ in results)
    assert ids == list(range(n)), "every request answered exactly once"
    for rid, res in results:
        assert res.reason == expected[rid % len(requests)].reason, rid


class _SlowTFM:
    """The real TFM, answering `delay` s late (a hung or overloaded worker)."""

    def __init__(self, tfm, delay):
        self.tfm, self.delay = tfm, delay

    def check(self, request):
        time.sleep(self.delay)
        return self.tfm.check(request)


def test_timeouts_and_busy_answers_are_retried_elsewhere(zenoh_hub, run_name, tfm, requests, expected):
    """Worker "slow" answers after the dispatcher's timeout; worker "tiny" holds one request and answers the
    rest "busy"; "ok" is normal. Every request still completes once, with the right verdict."""
    n = 40
    with open_session(zenoh_hub) as wbus, open_session(zenoh_hub) as dbus:
        workers = [Worker(wbus, run_name, "slow", tfm=_SlowTFM(TFM(), 0.6)).start(),
                   Worker(wbus, run_name, "tiny", tfm=TFM(), queue_size=1).start(),
                   Worker(wbus, run_name, "ok", tfm=TFM()).start()]
        try:
            with Dispatcher(dbus, run_name, max_in_flight=3, timeout=0.3, max_attempts=20) as d:
                assert d.wait_for_workers(3, timeout=10)
                for i, r in enumerate(requests[:n]):
                    d.submit(i, r)
                results = d.wait_all(timeout=60)
                results += d.poll(1.0)  # the slow worker's late replies must not show up
                st = d.stats()
        finally:
            for w in workers:
                w.stop()
    _check_all_once(results, expected, n)
    assert st["workers"]["slow"]["failed"] >= 1 and st["workers"]["slow"]["answered"] == 0
    assert st["workers"]["tiny"]["failed"] >= 1 and st["workers"]["tiny"]["answered"] >= 1
    assert st["retries"] >= st["workers"]["slow"]["failed"] and st["gave_up"] == 0
    assert workers[1].rejected_busy >= 1


def test_duplicate_replies_are_delivered_once(zenoh_hub, run_name, tfm, requests, expected):
    """A rogue worker answers every query twice: the dispatcher delivers the first, drops the second."""
    n = 10
    with open_session(zenoh_hub) as wbus, open_session(zenoh_hub) as dbus:
        key = P.keys.worker(run_name, "twice")

        def on_query(q):
            msg = P.decode(q.payload.to_bytes(), expect=P.FeasibilityRequest)
            body = P.encode(P.FeasibilityReply.of(msg.request_id, tfm.check(msg.transition_request()), "twice"))
            with q:
                q.reply(key, body)
                q.reply(key, body)

        wbus.queryable(key, Callback(on_query))
        wbus.token(P.keys.worker_liveliness(run_name, "twice"))
        with Dispatcher(dbus, run_name) as d:
            assert d.wait_for_workers(1, timeout=10)
            for i, r in enumerate(requests[:n]):
                d.submit(i, r)
            results = d.wait_all(timeout=30)
            results += d.poll(0.5)
            st = d.stats()
    _check_all_once(results, expected, n)
    assert st["duplicates"] == n and st["workers"]["twice"]["answered"] == 2 * n


def test_worker_publishes_metrics(zenoh_hub, run_name, requests):
    with open_session(zenoh_hub) as wbus, open_session(zenoh_hub) as dbus:
        sub = dbus.subscriber(P.keys.metrics(run_name, "worker", "*"), zenoh.handlers.FifoChannel(64))
        with Worker(wbus, run_name, "m0", metrics_period=0.3), Dispatcher(dbus, run_name) as d:
            assert d.wait_for_workers(1, timeout=10)
            for i, r in enumerate(requests[:20]):
                d.submit(i, r)
            assert len(d.wait_all(timeout=30)) == 20
            deadline, seen = time.monotonic() + 5, []
            while time.monotonic() < deadline and sum(m.values["window_served"] for m in seen) < 20:
                s = sub.try_recv()
                if s is None:
                    time.sleep(0.05)
                    continue
                seen.append(P.decode(s.payload.to_bytes(), expect=P.Metrics))
    assert seen and all(m.role == "worker" and m.id == "m0" for m in seen)
    assert sum(m.values["window_served"] for m in seen) == 20
    last = seen[-1].values
    assert last["served"] == 20 and last["errors"] == 0
    busy = [m for m in seen if m.values["window_served"]]
    assert all(0 < m.values["solve_p50"] <= m.values["solve_p95"] < 1.0 for m in busy)
    assert all(0 < m.values["busy_fraction"] <= 1 for m in busy)


# ----- bus plumbing ---------------------------------------------------------------------------------------------
def test_rollouts_and_latest_weights_over_the_bus(zenoh_hub, run_name):
    """A rollout batch put with BLOCK arrives intact; a RingChannel(1) weights subscriber keeps only the newest."""
    import numpy as np
    import torch

    with open_session(zenoh_hub) as learner, open_session(zenoh_hub) as actor:
        rollouts = learner.subscriber(P.keys.rollouts(run_name), zenoh.handlers.FifoChannel(16))
        weights = actor.subscribe_latest(P.keys.weights(run_name))
        time.sleep(0.2)  # let the subscriptions propagate through the router
        T = 256
        batch = P.RolloutBatch("a0", 0, np.full(T, 3), {"obs": np.random.rand(T, 64).astype(np.float32)},
                               {"piles": np.random.rand(2, 600, 3).astype(np.float32)},
                               np.repeat(np.arange(2), T // 2))
        actor.put(P.keys.rollouts(run_name, "a0"), P.encode(batch))  # BLOCK by default
        sample = rollouts.handler.recv()
        assert str(sample.key_expr) == P.keys.rollouts(run_name, "a0")
        got = P.decode(sample.payload.to_bytes(), expect=P.RolloutBatch)
        np.testing.assert_array_equal(got.frames["obs"], batch.frames["obs"])
        np.testing.assert_array_equal(got.fields["piles"], batch.fields["piles"])
        pub = learner.publisher(P.keys.weights(run_name))
        for v in range(5):
            pub.put(P.encode(P.Weights(v, {"w": torch.full((4, 4), float(v))})))
        time.sleep(0.3)
        newest = P.decode(weights.try_recv().payload.to_bytes(), expect=P.Weights, tensors="torch")
        assert newest.version == 4 and torch.equal(newest.state["w"], torch.full((4, 4), 4.0))
        assert weights.try_recv() is None


def test_bus_closes_callback_entities_so_the_interpreter_exits(zenoh_hub, tmp_path):
    """Callback subscribers/queryables left declared hang exit; through `Bus` they are closed."""
    import subprocess
    import sys

    script = tmp_path / "exit.py"
    script.write_text(
        "from zenoh.handlers import Callback\n"
        "from common.bus import open_session\n"
        f"with open_session({zenoh_hub!r}) as b:\n"
        "    b.subscriber('hexapod/x/a', Callback(lambda s: None))\n"
        "    b.queryable('hexapod/x/b', Callback(lambda q: q.drop()))\n"
        "    b.liveliness_subscriber('hexapod/x/alive/*', Callback(lambda s: None))\n"
        "    b.token('hexapod/x/alive/me')\n"
        "print('closed', flush=True)\n"
    )
    from bench.pool import ROOT

    out = subprocess.run([sys.executable, str(script)], cwd=ROOT, capture_output=True, text=True, timeout=30,
                         env={"PYTHONPATH": ROOT, "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0 and "closed" in out.stdout, out.stderr


def test_a_request_marked_closed_form_tried_starts_at_the_path_profiles(zenoh_hub, run_name, tfm, requests,
                                                                        expected):
    """Actors mark what their `pre_decide` left open (`FeasibilityRequest.closed_form_tried`), so the worker does
    not try the closed-form profiles again. The same requests sent unmarked and marked: every verdict is the
    in-process TFM's; unmarked, the closed-form sine profile certifies them, marked a path LP does (a false mark
    costs the worker time, never a verdict)."""
    ids = [i for i, e in enumerate(expected) if e.feasible][:6]
    assert len(ids) == 6 and all("(sine" in expected[i].message for i in ids)
    with open_session(zenoh_hub) as wbus, open_session(zenoh_hub) as dbus:
        with Worker(wbus, run_name, "w0", tfm=tfm), Dispatcher(dbus, run_name) as d:
            assert d.wait_for_workers(1, timeout=10)
            for i in ids:
                d.submit(f"plain{i}", requests[i])
                d.submit(f"marked{i}", requests[i], closed_form_tried=True)
            results = dict(d.wait_all(timeout=60))
    assert len(results) == 2 * len(ids)
    for i in ids:
        plain, marked = results[f"plain{i}"], results[f"marked{i}"]
        assert plain.feasible and marked.feasible
        assert "(sine" in plain.message and "(path" in marked.message, (plain.message, marked.message)


def test_recorded_requests_are_what_actors_send(tfm):
    """bench.pool replays MDP proposals that pass the endpoint check, over all three terrains, reproducibly."""
    from bench.pool import record_requests

    reqs = record_requests(12, seed=3)
    assert len(reqs) == 12 and all(tfm.kinematic_check(r).feasible for r in reqs)
    assert len({round(float(r.stance_feet[:, 2].std()), 6) for r in reqs[4:8]}) > 1, "E2 piles have heights"
    again = record_requests(12, seed=3)
    assert all((a.com1 == b.com1).all() and (a.swing_feet == b.swing_feet).all() for a, b in zip(reqs, again))


def test_regime_requests_are_left_to_the_pool():
    """bench.pool --regime dynamic replays that regime's MDP proposals which the actors' stages (refutation, the
    closed-form certificate profiles) leave undecided: each has the regime's step duration, and the pool decides
    it by a path LP's witness ("path", "tilt", "torque"), the hop bound or an NLP solve."""
    from bench.requests import nlp_requests
    from common.config import regime_robot
    from common.transition import Stage
    from feasibility_workers.certificate import PATH_PROFILES
    from feasibility_workers.tfm import TFM

    robot = regime_robot("dynamic")
    reqs = nlp_requests(6, seed=1, robot=robot)
    tfm = TFM(robot)
    assert len(reqs) == 6 and all(r.duration == robot.step_duration for r in reqs)
    assert all(tfm.kinematic_check(r).feasible and tfm.pre_decide(r) is None for r in reqs)
    for r in reqs:
        res = tfm.check(r)
        assert (res.stage is Stage.NLP or (res.stage is Stage.CERTIFICATE and tfm.witness(r).profile in PATH_PROFILES)
                or (res.stage is Stage.REFUTATION and res.message.startswith("box-limited hop"))), res.message


def test_malformed_and_oversize_queries_do_not_wait_behind_solves(zenoh_hub, run_name, tfm, requests):
    """A worker busy with slow solves answers a malformed or oversize query at once: its reply arrives before
    the replies of the good queries sent just ahead of it, and the good ones are still answered."""
    with open_session(zenoh_hub) as wbus, open_session(zenoh_hub) as qbus:
        worker = Worker(wbus, run_name, "slow", tfm=_SlowTFM(tfm, 0.5)).start()
        key = P.keys.worker(run_name, "slow")
        try:
            time.sleep(0.3)
            order, lock, done = [], threading.Lock(), threading.Semaphore(0)

            def ask(name, payload):
                def got(reply):
                    with lock:
                        order.append((name, reply.ok is not None))
                qbus.get(key, Callback(got, done.release), payload=payload, timeout=10.0)

            for i in range(2):
                ask(f"good{i}", P.encode(P.FeasibilityRequest.of(i, requests[i])))
            time.sleep(0.1)  # both queued: the first is being solved
            ask("garbage", b"\x93not msgpack")
            ask("oversize", bytes(P.MAX_BYTES["feas_req"] + 1))
            for _ in range(4):
                assert done.acquire(timeout=15)
        finally:
            worker.stop()
    # The two refusals are answered on the query thread, each at once: either may come first.
    assert sorted(order[:2]) == [("garbage", False), ("oversize", False)], order
    assert sorted(order[2:]) == [("good0", True), ("good1", True)], order
    assert worker.refused.counts == {"worker": 2}
