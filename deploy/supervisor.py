"""Restart what dies: per-slot exponential backoff and a restart budget, for any launcher of `deploy.procs.Child`.

    sup = Supervisor(children, RestartPolicy(), restart_args={"learner": ["--resume"]})
    while running:
        for c, event in sup.poll():      # ("died", ...), ("restarted", ...), ("gave_up", ...)
            ...

A slot is one named child (e.g. "worker w0"). When its process exits while the run is on, it is started again
with the same command (plus `restart_args[role]`: the learner resumes from its last checkpoint) after a backoff
of `backoff_s` doubling per recent restart up to `backoff_max_s`. A slot that would need more than `budget`
restarts within `window_s` is given up and reported by name. `expected_exit(child)` says which exits are the
end of the job (the learner's exit 0 when it has trained --total-steps) rather than a death.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

from deploy.procs import Child


@dataclass
class RestartPolicy:
    """When a dead child is started again."""

    budget: int = 5
    """Restarts allowed per slot within `window_s`; one more and the slot is given up."""
    window_s: float = 600.0
    """Sliding window of the budget (s)."""
    backoff_s: float = 1.0
    """Delay before the first restart (s); doubled for each restart still inside the window."""
    backoff_max_s: float = 30.0
    """Longest delay before a restart (s)."""


@dataclass
class _Slot:
    child: Child
    restarts: deque = field(default_factory=deque)  # monotonic times of restarts inside the window
    due: float | None = None  # when the pending restart happens
    given_up: bool = False
    retired: bool = False
    """Stopped on purpose (the pool was scaled down): never restarted, its exit is not a death."""
    total: int = 0


class Supervisor:
    """Watches children; `poll()` restarts the dead ones when due and returns what happened since the last call."""

    def __init__(self, children: list[Child], policy: RestartPolicy | None = None,
                 restart_args: dict[str, list[str]] | None = None,
                 expected_exit: Callable[[Child], bool] = lambda c: False, clock=time.monotonic):
        self.policy, self.restart_args, self.expected_exit, self.clock = (
            policy or RestartPolicy(), restart_args or {}, expected_exit, clock)
        self.slots = [_Slot(c) for c in children]

    def poll(self) -> list[tuple[Child, str]]:
        now, events = self.clock(), []
        for s in self.slots:
            c = s.child
            if s.given_up or s.retired or c.popen is None:
                continue
            if s.due is None and c.returncode is not None and not self.expected_exit(c):
                c.sample_cpu()
                events.append((c, "died"))
                while s.restarts and s.restarts[0] < now - self.policy.window_s:
                    s.restarts.popleft()
                if len(s.restarts) >= self.policy.budget:
                    s.given_up = True
                    events.append((c, "gave_up"))
                    continue
                s.due = now + min(self.policy.backoff_max_s, self.policy.backoff_s * 2 ** len(s.restarts))
            if s.due is not None and now >= s.due:
                s.due = None
                s.restarts.append(now)
                s.total += 1
                extra = [x for x in self.restart_args.get(c.role, []) if x not in c.cmd]
                c.cmd = [*c.cmd, *extra]
                try:
                    c.restart()
                    events.append((c, "restarted"))
                except OSError as e:  # counted as a failed start: the next poll sees it dead again
                    events.append((c, f"could not restart: {e}"))
        return events

    def add(self, child: Child) -> None:
        """Watch one more (started) child, e.g. a worker added at run time."""
        self.slots.append(_Slot(child))

    def retire(self, child: Child) -> None:
        """The caller stops `child` on purpose: from now on it is neither restarted nor reported dead."""
        for s in self.slots:
            if s.child is child:
                s.retired, s.due = True, None

    def active(self, role: str) -> list[Child]:
        """Children of `role` that are neither retired nor given up, in the order they were added."""
        return [s.child for s in self.slots if s.child.role == role and not (s.retired or s.given_up)]

    def pending(self, role: str) -> bool:
        """Some slot of `role` is alive or waiting for its restart."""
        return any(s.child.role == role and not s.given_up and not s.retired and (s.child.alive or s.due is not None)
                   for s in self.slots)

    def given_up(self) -> list[str]:
        return [s.child.name for s in self.slots if s.given_up]

    def restarts(self) -> dict[str, int]:
        """Restarts so far per slot name."""
        return {s.child.name: s.total for s in self.slots}

    def restarts_by_role(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for s in self.slots:
            out[s.child.role] = out.get(s.child.role, 0) + s.total
        return out
