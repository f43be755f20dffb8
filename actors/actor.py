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

Rollout layout (one `RolloutBatch` per env per `--segment` consecutive frames; see `pack_segment`):

- fields (once per distinct episode of the segment): "piles" (F, P, 3) float32, "pile_mask" (F, P) bool,
  "knn" (F, P, 5) int16, "field_id" (F, 1) int64; `field_index` (T,) maps each frame to its field.
- frames (T, ...): "local_idx" (3, L) int16, "local_rel" (3, L, 3) float32, "proprio" float32, "action" (8,)
  float32, "action_log_prob" () float32, and the *next* observation and outcome sent explicitly (simplest and
  safe: no reconstruction across episode or segment boundaries): "next.local_idx", "next.local_rel",
  "next.proprio", "next.reward" (1,) float32, "next.done" / "next.terminated" / "next.truncated" (1,) bool,
  "next.accepted" (1,) bool, "next.reason" (1,) int8 (index into REASON_CODES), "next.success" (1,) bool,
  "next.start_dist" (1,) float32 (m), "next.episode_reward" (1,) float32 (running return, as TorchRL's
  RewardSum), "next.step_count" (1,) int16 (steps so far, as StepCounter), "next.stage" (1,) int8 (the TFM
  stage that decided, index into common.transition.STAGE_CODES), "next.check_s" (1,) float32 (its check time,
  s). The field of ("next", ...) is the
  frame's own field (a done step's next observation is the final one of its episode).
- policy_version (T,): learner version of the weights each frame was acted with. info: "incarnation" (random per
  actor process: the learner deduplicates by (actor, incarnation, seq)), "learner" (the incarnation of the
  learner whose weights acted every frame of it: weights from a new learner discard unfinished segments),
  "env", "kind", "feasibility". `check_segment` is what the learner checks before training on one.

Before each segment put, a `Metrics` of role "ledger" (incarnation, frames shipped so far including it, env
steps) goes out, so the frames the actors claim bound what any learner trained on, even after a kill -9.

`unpack_segments` turns a list of same-length segments into the learner's [B, T] TensorDict.
"""

from __future__ import annotations

import os

from common.threads import one_thread  # noqa: E402

one_thread()  # before numpy is imported: one core per actor process

import argparse  # noqa: E402
import functools  # noqa: E402
import signal  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
import zlib  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from actors.mdp import REASON_CODES, PileMDP, State  # noqa: E402
from common import protocol as P  # noqa: E402
from common.guard import Refusals  # noqa: E402
from common.config import BusConfig, EnvConfig, PolicyConfig, TFMConfig, env_piles, piles_arg, piles_text  # noqa: E402
from common.observation import ACTION_DIM  # noqa: E402
from common.transition import STAGE_CODES, FeasibilityResult, stage_and_time  # noqa: E402

FIELD_KEYS = ("piles", "pile_mask", "knn", "field_id")
"""Per-episode observation entries: sent once per segment and episode in `RolloutBatch.fields`."""
STEP_OBS = ("local_idx", "local_rel", "proprio")
"""Per-step observation entries: sent per frame, at t and (as "next.<key>") at t+1."""
OUTCOME = {  # name → (dtype on the wire, dtype on the learner)
    "reward": (np.float32, torch.float32), "done": (np.bool_, torch.bool), "terminated": (np.bool_, torch.bool),
    "truncated": (np.bool_, torch.bool), "accepted": (np.bool_, torch.bool), "reason": (np.int8, torch.int64),
    "success": (np.bool_, torch.bool), "start_dist": (np.float32, torch.float32),
    "episode_reward": (np.float32, torch.float32), "step_count": (np.int16, torch.int64),
    "stage": (np.int8, torch.int64), "check_s": (np.float32, torch.float32),
}
"""("next", name) entries of every frame, each of shape (1,)."""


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
    NLP can decide), then the `Dispatcher` for the requests they leave open."""

    def __init__(self, dispatcher, pre_decide):
        self.dispatcher, self.pre_decide = dispatcher, pre_decide
        self._local = LocalFeasibility(pre_decide)
        self.remote = 0

    def submit(self, rid, request) -> None:
        pre = self.pre_decide(request)
        if pre is None:  # only the NLP is left to decide: a worker's job
            self.remote += 1
            self.dispatcher.submit(rid, request)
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


# ----- segments on the wire -------------------------------------------------------------------------------------
def pack_segment(actor_id: str, seq: int, frames: list[dict], info: dict) -> P.RolloutBatch:
    """One `RolloutBatch` from an env's consecutive frames (dicts made by `Actor._frame`)."""
    episodes, index = {}, []
    for f in frames:
        index.append(episodes.setdefault(f["episode"].field_id, (len(episodes), f["episode"]))[0])
    eps = [ep for _, ep in episodes.values()]
    fields = {
        "piles": np.stack([ep.piles_obs for ep in eps]),
        "pile_mask": np.stack([ep.pile_mask for ep in eps]),
        "knn": np.stack([ep.knn for ep in eps]).astype(np.int16),
        "field_id": np.array([[ep.field_id] for ep in eps], dtype=np.int64),
    }
    out = {}
    for k in STEP_OBS:
        dt = np.int16 if k == "local_idx" else np.float32
        out[k] = np.stack([f["obs"][k] for f in frames]).astype(dt)
        out[f"next.{k}"] = np.stack([f["next"][k] for f in frames]).astype(dt)
    out["action"] = np.stack([f["action"] for f in frames]).astype(np.float32)
    out["action_log_prob"] = np.array([f["log_prob"] for f in frames], dtype=np.float32)
    for k, (dt, _) in OUTCOME.items():
        out[f"next.{k}"] = np.array([[f[k]] for f in frames], dtype=dt)
    return P.RolloutBatch(actor_id, seq, np.array([f["version"] for f in frames], dtype=np.int64), out, fields,
                          np.array(index, dtype=np.int32), info)


def unpack_segments(msgs: list[P.RolloutBatch]):
    """[B, T] TensorDict in TorchRL collector layout (see learner.ppo) from B segments of equal length T.

    Field entries are gathered once from the concatenated fields and shared by the root and ("next", ...).
    "knn" is int32 (the learner's own working dtype); "policy_version" (B, T) is kept at the root for lag stats."""
    from tensordict import TensorDict

    T = len(msgs[0].policy_version)
    if any(len(m.policy_version) != T for m in msgs):
        raise ValueError("segments of one batch must have the same length")
    offsets = np.cumsum([0] + [len(m.fields["field_id"]) for m in msgs[:-1]])
    idx = torch.from_numpy(np.stack([m.field_index.astype(np.int64) + o for m, o in zip(msgs, offsets)]))
    shared = {}
    for k in FIELD_KEYS:
        cat = torch.from_numpy(np.concatenate([m.fields[k] for m in msgs]))
        shared[k] = (cat.to(torch.int32) if k == "knn" else cat)[idx]

    def frames(name, dtype=None):
        t = torch.from_numpy(np.stack([m.frames[name] for m in msgs]))
        return t if dtype is None else t.to(dtype)

    root = {**shared, "action": frames("action"), "action_log_prob": frames("action_log_prob"),
            "policy_version": torch.from_numpy(np.stack([m.policy_version for m in msgs]).astype(np.int64))}
    nxt = dict(shared)
    for k in STEP_OBS:
        dt = torch.int64 if k == "local_idx" else None
        root[k], nxt[k] = frames(k, dt), frames(f"next.{k}", dt)
    for k, (_, dt) in OUTCOME.items():
        nxt[k] = frames(f"next.{k}", dt)
    B = len(msgs)
    return TensorDict({**root, "next": TensorDict(nxt, batch_size=[B, T])}, batch_size=[B, T])


def segment_layout(env_cfg: EnvConfig) -> dict:
    """{"frames" | "fields": {name: (shape after the leading dim, dtype)}} of this env config's segments, taken
    from a real one-frame segment (so it can never disagree with `pack_segment`), and "max_piles"."""
    mdp = PileMDP(env_cfg)
    state = mdp.reset(0)
    obs = mdp.observe(state)
    frame = {"episode": state.episode, "obs": obs, "next": obs, "action": np.zeros(ACTION_DIM), "log_prob": 0.0,
             "version": 0, "done": False, "terminated": False, "truncated": False, "accepted": True, "reason": 0,
             "success": False, "start_dist": 0.0, "reward": 0.0, "episode_reward": 0.0, "step_count": 0,
             "stage": 0, "check_s": 0.0}
    seg = pack_segment("layout", 0, [frame], {})
    sig = lambda d: {k: (v.shape[1:], v.dtype) for k, v in d.items()}  # noqa: E731
    return {"frames": sig(seg.frames), "fields": sig(seg.fields), "max_piles": env_cfg.max_piles}


_INDEX_RANGES = {"local_idx": "piles", "next.local_idx": "piles", "knn": "piles",
                 "next.reason": len(REASON_CODES), "next.stage": len(STAGE_CODES)}


def check_segment(msg: P.RolloutBatch, layout: dict) -> None:
    """Raise ProtocolError unless a decoded `RolloutBatch` can be trained on: exactly the layout's entries with
    its shapes and dtypes, finite floats, actions inside [-1, 1] (the tanh's image), indices in range. The schema
    check of `common.protocol` knows only the message's outer shape; this is what keeps a hostile or corrupted
    segment out of a PPO update."""
    for part in ("frames", "fields"):
        got, want = getattr(msg, part), layout[part]
        if set(got) != set(want):
            raise P.ProtocolError(f"{part}: entries {sorted(got)}, expected {sorted(want)}")
        for k, (shape, dtype) in want.items():
            v = got[k]
            if v.shape[1:] != shape or v.dtype != dtype:
                raise P.ProtocolError(f"{part}.{k}: {v.dtype}{v.shape[1:]} per row, expected {dtype}{shape}")
            if v.dtype.kind == "f" and not np.isfinite(v).all():
                raise P.ProtocolError(f"{part}.{k}: not finite")
            hi = _INDEX_RANGES.get(k)
            if hi is not None:
                hi = layout["max_piles"] if hi == "piles" else hi
                if v.size and (v.min() < 0 or v.max() >= hi):
                    raise P.ProtocolError(f"{part}.{k}: indices outside [0, {hi})")
    if msg.frames["action"].size and np.abs(msg.frames["action"]).max() > 1.0:
        raise P.ProtocolError("frames.action: outside [-1, 1]")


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
        with torch.no_grad():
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
        done = step.terminated or step.truncated
        stage, check_s = stage_and_time(result)
        if learner != self.learner:  # acted for a learner that has been replaced since
            self.discarded += 1
        else:
            env.frames.append({
                "episode": env.state.episode, "obs": env.obs, "next": nobs, "action": action, "log_prob": log_prob,
                "version": version, "reward": step.reward, "done": done, "terminated": step.terminated,
                "truncated": step.truncated, "accepted": step.accepted, "reason": REASON_CODES.index(step.reason),
                "success": step.success, "start_dist": env.state.episode.start_target_dist,
                "episode_reward": env.ep_reward, "step_count": step.state.step, "stage": stage, "check_s": check_s,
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


def parse_args(argv=None) -> argparse.Namespace:
    b = BusConfig()
    p = argparse.ArgumentParser(prog="python -m actors.actor", description=__doc__.split("\n\n")[0])
    p.add_argument("--endpoint", default=b.endpoint, help="router endpoint (default %(default)s)")
    p.add_argument("--run", default=b.run, help="run name (key prefix hexapod/<run>/)")
    p.add_argument("--id", required=True, help="actor id, unique in the run")
    p.add_argument("--envs", type=int, default=8, help="environments stepped by this actor")
    p.add_argument("--env", default="E1", choices=["E1", "E2", "E3", "E4"], help="terrain kind")
    p.add_argument("--piles", type=piles_arg, default="600", metavar="NP[,NP...]",
                   help="piles per field; several (400,500,600): each episode draws one")
    p.add_argument("--feasibility", default="tfm", choices=["tfm", "kinematic"],
                   help="tfm: endpoint check here, NLP on the worker pool; kinematic: endpoint check only")
    p.add_argument("--certificate", action=argparse.BooleanOptionalAction, default=TFMConfig().certificate,
                   help="the TFM's certificate stage before the NLP (default on)")
    p.add_argument("--actor-certificate", action=argparse.BooleanOptionalAction, default=b.actor_certificate,
                   help="tfm: run the certificate here and send only what it cannot decide to the pool "
                        "(default on; off: the endpoint check here, the rest on the workers)")
    p.add_argument("--seed", type=int, default=0, help="seed of the envs' episodes and of action sampling")
    p.add_argument("--segment", type=int, default=64, help="frames per env per RolloutBatch")
    p.add_argument("--max-episode-steps", type=int, default=0, help="episode cap (0: the environment's 300)")
    p.add_argument("--frames-ahead", type=int, default=0,
                   help="stop acting after this many steps with one weights version until newer weights arrive "
                        "(0: never). Frames the learner would drop as too old are then not collected at all")
    p.add_argument("--metrics-period", type=float, default=b.metrics_period, help="seconds between metrics")
    p.add_argument("--set", nargs="*", default=[], metavar="policy.FIELD=VALUE",
                   help="PolicyConfig overrides, as the learner's (ppo.* entries are ignored here)")
    p.add_argument("--config", default=None, help="Zenoh JSON5 config (default deploy/zenoh_client.json5)")
    a = p.parse_args(argv)
    P.keys.rollouts(a.run, a.id)  # validate names before building anything
    return a


LATEST_PERIOD = 2.0
"""Seconds an actor stays throttled before it asks the learner's latest weights, and between two asks
(`WeightsFollower.latest`)."""


def _stop_event() -> threading.Event:
    """Set by SIGTERM / SIGINT, or when the launcher named in HEXAPOD_PARENT_PID is gone (checked by callers)."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def parent_gone() -> bool:
    """True when this process was started by a launcher (HEXAPOD_PARENT_PID) that no longer is its parent."""
    pid = os.environ.get("HEXAPOD_PARENT_PID")
    return bool(pid) and os.getppid() != int(pid)


def main(argv=None) -> int:
    a = parse_args(argv)
    torch.set_num_threads(1)
    stop = _stop_event()
    from common.bus import open_session
    from common.policy import make_actor
    from common.config import parse_overrides
    from feasibility_workers.tfm import TFM

    policy_cfg = PolicyConfig(**parse_overrides(a.set)["policy"])
    over = {"max_steps": a.max_episode_steps} if a.max_episode_steps else {}
    env_cfg = EnvConfig(kind=a.env, feasibility=a.feasibility, **env_piles(a.piles),
                        tfm=TFMConfig(certificate=a.certificate), **over)
    tfm = TFM(env_cfg.robot, env_cfg.tfm)
    with open_session(a.endpoint, path=a.config) as bus:
        weights = WeightsFollower(bus, a.run)
        first = weights.first(stop)
        if first is None:
            return 0
        pub = bus.publisher(P.keys.rollouts(a.run, a.id))  # congestion control BLOCK: experience is never dropped
        dispatcher = None
        if a.feasibility == "tfm":
            from actors.dispatcher import Dispatcher

            dispatcher = Dispatcher(bus, a.run)
            feas = PoolFeasibility(dispatcher, functools.partial(tfm.pre_decide, certify=a.actor_certificate))
        else:
            feas = LocalFeasibility(tfm.kinematic_check)
        actor = Actor(env_cfg, a.id, make_actor(policy_cfg), feas, lambda m: ship(bus, a, actor, pub, m), a.envs,
                      a.segment, seed=a.seed * 1_000_003 + first.version,  # fresh episodes after a resume
                      frames_ahead=a.frames_ahead)
        actor.set_weights(first.state, first.learner)
        weights.loaded(first)
        print(f"[actor {a.id}] {a.envs} envs on {a.env}/{piles_text(a.piles)}, {a.feasibility}; weights v{actor.version}",
              flush=True)
        rates, t_metrics, t_asked = _Rates(), time.monotonic(), time.monotonic()
        while not stop.is_set() and not parent_gone():
            w = weights.newest()  # loaded between inference batches
            if not actor.throttled:
                t_asked = time.monotonic()
            elif w is None and time.monotonic() - t_asked >= LATEST_PERIOD:  # throttled that long: ask
                t_asked, w = time.monotonic(), weights.latest()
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
            if time.monotonic() - t_metrics >= a.metrics_period or (seq == 0 and actor.seq > 0):
                t_metrics = time.monotonic()
                _publish_metrics(bus, a, actor, feas, rates, weights)
        _publish_metrics(bus, a, actor, feas, rates, weights)  # the final totals
        if dispatcher is not None:
            dispatcher.close()
    print(f"[actor {a.id}] stopped after {actor.steps} steps, {actor.seq} segments", flush=True)
    return 0


def ship(bus, a, actor: Actor, pub, msg: P.RolloutBatch) -> None:
    """Put one segment, after a "ledger" Metrics claiming the frames shipped so far including it (so what the
    actors claim bounds what the learner can have trained on, even for an actor killed right after a put)."""
    actor.shipped += len(msg.policy_version)
    ledger = {"incarnation": actor.incarnation, "frames_shipped": actor.shipped, "env_steps": actor.steps}
    bus.put(P.keys.metrics(a.run, "ledger", a.id), P.encode(P.Metrics("ledger", a.id, time.time(), ledger)))
    pub.put(P.encode(msg))


def _publish_metrics(bus, a, actor: Actor, feas, rates: _Rates, weights: WeightsFollower) -> None:
    st = feas.stats()
    counters = {"env_steps": actor.steps, "episodes": actor.episodes, "segments": actor.seq,
                "feasibility_requests": st.get("remote", st.get("submitted", 0)), "infer_time": actor.infer_time,
                "inferences": actor.inferences}
    values = {**rates(counters), "env_steps": actor.steps, "version": actor.version, "in_flight": actor.in_flight,
              "pool_pending": feas.pending, "incarnation": actor.incarnation, "discarded_frames": actor.discarded,
              **weights.refused.metrics(), **{f"dispatcher_{k}": v for k, v in st.items()}}
    values["infer_share"] = values.pop("infer_time_s")
    try:
        bus.put(P.keys.metrics(a.run, "actor", a.id), P.encode(P.Metrics("actor", a.id, time.time(), values)),
                block=False)
    except Exception as e:  # metrics are best effort
        print(f"[actor {a.id}] metrics put failed: {e}", file=sys.stderr, flush=True)


if __name__ == "__main__":
    sys.exit(main())
