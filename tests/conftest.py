"""Shared fixtures: a real Zenoh router on loopback (multicast scouting off), client sessions, worker
subprocesses. Integration tests use real sessions, never mocks."""

from __future__ import annotations

import itertools
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from common.threads import one_thread  # noqa: E402

one_thread(force=False)  # before numpy loads, as in the actor and worker processes (see common/threads.py)

import pytest  # noqa: E402
from common.bus import free_endpoint, open_session, router  # noqa: E402

_runs = itertools.count()

UNCAPPED = {"max_cpu_time": 10.0, "max_wall_time": 30.0}
"""TFMConfig overrides that lift the fast mode's CPU/wall caps. The caps are a property of the machine (a slow
CI host spent 0.3 CPU s on 27 iterations of an infeasible solve and answered time_limit), so tests that assert
the model's physics or its agreement with the reference lift them; the caps have their own test
(test_tfm.py::test_time_limit_is_its_own_reason)."""


@pytest.fixture(scope="session")
def fast():
    """The fast mode with the training settings (iteration cap, tolerance, certificate), time caps lifted."""
    from common.config import TFMConfig
    from feasibility_workers.tfm import TFM

    return TFM(tfm_cfg=TFMConfig(**UNCAPPED), mode="fast")


@pytest.fixture(scope="session")
def reference():
    """The reference mode (tight tolerance, no caps) that the fast mode is validated against."""
    from feasibility_workers.tfm import TFM

    return TFM(mode="reference")


@pytest.fixture
def zenoh_hub():
    """A Python-run Zenoh router listening on tcp/127.0.0.1:<free port>; yields the endpoint, closes after."""
    endpoint = free_endpoint()
    hub = router(endpoint)
    try:
        yield endpoint
    finally:
        hub.close()


@pytest.fixture
def run_name():
    """A run name unique to the test (keys hexapod/<run>/... never collide)."""
    return f"t{os.getpid()}_{next(_runs)}"


@pytest.fixture
def bus(zenoh_hub):
    """A client session of the hub; every entity declared through it is closed after the test."""
    with open_session(zenoh_hub) as b:
        yield b


@pytest.fixture
def worker_procs(zenoh_hub, run_name):
    """Factory: start(wid) → a `python -m feasibility_workers.worker` subprocess on the hub; all are killed
    after the test if still running."""
    from bench.pool import spawn_worker

    procs = []

    def start(wid: str):
        p = spawn_worker(zenoh_hub, run_name, wid, quiet=False)
        procs.append(p)
        return p

    yield start
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait(10)
