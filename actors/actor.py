"""The actor process: N pile environments, batched policy inference, asynchronous feasibility checks, rollouts
shipped to the learner over Zenoh.

    python -m actors.actor --endpoint tcp/127.0.0.1:7447 --run RUN --id a0 --envs 8 --feasibility tfm

Each loop (`Actor.step`): the environments waiting for an action are acted on in one policy batch (stochastic
action, its behaviour log-probability, the policy version); `PileMDP.propose` gives each a proposal; a boundary
proposal (CoM left the field) commits at once; the others go to the feasibility back end, and each env commits
when its verdict comes back. Back ends:

- `PoolFeasibility` ("tfm" over the bus): the TFM's stages before the NLP run here first (`TFM.pre_decide`:
  validation, endpoint check and, unless --no-actor-certificate, the certificate; the same code a worker runs,
  so verdicts are identical); only requests they leave open go to the `Dispatcher`.
  Every env stays in flight; the actor acts as soon as the pool would otherwise run short of work (pending
  requests ≤ live workers × max in flight), so inference runs in batches and no worker idles.
- `LocalFeasibility(check)`: decides in process (`TFM.kinematic_check` for "kinematic"; `TFM.check` for a
  serial "tfm" actor in tests and debugging).

Rollouts: one `RolloutBatch` per env per `--segment` consecutive frames, in the layout of `common.rollout`.
Before each segment put, a `Metrics` of role "ledger" (incarnation, frames shipped so far including it, env
steps) goes out, so the frames the actors claim bound what any learner trained on, even after a kill -9.
"""

from __future__ import annotations

import os

from common.threads import one_thread  # noqa: E402

one_thread()  # before numpy is imported: one core per actor process

import argparse  # noqa: E402
import functools  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
import zlib  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from actors.mdp import PileMDP, State  # noqa: E402
from common import protocol as P  # noqa: E402
from common.cli import add_run_arguments, parser, run_config  # noqa: E402
from common.config import EnvConfig, RunConfig, piles_text  # noqa: E402
from common.guard import Refusals  # noqa: E402
from common.lifecycle import StopFlag  # noqa: E402
from common.rollout import pack_segment, step_outcome  # noqa: E402
from common.transition import FeasibilityResult  # noqa: E402


# ----- feasibility back ends ------------------------------------------------------------------------------------
class LocalFeasibility:
    """Decides in process with `check(request) -> FeasibilityResult`; `poll` returns what `submit` decided."""

    def __init__(self, check):
        self.check = check
        self._done: list = []
        self.submitted = 0

    def submit(self, rid, request) -> None:
        self.submitted += 1
        self._done.append((rid, self.check(request)))

    def poll(self, timeout: float = 0.0) -> list:
        """What `submit` decided; with nothing decided, waits `timeout` s (the caller is idle: a throttled
        actor waiting for weights must not spin)."""
        if not self._done and timeout > 0:
            time.sleep(timeout)
        out, self._done = self._done, []
        return out

    @property
    def pending(self) -> int:
        return len(self._done)

    def capacity(self) -> int:
        return 0

    def stats(self) -> dict:
        return {"submitted": self.submitted}


class PoolFeasibility:
    """The remote TFM: the stages before the NLP here (`pre_decide(request)` → a result, or None when only the
    NLP can decide), then the `Dispatcher` for the requests they leave open. closed_form_tried: pre_decide tries
    the closed-form certificate profiles (so the workers need not try them again)."""

    def __init__(self, dispatcher, pre_decide, closed_form_tried: bool = False):
        self.dispatcher, self.pre_decide, self.closed_form_tried = dispatcher, pre_decide, closed_form_tried
        self._local = LocalFeasibility(pre_decide)
        self.remote = 0

    def submit(self, rid, request) -> None:
        pre = self.pre_decide(request)
        if pre is None:  # only the NLP is left to decide: a worker's job
            self.remote += 1
            self.dispatcher.submit(rid, request, self.closed_form_tried)
        else:
            self._local._done.append((rid, pre))
            self._local.submitted += 1

    def poll(self, timeout: float = 0.0) -> list:
        local = self._local.poll()  # no wait: the dispatcher's poll below does the waiting
        return local + self.dispatcher.poll(0.0 if local else timeout)

    @property
    def pending(self) -> int:
        return self.dispatcher.pending

    def capacity(self) -> int:
        """Requests the live workers can hold without idling (solving + queued)."""
        return len(self.dispatcher.live_workers()) * self.dispatcher.max_in_flight

    def stats(self) -> dict:
        st = self.dispatcher.stats()
        st.pop("workers", None)
        return {**st, "local_rejects": self._local.submitted, "remote": self.remote}


# ----- the actor ----------------------------------------------------------------------------------------------------
@dataclass
class _Env:
    state: State
    obs: dict
    rng: np.random.Generator
    frames: list = field(default_factory=list)
    ep_reward: float = 0.0
    pending: tuple | None = None  # (proposal, action, log_prob, version, learner) waiting for its verdict


class Actor:
    """N pile environments stepped with one policy; usable in process (tests, debugging) with any back end.

    feasibility: `LocalFeasibility` or `PoolFeasibility`. sink: called with each finished `RolloutBatch`.
    policy: an actor from `common.policy.make_actor` (weights via `set_weights`)."""

    def __init__(self, env_cfg: EnvConfig, actor_id: str, policy, feasibility, sink, n_envs: int = 8,
                 segment: int = 64, seed: int = 0, min_batch: int | None = None, frames_ahead: int = 0):
        if env_cfg.max_piles > 32767:
            raise ValueError("pile indices travel as int16: max_piles must be < 32768")
        from common.policy import enable_field_cache

        self.mdp, self.id, self.policy = PileMDP(env_cfg), actor_id, policy
        enable_field_cache(policy, 2 * n_envs)  # each env keeps its field for a whole episode
        self.feas, self.sink, self.segment = feasibility, sink, segment
        self.min_batch = min_batch or n_envs
        self.frames_ahead = frames_ahead
        """Steps taken with one weights version after which the actor stops acting until newer weights are set
        (0: never stops). Frames a slower learner would drop as too old are then not collected at all."""
        self.version = -1
        self.learner = 0
        """Incarnation of the learner whose weights are loaded (`Weights.learner`); frames are kept only while it
        stays the same (a restarted learner's versions start again from its checkpoint)."""
        self.discarded = 0
        """Frames dropped unshipped because the learner they were acted for was replaced."""
        self.steps_at_version = 0
        self.releases = 0
        """Times `release` let a throttled actor go on with the weights it held."""
        self.incarnation = int.from_bytes(os.urandom(6), "little")
        self.seq = 0
        self.shipped = 0
        """Frames handed to the bus in segments (counted by `ship`)."""
        self.steps = self.episodes = self.inferences = 0
        self.infer_time = 0.0
        ss = np.random.SeedSequence([seed, zlib.crc32(actor_id.encode())])
        self.envs = []
        for child in ss.spawn(n_envs):
            rng = np.random.default_rng(child)
            state = self.mdp.reset(int(rng.integers(2**63 - 1)))
            self.envs.append(_Env(state, self.mdp.observe(state), rng))
        torch.manual_seed(int(ss.generate_state(1)[0]))

    def set_weights(self, weights: dict, learner: int | None = None) -> int:
        """Load an `export_actor_weights` dict; returns and records its version. `learner`: the incarnation of
        the learner that sent it (`Weights.learner`); a new one discards the frames of unfinished segments and
        of steps in flight, all acted for the learner that is gone."""
        from common.policy import load_actor_weights

        version = load_actor_weights(self.policy, weights)
        new_learner = learner is not None and learner != self.learner
        if new_learner:
            if self.version >= 0:
                self.discarded += sum(len(e.frames) for e in self.envs)
                for e in self.envs:
                    e.frames = []
            self.learner = learner
        if version != self.version or new_learner:  # a restarted learner may resume at the version we hold
            self.version, self.steps_at_version = version, self.steps
        return self.version

    def release(self) -> None:
        """Let a throttled actor take another `frames_ahead` steps with the weights it holds: the learner's next
        version is overdue (e.g. an actor died and the others' shares cannot fill a batch until it is back)."""
        self.steps_at_version = self.steps
        self.releases += 1

    @property
    def throttled(self) -> bool:
        """True while `frames_ahead` steps have been taken with the current weights (see __init__)."""
        return bool(self.frames_ahead) and self.steps - self.steps_at_version >= self.frames_ahead

    # ----- one loop ---------------------------------------------------------------------------------------------
    def step(self, timeout: float = 0.05) -> None:
        """Act on the envs waiting for an action (when batching them is worth it and the actor is not
        `throttled`), then collect verdicts; blocks up to `timeout` s when there is nothing to act on."""
        act = not self.throttled
        ready = self._ready() if act else []
        if self._worth_acting(ready):
            for i, action, log_prob in zip(ready, *self._infer(ready)):
                env = self.envs[i]
                proposal = self.mdp.propose(env.state, action)
                env.pending = (proposal, action, log_prob, self.version, self.learner)
                if proposal.request is None:  # the CoM left the field: nothing to check
                    self._commit(i, None)
                else:
                    self.feas.submit(i, proposal.request)
        for i, result in self.feas.poll(0.0 if act and self._worth_acting(self._ready()) else timeout):
            self._commit(i, result)

    def _ready(self) -> list[int]:
        return [i for i, e in enumerate(self.envs) if e.pending is None]

    def _worth_acting(self, ready: list[int]) -> bool:
        """All `min_batch` envs are ready, or the pool would run short of work without new requests."""
        return bool(ready) and (len(ready) >= self.min_batch or self.feas.pending <= self.feas.capacity())

    def _infer(self, ready: list[int]):
        from tensordict import TensorDict

        from common.policy import OBS_KEYS

        t0 = time.perf_counter()
        obs = {k: torch.from_numpy(np.stack([self.envs[i].obs[k] for i in ready])) for k in OBS_KEYS}
        with torch.inference_mode():
            out = self.policy(TensorDict(obs, batch_size=[len(ready)]))
        self.infer_time += time.perf_counter() - t0
        self.inferences += 1
        return out["action"].numpy(), out["action_log_prob"].numpy()

    def _commit(self, i: int, result: FeasibilityResult | None) -> None:
        env = self.envs[i]
        proposal, action, log_prob, version, learner = env.pending
        env.pending = None
        step = self.mdp.commit(env.state, proposal, result)
        nobs = self.mdp.observe(step.state)
        env.ep_reward += step.reward
        outcome = step_outcome(step, result, env.state.episode.start_target_dist)
        done = outcome["done"]
        if learner != self.learner:  # acted for a learner that has been replaced since
            self.discarded += 1
        else:
            env.frames.append({
                "episode": env.state.episode, "obs": env.obs, "next": nobs, "action": action, "log_prob": log_prob,
                "version": version, **outcome, "episode_reward": env.ep_reward, "step_count": step.state.step,
            })  # fmt: skip
        self.steps += 1
        if done:
            self.episodes += 1
            env.state = self.mdp.reset(int(env.rng.integers(2**63 - 1)))
            env.obs, env.ep_reward = self.mdp.observe(env.state), 0.0
        else:
            env.state, env.obs = step.state, nobs
        if len(env.frames) >= self.segment:
            info = {"incarnation": self.incarnation, "learner": self.learner, "env": i, "kind": self.mdp.cfg.kind,
                    "feasibility": self.mdp.cfg.feasibility}
            self.sink(pack_segment(self.id, self.seq, env.frames, info))
            self.seq += 1
            env.frames = []

    @property
    def in_flight(self) -> int:
        return sum(e.pending is not None for e in self.envs)


# ----- process ------------------------------------------------------------------------------------------------------
class WeightsFollower:
    """The learner's weights as an actor sees them: `first` asks the learner's queryable (retried until it
    answers: late joiners get the current version), `newest` returns the newest put since the last call (the
    subscription keeps only one: RingChannel(1)), or None. Every payload is untrusted: one that is not a valid
    `Weights`, or whose version goes back while the learner incarnation stays the same, is counted in
    `refused` (per key family, a log line at most every 10 s) and dropped; nothing raises out of the loop."""

    def __init__(self, bus, run: str, who: str = "actor"):
        self.bus, self.key_latest = bus, P.keys.latest_weights(run)
        self.sub = bus.subscribe_latest(P.keys.weights(run))
        self.refused = Refusals(who)
        self.seen: tuple[int, int] | None = None  # (learner, version) of the last weights accepted

    def first(self, stop: threading.Event, timeout: float = 2.0, period: float = 0.5) -> P.Weights | None:
        while not stop.is_set():
            w = self.latest(timeout)
            if w is not None:
                return w
            stop.wait(period)
        return None

    def latest(self, timeout: float = 1.0) -> P.Weights | None:
        """One ask of the learner's queryable: its current weights, or None. A throttled actor asks now and then,
        because the put of a new version can be lost to it (the subscription keeps one sample, and a put by any
        other peer on the key displaces it)."""
        for reply in self.bus.get(self.key_latest, timeout=timeout):
            w = self._read("latest_weights", reply.ok.payload.to_bytes()) if reply.ok is not None else None
            if w is not None:
                return w
        return None

    def newest(self) -> P.Weights | None:
        """The newest acceptable put since the last call, or None."""
        sample = self.sub.try_recv()
        return None if sample is None else self._read("weights", sample.payload.to_bytes())

    def _read(self, family: str, payload: bytes) -> P.Weights | None:
        try:
            w = P.decode(payload, expect=P.Weights)
        except P.ProtocolError as e:
            self.refused.add(family, e)
            return None
        if self.seen is not None and w.learner == self.seen[0] and w.version < self.seen[1]:
            self.refused.add(family, f"version {w.version} after {self.seen[1]} from the same learner {w.learner}")
            return None
        return w

    def loaded(self, w: P.Weights) -> None:
        """`w` was loaded: later versions are compared with it."""
        self.seen = (w.learner, w.version)

class _Rates:
    """Per-period differences of counters, for metrics."""

    def __init__(self):
        self.t, self.last = time.monotonic(), {}

    def __call__(self, counters: dict) -> dict:
        now = time.monotonic()
        dt = max(now - self.t, 1e-9)
        out = {f"{k}_s": (v - self.last.get(k, 0)) / dt for k, v in counters.items()}
        self.t, self.last = now, dict(counters)
        return out


def parse_args(argv=None) -> tuple[RunConfig, argparse.Namespace]:
    p = parser("python -m actors.actor", __doc__)
    p.add_argument("--id", required=True, help="actor id, unique in the run")
    add_run_arguments(p, train=("env", "feasibility", "certificate", "regime", "seed", "max_episode_steps"),
                      bus=("endpoint", "run", "actor_certificate", "metrics_period"),
                      actor=("envs", "segment", "frames_ahead"))
    p.add_argument("--config", default=None, help="Zenoh JSON5 config (default deploy/zenoh_client.json5)")
    a = p.parse_args(argv)
    rc = run_config(a)
    P.keys.rollouts(rc.bus.run, a.id)  # validate names before building anything
    return rc, a


LATEST_PERIOD = 2.0
"""Seconds an actor stays throttled before it asks the learner's latest weights, and between two asks
(`WeightsFollower.latest`)."""
RELEASE_AFTER = 10.0
"""Seconds an actor stays throttled, with no newer weights, before it takes another `frames_ahead` steps with
the ones it holds (`Actor.release`): each actor's share of a batch is its part of the learner's pace, so when an
actor dies the others' shares fall short of a batch until the launcher has restarted it; a PPO update takes
1–5 s."""


def main(argv=None) -> int:
    rc, a = parse_args(argv)
    torch.set_num_threads(1)
    stop = StopFlag()
    from common.bus import open_session
    from common.policy import make_actor
    from feasibility_workers.tfm import TFM, field_bounds

    env_cfg, run, aid, ac = rc.env(), rc.bus.run, a.id, rc.actor
    tfm = TFM(env_cfg.robot, env_cfg.tfm, field_bounds=field_bounds(env_cfg.terrain))
    with open_session(rc.bus.endpoint, path=a.config) as bus:
        weights = WeightsFollower(bus, run)
        first = weights.first(stop.event)
        if first is None:
            return 0
        pub = bus.publisher(P.keys.rollouts(run, aid))  # congestion control BLOCK: experience is never dropped
        dispatcher = None
        if env_cfg.feasibility == "tfm":
            from actors.dispatcher import Dispatcher

            dispatcher = Dispatcher(bus, run, rc.bus)
            feas = PoolFeasibility(dispatcher, functools.partial(tfm.pre_decide, certify=rc.bus.actor_certificate),
                                   closed_form_tried=rc.bus.actor_certificate and tfm.certifier is not None)
        else:
            feas = LocalFeasibility(tfm.kinematic_check)
        actor = Actor(env_cfg, aid, make_actor(rc.policy()), feas, lambda m: ship(bus, run, actor, pub, m),
                      ac.envs, ac.segment, seed=rc.train.seed * 1_000_003 + first.version,  # fresh after a resume
                      frames_ahead=ac.frames_ahead)
        actor.set_weights(first.state, first.learner)
        weights.loaded(first)
        print(f"[actor {aid}] {ac.envs} envs on {env_cfg.kind}/{piles_text(rc.train.piles)}, {env_cfg.feasibility}; "
              f"weights v{actor.version}", flush=True)
        rates, t_metrics, t_asked = _Rates(), time.monotonic(), time.monotonic()
        t_throttled = t_asked
        while not stop:
            w = weights.newest()  # loaded between inference batches
            if not actor.throttled:
                t_asked = t_throttled = time.monotonic()
            elif w is None and time.monotonic() - t_asked >= LATEST_PERIOD:  # throttled that long: ask
                t_asked, w = time.monotonic(), weights.latest()
            if w is None and actor.throttled and time.monotonic() - t_throttled >= RELEASE_AFTER:
                actor.release()
            if w is not None and (w.version, w.learner) != (actor.version, actor.learner):
                try:
                    actor.set_weights(w.state, w.learner)
                    weights.loaded(w)
                except ValueError as e:  # decodes, but does not fit this policy: keep acting with the old
                    weights.refused.add("weights", e)
            seq = actor.seq
            actor.step()
            # Every period, and at once with the first segment: the learner's first update then sees actor
            # metrics (env steps/s, in-flight requests) even in a run shorter than a period.
            if time.monotonic() - t_metrics >= rc.bus.metrics_period or (seq == 0 and actor.seq > 0):
                t_metrics = time.monotonic()
                _publish_metrics(bus, run, actor, feas, rates, weights)
        _publish_metrics(bus, run, actor, feas, rates, weights)  # the final totals
        if dispatcher is not None:
            dispatcher.close()
    print(f"[actor {aid}] stopped after {actor.steps} steps, {actor.seq} segments", flush=True)
    return 0


def ship(bus, run: str, actor: Actor, pub, msg: P.RolloutBatch) -> None:
    """Put one segment, after a "ledger" Metrics claiming the frames shipped so far including it (so what the
    actors claim bounds what the learner can have trained on, even for an actor killed right after a put)."""
    actor.shipped += len(msg.policy_version)
    ledger = {"incarnation": actor.incarnation, "frames_shipped": actor.shipped, "env_steps": actor.steps}
    bus.put(P.keys.metrics(run, "ledger", actor.id), P.encode(P.Metrics.of("ledger", actor.id, ledger)))
    pub.put(P.encode(msg))


def _publish_metrics(bus, run: str, actor: Actor, feas, rates: _Rates, weights: WeightsFollower) -> None:
    st = feas.stats()
    counters = {"env_steps": actor.steps, "episodes": actor.episodes, "segments": actor.seq,
                "feasibility_requests": st.get("remote", st.get("submitted", 0)), "infer_time": actor.infer_time,
                "inferences": actor.inferences}
    values = {**rates(counters), "env_steps": actor.steps, "version": actor.version, "in_flight": actor.in_flight,
              "pool_pending": feas.pending, "incarnation": actor.incarnation, "discarded_frames": actor.discarded,
              "throttle_releases": actor.releases,
              **weights.refused.metrics(), **{f"dispatcher_{k}": v for k, v in st.items()}}
    values["infer_share"] = values.pop("infer_time_s")
    try:
        bus.put(P.keys.metrics(run, "actor", actor.id), P.encode(P.Metrics.of("actor", actor.id, values)),
                block=False)
    except Exception as e:  # metrics are best effort
        print(f"[actor {actor.id}] metrics put failed: {e}", file=sys.stderr, flush=True)


if __name__ == "__main__":
    sys.exit(main())
