"""The control plane at scale: how many feasibility transitions per second one router and one dispatcher carry.

    python -m bench.control_plane --workers 64 --solve-ms 5 --seconds 10
    python -m bench.control_plane --workers 16 64 --solve-ms 0 5 20      # a sweep

Runs a router (`python -m deploy.router`, its own process) and `--workers` simulated workers behind it: the real
`feasibility_workers.worker.Worker` (queryable, liveliness token, queue, busy answers, metrics) whose TFM only
sleeps `--solve-ms` and returns a fixed verdict, spread over `--hosts` processes (each one Zenoh session, as a
worker host would be). This process is the actor side: one client session of the router and one `Dispatcher`
(least-outstanding dispatch, retries, exactly-once delivery) kept `--depth` gets deep per worker, each get
carrying up to `--batch` requests (`BusConfig.dispatch_batch`; 1 is what training uses).

Reported per setting: transitions/s, the ideal workers / solve time, and CPU milliseconds per transition of the
dispatcher (this process), the router and the worker processes, measured from /proc over the same window. The
dispatcher's ms per transition tells how many transitions one actor core can route, the router's how many hosts
one router can front; the last line is JSON.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

from bench.requests import make_requests
from common.bus import free_endpoint, open_session
from common.config import BusConfig
from common.transition import FeasibilityResult, Reason, Stage
from common.lifecycle import cpu_seconds, stop_requested
from common.cli import parser

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class SleepTFM:
    """A stand-in solver: sleeps, then answers feasible (the bus cost without the NLP's)."""

    def __init__(self, solve_s: float):
        self.solve_s = solve_s

    def check(self, request) -> FeasibilityResult:
        if self.solve_s > 0:
            time.sleep(self.solve_s)
        return FeasibilityResult(True, Reason.OK, self.solve_s, 0, "sleep", Stage.NLP)


def serve_sim(endpoint: str, run: str, ids: list[str], solve_s: float, queue: int) -> int:
    """A simulated worker host: one session, one `Worker` per id, until SIGTERM."""
    from feasibility_workers.worker import Worker

    stop = stop_requested()
    with open_session(endpoint) as bus:
        workers = [Worker(bus, run, wid, tfm=SleepTFM(solve_s), metrics_period=5.0, queue_size=queue).start()
                   for wid in ids]
        print("ready", flush=True)
        stop.wait()
        for w in workers:
            w.stop()
    return 0


def _spawn(*args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, *args], env=env, cwd=ROOT, stdout=subprocess.PIPE, text=True)


def measure(endpoint: str, router_pid: int, workers: int, hosts: int, solve_s: float, seconds: float,
            depth: int, batch: int, run: str) -> dict:
    from actors.dispatcher import Dispatcher

    ids = [f"s{i}" for i in range(workers)]
    queue = max(BusConfig().worker_queue, depth * batch)  # what a worker queue must hold for this dispatch
    procs = [_spawn("-m", "bench.control_plane", "--serve-sim", endpoint, run, ",".join(ids[h::hosts]), str(solve_s),
                    str(queue)) for h in range(min(hosts, workers))]
    for p in procs:
        p.stdout.readline()  # "ready"
    requests = make_requests(256, seed=3, scale=0.02)
    with open_session(endpoint) as bus:
        with Dispatcher(bus, run, BusConfig(max_in_flight_per_worker=depth, dispatch_batch=batch)) as d:
            if not d.wait_for_workers(workers, timeout=60):
                raise RuntimeError(f"only {len(d.live_workers())} of {workers} workers appeared")
            n = done = 0

            def pump(until: float) -> int:
                nonlocal n
                got = 0
                while time.monotonic() < until:
                    while d.pending < workers * depth * batch:
                        d.submit(n, requests[n % len(requests)])
                        n += 1
                    got += len(d.poll(0.002))
                return got

            pump(time.monotonic() + min(2.0, seconds / 4))  # warm-up
            cpu0 = (time.process_time(), cpu_seconds(router_pid), sum(cpu_seconds(p.pid) or 0 for p in procs))
            t0 = time.monotonic()
            done = pump(t0 + seconds)
            wall = time.monotonic() - t0
            cpu1 = (time.process_time(), cpu_seconds(router_pid), sum(cpu_seconds(p.pid) or 0 for p in procs))
            d.wait_all(timeout=30)
            st = d.stats()
    for p in procs:
        p.send_signal(signal.SIGTERM)
    for p in procs:
        p.wait(30)
    ms = lambda i: 1e3 * (cpu1[i] - cpu0[i]) / max(done, 1)  # noqa: E731
    return {"workers": workers, "hosts": len(procs), "solve_ms": 1e3 * solve_s, "depth": depth, "batch": batch,
            "transitions_s": done / wall, "ideal_s": workers / solve_s if solve_s > 0 else None,
            "dispatcher_cpu_ms": ms(0), "router_cpu_ms": ms(1), "worker_cpu_ms": ms(2),
            "retries": st["retries"], "busy": st["busy"], "duplicates": st["duplicates"], "gave_up": st["gave_up"]}


def main(argv: list[str] | None = None) -> int:
    if argv is None and len(sys.argv) > 1 and sys.argv[1] == "--serve-sim":
        _, endpoint, run, ids, solve_s, queue = sys.argv[1:7]
        return serve_sim(endpoint, run, ids.split(","), float(solve_s), int(queue))
    ap = parser("python -m bench.control_plane", __doc__)
    ap.add_argument("--workers", type=int, nargs="+", default=[64], help="simulated workers (default 64)")
    ap.add_argument("--solve-ms", type=float, nargs="+", default=[5.0], help="sleep per solve (default 5 ms)")
    ap.add_argument("--hosts", type=int, default=4, help="processes the workers are spread over (default 4)")
    ap.add_argument("--depth", type=int, default=2, help="gets outstanding per worker (default 2)")
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 8],
                    help="requests per get (BusConfig.dispatch_batch; default 1 and 8)")
    ap.add_argument("--seconds", type=float, default=8.0, help="measured seconds per setting (default 8)")
    a = ap.parse_args(argv)
    endpoint = free_endpoint()
    router = _spawn("-m", "deploy.router", "--listen", endpoint)
    router.stdout.readline()
    rows = []
    try:
        for w, s, b in ((w, s, b) for w in a.workers for s in a.solve_ms for b in a.batch):
            r = measure(endpoint, router.pid, w, a.hosts, s / 1e3, a.seconds, a.depth, b, f"cp{w}_{len(rows)}")
            rows.append(r)
            print(f"[control_plane] {w} workers, {s:g} ms solves, batch {b}: {r['transitions_s']:.0f} transitions/s "
                  f"(ideal {r['ideal_s'] or float('inf'):.0f}); CPU ms per transition: dispatcher "
                  f"{r['dispatcher_cpu_ms']:.3f}, router {r['router_cpu_ms']:.3f}, workers {r['worker_cpu_ms']:.3f}",
                  flush=True)
    finally:
        router.send_signal(signal.SIGTERM)
        router.wait(30)
    print(json.dumps({"bench": "control_plane", "cpus": os.cpu_count(), "rows": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
