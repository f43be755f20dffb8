"""The learner process: rollouts in over Zenoh, PPO updates, weights out.

    python -m learner.learner --endpoint tcp/127.0.0.1:7447 --run RUN --total-steps 200000 --name NAME

- Weights: a queryable on `keys.latest_weights` answers the current `Weights` (late-joining actors); after
  every update the new version is put on `keys.weights` (actors keep only the newest, RingChannel(1)).
- Rollouts: a callback subscriber on `keys.rollouts(run)` appends the raw payloads to an unbounded FIFO (never
  drops, never blocks Zenoh's thread during an update); the main loop decodes them, drops duplicates by
  (actor, incarnation, seq), and counts and reports gaps (`Inbox`).
- Batches: segments are buffered by length T; once `--frames-per-batch` frames (B = frames / T rows) are there,
  segments whose oldest frame is more than `--max-policy-lag` versions behind the learner are dropped (a segment
  is the unit: the [B, T] layout needs whole rows) and the newest B rows are assembled
  (`common.rollout.unpack_segments`) and given to `PPOLearner.update`.
- TensorBoard under <logdir>/<name>/: every scalar of deploy.serial (same tags, among them tfm/certified_share,
  tfm/stage/<stage> and tfm/check_ms/<stage> from the frames' "stage" and "check_s"), plus perf/env_steps_s
  (actors' collection rate), perf/feasibility_requests_s, pool/solve_p50_s, pool/solve_p95_s, pool/workers_alive,
  pool/busy_fraction, pool/in_flight (from worker and actor metrics), pool/{retries,timeouts,busy,vanished,
  gave_up} (the actors' dispatcher totals; a gave_up request is a time_limit step no worker answered),
  rollout/policy_lag_{min,mean,max}, rollout/{received_frames,dropped_lag,duplicates,gaps}. Checkpoints
  (atomic) every --checkpoint-every updates and at exit; --resume continues from <logdir>/<name>/checkpoint.pt.
- Untrusted input: a rollout that does not decode or does not fit the segment layout (`check_segment`), and a
  metrics message that does not decode or holds the wrong kinds of values, is refused and counted
  (bus/refused/<family>, with the actors' and workers' own counts); checkpoint writes that fail are logged and
  retried after the next update.
- Restarts: the learner's incarnation (random per process) goes out with its weights; segments acted for
  another one, or with a version it has not published yet, are stale and dropped (rollout/stale); a resumed
  learner purges the TensorBoard events after its checkpoint's step. The launcher's restart counts arrive as its
  Metrics and are logged as supervision/restarts/<role>.
- Metrics (`keys.metrics(run, "learner", "learner")`, ~1 s) and Status ("ready", "done", "stopped") for the
  launcher. After --total-steps env steps have been trained on: final checkpoint, status "done", exit 0.
  SIGTERM/SIGINT: finish the running update, checkpoint, status "stopped", exit 0.
"""

from __future__ import annotations

import os

from common.threads import learner_threads  # noqa: E402

learner_threads()  # before torch loads (see common/threads.py)

import argparse  # noqa: E402
import math  # noqa: E402
import queue
import sys
import time
from collections import defaultdict, deque
from dataclasses import asdict

import torch

from common import protocol as P
from common.cli import add_run_arguments, parser, run_config
from common.config import RunConfig
from common.guard import Refusals, finite, number
from common.lifecycle import StopFlag
from learner.plan_view import PlanView, log_plan

LEARNER_ID = "learner"


# ----- rollouts in ------------------------------------------------------------------------------------------------
class Inbox:
    """Raw rollout payloads from a Zenoh callback into a FIFO; `drain` decodes, checks and deduplicates them.

    Per (actor, incarnation) it tracks the next expected seq: a higher seq records a gap (missing seqs), a lower
    one is accepted only if it was missing (late), otherwise it is a duplicate and dropped. The first seq seen of
    a source starts its count (a learner restarted mid-run meets actors at seq > 0). Every payload is untrusted:
    one that does not decode, or (with `layout`) cannot be trained on (`common.rollout.check_segment`), is refused
    and counted; a segment acted for another learner incarnation, or with a version this learner has not
    published yet, is `stale` (left over from before a learner restart) and dropped."""

    def __init__(self, layout: dict | None = None, learner: int | None = None, refused: Refusals | None = None):
        self.fifo: queue.SimpleQueue = queue.SimpleQueue()
        self.layout, self.learner = layout, learner
        self.next_seq: dict[tuple, int] = {}
        self.missing: dict[tuple, set] = defaultdict(set)
        self.received = self.frames = self.duplicates = self.gaps = self.late = self.stale = 0
        self.refused = refused or Refusals("learner")

    def on_sample(self, sample) -> None:  # Zenoh thread: enqueue only
        self.fifo.put(sample.payload.to_bytes())

    def accept(self, msg: P.RolloutBatch) -> bool:
        src = (msg.actor_id, msg.info.get("incarnation", 0))
        nxt = self.next_seq.get(src, msg.seq)
        if msg.seq >= nxt:
            if msg.seq > nxt:
                self.gaps += msg.seq - nxt
                self.missing[src].update(range(nxt, msg.seq))
                print(f"[learner] gap: {msg.actor_id} seq {nxt}..{msg.seq - 1} missing", file=sys.stderr, flush=True)
            self.next_seq[src] = msg.seq + 1
        elif msg.seq in self.missing[src]:
            self.missing[src].discard(msg.seq)
            self.gaps -= 1
            self.late += 1
        else:
            self.duplicates += 1
            return False
        self.received += 1
        self.frames += len(msg.policy_version)
        return True

    def drain(self, timeout: float = 0.0, limit: int = 10_000, version: int | None = None) -> list[P.RolloutBatch]:
        """New segments in arrival order; waits up to `timeout` s for the first. `version`: the learner's
        current one (newer frames are stale)."""
        from common.rollout import check_segment

        out = []
        for _ in range(limit):
            try:
                raw = self.fifo.get(timeout=timeout) if not out and timeout > 0 else self.fifo.get_nowait()
            except queue.Empty:
                break
            try:
                msg = P.decode(raw, expect=P.RolloutBatch)
                if self.layout is not None:
                    check_segment(msg, self.layout)
            except P.ProtocolError as e:
                self.refused.add("rollouts", e)
                continue
            if not self.accept(msg):  # a duplicate (stale ones count in the sequence too: no false gaps)
                continue
            if self._stale(msg, version):
                self.stale += 1
            else:
                out.append(msg)
        return out

    def _stale(self, msg: P.RolloutBatch, version: int | None) -> bool:
        if self.learner is not None and msg.info.get("learner") != self.learner:
            return True
        return version is not None and len(msg.policy_version) > 0 and int(msg.policy_version.max()) > version


class SegmentBuffer:
    """Segments waiting for an update, bucketed by length."""

    def __init__(self, frames_per_batch: int, max_lag: int):
        self.frames_per_batch, self.max_lag = frames_per_batch, max_lag
        self.buckets: dict[int, deque] = defaultdict(deque)
        self.dropped_frames = 0

    def add(self, msg: P.RolloutBatch) -> None:
        self.buckets[len(msg.policy_version)].append(msg)

    def rows(self, T: int) -> int:
        return max(1, round(self.frames_per_batch / T))

    @property
    def frames(self) -> int:
        return sum(T * len(b) for T, b in self.buckets.items())

    def take(self, version: int) -> list[P.RolloutBatch] | None:
        """Drop segments older than max_lag; then B rows of one length if available (oldest first), else None."""
        for T, b in self.buckets.items():
            keep = deque(m for m in b if version - int(m.policy_version.min()) <= self.max_lag)
            self.dropped_frames += T * (len(b) - len(keep))
            self.buckets[T] = keep
        for T, b in self.buckets.items():
            if len(b) >= self.rows(T):
                return [b.popleft() for _ in range(self.rows(T))]
        return None


# ----- what the other processes report ----------------------------------------------------------------------------
DISPATCH_COUNTERS = ("retries", "timeouts", "busy", "vanished", "gave_up")
"""Dispatcher counters (actors' `Dispatcher.stats()`) logged as pool/<name>."""
ENV_RATE_WINDOW = 10.0
"""Seconds over which the actors' collection rate is measured from their step totals."""


class Telemetry:
    """Worker and actor metrics (FIFO from a callback), worker liveliness; aggregated per logging window."""

    def __init__(self, refused: Refusals | None = None):
        self.fifo: queue.SimpleQueue = queue.SimpleQueue()
        self.workers_alive: set[str] = set()
        self.actors: dict[str, tuple[float, dict]] = {}  # id → (receipt time, latest values)
        self.workers: dict[str, tuple[float, dict]] = {}
        self._steps: dict[str, deque] = {}  # actor id → (send time, env steps so far) of recent reports
        self._win = defaultdict(float)
        self._p50: list[float] = []
        self._p95: list[float] = []
        self.launcher: dict = {}
        """The launcher's latest Metrics values (restarts per role, see deploy.supervisor)."""
        self.refused = refused or Refusals("learner")

    def on_metrics(self, sample) -> None:  # Zenoh thread
        self.fifo.put(("m", sample.payload.to_bytes()))

    def on_liveliness(self, sample) -> None:  # Zenoh thread
        from zenoh import SampleKind

        self.fifo.put(("alive", P.keys.worker_id(sample.key_expr), sample.kind == SampleKind.PUT))

    def drain(self) -> None:
        while True:
            try:
                ev = self.fifo.get_nowait()
            except queue.Empty:
                return
            if ev[0] == "alive":
                (self.workers_alive.add if ev[2] else self.workers_alive.discard)(ev[1])
                continue
            try:
                self._metrics(P.decode(ev[1], expect=P.Metrics))
            except Exception as e:  # ProtocolError, or a value of the wrong kind: untrusted input never raises
                self.refused.add("metrics", e)

    def _metrics(self, m: P.Metrics) -> None:
        now, v = time.monotonic(), m.values
        if m.role == "worker":
            self.workers[m.id] = (now, v)
            window = number(v, "window")
            self._win["served"] += number(v, "window_served")
            self._win["window"] += window
            self._win["busy"] += number(v, "busy_fraction") * window
            if number(v, "window_served"):
                self._p50.append(number(v, "solve_p50"))
                self._p95.append(number(v, "solve_p95"))
        elif m.role == "actor":
            self.actors[m.id] = (now, v)
            hist = self._steps.setdefault(m.id, deque())
            sent = finite(m.time, now)
            if "env_steps" in v and (not hist or sent > hist[-1][0]):
                hist.append((sent, number(v, "env_steps")))  # the sender's clock: reports that queued while
            while len(hist) > 1 and hist[0][0] < sent - ENV_RATE_WINDOW:  # the learner was busy arrive
                hist.popleft()  # together but were sent a second apart
        elif m.role == "launcher":
            self.launcher = v

    def fresh(self, table: dict, age: float = 3.0) -> list[dict]:
        now = time.monotonic()
        return [v for t, v in table.values() if now - t <= age]

    def env_steps_rate(self) -> float:
        """Env steps/s of the fresh actors over the last ENV_RATE_WINDOW s, from their step totals. An actor's
        own per-second rate reads 0 whenever it waits for the learner's weights, which it does for most of the
        second after each update once the learner is the bottleneck; an actor with one report counts that rate."""
        now, rate = time.monotonic(), 0.0
        for aid, (t, values) in self.actors.items():
            if now - t > 3.0:
                continue
            hist = self._steps.get(aid, ())
            if len(hist) > 1 and hist[-1][0] > hist[0][0]:
                rate += max(0.0, hist[-1][1] - hist[0][1]) / (hist[-1][0] - hist[0][0])
            else:
                rate += number(values, "env_steps_s")
        return rate

    def snapshot(self) -> dict[str, float]:
        """Aggregates since the last snapshot (pool) and over the latest actor reports."""
        w, out = self._win, {}
        n_workers = max(1, len(self.fresh(self.workers)))
        if w["window"] > 0:
            out["pool/busy_fraction"] = w["busy"] / w["window"]
            out["perf/feasibility_requests_s"] = w["served"] / (w["window"] / n_workers)
        if self._p50:
            out["pool/solve_p50_s"] = sorted(self._p50)[len(self._p50) // 2]
            out["pool/solve_p95_s"] = sorted(self._p95)[len(self._p95) // 2]
        actors = self.fresh(self.actors)
        out["pool/workers_alive"] = float(len(self.workers_alive))
        out["rollout/actors_reporting"] = float(len(actors))
        if actors:
            out["perf/env_steps_s"] = self.env_steps_rate()
            out["pool/in_flight"] = sum(number(a, "dispatcher_in_flight") for a in actors)
            for k in DISPATCH_COUNTERS:  # totals since the actors started
                out[f"pool/{k}"] = sum(number(a, f"dispatcher_{k}") for a in actors)
            if "perf/feasibility_requests_s" not in out:  # kinematic runs: the actors' own checks
                out["perf/feasibility_requests_s"] = sum(number(a, "feasibility_requests_s") for a in actors)
        out.update(self.health())
        self._win, self._p50, self._p95 = defaultdict(float), [], []
        return out

    def health(self) -> dict[str, float]:
        """bus/refused/<family> (refused messages: this learner's own and the latest totals of the actors and
        workers reporting) and supervision/restarts/<role> (the launcher's counts)."""
        refused = defaultdict(float, {k: float(v) for k, v in self.refused.counts.items()})
        for _, values in (*self.actors.values(), *self.workers.values()):
            for k in values:
                if k.startswith("refused_"):
                    refused[k[len("refused_"):]] += number(values, k)
        out = {f"bus/refused/{k}": v for k, v in refused.items()}
        for k in self.launcher:
            if k.startswith("restarts_"):
                out[f"supervision/restarts/{k[len('restarts_'):]}"] = number(self.launcher, k)
        return out


# ----- weights out ------------------------------------------------------------------------------------------------
class WeightsServer:
    """Queryable answering the newest `Weights`, and the publisher of each new version."""

    def __init__(self, bus, run: str, learner: int = 0):
        from zenoh.handlers import Callback

        self.key_latest, self.learner = P.keys.latest_weights(run), learner
        self._payload = b""
        self.pub = bus.publisher(P.keys.weights(run))
        bus.queryable(self.key_latest, Callback(self._on_query))

    def _on_query(self, query) -> None:  # Zenoh thread; the query's payload, if any, is ignored
        payload = self._payload
        try:
            with query:
                if payload:
                    query.reply(self.key_latest, payload)
        except Exception as e:  # the querier gave up, or the session is closing
            print(f"[learner] latest-weights reply failed: {e}", file=sys.stderr, flush=True)

    def publish(self, weights: dict, version: int) -> None:
        self._payload = P.encode(P.Weights(version, weights, self.learner))
        self.pub.put(self._payload)


# ----- the process ------------------------------------------------------------------------------------------------
def parse_args(argv=None) -> tuple[RunConfig, argparse.Namespace]:
    p = parser("python -m learner.learner", __doc__)
    add_run_arguments(p, train=("env", "feasibility", "regime", "total_steps", "logdir", "name", "resume", "seed",
                                "frames_per_batch", "max_policy_lag", "plan_every", "checkpoint_every"),
                      bus=("endpoint", "run", "metrics_period"))
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: leave torch's default)")
    p.add_argument("--config", default=None, help="Zenoh JSON5 config (default deploy/zenoh_client.json5)")
    a = p.parse_args(argv)
    rc = run_config(a).named()
    P.keys.rollouts(rc.bus.run)
    return rc, a


class SteadyClock:
    """Training throughput between update *starts*: a learner waiting for frames starts each update with an
    (almost) empty buffer, so the frames trained on between two starts are the frames collected in between."""

    def __init__(self):
        self.first = self.last = None  # (monotonic time, env steps trained on before that update)

    def update_starts(self, steps: int) -> None:
        self.last = (time.monotonic(), steps)
        self.first = self.first or self.last

    def rates(self) -> dict:
        if self.first is None or self.last[0] <= self.first[0]:
            return {}
        dt, dn = self.last[0] - self.first[0], self.last[1] - self.first[1]
        return {"train_steps_s": dn / dt, "steady_steps": dn, "steady_s": dt}


class LearnerProcess:
    """The learner's state and bus entities; `loop` is the main loop."""

    def __init__(self, rc: RunConfig, bus):
        from torch.utils.tensorboard import SummaryWriter
        from zenoh.handlers import Callback

        from learner.metrics import RunningEpisodes
        from learner.ppo import open_run

        cfg = rc.train
        self.rc, self.cfg, self.run, self.bus = rc, cfg, rc.bus.run, bus
        self.run_dir = os.path.join(cfg.logdir, cfg.name)
        self.ckpt_path = os.path.join(self.run_dir, "checkpoint.pt")
        self.learner, self.counters = open_run(rc, self.run_dir, "learner")
        from common.rollout import segment_layout

        self.incarnation = int.from_bytes(os.urandom(6), "little")
        """Random per learner process, sent with the weights: segments acted for another one are stale."""
        self.refused = Refusals("learner")
        layout = segment_layout(rc.env())
        self.inbox = Inbox(layout, self.incarnation, self.refused)
        self.tele = Telemetry(self.refused)
        self.save_failures = 0
        """Checkpoint writes that failed (disk full, ...): logged, retried after the next update, never fatal."""
        self.buffer = SegmentBuffer(cfg.frames_per_batch, cfg.max_policy_lag)
        self.episodes, self.clock = RunningEpisodes(100), SteadyClock()
        # a resumed learner drops the events its predecessor logged after this checkpoint (it trains them again)
        self.writer = SummaryWriter(self.run_dir, purge_step=int(self.counters["env_steps"]) + 1 if cfg.resume
                                    else None)
        self.plan = PlanView(rc.env()) if cfg.plan_every else None  # built lazily
        self.t0, self.wall0 = time.monotonic(), float(self.counters["wall"])
        self.t_metrics, self.last_lag = 0.0, float("nan")
        # subscribers before the weights queryable: an actor that got weights finds the learner listening
        bus.subscriber(P.keys.rollouts(self.run), Callback(self.inbox.on_sample))
        bus.subscriber(P.keys.metrics(self.run), Callback(self.tele.on_metrics))
        bus.liveliness_subscriber(P.keys.workers_liveliness(self.run), Callback(self.tele.on_liveliness))
        self.weights = WeightsServer(bus, self.run, self.incarnation)
        self.weights.publish(self.learner.export_weights(), self.learner.version)

    @property
    def done(self) -> bool:
        return self.counters["env_steps"] >= self.cfg.total_steps

    def loop(self, stop) -> str:
        """Until total steps ("done") or a stop request ("stopped")."""
        self.status("ready")
        while not stop and not self.done:
            for msg in self.inbox.drain(timeout=0.05, version=self.learner.version):
                self.buffer.add(msg)
            self.tele.drain()
            segs = self.buffer.take(self.learner.version)
            if segs:
                self.train(segs)
                self.t_metrics = 0.0  # report the new update at once
            if time.monotonic() - self.t_metrics >= self.rc.bus.metrics_period:
                self.t_metrics = time.monotonic()
                self.publish_metrics()
        return "done" if self.done else "stopped"

    def train(self, segs: list[P.RolloutBatch]) -> None:
        """One PPO update on B segments; the new weights out; TensorBoard; periodic checkpoint."""
        from common.rollout import unpack_segments
        from learner.metrics import batch_stats, episode_records
        from learner.ppo import count_fields

        pool = self.tele.snapshot()  # before the update: actor reports older than 3 s count as gone
        batch = unpack_segments(segs)
        lag = (self.learner.version - batch["policy_version"]).float()
        bstats = batch_stats(batch)
        self.episodes.add(episode_records(batch))
        self.clock.update_starts(int(self.counters["env_steps"]))
        ustats = self.learner.update(batch)
        self.weights.publish(self.learner.export_weights(), self.learner.version)
        self.counters["env_steps"] = step = int(self.counters["env_steps"]) + batch.numel()
        self.counters["episodes"] = int(self.counters["episodes"]) + int(bstats["episodes"])
        stats = {**bstats, **ustats, "fields": float(count_fields(batch))}
        extra = {**pool, "rollout/policy_lag_min": lag.min().item(),
                 "rollout/policy_lag_mean": lag.mean().item(), "rollout/policy_lag_max": lag.max().item(),
                 "rollout/received_frames": self.inbox.frames, "rollout/dropped_lag": self.buffer.dropped_frames,
                 "rollout/duplicates": self.inbox.duplicates, "rollout/gaps": self.inbox.gaps,
                 "rollout/stale": self.inbox.stale,
                 "perf/update_time_s": ustats["update_time"],
                 "perf/train_steps_s": self.clock.rates().get("train_steps_s", float("nan"))}
        _log(self.writer, step, stats, extra, self.episodes)
        self.last_lag = extra["rollout/policy_lag_mean"]
        ep = self.episodes
        print(f"[learner] upd {self.learner.updates:4d} | steps {step}/{self.cfg.total_steps} | update "
              f"{ustats['update_time']:.1f} s | lag {extra['rollout/policy_lag_mean']:.2f} | succ {ep.success:.2f} "
              f"rew {ep.reward:.1f}", flush=True)
        if self.save_failures or (self.cfg.checkpoint_every and self.learner.updates % self.cfg.checkpoint_every == 0):
            self.save()
        if self.plan is not None and self.learner.updates % self.cfg.plan_every == 0:
            log_plan(self.plan, self.writer, step, self.learner.actor)

    def save(self) -> bool:
        """Write the checkpoint (atomically); a failure is logged and retried after the next update."""
        self.counters["wall"] = self.wall0 + time.monotonic() - self.t0
        try:
            self.learner.save(self.ckpt_path, extra={"counters": dict(self.counters), "train": asdict(self.cfg),
                                                    "env": self.rc.env_switches()})
        except (OSError, RuntimeError) as e:  # disk full, permissions, ...; torch wraps some write errors
            self.save_failures += 1
            print(f"[learner] checkpoint write failed ({self.save_failures} in a row), the previous one stays; "
                  f"retrying after the next update: {e}", file=sys.stderr, flush=True)
            return False
        self.save_failures = 0
        return True

    def status(self, state: str) -> None:
        detail = {"env_steps": int(self.counters["env_steps"]), "updates": self.learner.updates,
                  **self.clock.rates()}
        self.bus.put(P.keys.status(self.run, "learner", LEARNER_ID),
                     P.encode(P.Status("learner", LEARNER_ID, time.time(), state, detail)))

    def publish_metrics(self) -> None:
        self.tele.drain()
        actors = self.tele.fresh(self.tele.actors)
        ib, ep = self.inbox, self.episodes
        v = {"env_steps": int(self.counters["env_steps"]), "total_steps": self.cfg.total_steps,
             "updates": self.learner.updates, "version": self.learner.version, "segments_received": ib.received,
             "frames_received": ib.frames, "buffered": self.buffer.frames, "dropped_lag": self.buffer.dropped_frames,
             "duplicates": ib.duplicates, "gaps": ib.gaps, "workers_alive": len(self.tele.workers_alive),
             "actors_reporting": len(actors), "env_steps_s": self.tele.env_steps_rate(),
             "success_rate": ep.success, "episode_reward": ep.reward, "episodes": ep.total,
             "policy_lag_mean": self.last_lag, "stale": ib.stale, "learner": self.incarnation,
             "checkpoint_failures": self.save_failures, **self.refused.metrics(), **self.clock.rates()}
        v = {k: (None if isinstance(x, float) and not math.isfinite(x) else x) for k, x in v.items()}
        self.bus.put(P.keys.metrics(self.run, "learner", LEARNER_ID),
                     P.encode(P.Metrics.of("learner", LEARNER_ID, v)), block=False)

    def close(self, final: str) -> None:
        """Final checkpoint, last metrics and status."""
        self.save()
        self.writer.close()
        ib = self.inbox
        print(f"[learner] {final}: checkpoint {self.ckpt_path} (update {self.learner.updates}, "
              f"{self.counters['env_steps']} steps; {ib.received} segments, {ib.duplicates} duplicates, "
              f"{ib.gaps} missing, {self.buffer.dropped_frames} frames dropped for lag)", flush=True)
        self.publish_metrics()
        self.status(final)


def run(rc: RunConfig, a: argparse.Namespace) -> int:
    from common.bus import open_session

    stop = StopFlag()
    if a.threads:
        torch.set_num_threads(a.threads)
    with open_session(rc.bus.endpoint, path=a.config) as bus:
        proc = LearnerProcess(rc, bus)
        print(f"[learner] ready: {rc.bus.run} on {rc.bus.endpoint}, v{proc.learner.version}, logging to {proc.run_dir}",
              flush=True)
        final = "stopped"
        try:
            final = proc.loop(stop)
        finally:
            proc.close(final)
    return 0


def _log(writer, step: int, stats: dict, extra: dict, episodes) -> None:
    """deploy.serial's scalars under the same tags, then the distributed ones."""
    from learner.metrics import write_scalars

    write_scalars(writer, step, stats)
    if episodes.buf:
        writer.add_scalar("train/success_rate_100ep", episodes.success, step)
    for tag, v in extra.items():
        if v is not None and math.isfinite(v):
            writer.add_scalar(tag, v, step)
    writer.flush()


def main(argv=None) -> int:
    cfg, a = parse_args(argv)
    return run(cfg, a)


if __name__ == "__main__":
    sys.exit(main())
