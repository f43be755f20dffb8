"""The planner as a Zenoh service (`python -m deploy.planner --endpoint tcp/127.0.0.1:7447 --id p0`).

A planner process loads the shipped policies of its regime (or --checkpoint), declares a queryable on
`keys.planner(run, id)` and a liveliness token on `keys.planner_liveliness(run, id)`, and prints
`ready <key>` as its first stdout line (the key expression is the last word). Each query carries a
`PlanRequest` (a field, start, target, budget); the reply is a `PlanReply` (status, reason, summary, the plan
as JSON text: deploy.planning), or an `ErrorReply`: "malformed" for a payload that is not a valid request or is
over its size cap, "busy" while it plans another request (it holds one at a time: the client tries another
planner), "internal" if planning raised. Planning runs `deploy.planning.Planner` with its in-process TFM
(deploy.planning says why not the worker pool), within the request's budget, counted from when the planner
takes the request.

Several planners are load-balanced the way the feasibility pool is, by their clients
(`deploy.planner_client.PlannerClient`): each picks a live planner from the liveliness tokens, a "busy"
planner is skipped, and a get that ends without a reply (the planner died) is sent to another one within the
request's budget. The queue, the immediate "busy" / "malformed" answers, the metrics (served, errors, busy
share, latency p50/p95 as solve_p50/solve_p95, replies by status as status_<status>) and a clean leave on
SIGTERM are the feasibility worker's (`feasibility_workers.worker.Worker`, of which `PlannerServer` is a
subclass). `deploy.local --planners N` starts N of them with the run.
"""

from __future__ import annotations

from common.threads import one_thread

one_thread()  # one core per planner process, like a worker

import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from collections import Counter  # noqa: E402

from common import protocol as P  # noqa: E402
from common.bus import open_session  # noqa: E402
from common.cli import add_run_arguments, parser, run_config  # noqa: E402
from common.field import FieldError, make_field  # noqa: E402
from common.lifecycle import stop_requested  # noqa: E402
from deploy.planning import Planner, PlanResult, summary_line  # noqa: E402
from feasibility_workers.worker import Worker, _peek_request_id  # noqa: E402


class PlannerServer(Worker):
    """Serves `PlanRequest`s on `keys.planner(run, pid)` with one `deploy.planning.Planner`, one at a time."""

    ROLE = "planner"
    REQUEST = P.PlanRequest

    def __init__(self, bus, run: str, pid: str, planner: Planner, **kw):
        kw.setdefault("queue_size", 1)
        super().__init__(bus, run, pid, **kw)  # no TFM of its own: the planner has one per robot
        self.planner = planner
        self.statuses: Counter = Counter()

    @staticmethod
    def keys(run: str, wid: str) -> tuple[str, str]:
        return P.keys.planner(run, wid), P.keys.planner_liveliness(run, wid)

    def _on_query(self, query) -> None:
        """A planner that holds a request answers "busy" before reading the next one: a plan request is tens of
        kilobytes to decode and check, and clients waiting for a free planner ask often; decoding each on
        Zenoh's thread would take the GIL from the plan being made."""
        with self._gate:
            full = not self._accepting or self._held >= self.queue_size
        if full:
            self.rejected_busy += 1
            self._answer(query, False, self._error(None, "busy", f"planner {self.wid} is planning or stopping"),
                         last=True)
            return
        super()._on_query(query)

    def read(self, payload: bytes):
        try:
            return [P.decode(payload, expect=P.PlanRequest)], b""
        except P.ProtocolError as e:
            self.refused.add(self.ROLE, e)
            return None, self._error(_peek_request_id(payload, P.PlanRequest), "malformed", str(e))

    def solve(self, msg: P.PlanRequest) -> tuple[bool, bytes]:
        """(True, PlanReply bytes) or (False, ErrorReply bytes "internal")."""
        t0 = time.monotonic()
        try:
            result = plan_request(self.planner, msg, {"via": "deploy.planner", "planner": self.wid})
            self.statuses[result.status] += 1
            summary = summary_line(result, time.monotonic() - t0)
            text = json.dumps(result.plan, allow_nan=False) if result.plan is not None else None
            return True, P.encode(P.PlanReply(msg.request_id, result.status, result.reason, summary, text, self.wid))
        except Exception as e:  # a planner bug must not take the planner down; the client is told
            traceback.print_exc(file=sys.stderr)
            return False, self._error(msg.request_id, "internal", f"{type(e).__name__}: {e}")

    def metrics(self) -> dict:
        return {**super().metrics(), **{f"status_{k}": v for k, v in self.statuses.items()}}


def plan_request(planner: Planner, msg: P.PlanRequest, source: dict) -> PlanResult:
    """Plan one decoded request: its field validated (invalid_field with the reason), then `Planner.plan`."""
    try:
        terrain = make_field(msg.piles, msg.bounds)
    except FieldError as e:
        return PlanResult("invalid_field", str(e))
    radius = msg.target[2] if len(msg.target) == 3 else None
    return planner.plan(terrain, msg.start, msg.target[:2], radius, msg.budget_s, msg.search, msg.seed, source)


def main(argv: list[str] | None = None) -> int:
    ap = parser("python -m deploy.planner", __doc__)
    ap.add_argument("--id", required=True, help="planner id, unique in the run (letters, digits, _ . -)")
    ap.add_argument("--checkpoint", default=None,
                    help="plan every request with this policy (default: the shipped one that fits each field)")
    ap.add_argument("--max-steps", type=int, default=300, help="MDP steps per rollout (the paper's 300)")
    add_run_arguments(ap, train=("regime",), bus=("endpoint", "run", "metrics_period"), piles=False,
                      overrides=False)
    ap.add_argument("--config", default=None, help="Zenoh JSON5 config (default deploy/zenoh_client.json5)")
    a = ap.parse_args(argv)
    rc = run_config(a)
    key = P.keys.planner(rc.bus.run, a.id)  # validates the names before anything is built
    if a.max_steps < 1:
        ap.error("--max-steps must be at least 1")
    import torch

    torch.set_num_threads(1)
    t0 = time.monotonic()
    planner = Planner(rc.train.regime, a.checkpoint, a.max_steps)
    planner.warm()
    with open_session(rc.bus.endpoint, path=a.config) as bus:
        server = PlannerServer(bus, rc.bus.run, a.id, planner, metrics_period=rc.bus.metrics_period)
        stop_requested(server.request_stop)
        server.declare()
        print(f"ready {key}", flush=True)
        print(f"planner {a.id}: regime {rc.train.regime}, policies loaded in {time.monotonic() - t0:.1f} s",
              file=sys.stderr, flush=True)
        server.serve()
    print(f"planner {a.id} stopped after {server.served} requests", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
