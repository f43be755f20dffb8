"""Run the whole training service on this machine (`python -m deploy.local --actors 2 --workers 2`).

The launcher runs the Zenoh router itself (loopback, a free port unless --endpoint), then starts the learner,
N actors and M feasibility workers as separate processes (none with --feasibility kinematic: the actors then
check endpoint kinematics themselves; with tfm the actors also run the TFM's certificate and send the workers
only what it cannot decide, unless --no-actor-certificate; --no-certificate solves every valid step), and prints
one progress line per learner update (steps, env and training steps/s, success rate and reward over the last
100 episodes, workers alive and busy, policy lag, ETA). With --planners N it also starts N planner services
(`deploy.planner` p0 … p<N-1>, the run's regime and the shipped policies), which answer plan requests on the
run's bus while it trains (docs/cluster.md); they take no part in training.

Default --total-steps is 200 000: a fifth of the paper's 1M, enough for the success rate to move on E1, and
finite: about 10–15 minutes on a 2-core machine (bench.pipeline measured 340–410 trained steps/s with 2 workers
and the certificate, 1 or 2 actors, 66 without it; the actors' MDP steps are what limits the rate). Each actor
takes its share of a batch per weights version (frames_ahead), so the actors collect what the learner trains
on rather than frames it would drop as too old. Child logs go to
<logdir>/<name>/logs/, TensorBoard events and checkpoint.pt to <logdir>/<name>/; --resume continues that
checkpoint. At exit the launcher writes <logdir>/<name>/local_summary.json (exit codes, pids, CPU seconds per
role, the steady-state window between the learner's first and last update: training steps/s, worker busy
fraction, CPU per role).

The defaults are the recipe of the shipped policies (`--preset shipped`: three kinematic boxes, Np drawn from
400/500/600, 5 PPO epochs, row minibatches); `--preset paper` is the literal reading of the paper
(common.config.PRESETS). When training ends (or after Ctrl-C, once a checkpoint exists) the final policy is
evaluated on --final-eval episodes (default 50) of a held-out evaluation seed, in parallel, and printed beside
the paper's Table 2 row: the line with "held-out ASR" near the end of the output.

Ctrl-C or SIGTERM: actors, then the learner (it finishes its update and writes a final checkpoint), then the
workers and planners are stopped; exit 0. A second Ctrl-C kills them at once (and skips the evaluation).

Supervision (`deploy.supervisor`): a worker, planner, actor or learner that dies is reported with the end of its
log and started again after a backoff (1 s, doubling per recent restart, at most 30 s); the learner restarts with
--resume from its last checkpoint while actors and workers keep running and pick up its new weights. A slot
that needs more than --restarts restarts in 10 minutes is given up and named; the run stops (exit 1) when the
learner is given up, or when no actor or (tfm) no worker is left (planners given up stop nothing). Restarts are
printed, counted in TensorBoard (supervision/restarts/<role>, via the launcher's Metrics on the bus) and in
local_summary.json, which also holds the frames the actors shipped (their "ledger" Metrics) against the env
steps trained.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import queue
import re
import signal
import sys
import time

from common import protocol as P
from common.bus import free_endpoint, router
from common.cli import add_run_arguments, parser, run_config
from common.config import RunConfig
from common.guard import Refusals, number
from deploy.progress import fmt_eta
from deploy.procs import Child, stop_in_order
from deploy.supervisor import RestartPolicy, Supervisor

STOP_TIMEOUT = {"actor": 20.0, "learner": 300.0, "worker": 20.0, "planner": 20.0}
"""Seconds each role gets to stop after SIGTERM (the learner may be inside an update, a planner inside a
request) before SIGKILL."""
STOP_ORDER = (("actor",), ("learner",), ("worker", "planner"))
"""Roles stopped together, group after group."""


def parse_args(argv=None) -> argparse.Namespace:
    """The launcher's own flags, and `a.rc`: the RunConfig its children get (endpoint and frames_ahead are set by
    `run_config_for` once the router listens)."""
    p = parser("python -m deploy.local", __doc__)
    p.add_argument("--actors", type=int, default=2, help="actor processes")
    p.add_argument("--workers", type=int, default=2, help="feasibility worker processes (tfm only)")
    p.add_argument("--planners", type=int, default=0,
                   help="planner services (deploy.planner p0, p1, ...) on the run's bus; default none")
    add_run_arguments(p, train=("total_steps", "env", "feasibility", "certificate", "regime", "logdir", "name", "resume", "seed",
                                "frames_per_batch", "max_policy_lag", "plan_every", "checkpoint_every",
                                "max_episode_steps"),
                      bus=("actor_certificate",), actor=("envs", "segment"), run_file=False,
                      flags={"envs": "--envs-per-actor"}, defaults={"total_steps": 200_000}, preset=True)
    p.add_argument("--endpoint", default=None, help="router endpoint to listen on (default: a free loopback port)")
    p.add_argument("--learner-threads", type=int, default=1,
                   help="torch threads of the learner (0: torch's default). Default 1: with actors and workers "
                        "busy on the other cores, 2 OpenMP threads made an update 30x slower on 2 cores")
    p.add_argument("--restarts", type=int, default=RestartPolicy().budget,
                   help="restarts allowed per process within 10 minutes before it is given up (0: none; "
                        "default %(default)s)")
    p.add_argument("--final-eval", type=int, default=50, metavar="EPISODES",
                   help="at the end (also after Ctrl-C, once a checkpoint exists) evaluate the final policy on "
                        "this many episodes of a held-out evaluation seed, in parallel, and print it beside the "
                        "paper's Table 2 row (0: none; default %(default)s)")
    p.add_argument("--final-eval-seed", type=int, default=1, help="its evaluation seed (deploy.evaluate)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    a = p.parse_args(argv)
    if a.actors < 1:
        p.error("--actors must be at least 1")
    if a.planners < 0:
        p.error("--planners must be at least 0")
    if a.final_eval < 0:
        p.error("--final-eval must be at least 0")
    rc = run_config(a).named()
    name = rc.train.name
    a.rc = dataclasses.replace(
        rc, train=dataclasses.replace(rc.train, logdir=os.path.abspath(rc.train.logdir)),
        bus=dataclasses.replace(rc.bus, run=re.sub(r"[^A-Za-z0-9_.-]", "_", name)))
    a.run_dir = os.path.join(a.rc.train.logdir, name)
    return a


def run_config_for(a: argparse.Namespace, endpoint: str) -> RunConfig:
    """`a.rc` with the router's endpoint and the actors' frames_ahead: each actor's share of a batch (the
    learner consumes frames_per_batch frames per version) plus what its envs may hold in unfinished segments. The
    actors together then collect about what the learner trains on, instead of frames it would drop as too old;
    an actor left short by a dead peer goes on after actors.actor.RELEASE_AFTER s."""
    ac = a.rc.actor
    ahead = -(-a.rc.train.frames_per_batch // max(1, a.actors)) + ac.envs * ac.segment
    return dataclasses.replace(a.rc, bus=dataclasses.replace(a.rc.bus, endpoint=endpoint),
                               actor=dataclasses.replace(ac, frames_ahead=ahead))


def make_children(a: argparse.Namespace, run_file: str) -> list[Child]:
    """The learner and the actors, workers and planners of `a`, each started with the run's RunConfig file and
    its id."""
    logs = os.path.join(a.run_dir, "logs")
    seed = a.rc.train.seed
    out = [Child("learner", "learner", ["learner.learner", "--run-config", run_file, "--threads", str(a.learner_threads)],
                 os.path.join(logs, "learner.log"))]
    for i in range(a.actors):
        cmd = ["actors.actor", "--run-config", run_file, "--id", f"a{i}", "--seed", str(seed * 1000 + i)]
        out.append(Child(f"actor a{i}", "actor", cmd, os.path.join(logs, f"actor_a{i}.log")))
    out += [worker_child(a, run_file, i) for i in range(a.workers if a.rc.train.feasibility == "tfm" else 0)]
    for i in range(a.planners):  # the run's regime (run.json) and the shipped policies
        cmd = ["deploy.planner", "--run-config", run_file, "--id", f"p{i}"]
        out.append(Child(f"planner p{i}", "planner", cmd, os.path.join(logs, f"planner_p{i}.log")))
    return out


def worker_child(a: argparse.Namespace, run_file: str, i: int) -> Child:
    cmd = ["feasibility_workers.worker", "--run-config", run_file, "--id", f"w{i}"]
    return Child(f"worker w{i}", "worker", cmd, os.path.join(a.run_dir, "logs", f"worker_w{i}.log"))


class Monitor:
    """Learner metrics/status, worker metrics and the actors' ledgers from the bus (callbacks enqueue; `drain`
    on the main thread). Every payload is untrusted: what does not decode or fit is counted and dropped."""

    def __init__(self, bus, run: str):
        from zenoh.handlers import Callback

        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.learner: dict = {}
        self.learner_state = ""
        self.workers: dict[str, dict] = {}
        self.busy = {"busy_s": 0.0, "window_s": 0.0, "counting": False}
        self.shipped: dict[tuple, float] = {}  # (actor id, incarnation) → frames shipped (its ledger)
        self.learners: dict[float, dict] = {}  # learner incarnation → its latest metrics
        self.steps_at_start: float | None = None
        self.refused = Refusals("local")
        self.scale: P.Scale | None = None
        """The latest pool size asked on the control key, until `supervise` applies it."""
        put = lambda s: self.events.put(s.payload.to_bytes())  # noqa: E731
        bus.subscriber(P.keys.metrics(run), Callback(put))
        bus.subscriber(P.keys.status(run), Callback(put))
        bus.subscriber(P.keys.control_workers(run), Callback(put))

    def drain(self) -> None:
        while True:
            try:
                raw = self.events.get_nowait()
            except queue.Empty:
                return
            try:
                self._handle(P.decode(raw, expect=(P.Metrics, P.Status, P.Scale)))
            except Exception as e:  # ProtocolError, or values of the wrong kind
                self.refused.add("metrics", e)

    def _handle(self, m) -> None:
        if isinstance(m, P.Scale):
            self.scale = m
        elif isinstance(m, P.Status):
            if m.role == "learner":
                self.learner_state = m.state
                self.learner.update(m.detail)
                if m.state == "ready" and self.steps_at_start is None:
                    self.steps_at_start = number(m.detail, "env_steps")
        elif m.role == "learner":
            self.learner = m.values
            self.learners[number(m.values, "learner")] = m.values
        elif m.role == "ledger":
            key = (m.id, number(m.values, "incarnation"))
            self.shipped[key] = max(self.shipped.get(key, 0.0), number(m.values, "frames_shipped"))
        elif m.role == "worker":
            self.workers[m.id] = {**m.values, "_t": time.monotonic()}
            if self.busy["counting"]:
                w = number(m.values, "window")
                self.busy["busy_s"] += number(m.values, "busy_fraction") * w
                self.busy["window_s"] += w

    def worker_busy(self) -> float:
        fresh = [w for w in self.workers.values() if time.monotonic() - w["_t"] < 3.0]
        return sum(number(w, "busy_fraction") for w in fresh) / len(fresh) if fresh else float("nan")

    def ledger(self) -> dict:
        """Frames the actors shipped against env steps trained in this launch, duplicates over all learners."""
        final = number(self.learner, "env_steps")
        return {"frames_shipped": sum(self.shipped.values()), "actor_incarnations": len(self.shipped),
                "env_steps_trained": final - (self.steps_at_start or 0.0),
                "duplicates": sum(number(v, "duplicates") for v in self.learners.values()),
                "learner_incarnations": len(self.learners)}


def progress_line(a, mon: Monitor, children: list[Child]) -> str:
    m, nan = mon.learner, float("nan")
    steps = int(number(m, "env_steps"))
    rate = number(m, "train_steps_s") or number(m, "env_steps_s")
    eta = (a.rc.train.total_steps - steps) / rate if rate else float("inf")
    pool = (f"workers {sum(c.alive for c in children if c.role == 'worker')} busy {mon.worker_busy():.2f}"
            if a.rc.train.feasibility == "tfm" else "kinematic (no workers)")
    return (f"[local] upd {int(number(m, 'updates')):4d} | steps {steps}/{a.rc.train.total_steps} | "
            f"env {number(m, 'env_steps_s'):.0f}/s train {number(m, 'train_steps_s'):.0f}/s | "
            f"succ {number(m, 'success_rate', nan):.2f} rew {number(m, 'episode_reward', nan):.1f} "
            f"({int(number(m, 'episodes'))} ep) | {pool} | lag {number(m, 'policy_lag_mean', nan):.2f} | "
            f"ETA {fmt_eta(eta)}")


class _Signals:
    def __init__(self):
        self.count = 0
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handler)

    def _handler(self, signum, frame):
        self.count += 1
        if self.count == 1:
            print(f"\n[local] {signal.Signals(signum).name}: stopping (again to kill)", flush=True)


def supervise(a, children: list[Child], mon: Monitor, sig: _Signals, window: dict, hub) -> tuple[int, str, Supervisor]:
    """Until the learner finishes, a signal, or the run cannot go on: (exit code, reason, supervisor)."""
    learner = next(c for c in children if c.role == "learner")
    sup = Supervisor(children, RestartPolicy(budget=a.restarts), restart_args={"learner": ["--resume"]},
                     expected_exit=lambda c: c.role == "learner" and c.returncode == 0)
    shown = {"upd": -1, "t": time.monotonic()}
    while not sig.count:
        time.sleep(0.5)
        if sig.count:  # a signal during the sleep: what exits from here on is the shutdown, not a death
            break
        finished = learner.returncode == 0
        mon.drain()  # after the exit check: a learner's last metrics arrive before its exit is seen
        for c in children:
            c.sample_cpu()
        if int(number(mon.learner, "updates")) >= 1 and "t0" not in window:  # steady window: first update on
            window.update(t0=time.monotonic(), cpu0=_cpu(children))
            mon.busy["counting"] = True
        _progress(a, mon, children, shown)
        if finished:
            print("[local] learner finished", flush=True)
            return 0, f"learner {mon.learner_state or 'exited'}", sup
        for c, event in sup.poll():
            if event == "died":
                print(f"[local] {c.name} died (exit {c.returncode})\n{c.tail()}", flush=True)
            elif event == "restarted":
                print(f"[local] restarted {c.name} (pid {c.pid}; {sup.restarts()[c.name]} restarts)", flush=True)
            else:
                print(f"[local] {c.name}: {event}", flush=True)
            _put_restarts(hub, a.rc.bus.run, sup)
        if time.monotonic() - shown.get("restarts_put", 0.0) > 3.0 and any(sup.restarts_by_role().values()):
            shown["restarts_put"] = time.monotonic()  # again now and then: a restarted learner missed them
            _put_restarts(hub, a.rc.bus.run, sup)
        _rescale(a, mon, children, sup)
        if not sup.pending("learner"):
            return 1, f"learner given up after {sup.restarts()[learner.name]} restarts", sup
        for role in ("actor", "worker"):  # not "planner": the run goes on without its planners
            if any(c.role == role for c in children) and not sup.pending(role):
                return 1, f"no {role} left", sup
    return 0, "interrupted", sup


MAX_WORKERS = 64
"""Most workers one deploy.local may run (a larger pool spans hosts: docs/cluster.md)."""


def _rescale(a, mon: Monitor, children: list[Child], sup: Supervisor) -> None:
    """Apply the pool size asked on the control key: start workers w<next>, or SIGTERM the newest ones (they
    withdraw their token, finish what they hold, exit 0)."""
    ask, mon.scale = mon.scale, None
    if ask is None:
        return
    active = sup.active("worker")
    if a.rc.train.feasibility != "tfm" or not 1 <= ask.workers <= MAX_WORKERS:
        print(f"[local] refused {ask.sender}'s request for {ask.workers} workers: a {a.rc.train.feasibility} run takes "
              + (f"1 to {MAX_WORKERS}" if a.rc.train.feasibility == "tfm" else "none"), flush=True)
        return
    print(f"[local] {ask.sender} asks for {ask.workers} workers (now {len(active)})", flush=True)
    n = max((int(c.name.rsplit("w", 1)[1]) for c in children if c.role == "worker"), default=-1) + 1
    for i in range(n, n + ask.workers - len(active)):
        c = worker_child(a, a.run_file, i)
        try:
            c.start()
        except OSError as e:
            print(f"[local] could not start {c.name}: {e}", flush=True)
            continue
        children.append(c)
        sup.add(c)
        print(f"[local] started {c.name} (pid {c.pid})", flush=True)
    for c in active[ask.workers:][::-1]:
        sup.retire(c)
        if c.alive:
            c.popen.send_signal(signal.SIGTERM)
        print(f"[local] stopping {c.name} (scaled down)", flush=True)


def _put_restarts(hub, run: str, sup: Supervisor) -> None:
    """The launcher's Metrics: restarts per role (the learner logs them to TensorBoard) and slots given up."""
    values = {f"restarts_{r}": n for r, n in sup.restarts_by_role().items()}
    values["given_up"] = len(sup.given_up())
    try:
        hub.put(P.keys.metrics(run, "launcher", "local"), P.encode(P.Metrics.of("launcher", "local", values)))
    except Exception as e:  # best effort
        print(f"[local] launcher metrics put failed: {e}", flush=True)


def _progress(a, mon: Monitor, children: list[Child], shown: dict) -> None:
    """A line per learner update, and one every 30 s meanwhile."""
    upd = int(mon.learner.get("updates", 0) or 0)
    if not a.quiet and (upd != shown["upd"] or time.monotonic() - shown["t"] > 30):
        print(progress_line(a, mon, children) if mon.learner else "[local] waiting for the learner", flush=True)
        shown.update(upd=upd, t=time.monotonic())


def _cpu(children: list[Child]) -> dict[str, float]:
    """CPU seconds per role so far; the router runs in this launcher, so "router" is the launcher's own."""
    out = {"router": time.process_time()}
    for c in children:
        out[c.role] = out.get(c.role, 0.0) + c.sample_cpu()
    return out


def main(argv=None) -> int:
    a = parse_args(argv)
    run_dir = a.run_dir
    ckpt_path = os.path.join(run_dir, "checkpoint.pt")
    if a.rc.train.resume and os.path.exists(ckpt_path):  # refused once here, not by a learner restarted in a loop
        from learner.ppo import resume_conflict

        try:
            why = resume_conflict(a.rc, ckpt_path)
        except Exception as e:  # noqa: BLE001 - not a checkpoint this learner could load either
            why = f"--resume: cannot read {ckpt_path} ({type(e).__name__}: {e})"
        if why:
            print(f"deploy.local: error: {why}", file=sys.stderr)
            return 2
    os.makedirs(run_dir, exist_ok=True)
    endpoint = a.endpoint = a.endpoint or free_endpoint()
    a.run_file = os.path.join(run_dir, "run.json")
    run_config_for(a, endpoint).save(a.run_file)  # what every child reads (`--run-config`)
    sig = _Signals()
    t_start, window = time.monotonic(), {}
    with router(endpoint) as hub:
        mon = Monitor(hub, a.rc.bus.run)
        children = make_children(a, a.run_file)
        print(f"[local] router on {endpoint}, run {a.rc.bus.run!r}; logs in {os.path.join(run_dir, 'logs')}", flush=True)
        if a.rc.train.feasibility == "kinematic":
            print("[local] feasibility kinematic: the actors check endpoint kinematics themselves, no workers",
                  flush=True)
        print(f"[local] TensorBoard: tensorboard --logdir {a.rc.train.logdir}", flush=True)
        try:
            # workers first: slowest to build; planners last: training does not wait for them
            for c in sorted(children, key=lambda c: (c.role != "worker", c.role == "planner")):
                try:
                    c.start()
                    print(f"[local] started {c.name} (pid {c.pid})", flush=True)
                except OSError as e:
                    print(f"[local] could not start {c.name}: {e}", flush=True)
                    if c.role == "learner":
                        raise
            children = [c for c in children if c.popen is not None]
            code, reason, sup = supervise(a, children, mon, sig, window, hub)
        finally:
            mon.drain()
            mon.busy["counting"] = False
            end = {"t1": time.monotonic(), "cpu1": _cpu(children)}
            by_role = lambda r: [c for c in children if c.role == r]  # noqa: E731
            groups = [([c for r in g for c in by_role(r)], max(STOP_TIMEOUT[r] for r in g)) for g in STOP_ORDER]
            stop_in_order(groups, force=lambda: sig.count > 1)
            mon.drain()
    summary = _summary(a, endpoint, children, mon, window, end, code, reason, time.monotonic() - t_start, sup)
    ckpt_file = os.path.join(run_dir, "checkpoint.pt")
    if a.final_eval and sig.count <= 1 and os.path.isfile(ckpt_file):
        summary["held_out"] = held_out(a, ckpt_file)
    with open(os.path.join(run_dir, "local_summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    learner = next(c for c in children if c.role == "learner")
    print(f"[local] {reason}; exit {code} (learner exit {learner.returncode}); summary "
          f"{os.path.join(run_dir, 'local_summary.json')}", flush=True)
    return code


def held_out(a, checkpoint: str) -> dict:
    """Evaluate the run's final checkpoint on --final-eval episodes of evaluation seed --final-eval-seed (at
    the run's largest Np, in parallel on every core; deploy.evaluate's protocol) and print it beside the paper's
    Table 2 row. Never raises: a failed evaluation is reported, the run's result stands."""
    from deploy.evaluate import evaluate
    from deploy.table2 import PAPER

    t = a.rc.train
    t0 = time.monotonic()
    print(f"[local] evaluating the final policy: {a.final_eval} episodes of held-out evaluation seed "
          f"{a.final_eval_seed}, {t.env} Np {t.n_piles}", flush=True)
    try:
        res = evaluate(checkpoint, t.env, t.n_piles, a.final_eval, a.final_eval_seed, t.feasibility,
                       workers=min(os.cpu_count() or 1, a.final_eval), regime=t.regime)
    except Exception as e:  # noqa: BLE001 - the training result stands; say why there is no evaluation
        print(f"[local] held-out evaluation failed: {type(e).__name__}: {e}", flush=True)
        return {"error": f"{type(e).__name__}: {e}"}
    agg = res["aggregate"]
    paper = PAPER.get((t.n_piles, t.env, t.feasibility)) if t.regime == "default" else None
    beside = lambda k, f: f" (paper {f.format(paper[k])})" if paper and paper.get(k) is not None else ""  # noqa: E731
    mode = "with TFM" if t.feasibility == "tfm" else "without TFM (kinematic)"
    print(f"[local] held-out ASR {agg['ASR']:.2f}{beside('ASR', '{:.2f}')} | AES {agg['AES']:.3f}"
          f"{beside('AES', '{:.3f}')} | repaired {agg['repaired']:.2f} | {a.final_eval} episodes, evaluation seed "
          f"{a.final_eval_seed}, {t.env} Np {t.n_piles} {mode}, {time.monotonic() - t0:.0f} s", flush=True)
    return {"episodes": a.final_eval, "seed": a.final_eval_seed, "env": t.env, "piles": t.n_piles,
            "aggregate": agg, "paper": paper, "wall_s": time.monotonic() - t0}


def _summary(a, endpoint, children, mon: Monitor, window, end, code, reason, wall, sup: Supervisor) -> dict:
    cpu_total = _cpu(children)
    restarts = sup.restarts()
    out = {"name": a.rc.train.name, "run": a.rc.bus.run, "endpoint": endpoint, "exit_code": code, "reason": reason, "wall_s": wall,
           "feasibility": a.rc.train.feasibility, "actors": a.actors, "workers": sum(c.role == "worker" for c in children),
           "planners": sum(c.role == "planner" for c in children),
           "children": {c.name: {"role": c.role, "pid": c.pid, "pids": c.pids, "exit_code": c.returncode,
                                 "cpu_s": c.cpu_s, "restarts": restarts[c.name]} for c in children},
           "restarts": sup.restarts_by_role(), "given_up": sup.given_up(), "ledger": mon.ledger(),
           "refused_by_launcher": mon.refused.counts,
           "cpu_s": cpu_total, "learner": mon.learner, "learner_state": mon.learner_state}
    if "t0" in window:
        dt = max(end["t1"] - window["t0"], 1e-9)
        cpu = {r: end["cpu1"].get(r, 0.0) - window["cpu0"].get(r, 0.0) for r in end["cpu1"]}
        total = sum(cpu.values()) or 1.0
        out["steady"] = {
            "wall_s": dt, "cpu_s": cpu, "cores": {r: v / dt for r, v in cpu.items()},
            "cpu_share": {r: v / total for r, v in cpu.items()},
            "busy_fraction": (mon.busy["busy_s"] / mon.busy["window_s"]) if mon.busy["window_s"] else None,
            "train_steps_s": mon.learner.get("train_steps_s"),
        }
    return out


if __name__ == "__main__":
    sys.exit(main())
