"""Which of our files and functions one feasibility request passes through (issue 14): `python -m bench.request_path`.

One valid step of a reset field is proposed and sent the way an actor sends it (`PoolFeasibility.submit`, the
actor's certificate off so that the request travels), over a real Zenoh router on loopback to a `Worker` in this
process, solved by the TFM, answered, polled and committed. Every call of a function of this repository on the
way is recorded (named functions; not comprehensions and lambdas) with `sys.setprofile`, in the calling thread, the worker's threads and the Zenoh callbacks (run on
Zenoh's own threads, so they are wrapped to profile themselves). Printed as JSON: files and functions crossed, with
and without the solver's own modules (the TFM and certificate internals a reader of the request path skips), and
the functions per file.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SOLVER = ("feasibility_workers/tfm.py", "feasibility_workers/certificate.py", "common/robot.py")
"""The model itself: what a reader following the request treats as one call, `TFM.check`."""


class Trace:
    """(file, qualified name) of every repository function called while `on`."""

    def __init__(self):
        self.seen: set[tuple[str, str]] = set()
        self.on = False
        self._lock = threading.Lock()

    def __call__(self, frame, event, arg):
        if event == "call" and self.on:
            path = frame.f_code.co_filename
            name = frame.f_code.co_qualname
            if path.startswith(ROOT) and "/tests/" not in path and not path.endswith("request_path.py") \
                    and not name.rpartition(".")[2].startswith("<"):  # comprehensions and lambdas are not read

                with self._lock:
                    self.seen.add((os.path.relpath(path, ROOT), name))
        return None

    def wrap(self, fn):
        """`fn` profiled on whatever thread calls it (Zenoh calls Python back on threads of its own)."""
        if fn is None:
            return None

        @functools.wraps(fn)
        def profiled(*args):
            sys.setprofile(self)
            try:
                return fn(*args)
            finally:
                sys.setprofile(None)

        return profiled


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.request_path", description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0, help="first reset seed tried (default 0)")
    a = ap.parse_args(argv)
    import numpy as np
    import zenoh.handlers

    import actors.dispatcher
    import feasibility_workers.worker
    from actors.actor import PoolFeasibility
    from actors.dispatcher import Dispatcher
    from actors.mdp import PileMDP
    from common.bus import free_endpoint, open_session, router
    from common.config import EnvConfig
    from feasibility_workers.tfm import TFM
    from feasibility_workers.worker import Worker

    trace = Trace()
    real = zenoh.handlers.Callback

    def callback(fn, drop=None, *args, **kw):
        return real(trace.wrap(fn), trace.wrap(drop), *args, **kw)

    actors.dispatcher.Callback = feasibility_workers.worker.Callback = callback
    threading.setprofile(trace)  # the worker's serving thread
    cfg = EnvConfig()
    mdp, tfm = PileMDP(cfg), TFM(cfg.robot, cfg.tfm)
    pre = functools.partial(tfm.pre_decide, certify=False)
    seed = a.seed
    while True:  # a step the endpoint check passes, so that only the NLP can decide it
        state = mdp.reset(seed)
        proposal = mdp.propose(state, np.array([0.3, 0.0, 0.0, 0.0, 0.0, -1.0, -1.0, -1.0]))
        if proposal.request is not None and pre(proposal.request) is None:
            break
        seed += 1
    endpoint, run = free_endpoint(), f"path{os.getpid()}"
    hub = router(endpoint)
    try:
        with open_session(endpoint) as wbus, open_session(endpoint) as abus:
            with Worker(wbus, run, "w0", tfm=tfm).start(), Dispatcher(abus, run) as dispatcher:
                if not dispatcher.wait_for_workers(1, timeout=30):
                    raise SystemExit("the worker did not come up")
                feas = PoolFeasibility(dispatcher, pre)
                sys.setprofile(trace)
                trace.on = True
                feas.submit(0, proposal.request)
                got, deadline = [], time.monotonic() + 60
                while not got and time.monotonic() < deadline:
                    got = feas.poll(0.05)
                step = mdp.commit(state, proposal, got[0][1])
                trace.on = False
                sys.setprofile(None)
    finally:
        threading.setprofile(None)
        hub.close()
    per_file: dict[str, list[str]] = {}
    for path, name in sorted(trace.seen):
        per_file.setdefault(path, []).append(name)
    path_only = {p: f for p, f in per_file.items() if p not in SOLVER}
    print(json.dumps({
        "reset_seed": seed, "verdict": got[0][1].reason.value, "accepted": step.accepted,
        "files": len(per_file), "functions": sum(map(len, per_file.values())),
        "files_without_solver": len(path_only), "functions_without_solver": sum(map(len, path_only.values())),
        "per_file": per_file,
    }, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
