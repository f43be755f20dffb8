"""A feasibility worker: one TFM, one queryable, one request at a time.

    python -m feasibility_workers.worker --endpoint tcp/127.0.0.1:7447 --run RUN --id w0

The worker declares a queryable on `keys.worker(run, id)` and a liveliness token on
`keys.worker_liveliness(run, id)`, then serves queries one by one on its main thread (the NLP is CPU-bound; a
second query waits in the worker's queue). Every request gets exactly one reply: a `FeasibilityReply`, or a
`query.reply_err` with an `ErrorReply` ("malformed" for a payload that is not a valid `FeasibilityRequest` or is
over its size cap, "busy" when the queue is full or the worker is stopping, "internal" if the TFM raised). A
`FeasibilityBatch` query gets one reply per request, each sent when solved; "malformed" or "busy" for the whole
batch is one `ErrorReply` without a request id.
"malformed" and "busy" are answered on Zenoh's thread at once (size cap, then decode: microseconds), never behind
a solve. A bad request never kills the worker. About once a second it puts `Metrics` (requests served, busy
fraction, solve-time p50/p95, errors, refused queries) on `keys.metrics(run, "worker", id)`.
SIGTERM/SIGINT: leave the pool (token first), answer new queries "busy", solve every query already held, close
every entity, exit 0. A worker started during a run joins the pool as soon as its token is seen.

`Worker` also runs in-process (`Worker(bus, run, wid).start()` serves on a thread) for tests and serial runs.
"""

from __future__ import annotations

from common.threads import one_thread  # noqa: E402

one_thread()  # before numpy (and CasADi's BLAS) is imported: one core per worker process

import queue  # noqa: E402
from common.lifecycle import stop_requested  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402

import numpy as np  # noqa: E402
import zenoh  # noqa: E402
from zenoh.handlers import Callback  # noqa: E402

from common import protocol as P  # noqa: E402
from common.bus import Bus, open_session  # noqa: E402
from common.codec import unpackb  # noqa: E402
from common.cli import add_run_arguments, parser, run_config  # noqa: E402
from common.config import BusConfig  # noqa: E402
from common.guard import Refusals  # noqa: E402


LEAVE_GRACE_S = 0.3
"""Seconds between withdrawing the token and undeclaring the queryable of a leaving worker."""


class _Window:
    """Counters of one metrics period."""

    def __init__(self):
        self.t0 = time.monotonic()
        self.served = 0
        self.errors = 0
        self.busy = 0.0
        self.solve_times: list[float] = []


class Worker:
    """Serves `FeasibilityRequest`s on `keys.worker(run, wid)` with one TFM.

    bus: an open `Bus` (not closed by the worker). tfm: an object with `.check(TransitionRequest)`; default
    `TFM()` built here once (a subclass with another ROLE gets none). queue_size: requests held (solving + waiting) before answering "busy" (an idle worker
    takes a batch of any size).

    A subclass serves another request type the same way (queue, "busy" / "malformed" answers, metrics, leaving
    without losing a request; deploy.planner's `PlannerServer`): it sets ROLE, REQUEST and overrides `keys`,
    `read` and `solve`.
    """

    ROLE = "worker"
    """The role its metrics and status are put under."""
    REQUEST = P.FeasibilityRequest
    """The message type whose size cap bounds `_peek_request_id`."""

    @staticmethod
    def keys(run: str, wid: str) -> tuple[str, str]:
        """(queryable key, liveliness token key)."""
        return P.keys.worker(run, wid), P.keys.worker_liveliness(run, wid)

    def __init__(self, bus: Bus, run: str, wid: str, tfm=None, queue_size: int | None = None,
                 metrics_period: float | None = None, cfg: BusConfig | None = None):
        cfg = cfg or BusConfig()
        self.bus, self.run, self.wid = bus, run, str(wid)
        self.key, self._token_key = self.keys(run, self.wid)
        if tfm is None and self.ROLE == "worker":
            from feasibility_workers.tfm import TFM

            tfm = TFM()
        self.tfm = tfm
        self.queue_size = queue_size or cfg.worker_queue
        self.metrics_period = metrics_period or cfg.metrics_period
        self._queue: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._accepting = False
        self._gate = threading.Lock()
        self._held = 0
        """Requests accepted and not answered yet (waiting or being solved)."""
        self._entities: list = []
        self._thread: threading.Thread | None = None
        self.served = 0
        self.errors = 0
        self.rejected_busy = 0
        self.refused = Refusals(f"{self.ROLE} {self.wid}")
        """Queries answered "malformed" at once on the Zenoh thread (not in `served`: they never queue)."""
        self._win = _Window()
        self._last_metrics = time.monotonic()

    # ----- pure request handling (no bus) ------------------------------------------------------------------------
    def read(self, payload: bytes) -> tuple[list[P.FeasibilityRequest] | None, bytes]:
        """([request], b"") for a valid `FeasibilityRequest` payload, (its requests, b"") for a valid
        `FeasibilityBatch`, else (None, ErrorReply bytes "malformed"). Cheap (size cap, then decode): the Zenoh
        thread runs it, so a bad query is answered at once."""
        try:
            msg = P.decode(payload, expect=(P.FeasibilityRequest, P.FeasibilityBatch))
            return (msg.items() if isinstance(msg, P.FeasibilityBatch) else [msg]), b""
        except P.ProtocolError as e:
            self.refused.add(self.ROLE, e)
            return None, self._error(_peek_request_id(payload, self.REQUEST), "malformed", str(e))

    def solve(self, msg: P.FeasibilityRequest) -> tuple[bool, bytes]:
        """(True, FeasibilityReply bytes), or (False, ErrorReply bytes "internal") if the TFM raised."""
        try:
            request = msg.transition_request()
            if msg.closed_form_tried:  # the sender's pre_decide found no closed-form witness: skip those profiles
                from feasibility_workers.certificate import PATH_PROFILES

                result = self.tfm.check(request, profiles=PATH_PROFILES)
            else:
                result = self.tfm.check(request)
            return True, P.encode(P.FeasibilityReply.of(msg.request_id, result, self.wid))
        except Exception as e:  # a TFM bug must not kill the worker; the dispatcher retries elsewhere
            traceback.print_exc(file=sys.stderr)
            return False, self._error(msg.request_id, "internal", f"{type(e).__name__}: {e}")

    def _error(self, rid, code: str, message: str) -> bytes:
        return P.encode(P.ErrorReply(rid, code, message[:2000], self.wid))

    # ----- bus side -----------------------------------------------------------------------------------------------
    def _on_query(self, query: zenoh.Query) -> None:
        """Zenoh thread: answer a malformed query "malformed" and a full queue "busy" at once; else enqueue."""
        try:
            msgs, err = self.read(query.payload.to_bytes() if query.payload is not None else b"")
        except Exception as e:  # nothing a peer sends may escape into Zenoh's thread
            self.refused.add(self.ROLE, e)
            msgs, err = None, self._error(None, "malformed", f"{type(e).__name__}: {e}")
        if msgs is None:
            self._answer(query, False, err, last=True)
            return
        with self._gate:  # no query may slip into the queue after _shutdown drained it; an idle worker takes
            accept = self._accepting and (self._held == 0 or self._held + len(msgs) <= self.queue_size)  # any batch
            if accept:
                self._held += len(msgs)
                self._queue.put((query, msgs))
        if not accept:
            self.rejected_busy += len(msgs)
            rid = msgs[0].request_id if len(msgs) == 1 else None  # no id: the whole batch
            self._answer(query, False, self._error(rid, "busy", f"worker {self.wid} is full or stopping"), last=True)

    def _answer(self, query: zenoh.Query, ok: bool, body: bytes, last: bool) -> None:
        """One reply; `last` also finalizes the query (the caller's get ends once every reply is in)."""
        try:
            if ok:
                query.reply(self.key, body)
            else:
                query.reply_err(body)
        except Exception as e:  # the caller gave up (timeout) or the session is closing
            print(f"worker {self.wid}: reply failed: {e}", file=sys.stderr)
        if last:
            try:
                query.drop()
            except Exception:
                pass

    def declare(self) -> "Worker":
        """Declare the queryable, then the liveliness token (so a visible worker can always be queried)."""
        self._accepting = True
        self._entities.append(self.bus.queryable(self.key, Callback(self._on_query)))
        self._entities.append(self.bus.token(self._token_key))
        self._status("ready")
        return self

    def serve(self) -> None:
        """Main loop until `stop()`: one query at a time, metrics every period."""
        while not self._stop.is_set():
            try:
                self._serve_one(*self._queue.get(timeout=0.05))
            except queue.Empty:
                pass
            if time.monotonic() - self._last_metrics >= self.metrics_period:
                self.publish_metrics()
        self._shutdown()

    def _serve_one(self, query: zenoh.Query, msgs: list[P.FeasibilityRequest]) -> None:
        """Solve the requests of one query in order, replying to each as soon as it is solved."""
        for i, msg in enumerate(msgs):
            t0 = time.perf_counter()
            ok, body = self.solve(msg)
            with self._gate:  # free the slot before the reply: a caller that asks again at once finds it free
                self._held -= 1
            self._answer(query, ok, body, last=i == len(msgs) - 1)
            dt = time.perf_counter() - t0
            self.served += 1
            self._win.served += 1
            self._win.busy += dt
            self._win.solve_times.append(dt)
            if not ok:
                self.errors += 1
                self._win.errors += 1


    def metrics(self) -> dict:
        """What is put on the bus: totals (served, errors, rejected_busy, refused_worker) and, over the window since the last put,
        window (s), window_served, window_errors, busy_fraction (share of the window spent serving),
        solve_p50 / solve_p95 (s per request: decode + TFM + reply), and the queue length now."""
        w, now = self._win, time.monotonic()
        st = np.asarray(w.solve_times) if w.solve_times else np.zeros(1)
        return {
            "served": self.served, "errors": self.errors, "rejected_busy": self.rejected_busy,
            **self.refused.metrics(),
            "window": now - w.t0, "window_served": w.served, "window_errors": w.errors,
            "busy_fraction": min(1.0, w.busy / max(now - w.t0, 1e-9)),
            "solve_p50": float(np.percentile(st, 50)), "solve_p95": float(np.percentile(st, 95)),
            "queue": self._held,
        }

    def publish_metrics(self) -> None:
        values = self.metrics()
        self._win, self._last_metrics = _Window(), time.monotonic()
        try:
            self.bus.put(P.keys.metrics(self.run, self.ROLE, self.wid),
                         P.encode(P.Metrics.of(self.ROLE, self.wid, values)), block=False)
        except Exception as e:  # metrics are best effort
            print(f"worker {self.wid}: metrics put failed: {e}", file=sys.stderr)

    def _status(self, state: str) -> None:
        try:
            self.bus.put(P.keys.status(self.run, self.ROLE, self.wid),
                         P.encode(P.Status(self.ROLE, self.wid, time.time(), state, {"served": self.served})))
        except Exception:
            pass

    def _shutdown(self) -> None:
        """Leave the pool without losing a request: withdraw the token first (dispatchers stop choosing this
        worker), answer new queries "busy" (they are re-sent elsewhere), solve every query already held, then
        undeclare the queryable."""
        with self._gate:
            self._accepting = False
        queryable, token = (self._entities + [None, None])[:2]
        _undeclare(token)
        left = time.monotonic()
        self._finish_held()
        # Dispatchers see the token go within milliseconds; until then a query still comes and is answered
        # "busy" (re-sent at once). Undeclared earlier, the queryable would leave such a get with no reply.
        time.sleep(max(0.0, LEAVE_GRACE_S - (time.monotonic() - left)))
        _undeclare(queryable)
        self._entities.clear()
        self._status("stopped")

    def _finish_held(self) -> None:
        while True:
            try:
                self._serve_one(*self._queue.get_nowait())
            except queue.Empty:
                return

    # ----- in-process use -------------------------------------------------------------------------------------
    def start(self) -> "Worker":
        """Declare and serve on a daemon thread."""
        self.declare()
        self._thread = threading.Thread(target=self.serve, name=f"worker-{self.wid}", daemon=True)
        self._thread.start()
        return self

    def request_stop(self) -> None:
        """Ask `serve` to return after the current request (safe from a signal handler)."""
        self._stop.set()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop serving (after the current request) and undeclare; joins the thread if `start` made one."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def __enter__(self) -> "Worker":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _undeclare(entity) -> None:
    try:
        if entity is not None:
            entity.undeclare()
    except Exception:  # already gone with the session
        pass


def _peek_request_id(payload: bytes, cls=P.FeasibilityRequest):
    """Best effort: the request id of a payload that failed validation, for the error reply (None if oversize)."""
    if len(payload) > P.MAX_BYTES[cls.TYPE]:
        return None
    try:
        d = unpackb(payload)
        rid = d.get("request_id") if isinstance(d, dict) else None
        return rid if isinstance(rid, (int, str)) and not isinstance(rid, bool) else None
    except Exception:
        return None


def main(argv: list[str] | None = None) -> int:
    ap = parser("python -m feasibility_workers.worker", "Serve transition feasibility requests over Zenoh.")
    ap.add_argument("--id", required=True, help="worker id, unique in the run (letters, digits, _ . -)")
    ap.add_argument("--mode", default="fast", choices=("fast", "reference"), help="TFM mode")
    add_run_arguments(ap, train=("certificate", "regime"), bus=("endpoint", "run", "worker_queue", "metrics_period"),
                      piles=False, overrides=False, flags={"worker_queue": "--queue"})
    ap.add_argument("--config", default=None, help="Zenoh JSON5 config (default deploy/zenoh_client.json5)")
    args = ap.parse_args(argv)
    rc = run_config(args)
    P.keys.worker(rc.bus.run, args.id)  # validate names before building anything

    from feasibility_workers.tfm import TFM, field_bounds

    env = rc.env()  # the robot and TFM settings the run's actors use for their stages before the NLP
    tfm = TFM(env.robot, env.tfm, mode=args.mode, field_bounds=field_bounds(env.terrain))
    with open_session(rc.bus.endpoint, path=args.config) as bus:
        worker = Worker(bus, rc.bus.run, args.id, tfm=tfm, queue_size=rc.bus.worker_queue,
                        metrics_period=rc.bus.metrics_period)
        stop_requested(worker.request_stop)
        worker.declare()
        print(f"worker {args.id} ready on {worker.key} (TFM built in {tfm.build_s:.2f} s, "
              f"{tfm.robot.n_boxes} kinematic boxes per leg)", flush=True)
        worker.serve()
    print(f"worker {args.id} stopped after {worker.served} requests", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
