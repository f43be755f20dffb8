"""Child processes of a launcher: start (`sys.executable -m ...`, a fresh interpreter: never a fork of a process
holding a Zenoh session), log to a file, sample CPU time, stop in order.

Each child runs in its own session (a terminal's Ctrl-C reaches only the launcher, which stops the children in
order). Each child runs through this module's bootstrap,

    python -m deploy.procs MODULE [ARGS...]

which asks Linux to send it SIGTERM when the launcher dies (`common.lifecycle.die_with_parent`) and then runs
`python -m MODULE ARGS...` in the same interpreter. Children also get HEXAPOD_PARENT_PID (the actor and learner
check it too, where prctl is unavailable).
"""

from __future__ import annotations

import os
import runpy
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field

from common.lifecycle import PARENT_ENV, cpu_seconds, die_with_parent

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@dataclass
class Child:
    """One named component (role "learner", "actor", "worker" or "planner") of the run."""

    name: str
    role: str
    cmd: list[str]
    log_path: str
    popen: subprocess.Popen | None = None
    cpu_now: float = 0.0
    """Latest CPU-time sample of the current process (it stays at the last value seen alive)."""
    cpu_before: float = 0.0
    """CPU seconds of the earlier processes of this slot (before restarts)."""
    started: float = 0.0
    reported: bool = False
    """Its exit has been reported by the launcher."""
    pids: list = field(default_factory=list)
    """Every pid this slot has had (restarts append)."""

    def start(self) -> "Child":
        env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
                   PYTHONUNBUFFERED="1", **{PARENT_ENV: str(os.getpid())})
        os.makedirs(os.path.dirname(self.log_path), exist_ok=True)
        with open(self.log_path, "ab") as log:
            # Own session: a terminal Ctrl-C reaches only the launcher, which then stops the children in order
            # (actors, learner with its final checkpoint, workers); PR_SET_PDEATHSIG still ties them to it.
            self.popen = subprocess.Popen([sys.executable, "-m", "deploy.procs", *self.cmd], stdout=log,
                                          stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                          start_new_session=True)
        self.started = time.monotonic()
        self.pids.append(self.popen.pid)
        return self

    def restart(self) -> "Child":
        """Start the command again (the previous process has exited); CPU time accumulates."""
        if self.popen is not None:
            self.popen.wait()
        self.cpu_before += self.cpu_now
        self.cpu_now, self.reported = 0.0, False
        return self.start()

    @property
    def cpu_s(self) -> float:
        """CPU seconds of this slot's processes so far."""
        return self.cpu_before + self.cpu_now

    @property
    def pid(self) -> int:
        return self.popen.pid

    @property
    def alive(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    @property
    def returncode(self) -> int | None:
        return None if self.popen is None else self.popen.poll()

    def sample_cpu(self) -> float:
        if self.popen is not None:
            v = cpu_seconds(self.pid)
            if v is not None:
                self.cpu_now = v
        return self.cpu_s

    def signal(self, sig: int) -> None:
        if self.alive:
            try:
                self.popen.send_signal(sig)
            except ProcessLookupError:
                pass

    def tail(self, n: int = 15) -> str:
        try:
            with open(self.log_path, "rb") as f:
                f.seek(max(0, os.path.getsize(self.log_path) - 8192))
                lines = f.read().decode(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join("    " + line for line in lines[-n:])


def stop_in_order(groups: list[tuple[list[Child], float]], force=lambda: False, log=print) -> None:
    """SIGTERM each group in turn and wait up to its timeout (s); SIGKILL what is left of it. `force()` true:
    kill everything at once."""
    for children, timeout in groups:
        children = [c for c in children if c.popen is not None]
        for c in children:
            c.sample_cpu()
            c.signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        while any(c.alive for c in children) and time.monotonic() < deadline and not force():
            time.sleep(0.1)
        for c in children:
            if c.alive:
                log(f"[local] {c.name} did not stop in {timeout:.0f} s: killed")
                c.popen.kill()
            c.popen.wait()


def main(argv: list[str]) -> None:
    """Bootstrap of a launcher's child: `python -m deploy.procs MODULE [ARGS...]`."""
    if not argv or argv[0].startswith("-"):
        raise SystemExit("usage: python -m deploy.procs MODULE [ARGS...]")
    die_with_parent()
    sys.argv = [argv[0], *argv[1:]]
    runpy.run_module(argv[0], run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main(sys.argv[1:])
