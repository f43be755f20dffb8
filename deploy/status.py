"""Live status of a run, from what its processes put on the bus (metrics, status, worker/planner liveliness).

    python -m deploy.status --endpoint tcp/127.0.0.1:7447 --run E1_tfm_600_s0          # refreshing table
    python -m deploy.status --endpoint tls/10.0.0.1:7447 --run R --once --json         # one snapshot, for scripts

Shows the learner (state, policy version, env steps, steps/s, ETA, success rate), every actor (steps/s,
policy version and lag behind the learner, requests in flight), every worker (token alive, busy share, queue,
served, solve p50), every planner (deploy.planner: token alive, requests served, median request latency in
its latest metrics window that served any, busy share, queue, errors) and the launcher's restart counts. A
process is "alive" while its metrics keep coming (`--stale` s), a worker or planner while its liveliness token
exists. Works against any router of the run,
from any host; against a secured router, log in as "monitor" (docs/cluster.md).
"""

from __future__ import annotations

import json
import math
import queue
import sys
import time

from common import protocol as P
from common.bus import open_session
from common.config import BusConfig
from common.guard import Refusals, number
from deploy.progress import fmt_eta
from common.cli import parser


class StatusView:
    """What the bus said about one run. `feed(payload)` takes raw, untrusted metrics/status payloads;
    `token(id, alive, role)` worker (or planner) liveliness; `snapshot()` the JSON-able state now."""

    def __init__(self, run: str, stale_s: float = 5.0, clock=time.monotonic):
        self.run, self.stale_s, self.clock = run, stale_s, clock
        self.metrics: dict[tuple[str, str], tuple[float, dict]] = {}  # (role, id) → (seen, values)
        self.states: dict[tuple[str, str], str] = {}
        self.tokens: dict[tuple[str, str], bool] = {}  # (role, id) → token alive
        self.last_busy: dict[tuple[str, str], dict] = {}
        """(role, id) → its latest metrics whose window served a request (a planner's latency percentiles are
        over its window: an idle window has none)."""
        self.refused = Refusals("status")

    def feed(self, payload: bytes) -> None:
        try:
            m = P.decode(payload, expect=(P.Metrics, P.Status))
        except Exception as e:
            self.refused.add("metrics", e)
            return
        if isinstance(m, P.Status):
            self.states[(m.role, m.id)] = m.state
        else:
            self.metrics[(m.role, m.id)] = (self.clock(), m.values)
            if number(m.values, "window_served") > 0:
                self.last_busy[(m.role, m.id)] = m.values

    def token(self, id: str, alive: bool, role: str = "worker") -> None:
        self.tokens[(role, id)] = alive

    def _pool(self, role: str) -> dict[str, tuple[bool, float, dict]]:
        """id → (token alive, metrics age, metrics) of every worker or planner seen by metrics or token."""
        nan, m = float("nan"), self._of(role)
        ids = set(m) | {i for r, i in self.tokens if r == role}
        return {i: (bool(self.tokens.get((role, i))), *m.get(i, (nan, {}))) for i in sorted(ids)}

    def _of(self, role: str) -> dict[str, tuple[float, dict]]:
        now = self.clock()
        return {i: (now - t, v) for (r, i), (t, v) in self.metrics.items() if r == role}

    def snapshot(self) -> dict:
        nan = float("nan")
        learners = self._of("learner")
        age, lv = next(iter(learners.values()), (nan, {}))
        version = number(lv, "version", nan)
        steps, total, rate = number(lv, "env_steps", nan), number(lv, "total_steps", nan), number(lv, "env_steps_s", nan)
        learner = {"state": self.states.get(("learner", "learner"), "unknown" if not lv else "running"),
                   "alive": age < self.stale_s, "age_s": age, "version": version, "updates": number(lv, "updates", nan),
                   "env_steps": steps, "total_steps": total, "env_steps_s": rate,
                   "eta_s": (total - steps) / rate if rate and rate > 0 else None,
                   "success_rate": number(lv, "success_rate", nan), "policy_lag_mean": number(lv, "policy_lag_mean", nan)}
        actors = {i: {"alive": a < self.stale_s, "age_s": a, "env_steps_s": number(v, "env_steps_s", nan),
                      "version": number(v, "version", nan), "lag": version - number(v, "version", nan),
                      "in_flight": number(v, "in_flight", nan), "pool_pending": number(v, "pool_pending", nan)}
                  for i, (a, v) in sorted(self._of("actor").items())}
        workers = {i: {"alive": alive, "age_s": a, "busy": number(v, "busy_fraction", nan),
                       "queue": number(v, "queue", nan), "served": number(v, "served", nan),
                       "solve_p50_s": number(v, "solve_p50", nan), "state": self.states.get(("worker", i), "")}
                   for i, (alive, a, v) in self._pool("worker").items()}
        planners = {i: {"alive": alive, "age_s": a, "served": number(v, "served", nan),
                        "latency_p50_s": number(self.last_busy.get(("planner", i), {}), "solve_p50", nan),
                        "busy": number(v, "busy_fraction", nan),
                        "queue": number(v, "queue", nan), "errors": number(v, "errors", nan),
                        "state": self.states.get(("planner", i), "")}
                    for i, (alive, a, v) in self._pool("planner").items()}
        launcher = {k: x for _, v in self._of("launcher").values() for k, x in v.items()}
        live_actors = [x for x in actors.values() if x["alive"]]
        out = {"run": self.run, "learner": learner, "actors": actors, "workers": workers, "planners": planners,
               "restarts": {k[len("restarts_"):]: x for k, x in launcher.items() if k.startswith("restarts_")},
               "totals": {"actors_alive": len(live_actors), "workers_alive": sum(w["alive"] for w in workers.values()),
                          "planners_alive": sum(p["alive"] for p in planners.values()),
                          "requests_in_flight": sum(number(x, "pool_pending") for x in live_actors),
                          "actor_env_steps_s": sum(number(x, "env_steps_s") for x in live_actors)},
               "refused": self.refused.counts}
        return _finite(out)


def _finite(x):
    """NaN/inf → None, so the JSON is strict."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    return x


def _f(x, fmt="{:.0f}") -> str:
    return "-" if x is None else fmt.format(x)


def render(s: dict) -> str:
    L, t = s["learner"], s["totals"]
    eta = fmt_eta(L["eta_s"]) if L["eta_s"] is not None else "-"
    lines = [f"run {s['run']}   learner {L['state']}{'' if L['alive'] else ' (silent)'}   version {_f(L['version'])}   "
             f"steps {_f(L['env_steps'])}/{_f(L['total_steps'])}   {_f(L['env_steps_s'])} steps/s   ETA {eta}   "
             f"success {_f(L['success_rate'], '{:.2f}')}   lag {_f(L['policy_lag_mean'], '{:.2f}')}",
             f"actors {t['actors_alive']} alive, {_f(t['actor_env_steps_s'])} steps/s, "
             f"{_f(t['requests_in_flight'])} requests in flight   workers {t['workers_alive']} alive   "
             + (f"planners {t['planners_alive']} alive   " if s["planners"] else "") + "restarts "
             + (", ".join(f"{r} {int(n)}" for r, n in s["restarts"].items()) or "none"),
             "", f"{'actor':<10}{'alive':>6}{'steps/s':>9}{'version':>9}{'lag':>5}{'in flight':>11}{'pool':>6}"]
    for i, x in s["actors"].items():
        lines.append(f"{i:<10}{'yes' if x['alive'] else 'no':>6}{_f(x['env_steps_s']):>9}{_f(x['version']):>9}"
                     f"{_f(x['lag']):>5}{_f(x['in_flight']):>11}{_f(x['pool_pending']):>6}")
    lines += ["", f"{'worker':<10}{'alive':>6}{'busy':>6}{'queue':>7}{'served':>9}{'p50 ms':>8}  state"]
    for i, w in s["workers"].items():
        p50 = None if w["solve_p50_s"] is None else 1e3 * w["solve_p50_s"]
        lines.append(f"{i:<10}{'yes' if w['alive'] else 'no':>6}{_f(w['busy'], '{:.2f}'):>6}{_f(w['queue']):>7}"
                     f"{_f(w['served']):>9}{_f(p50, '{:.1f}'):>8}  {w['state']}")
    if s["planners"]:  # deploy.planner services of the run (deploy.local --planners N)
        lines += ["", f"{'planner':<10}{'alive':>6}{'served':>9}{'p50 s':>8}{'busy':>6}{'queue':>7}{'errors':>8}"
                      "  state"]
        for i, p in s["planners"].items():
            lines.append(f"{i:<10}{'yes' if p['alive'] else 'no':>6}{_f(p['served']):>9}"
                         f"{_f(p['latency_p50_s'], '{:.2f}'):>8}{_f(p['busy'], '{:.2f}'):>6}{_f(p['queue']):>7}"
                         f"{_f(p['errors']):>8}  {p['state']}")
    return "\n".join(lines)


def watch(endpoint: str, run: str, gather_s: float, period_s: float, once: bool, stale_s: float, out,
          fmt=render) -> dict:
    """Subscribe, gather `gather_s`, then print `fmt(snapshot)` every `period_s`; with `once`, return the first
    snapshot instead."""
    from zenoh import SampleKind
    from zenoh.handlers import Callback

    view, events = StatusView(run, stale_s), queue.SimpleQueue()
    with open_session(endpoint) as bus:
        put = lambda s: events.put(("p", s.payload.to_bytes()))  # noqa: E731
        bus.subscriber(P.keys.metrics(run), Callback(put))
        bus.subscriber(P.keys.status(run), Callback(put))
        for role, key in (("worker", P.keys.workers_liveliness(run)), ("planner", P.keys.planner_liveliness(run))):
            bus.liveliness_subscriber(key, Callback(lambda s, role=role: events.put(
                ("t", (P.keys.worker_id(s.key_expr), s.kind == SampleKind.PUT, role)))))
        t_next = time.monotonic() + gather_s
        while True:
            try:
                kind, x = events.get(timeout=max(0.0, t_next - time.monotonic()))
                view.feed(x) if kind == "p" else view.token(*x)
                continue
            except queue.Empty:
                pass
            snap = view.snapshot()
            if once:
                return snap
            tty = fmt is render and getattr(out, "isatty", lambda: False)()
            out.write(("\x1b[H\x1b[2J" if tty else "") + fmt(snap) + "\n")
            out.flush()
            t_next = time.monotonic() + period_s


def main(argv: list[str] | None = None) -> int:
    d = BusConfig()
    ap = parser("python -m deploy.status", __doc__)
    ap.add_argument("--endpoint", default=d.endpoint, help="any router of the run (default %(default)s)")
    ap.add_argument("--run", required=True, help="run name (deploy.local prints it)")
    ap.add_argument("--once", action="store_true", help="print one snapshot and exit")
    ap.add_argument("--json", action="store_true", help="JSON instead of the table")
    ap.add_argument("--gather", type=float, default=3.0, help="seconds of listening before the first print")
    ap.add_argument("--period", type=float, default=2.0, help="seconds between refreshes")
    ap.add_argument("--stale", type=float, default=5.0, help="seconds without metrics before a process is not alive")
    a = ap.parse_args(argv)
    try:
        P.keys.prefix(a.run)
    except ValueError as e:
        ap.error(str(e))
    fmt = json.dumps if a.json else render
    try:
        snap = watch(a.endpoint, a.run, a.gather, a.period, a.once, a.stale, sys.stdout, fmt)
    except KeyboardInterrupt:
        return 0
    except ConnectionError as e:
        print(f"deploy.status: {e}", file=sys.stderr)
        return 2
    print(fmt(snap))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
