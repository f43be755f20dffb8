"""The life of a process of the service, written once: stop requests, orphan detection, CPU time.

- `stop_requested()` → an event set by SIGTERM / SIGINT (the loops of the actor, learner, worker and router
  check it). `StopFlag` is that event and `parent_gone()` together, for loops that must also end when their
  launcher is gone.
- A launcher's child is started with HEXAPOD_PARENT_PID (`PARENT_ENV`). `die_with_parent()` (run by the
  bootstrap `python -m deploy.procs`) asks Linux for SIGTERM when the parent dies (prctl PR_SET_PDEATHSIG, even
  after a SIGKILL of it) and starts a backstop thread that ends the process ORPHAN_GRACE s after the parent is
  gone; `parent_gone()` is the same test for loops on systems without prctl.
- `cpu_seconds(pid)` and `machine_busy_seconds()`: what the launcher's CPU report and the benches sample
  (Linux /proc).
"""

from __future__ import annotations

import os
import signal
import threading
import time

PARENT_ENV = "HEXAPOD_PARENT_PID"
"""Set by the launcher for its children: its own pid."""
ORPHAN_GRACE = 10.0
"""Seconds an orphaned child may take over its own clean shutdown before it is ended."""
CLK_TCK = os.sysconf("SC_CLK_TCK")


def stop_requested(on_stop=None) -> threading.Event:
    """An event that SIGTERM and SIGINT set (and call `on_stop()` too, when given). Main thread only."""
    stop = threading.Event()

    def handler(*_):
        stop.set()
        if on_stop is not None:
            on_stop()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, handler)
    return stop


def parent_gone() -> bool:
    """True when this process was started by a launcher (HEXAPOD_PARENT_PID) that no longer is its parent."""
    pid = os.environ.get(PARENT_ENV)
    return bool(pid) and os.getppid() != int(pid)


class StopFlag:
    """True once SIGTERM / SIGINT arrived or the launcher is gone: `while not stop: ...`."""

    def __init__(self):
        self.event = stop_requested()

    def __bool__(self) -> bool:
        return self.event.is_set() or parent_gone()


def die_with_parent(sig: int = signal.SIGTERM) -> None:
    """Get `sig` when the parent process exits (Linux prctl PR_SET_PDEATHSIG; a no-op elsewhere)."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if parent_gone():  # the launcher died before prctl took effect
        os.kill(os.getpid(), sig)
    threading.Thread(target=_exit_after_orphaned, args=(os.getppid(),), daemon=True).start()


def _exit_after_orphaned(parent: int) -> None:
    """Backstop of PR_SET_PDEATHSIG: with the launcher (and the Zenoh router it hosts) gone, a clean shutdown can
    block in the bus (seen once under load: an actor still alive a minute later); end the process then."""
    while os.getppid() == parent:
        time.sleep(0.5)
    time.sleep(ORPHAN_GRACE)
    os._exit(70)


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a live (or not yet reaped) process, from /proc/<pid>/stat; None if gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            parts = f.read().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return None
    return (int(parts[11]) + int(parts[12])) / CLK_TCK


def machine_busy_seconds() -> float:
    """CPU seconds all cores have spent busy so far (Linux /proc/stat)."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    idle = v[3] + v[4]
    return (sum(v[:8]) - idle) / CLK_TCK
