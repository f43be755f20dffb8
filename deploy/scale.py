"""Resize the feasibility pool of a running `deploy.local`.

    python -m deploy.scale --endpoint tcp/127.0.0.1:7447 --run E1_tfm_600_s0 --workers 4

The launcher starts workers w<next> or stops its newest ones with SIGTERM (each withdraws its token, solves what
it holds, exits 0: no request is lost). Workers started by hand on other hosts (docs/cluster.md) join and leave
the pool the same way without the launcher; this command sizes only the launcher's own pool. deploy.local prints
its endpoint and run name when it starts.
"""

from __future__ import annotations

import getpass
import socket
import time

from common import protocol as P
from common.bus import open_session
from common.config import BusConfig
from common.cli import parser


def main(argv: list[str] | None = None) -> int:
    d = BusConfig()
    ap = parser("python -m deploy.scale", __doc__)
    ap.add_argument("--endpoint", default=d.endpoint, help="the run's router (default %(default)s)")
    ap.add_argument("--run", required=True, help="run name (deploy.local prints it)")
    ap.add_argument("--workers", type=int, required=True, help="pool size wanted")
    a = ap.parse_args(argv)
    if a.workers < 1:
        ap.error("--workers must be at least 1")
    msg = P.encode(P.Scale(a.workers, f"{getpass.getuser()}@{socket.gethostname()}", time.time()))
    with open_session(a.endpoint) as bus:
        bus.put(P.keys.control_workers(a.run), msg)
        time.sleep(0.2)  # let the put leave before the session closes
    print(f"asked run {a.run!r} for {a.workers} workers")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
