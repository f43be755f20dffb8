"""Client side of the planner service (deploy.planner): send a `PlanRequest`, get its `PlanReply`, never hang.

Zenoh does not load-balance, so the client does, as the feasibility dispatcher does: it tracks live planners
from their liveliness tokens, sends each request to a live planner with the fewest of this client's requests
outstanding (ties at random, so independent clients spread), and moves on when that planner answers "busy"
(it plans another request: it is skipped for about BUSY_BACKOFF s), "internal", or ends the get without a reply (it
died: skipped until its token comes back). Each attempt's budget is what is left of the request's, and a get
waits at most that budget plus REPLY_GRACE_S; when the whole time is spent the call raises `PlannerError`
(code "unavailable"). A "malformed" answer is final (`PlannerError` with the planner's reason).

Thread-safe: one client may serve several threads (bench.planner runs 1–8 concurrent callers on one).
"""

from __future__ import annotations

import random
import threading
import time

from zenoh import SampleKind
from zenoh.handlers import Callback

from common import protocol as P
from common.bus import Bus

BUSY_BACKOFF = 0.05
"""Seconds (± half, `PlannerClient._backoff`) a planner that answered "busy" gets no request from this client."""
REPLY_GRACE_S = 15.0
"""Seconds beyond the planning budget a get waits for its reply: the plan's build spread and a large reply's
transfer (a planner ends its search at the budget less the time it reserves to build the plan)."""
MIN_BUDGET_S = 0.05
"""A retry with less budget left than this is not sent."""


class PlannerError(RuntimeError):
    """A request the planners did not answer with a plan. code: "malformed", "unavailable" or "internal"."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code


class PlannerClient:
    """Requests plans from the planners of `run` on an open `Bus` (not closed by the client)."""

    def __init__(self, bus: Bus, run: str, grace_s: float = REPLY_GRACE_S):
        self.bus, self.run, self.grace_s = bus, run, grace_s
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._outstanding: dict[str, int] = {}
        self._skip_until: dict[str, float] = {}
        self.stats = {"sent": 0, "busy": 0, "vanished": 0, "internal": 0, "timeouts": 0}
        self._sub = bus.liveliness_subscriber(P.keys.planner_liveliness(run), Callback(self._on_liveliness),
                                              history=True)
        for key in bus.alive(P.keys.planner_liveliness(run)):
            self._alive.add(P.keys.worker_id(key))

    def _on_liveliness(self, sample) -> None:
        pid = P.keys.worker_id(sample.key_expr)
        with self._lock:
            if sample.kind == SampleKind.PUT:
                self._alive.add(pid)
                self._skip_until.pop(pid, None)
            else:
                self._alive.discard(pid)

    def planners(self) -> list[str]:
        with self._lock:
            return sorted(self._alive)

    def wait_for_planners(self, n: int = 1, timeout: float = 30.0) -> bool:
        deadline = time.monotonic() + timeout
        while len(self.planners()) < n and time.monotonic() < deadline:
            time.sleep(0.05)
        return len(self.planners()) >= n

    def _pick(self) -> str | None:
        now = time.monotonic()
        with self._lock:
            ok = [p for p in self._alive if self._skip_until.get(p, 0.0) <= now]
            if not ok:
                return None
            random.shuffle(ok)
            pid = min(ok, key=lambda p: self._outstanding.get(p, 0))
            self._outstanding[pid] = self._outstanding.get(pid, 0) + 1
            return pid

    @staticmethod
    def _backoff() -> float:
        """Seconds a busy planner is skipped: BUSY_BACKOFF, jittered so that waiting clients do not ask in step.
        (Growing it per busy answer cut the polling but let some clients wait far longer than others: p95
        latency 16 s instead of 5 s, 8 clients on 1 planner, bench.planner.)"""
        return BUSY_BACKOFF * random.uniform(0.5, 1.5)

    def _skip(self, pid: str, seconds: float) -> None:
        with self._lock:
            self._skip_until[pid] = time.monotonic() + seconds

    def plan(self, request: P.PlanRequest) -> P.PlanReply:
        """The reply to `request` from some planner, within request.budget_s + grace_s; PlannerError if none."""
        deadline = time.monotonic() + request.budget_s + self.grace_s
        last = "no planner alive"
        while True:
            left = deadline - time.monotonic() - self.grace_s
            if left < MIN_BUDGET_S:
                raise PlannerError("unavailable", f"no plan within the budget ({last})")
            pid = self._pick()
            if pid is None:
                time.sleep(0.02)
                continue
            try:
                reply, why = self._ask(pid, request, min(request.budget_s, left))
            finally:
                with self._lock:
                    self._outstanding[pid] -= 1
            if reply is not None:
                return reply
            last = f"planner {pid}: {why}"

    def _ask(self, pid: str, request: P.PlanRequest, budget: float) -> tuple[P.PlanReply | None, str]:
        """(reply, "") or (None, why this attempt failed); raises PlannerError on a final answer."""
        msg = P.PlanRequest(**{**request.__dict__, "budget_s": budget})
        self.stats["sent"] += 1
        replies = list(self.bus.get(P.keys.planner(self.run, pid), payload=P.encode(msg),
                                    timeout=budget + self.grace_s))
        for r in replies:
            if r.ok is not None:
                try:
                    rep = P.decode(r.ok.payload.to_bytes(), expect=P.PlanReply)
                except P.ProtocolError as e:
                    return None, f"unreadable reply ({e})"
                if rep.request_id == request.request_id:
                    return rep, ""
                continue
            body = r.err.payload.to_bytes()
            try:
                err = P.decode(body, expect=P.ErrorReply)
            except P.ProtocolError:
                self.stats["timeouts"] += 1
                return None, "timeout" if body == b"Timeout" else f"error {body[:200]!r}"
            if err.code == "malformed":
                raise PlannerError("malformed", err.message)
            self.stats[err.code] += 1
            self._skip(pid, self._backoff() if err.code == "busy" else 1.0)
            return None, f"{err.code}: {err.message}"
        self.stats["vanished"] += 1
        self._skip(pid, 5.0)  # it died or is leaving: until its token comes back
        return None, "no reply (the planner is gone)"

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass

    def __enter__(self) -> "PlannerClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
