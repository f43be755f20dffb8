"""Actor ↔ learner over real Zenoh sessions on loopback (conftest's router), in process: rollouts arrive once each
and in per-actor order, duplicates are dropped, weights reach actors with their version (late joiners too),
segments older than the policy-lag bound are dropped, and a segment is exactly what PPO needs."""

from __future__ import annotations

import functools
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch
from zenoh.handlers import Callback

from actors.actor import Actor, LocalFeasibility, PoolFeasibility, WeightsFollower
from actors.dispatcher import Dispatcher
from common.rollout import REASON_CODES, unpack_segments
from common import protocol as P
from common.bus import open_session
from common.config import EnvConfig, PolicyConfig
from common.policy import export_actor_weights, make_actor
from common.transition import STAGE_CODES
from feasibility_workers.tfm import TFM
from feasibility_workers.worker import Worker
from learner.learner import Inbox, SegmentBuffer, WeightsServer
from learner.ppo import REQUIRED_KEYS

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = EnvConfig(feasibility="kinematic", max_steps=12)
"""Short episodes, so that segments hold several episodes and resets."""
POLICY = PolicyConfig(init_selector_loc=-1.2, init_log_std=(-1.6,))
"""Nearest-pile footholds and small steps: ~40 % of proposals pass the endpoint check and reach the NLP."""


@pytest.fixture(scope="module")
def tfm():
    return TFM(ENV.robot, ENV.tfm)


def make_local_actor(tfm, actor_id, sink, n_envs=2, segment=8, seed=0, version=0, check=None):
    policy = make_actor(POLICY)
    actor = Actor(ENV, actor_id, policy, LocalFeasibility(check or tfm.kinematic_check), sink, n_envs=n_envs,
                  segment=segment, seed=seed)
    actor.set_weights(export_actor_weights(policy, version))
    return actor


def run_until(actor, segments, timeout=60.0):
    deadline = time.monotonic() + timeout
    while actor.seq < segments:
        assert time.monotonic() < deadline, f"only {actor.seq} segments in {timeout} s"
        actor.step()


def drain_until(inbox, n, timeout=10.0):
    out, deadline = [], time.monotonic() + timeout
    while len(out) < n and time.monotonic() < deadline:
        out += inbox.drain(timeout=0.1)
    return out


def test_segment_layout_is_what_ppo_needs(tfm):
    sent = []
    actor = make_local_actor(tfm, "a0", sent.append, n_envs=2, segment=16, version=3)
    run_until(actor, 4)
    msgs = [P.decode(P.encode(m), expect=P.RolloutBatch) for m in sent]  # through the wire codec
    assert msgs[0].fields["knn"].dtype == np.int16 and msgs[0].frames["local_idx"].dtype == np.int16
    batch = unpack_segments(msgs)
    assert batch.batch_size == torch.Size([4, 16])
    keys = batch.keys(include_nested=True)
    assert all(k in keys for k in REQUIRED_KEYS)
    assert (batch["policy_version"] == 3).all()
    nxt, done = batch["next"], batch["next", "done"].squeeze(-1)
    assert done.any(), "segments span episode ends"
    for b in range(4):  # next observation of frame t = observation of frame t+1 within an episode
        for t in range(15):
            same_ep = not done[b, t]
            for k in ("proprio", "local_rel", "local_idx", "field_id"):
                if same_ep:
                    assert torch.equal(nxt[k][b, t], batch[k][b, t + 1]), (b, t, k)
            if done[b, t]:
                assert batch["field_id"][b, t + 1] != batch["field_id"][b, t], "a reset draws a new field"
    assert torch.equal(nxt["piles"], batch["piles"]) and torch.equal(nxt["knn"], batch["knn"])
    steps, success = batch["next", "step_count"].squeeze(-1), batch["next", "success"].squeeze(-1)
    assert steps.max() <= ENV.max_steps
    assert ((steps[done] == ENV.max_steps) | success[done]).all(), "an episode ends at the cap or the target"


def test_actor_waits_for_new_weights_after_frames_ahead_steps(tfm):
    """With frames_ahead = 10 the actor stops acting after 10 steps (plus the verdicts in flight) with one
    weights version, collects nothing more while it waits, and goes on when newer weights arrive."""
    actor = make_local_actor(tfm, "a0", lambda m: None, n_envs=2, segment=4, version=0)
    actor.frames_ahead = 10
    for _ in range(200):
        actor.step(timeout=0.0)
    assert actor.throttled and 10 <= actor.steps <= 10 + 2 and actor.in_flight == 0
    stopped = actor.steps
    actor.set_weights(export_actor_weights(actor.policy, 0))  # the same version again: still waiting
    actor.step(timeout=0.0)
    assert actor.steps == stopped
    actor.set_weights(export_actor_weights(actor.policy, 1))
    for _ in range(5):
        actor.step(timeout=0.0)
    assert actor.steps > stopped


def test_a_released_actor_takes_one_more_share_with_the_weights_it_holds(tfm):
    """`release` (what the process loop calls after RELEASE_AFTER s throttled with no newer weights): another
    frames_ahead steps with the same version, then throttled again."""
    actor = make_local_actor(tfm, "a0", lambda m: None, n_envs=2, segment=4, version=0)
    actor.frames_ahead = 10
    for _ in range(200):
        actor.step(timeout=0.0)
    stopped = actor.steps
    assert actor.throttled
    actor.release()
    assert not actor.throttled
    for _ in range(200):
        actor.step(timeout=0.0)
    assert actor.throttled and stopped + 10 <= actor.steps <= stopped + 10 + 2 and actor.releases == 1
    assert actor.version == 0


def test_rollouts_arrive_once_in_per_actor_order(zenoh_hub, run_name, tfm):
    inbox = Inbox()
    with open_session(zenoh_hub) as learner_bus:
        learner_bus.subscriber(P.keys.rollouts(run_name), Callback(inbox.on_sample))
        time.sleep(0.3)
        with open_session(zenoh_hub) as b0, open_session(zenoh_hub) as b1:
            pubs, sent, actors = {}, {"a0": [], "a1": []}, []

            def sink(aid):
                def put(m):
                    sent[aid].append(P.encode(m))
                    pubs[aid].put(sent[aid][-1])

                return put

            for aid, bus, seed in (("a0", b0, 0), ("a1", b1, 1)):
                pubs[aid] = bus.publisher(P.keys.rollouts(run_name, aid))
                actors.append(make_local_actor(tfm, aid, sink(aid), seed=seed))
            for _ in range(200):  # interleave the two actors
                for a in actors:
                    a.step()
                if min(a.seq for a in actors) >= 6:
                    break
            pubs["a0"].put(sent["a0"][2])  # a re-sent batch
            n = sum(len(v) for v in sent.values())
            got = drain_until(inbox, n)
            got += inbox.drain(timeout=0.5)
    assert len(got) == n and inbox.duplicates == 1 and inbox.gaps == 0
    for aid in ("a0", "a1"):
        seqs = [m.seq for m in got if m.actor_id == aid]
        assert seqs == list(range(len(sent[aid]))), (aid, seqs)


def test_inbox_counts_gaps_and_late_arrivals():
    inbox = Inbox()
    mk = lambda seq, inc=7: P.RolloutBatch("a0", seq, np.zeros(1, np.int64), {"x": np.zeros(1)},  # noqa: E731
                                           {"f": np.zeros(1)}, np.zeros(1, np.int32), {"incarnation": inc})
    assert [inbox.accept(mk(s)) for s in (0, 1, 4, 2, 2, 5)] == [True, True, True, True, False, True]
    assert inbox.gaps == 1 and inbox.late == 1 and inbox.duplicates == 1  # 3 is still missing
    assert inbox.accept(mk(0, inc=8)), "a restarted actor (new incarnation) starts again from 0"


def test_weights_reach_actors_and_late_joiners(zenoh_hub, run_name, tfm):
    stop = threading.Event()
    with open_session(zenoh_hub) as lbus, open_session(zenoh_hub) as abus:
        server = WeightsServer(lbus, run_name)
        reference = make_actor(POLICY)
        server.publish(export_actor_weights(reference, 0), 0)
        follower = WeightsFollower(abus, run_name)
        first = follower.first(stop)
        actor = make_local_actor(tfm, "a0", lambda m: None)
        assert first.version == 0 and actor.set_weights(first.state) == 0
        with torch.no_grad():
            for p in reference.parameters():
                p.add_(0.5)
        time.sleep(0.2)
        for v in (1, 2, 3):  # three versions before the actor looks: it keeps only the newest
            server.publish(export_actor_weights(reference, v), v)
        time.sleep(1.0)
        w = follower.newest()
        assert w is not None and w.version == 3 and follower.newest() is None
        assert actor.set_weights(w.state) == 3
        for (n, p), q in zip(actor.policy.named_parameters(), reference.parameters()):
            assert torch.equal(p, q), n
        with open_session(zenoh_hub) as late_bus:  # a late joiner asks the queryable
            late = WeightsFollower(late_bus, run_name).first(stop)
        assert late.version == 3


def test_malformed_or_misfit_weights_are_refused_not_fatal(zenoh_hub, run_name, tfm):
    """Garbage, a wrong message type and weights of another shape on the weights key: each is refused (counted,
    nothing loaded, the actor's policy unchanged) and well-formed weights after them still arrive."""
    with open_session(zenoh_hub) as lbus, open_session(zenoh_hub) as abus:
        follower = WeightsFollower(abus, run_name)
        actor = make_local_actor(tfm, "a0", lambda m: None)
        actor.set_weights(export_actor_weights(actor.policy, 0))
        before = {k: v.clone() for k, v in actor.policy.state_dict().items()}
        pub = lbus.publisher(P.keys.weights(run_name))
        time.sleep(0.3)
        good = export_actor_weights(make_actor(POLICY), 5)
        misfit = {k: (v[..., :1] if v.ndim else v) for k, v in good.items()}  # every tensor cut to width 1
        for i, payload in enumerate((b"\x93garbage", P.encode(P.Status("x", "y", 0.0, "s")))):
            pub.put(payload)
            deadline = time.monotonic() + 5.0
            while follower.refused.total <= i and time.monotonic() < deadline:
                assert follower.newest() is None  # never raises, never returns a bad message
                time.sleep(0.05)
        assert follower.refused.total == 2
        pub.put(P.encode(P.Weights(4, misfit)))
        w = _wait_weights(follower, 4, timeout=5.0)  # well-formed on the wire, but not this policy's shapes
        with pytest.raises(ValueError, match="do not fit"):
            actor.set_weights(w.state)
        assert actor.version == 0
        assert all(torch.equal(before[k], v) for k, v in actor.policy.state_dict().items()), "nothing half-loaded"
        pub.put(P.encode(P.Weights(5, good)))
        w = _wait_weights(follower, 5)
        assert w is not None and actor.set_weights(w.state) == 5


def test_env_rate_comes_from_step_totals_not_the_last_second(monkeypatch):
    """An actor throttled by a slow learner reports env_steps_s 0 right after each update; the learner's
    collection rate is measured from the step totals over the window instead."""
    from learner import learner as L

    clock = [100.0]
    monkeypatch.setattr(L.time, "monotonic", lambda: clock[0])
    tele = L.Telemetry()
    for t, steps, rate in ((100.0, 0, 300.0), (102.0, 400, 0.0), (104.0, 800, 0.0)):
        clock[0] = t
        tele.fifo.put(("m", P.encode(P.Metrics("actor", "a0", t, {"env_steps": steps, "env_steps_s": rate}))))
        tele.drain()
    assert tele.env_steps_rate() == pytest.approx(200.0)  # 800 steps in 4 s, though the last report said 0
    clock[0] = 120.0
    assert tele.env_steps_rate() == 0.0  # a silent actor no longer counts
    # reports that queued while the learner was busy (a resume, a long update) arrive in one drain: the rate
    # comes from the times they were sent, not from one receipt instant (it read 700,000 steps/s)
    for t, steps in ((121.0, 1000), (122.0, 1300), (123.0, 1600)):
        tele.fifo.put(("m", P.encode(P.Metrics("actor", "a0", t, {"env_steps": steps, "env_steps_s": 0.0}))))
    clock[0] = 123.5
    tele.drain()
    assert tele.env_steps_rate() == pytest.approx(300.0)


def test_segments_beyond_max_lag_are_dropped(tfm):
    sent = []
    actor = make_local_actor(tfm, "a0", sent.append, n_envs=1, segment=4)
    versions = [0, 1, 2, 3, 3, 4]
    for v in versions:  # one segment per version
        actor.set_weights(export_actor_weights(actor.policy, v))
        run_until(actor, actor.seq + 1)
    buf = SegmentBuffer(frames_per_batch=8, max_lag=2)
    for m in sent:
        buf.add(m)
    rows = buf.take(version=4)  # lag 4, 3 dropped; 2 kept; 2 rows of 4 frames, oldest first
    assert [int(m.policy_version.min()) for m in rows] == [2, 3]
    assert buf.dropped_frames == 8
    assert buf.take(version=6) is None and buf.dropped_frames == 8 + 4  # the v3 left is 3 behind: dropped
    assert [int(m.policy_version[0]) for m in buf.buckets[4]] == [4]


def test_mixed_version_segment_is_judged_by_its_oldest_frame(tfm):
    sent = []
    actor = make_local_actor(tfm, "a0", sent.append, n_envs=1, segment=6)
    for v in (1, 2, 3):
        actor.set_weights(export_actor_weights(actor.policy, v))
        for _ in range(2):
            actor.step()
    assert [int(x) for x in sent[0].policy_version] == [1, 1, 2, 2, 3, 3]
    buf = SegmentBuffer(frames_per_batch=6, max_lag=2)
    buf.add(sent[0])
    assert buf.take(version=4) is None and buf.dropped_frames == 6


def _pool_actor_frames(zenoh_hub, run_name, tfm, certify: bool):
    """Run a tfm actor over the pool (an in-process worker) until every verdict is in; (actor's back end, the
    dispatcher's stats, the reason and stage codes of every frame)."""
    sent = []
    with open_session(zenoh_hub) as wbus, open_session(zenoh_hub) as abus:
        with Worker(wbus, run_name, "w0", tfm=tfm):
            with Dispatcher(abus, run_name) as d:
                assert d.wait_for_workers(1, timeout=10)
                feas = PoolFeasibility(d, functools.partial(tfm.pre_decide, certify=certify))
                policy = make_actor(POLICY)
                # the literal selector and no reach repair: an untrained policy proposes unreachable footholds
                env = EnvConfig(max_steps=12, reach_projection=False, selector_mapping="all")
                actor = Actor(env, "a0", policy, feas, sent.append, n_envs=4, segment=8)
                actor.set_weights(export_actor_weights(policy, 0))
                run_until(actor, 6, timeout=120)
                while feas.pending:  # commit the verdicts still out, acting no more
                    for i, result in feas.poll(0.1):
                        actor._commit(i, result)
                st = d.stats()
    frames = [(m.frames["next.reason"][:, 0], m.frames["next.stage"][:, 0]) for m in sent]
    frames += [(np.array([f["reason"] for f in e.frames]), np.array([f["stage"] for f in e.frames]))
               for e in actor.envs]
    return feas, st, np.concatenate([r for r, _ in frames]), np.concatenate([s for _, s in frames])


def test_pool_actor_sends_only_kinematically_valid_requests(zenoh_hub, run_name, tfm):
    """--no-actor-certificate: requests failing the endpoint check never leave the actor; every other one is
    decided on the worker (by its certificate or its NLP); the actor's frames count them exactly."""
    feas, st, reasons, stages = _pool_actor_frames(zenoh_hub, run_name, tfm, certify=False)
    nlp = {REASON_CODES.index(r) for r in ("ok", "dynamics", "time_limit")}
    remote = np.isin(stages, [STAGE_CODES.index("certificate"), STAGE_CODES.index("nlp")])
    assert feas.remote > 0 and st["delivered"] == feas.remote == sum(int(r) in nlp for r in reasons) == remote.sum()
    assert st["workers"]["w0"]["answered"] == feas.remote and feas.stats()["local_rejects"] > 0
    assert (stages == STAGE_CODES.index("certificate")).any()  # the worker's certificate decided some


def test_pool_actor_certifies_locally_and_sends_only_the_rest(zenoh_hub, run_name, tfm):
    """The default: the actor runs the certificate too, so only requests it cannot certify travel, and every
    certified step is accepted without a worker having seen it."""
    feas, st, reasons, stages = _pool_actor_frames(zenoh_hub, run_name, tfm, certify=True)
    certified = stages == STAGE_CODES.index("certificate")
    assert certified.sum() > 0 and np.all(reasons[certified] == REASON_CODES.index("ok"))
    assert feas.remote == st["delivered"] == int((stages == STAGE_CODES.index("nlp")).sum())
    assert st["workers"].get("w0", {}).get("answered", 0) == feas.remote


def test_learner_process_trains_dedupes_and_drops_stale_frames(zenoh_hub, run_name, tfm, tmp_path):
    """`python -m learner.learner` against hand-fed segments: two fresh segments → update 1 (weights v1 put);
    then a segment acted with v0 (lag 1 > --max-policy-lag 0: dropped), a re-sent one (duplicate) and two v1
    segments → update 2 → total steps reached: status "done", exit 0."""
    segs = []
    actor = make_local_actor(tfm, "a0", segs.append, n_envs=1, segment=8)
    run_until(actor, 3)
    actor.set_weights(export_actor_weights(actor.policy, 1))
    run_until(actor, 5)
    assert [int(m.policy_version[0]) for m in segs] == [0, 0, 0, 1, 1]
    cmd = [sys.executable, "-m", "learner.learner", "--endpoint", zenoh_hub, "--run", run_name, "--feasibility",
           "kinematic", "--total-steps", "32", "--frames-per-batch", "16", "--max-policy-lag", "0", "--epochs", "1",
           "--mini-batch", "16", "--threads", "1", "--logdir", str(tmp_path), "--name", "L", "--set",
           "policy.init_selector_loc=-1.2", "policy.init_log_std=-1.6"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": ROOT}, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    learner_msgs = []
    try:
        with open_session(zenoh_hub) as bus:
            bus.subscriber(P.keys.metrics(run_name, "learner"), Callback(
                lambda s: learner_msgs.append(P.decode(s.payload.to_bytes()))))
            bus.subscriber(P.keys.status(run_name, "learner"), Callback(
                lambda s: learner_msgs.append(P.decode(s.payload.to_bytes()))))
            follower = WeightsFollower(bus, run_name)
            first = follower.first(threading.Event())
            assert first.version == 0
            for m in segs:  # acted for this learner (an actor stamps the incarnation of the weights it acts with)
                m.info["learner"] = first.learner
            pub = bus.publisher(P.keys.rollouts(run_name, "a0"))
            time.sleep(0.5)
            for m in segs[:2]:
                pub.put(P.encode(m))
            w = _wait_weights(follower, 1)
            assert w.version == 1
            for m in (segs[2], segs[0], segs[3], segs[4]):
                pub.put(P.encode(m))
            assert _wait_weights(follower, 2).version == 2
            out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out[-3000:]
    status = [m for m in learner_msgs if isinstance(m, P.Status)]
    assert status[-1].state == "done" and status[-1].detail["env_steps"] == 32 and status[-1].detail["updates"] == 2
    last = [m for m in learner_msgs if isinstance(m, P.Metrics)][-1].values
    assert last["dropped_lag"] == 8 and last["duplicates"] == 1 and last["gaps"] == 0
    assert last["frames_received"] == 40, "5 distinct segments of 8 frames"
    assert os.path.exists(tmp_path / "L" / "checkpoint.pt")


def _wait_weights(follower, version, timeout=90.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        w = follower.newest()
        if w is not None and w.version >= version:
            return w
        time.sleep(0.05)
    raise AssertionError(f"no weights v{version} in {timeout} s")


def test_actor_reports_reach_tensorboard_across_a_slow_update(zenoh_hub, run_name, tfm, tmp_path, monkeypatch):
    """An update's pool and actor scalars come from the reports received before it: an update longer than the
    3 s freshness window must not make the actors look gone (it did: long runs had no perf/env_steps_s)."""
    from learner.learner import LearnerProcess, parse_args
    from learner.metrics import read_scalars

    segs = []
    run_until(make_local_actor(tfm, "a0", segs.append, n_envs=1, segment=8), 2)
    cfg, a = parse_args(["--endpoint", zenoh_hub, "--run", run_name, "--feasibility", "kinematic", "--total-steps",
                         "16", "--frames-per-batch", "16", "--epochs", "1", "--mini-batch", "16", "--threads", "1",
                         "--logdir", str(tmp_path), "--name", "L"])
    with open_session(zenoh_hub) as bus:
        lp = LearnerProcess(cfg, bus)
        update = lp.learner.update

        def slow_update(batch):
            time.sleep(3.5)
            return update(batch)

        monkeypatch.setattr(lp.learner, "update", slow_update)
        report = {"env_steps_s": 12.5, "dispatcher_in_flight": 3, "dispatcher_retries": 2, "dispatcher_gave_up": 1}
        lp.tele.fifo.put(("m", P.encode(P.Metrics("actor", "a0", time.time(), report))))
        lp.tele.drain()
        lp.train(segs)
        lp.writer.close()
    tags = read_scalars(tmp_path / "L")
    got = {t: tags[t][0].value for t in ("perf/env_steps_s", "pool/in_flight", "pool/retries", "pool/gave_up")}
    assert got == {"perf/env_steps_s": 12.5, "pool/in_flight": 3.0, "pool/retries": 2.0, "pool/gave_up": 1.0}


# ----- untrusted input and restarts ---------------------------------------------------------------------------
def test_segments_are_checked_against_the_layout_before_training(tfm):
    """A real segment passes `check_segment`; one that decodes but cannot be trained on is refused, with the
    entry named: indices out of range, NaN, an entry missing, another field size, actions outside [-1, 1]."""
    import dataclasses

    from common.rollout import check_segment, segment_layout

    segs = []
    run_until(make_local_actor(tfm, "a0", segs.append, n_envs=1, segment=8), 1)
    layout = segment_layout(ENV)
    good = P.decode(P.encode(segs[0]), expect=P.RolloutBatch)
    check_segment(good, layout)
    f, fl = good.frames, good.fields
    bad = {
        "local_idx": {**f, "local_idx": np.full_like(f["local_idx"], ENV.max_piles)},
        "next.reward": {**f, "next.reward": np.full_like(f["next.reward"], np.nan)},
        "entries": {k: v for k, v in f.items() if k != "action"},
        "action": {**f, "action": f["action"] * 0 + 1.5},
    }
    for what, frames in bad.items():
        with pytest.raises(P.ProtocolError, match=what):
            check_segment(dataclasses.replace(good, frames=frames), layout)
    with pytest.raises(P.ProtocolError, match="fields.piles"):
        check_segment(dataclasses.replace(good, fields={**fl, "piles": fl["piles"][:, :10]}), layout)


def test_inbox_drops_segments_of_another_learner_and_from_the_future():
    """After a learner restart: segments acted for the old learner (another incarnation) or with versions the
    new one has not published are stale; a source first seen at seq > 0 records no gap."""
    inbox = Inbox(learner=11)
    mk = lambda seq, learner=11, v=0: P.encode(P.RolloutBatch(  # noqa: E731
        "a0", seq, np.full(1, v, np.int64), {"x": np.zeros(1)}, {"f": np.zeros(1)}, np.zeros(1, np.int32),
        {"incarnation": 7, "learner": learner}))
    for payload in (mk(40), mk(41, learner=10), mk(42, v=5), mk(43), b"\x93garbage"):
        inbox.fifo.put(payload)
    got = inbox.drain(version=3)
    assert [m.seq for m in got] == [40, 43] and inbox.stale == 2 and inbox.gaps == 0
    assert inbox.refused.counts == {"rollouts": 1}


def test_a_new_learner_discards_the_frames_acted_for_the_old_one(tfm):
    """Weights from another learner incarnation: the unfinished segments' frames are dropped (the new learner
    would find them stale), later segments carry the new incarnation and start clean."""
    segs = []
    actor = make_local_actor(tfm, "a0", segs.append, n_envs=2, segment=8)
    actor.set_weights(export_actor_weights(actor.policy, 3), learner=1)
    run_until(actor, 1)
    while not any(e.frames for e in actor.envs):
        actor.step()
    held = sum(len(e.frames) for e in actor.envs)
    assert segs[0].info["learner"] == 1
    actor.frames_ahead = 1  # throttled now: a new learner's weights must release the actor ...
    assert actor.throttled
    actor.set_weights(export_actor_weights(actor.policy, 3), learner=2)  # ... even at the version it holds
    assert actor.discarded == held and all(not e.frames for e in actor.envs) and not actor.throttled
    actor.frames_ahead = 0
    n = len(segs)
    run_until(actor, n + 2)
    assert all(m.info["learner"] == 2 for m in segs[n:])


def test_weights_going_back_from_the_same_learner_are_refused(zenoh_hub, run_name):
    with open_session(zenoh_hub) as lbus, open_session(zenoh_hub) as abus:
        follower = WeightsFollower(abus, run_name)
        pub = lbus.publisher(P.keys.weights(run_name))
        time.sleep(0.3)
        w = export_actor_weights(make_actor(POLICY), 0)
        pub.put(P.encode(P.Weights(5, w, 1)))
        follower.loaded(_wait_weights(follower, 5, timeout=10))
        pub.put(P.encode(P.Weights(4, w, 1)))  # back, same learner: refused
        deadline = time.monotonic() + 5
        while not follower.refused.total and time.monotonic() < deadline:
            assert follower.newest() is None
            time.sleep(0.05)
        assert follower.refused.counts == {"weights": 1}
        pub.put(P.encode(P.Weights(2, w, 9)))  # back, another learner: a restart, accepted
        assert _wait_weights(follower, 0, timeout=10).learner == 9


def test_failed_checkpoint_write_is_logged_and_retried(zenoh_hub, run_name, tfm, tmp_path, monkeypatch, capsys):
    """Disk full at a checkpoint: the update goes on, the error is logged, the next update writes it."""
    from learner.learner import LearnerProcess, parse_args

    segs = []
    run_until(make_local_actor(tfm, "a0", segs.append, n_envs=1, segment=8), 4)
    cfg, a = parse_args(["--endpoint", zenoh_hub, "--run", run_name, "--feasibility", "kinematic", "--total-steps",
                         "32", "--frames-per-batch", "16", "--epochs", "1", "--mini-batch", "16", "--threads", "1",
                         "--checkpoint-every", "1", "--plan-every", "0", "--logdir", str(tmp_path), "--name", "L"])
    with open_session(zenoh_hub) as bus:
        lp = LearnerProcess(cfg, bus)
        real, calls = lp.learner.save, []

        def disk_full_once(path, extra=None):
            calls.append(path)
            if len(calls) == 1:
                raise OSError(28, "No space left on device")
            return real(path, extra=extra)

        monkeypatch.setattr(lp.learner, "save", disk_full_once)
        lp.train(segs[:2])
        assert lp.save_failures == 1 and not os.path.exists(lp.ckpt_path)
        assert "checkpoint write failed" in capsys.readouterr().err
        lp.train(segs[2:])
        assert lp.save_failures == 0 and len(calls) == 2
        lp.writer.close()
    assert torch.load(lp.ckpt_path, weights_only=True)["extra"]["counters"]["env_steps"] == 32
