"""Client side of the feasibility pool: an actor submits many requests and polls for their results.

Zenoh does not load-balance, so the dispatcher does: it tracks live workers from their liveliness tokens (the
tokens present at start, then changes), sends each request as an asynchronous `get` to the worker with the
fewest outstanding requests, and keeps at most `max_in_flight` requests outstanding per worker (one solving, one
queued, by default); the rest wait here, so a dying worker takes only a few requests with it.

A request is re-sent to another worker when its `get` ends without a result: the worker vanished (the get ends
with 0 replies), timed out (Zenoh's "Timeout" error reply), or answered "busy"/"internal". The first result for a
request id is delivered exactly once; any later reply for it is counted in `duplicates` and dropped. A
"malformed" answer is final (resending the same bytes cannot help) and is delivered as an INVALID_INPUT result;
after `max_attempts` failed dispatches the dispatcher gives up with a TIME_LIMIT result (message
"dispatcher: ..."). So every submitted request completes exactly once. A "busy" answer is not a failure: that
worker just gets no new request for `busy_backoff` s, and the request goes to another worker or waits.

Zenoh callbacks only record events; all state changes and all sends happen in `submit` / `poll` on the caller's
thread (call them from one thread). A get's replies are appended to a list of its own and handled when the get
ends, so each get puts one event on the queue (one wake-up of the caller, not two). The callbacks of the gets
run directly on Zenoh's thread (`direct=True`): a Python thread per get (Zenoh's default "indirect" callbacks)
cost 0.5 ms of CPU per request, a third of it with direct ones. They need the GIL, so a caller holding the GIL
in long C calls delays Zenoh's receive thread; pass `direct=False` if that matters more than CPU.

An actor keeps many envs in flight with no threads of its own:

    d = Dispatcher(bus, run)
    d.submit(env_id, request)                      # returns at once
    for env_id, result in d.poll(timeout=0.01):    # completions since the last poll
        ...
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field

from zenoh import ConsolidationMode, SampleKind
from zenoh.handlers import Callback

from common import protocol as P
from common.bus import Bus
from common.config import BusConfig
from common.transition import FeasibilityResult, Reason, TransitionRequest

@dataclass
class WorkerState:
    """What the dispatcher knows of one worker."""

    wid: str
    alive: bool = True
    outstanding: int = 0
    """Gets sent to it that have not ended yet."""
    sent: int = 0
    answered: int = 0
    """Results received from it (delivered or dropped as duplicates)."""
    failed: int = 0
    """Requests sent to it whose get ended without their result (vanished, timeout, busy, internal)."""
    suspect_until: float = 0.0
    """No new request before this monotonic time: its last get ended with 0 replies (it died or is leaving), or
    it answered "busy" (its queue is full of other dispatchers' requests)."""


@dataclass
class _Entry:
    rid: object
    request: TransitionRequest
    t_submit: float
    closed_form_tried: bool = False
    """Sent with each dispatch (`FeasibilityRequest.closed_form_tried`)."""
    attempt: int = -1
    """Number of the latest dispatch (0 for the first)."""
    failures: int = 0
    """Dispatches that ended without a result, "busy" answers excepted (those only mean "try later")."""
    done: bool = False
    tried: set = field(default_factory=set)
    outcome: dict = field(default_factory=dict)
    """attempt → why its get ended without a result ("busy", "timeout", ...), or "result"."""


class Dispatcher:
    """Least-outstanding dispatch of feasibility requests over the workers of `run`.

    bus: an open `Bus` (the dispatcher closes only what it declared). max_in_flight: outstanding gets per
    worker; timeout: seconds per get; max_attempts: failed dispatches before giving up (all default to `cfg`).
    busy_backoff: seconds a worker that answered "busy" gets no new request. direct: run reply callbacks on
    Zenoh's thread (see the module docstring). batch: most requests sent to one worker in one get (a
    `FeasibilityBatch`), taken from those waiting; max_in_flight then counts gets.
    """

    def __init__(self, bus: Bus, run: str, cfg: BusConfig | None = None, max_in_flight: int | None = None,
                 timeout: float | None = None, max_attempts: int | None = None, busy_backoff: float = 0.05,
                 direct: bool = True, batch: int | None = None):
        cfg = cfg or BusConfig()
        self.bus, self.run = bus, run
        self.max_in_flight = max_in_flight or cfg.max_in_flight_per_worker
        self.batch = min(batch or cfg.dispatch_batch, P.FeasibilityBatch.MAX_REQUESTS)
        self.timeout = timeout or cfg.request_timeout
        self.max_attempts = max_attempts or cfg.max_attempts
        self.suspect_time = cfg.suspect_time
        self.busy_backoff = busy_backoff
        self.direct = direct
        self.workers: dict[str, WorkerState] = {}
        self._entries: dict[object, _Entry] = {}
        self._waiting: deque = deque()
        self._events: queue.SimpleQueue = queue.SimpleQueue()
        self._completed: list[tuple[object, FeasibilityResult]] = []
        self._lock = threading.RLock()
        self.submitted = self.delivered = self.retries = self.duplicates = self.gave_up = self.malformed = 0
        self.busy = self.timeouts = self.vanished = 0
        self._sub = bus.liveliness_subscriber(
            P.keys.workers_liveliness(run), Callback(self._on_liveliness), history=True)
        for key in bus.alive(P.keys.workers_liveliness(run)):  # tokens already present: usable at once
            self._set_alive(P.keys.worker_id(key), True)

    # ----- public API ---------------------------------------------------------------------------------------------
    def submit(self, request_id, request: TransitionRequest, closed_form_tried: bool = False) -> None:
        """Queue one request; its result comes back once, from `poll()`. request_id (int or str) must not be in
        flight already. closed_form_tried: the caller's `TFM.pre_decide` found no closed-form witness (the
        worker then skips those profiles)."""
        with self._lock:
            if request_id in self._entries:
                raise ValueError(f"request id {request_id!r} is already in flight")
            self._entries[request_id] = _Entry(request_id, request, time.monotonic(), closed_form_tried)
            self._waiting.append(request_id)
            self.submitted += 1
            self._pump()

    def poll(self, timeout: float = 0.0) -> list[tuple[object, FeasibilityResult]]:
        """Process replies and dispatch; return the (request_id, result) pairs completed since the last call.
        Blocks up to `timeout` s until at least one completes."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while True:
                self._drain()
                self._pump()
                if self._completed or time.monotonic() >= deadline:
                    out, self._completed = self._completed, []
                    return out
                wait = deadline - time.monotonic()
                if self._waiting:  # something waits for a slot or a suspect's expiry: re-check soon
                    wait = min(wait, 0.05)
                try:
                    self._handle(self._events.get(timeout=max(wait, 0.0)))
                except queue.Empty:
                    pass

    def wait_all(self, timeout: float | None = None) -> list[tuple[object, FeasibilityResult]]:
        """Poll until nothing is pending (or `timeout` s); returns every completion collected."""
        deadline = None if timeout is None else time.monotonic() + timeout
        out = []
        while self.pending and (deadline is None or time.monotonic() < deadline):
            out += self.poll(0.1 if deadline is None else min(0.1, max(0.0, deadline - time.monotonic())))
        return out + self.poll(0.0)

    @property
    def pending(self) -> int:
        """Submitted requests not completed yet (waiting here or in flight)."""
        return len(self._entries)

    @property
    def in_flight(self) -> int:
        """Gets outstanding at workers."""
        return sum(w.outstanding for w in self.workers.values())

    def live_workers(self) -> list[str]:
        return sorted(w.wid for w in self.workers.values() if w.alive)

    def wait_for_workers(self, n: int, timeout: float = 10.0) -> bool:
        """Block until at least n workers are alive."""
        deadline = time.monotonic() + timeout
        while len(self.live_workers()) < n and time.monotonic() < deadline:
            self.poll(0.05)
        return len(self.live_workers()) >= n

    def stats(self) -> dict:
        """Counters: submitted, delivered, pending, in_flight, waiting, retries (of which busy,
        timeouts, vanished: gets ended with 0 replies), duplicates, gave_up, malformed,
        and per worker {alive, outstanding, sent, answered, failed}."""
        with self._lock:
            return {
                "submitted": self.submitted, "delivered": self.delivered, "pending": self.pending,
                "in_flight": self.in_flight, "waiting": len(self._waiting), "retries": self.retries, "busy": self.busy,
                "timeouts": self.timeouts, "vanished": self.vanished,
                "duplicates": self.duplicates, "gave_up": self.gave_up, "malformed": self.malformed,
                "workers": {w.wid: {"alive": w.alive, "outstanding": w.outstanding, "sent": w.sent,
                                    "answered": w.answered, "failed": w.failed} for w in self.workers.values()},
            }

    def close(self) -> None:
        """Undeclare the liveliness subscriber. Requests still pending are abandoned."""
        try:
            self._sub.undeclare()
        except Exception:
            pass

    def __enter__(self) -> "Dispatcher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ----- Zenoh threads: enqueue only ----------------------------------------------------------------------------
    def _on_liveliness(self, sample) -> None:
        self._events.put(("alive", P.keys.worker_id(sample.key_expr), sample.kind == SampleKind.PUT))

    # ----- caller's thread ------------------------------------------------------------------------------------------
    def _drain(self) -> None:
        while True:
            try:
                self._handle(self._events.get_nowait())
            except queue.Empty:
                return

    def _handle(self, ev) -> None:
        kind = ev[0]
        if kind == "alive":
            self._set_alive(ev[1], ev[2])
        elif kind == "done":
            _, sent, w, replies = ev
            for reply in replies:
                self._on_reply(sent, w, reply)
            w.outstanding -= 1
            for entry, attempt in sent:
                self._on_done(entry, attempt, w)

    def _set_alive(self, wid: str, alive: bool) -> None:
        w = self.workers.get(wid)
        if w is None:
            w = self.workers[wid] = WorkerState(wid, alive=alive)
        w.alive = alive
        if alive:
            w.suspect_until = 0.0

    def _pick(self, entry: _Entry) -> WorkerState | None:
        now = time.monotonic()
        ok = [w for w in self.workers.values()
              if w.alive and w.outstanding < self.max_in_flight and w.suspect_until <= now]
        if not ok:
            return None
        return min(ok, key=lambda w: (w.wid in entry.tried, w.outstanding, w.sent))

    def _pump(self) -> None:
        """Send waiting requests while some worker has a free slot (up to `batch` of them per get)."""
        while self._waiting:
            entry = self._entries.get(self._waiting[0])
            if entry is None or entry.done:
                self._waiting.popleft()
                continue
            w = self._pick(entry)
            if w is None:
                return
            self._waiting.popleft()
            batch = [entry]
            while self._waiting and len(batch) < self.batch:
                more = self._entries.get(self._waiting.popleft())
                if more is not None and not more.done:
                    batch.append(more)
            self._send(batch, w)

    def _send(self, entries: list[_Entry], w: WorkerState) -> None:
        sent = []
        for e in entries:
            e.attempt += 1
            e.tried.add(w.wid)
            sent.append((e, e.attempt))
        w.outstanding += 1
        w.sent += len(entries)
        msgs = [P.FeasibilityRequest.of(e.rid, e.request, a, e.closed_form_tried) for e, a in sent]
        payload = P.encode(msgs[0] if len(msgs) == 1 else P.FeasibilityBatch.of(msgs))
        ev, replies = self._events, []
        on_done = lambda: ev.put(("done", sent, w, replies))  # noqa: E731
        try:  # replies are kept with the get and handled when it ends: one event (and wake-up) per get
            self.bus.get(P.keys.worker(self.run, w.wid), Callback(replies.append, on_done, indirect=not self.direct),
                         payload=payload, timeout=self.timeout, consolidation=ConsolidationMode.NONE)
        except Exception as e:  # session closing, or the key was refused: count it as a failed attempt
            for entry, attempt in sent:
                entry.outcome[attempt] = f"send failed: {e}"
            ev.put(("done", sent, w, replies))

    def _on_reply(self, sent: list[tuple[_Entry, int]], w: WorkerState, reply) -> None:
        """One reply of a get: a result for one of its requests, or an error for one or all of them."""
        by_id = {entry.rid: (entry, attempt) for entry, attempt in sent}
        if reply.ok is not None:
            try:
                msg = P.decode(reply.ok.payload.to_bytes(), expect=P.FeasibilityReply)
                entry, attempt = by_id[msg.request_id]
            except (P.ProtocolError, KeyError, TypeError) as e:
                for entry, attempt in sent:
                    entry.outcome.setdefault(attempt, f"bad reply: {e}")
                return
            w.answered += 1
            entry.outcome[attempt] = "result"
            self._complete(entry, msg.feasibility_result())
            return
        body = reply.err.payload.to_bytes()
        try:
            err = P.decode(body, expect=P.ErrorReply)
        except P.ProtocolError:  # not from a worker: Zenoh's own "Timeout"
            for entry, attempt in sent:
                entry.outcome.setdefault(attempt, "timeout" if body == b"Timeout" else f"error: {body[:200]!r}")
            return
        try:
            targets = [by_id[err.request_id]] if err.request_id is not None else sent
        except (KeyError, TypeError):
            return  # an id this get did not ask: nothing to apply it to
        for entry, attempt in targets:
            entry.outcome[attempt] = err.code
            if err.code == "malformed":
                self.malformed += 1
                self._complete(entry, FeasibilityResult(False, Reason.INVALID_INPUT, message=f"worker: {err.message}"))

    def _on_done(self, entry: _Entry, attempt: int, w: WorkerState) -> None:
        outcome = entry.outcome.get(attempt)
        if outcome == "result" or outcome == "malformed":
            return
        w.failed += 1
        if outcome is None:  # 0 replies: the worker vanished (or is leaving); avoid it until liveliness says
            self.vanished += 1
            w.suspect_until = time.monotonic() + self.suspect_time
        elif outcome == "timeout":
            self.timeouts += 1
        elif outcome == "busy":
            self.busy += 1
            w.suspect_until = max(w.suspect_until, time.monotonic() + self.busy_backoff)
        if entry.done or self._entries.get(entry.rid) is not entry or attempt != entry.attempt:
            return
        entry.failures += outcome != "busy"
        if entry.failures >= self.max_attempts:
            self.gave_up += 1
            why = ", ".join(f"{a}: {entry.outcome.get(a, 'no reply')}" for a in range(entry.attempt + 1))
            self._complete(entry, FeasibilityResult(
                False, Reason.TIME_LIMIT, message=f"dispatcher: no result after {entry.attempt + 1} attempts ({why})"))
            return
        self.retries += 1
        self._waiting.appendleft(entry.rid)

    def _complete(self, entry: _Entry, result: FeasibilityResult) -> None:
        if entry.done or self._entries.get(entry.rid) is not entry:
            self.duplicates += 1
            return
        entry.done = True
        del self._entries[entry.rid]
        self.delivered += 1
        self._completed.append((entry.rid, result))
