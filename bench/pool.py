"""Throughput of the feasibility pool over Zenoh, for 1 and 2 (or more) worker processes.

    python -m bench.pool --workers 1 2 --requests 400

Starts a router in this process and M `python -m feasibility_workers.worker` subprocesses, replays one fixed
set of requests through the `Dispatcher` with `--concurrency` requests outstanding, and reports requests per
second for each M and the ratio to M = 1. The last line is JSON. By default the requests are those that still
need the NLP once the certificate runs (`bench.requests.nlp_requests`: hard requests the certificate cannot
decide, each a solve on the worker); `--source recorded` replays what the pile MDP proposes (nearly all
certified, so it measures the bus more than the solver), `--source synthetic` the flat-ground `make_requests`.
`--regime dynamic` (common.config.REGIMES) starts the workers in that regime and replays its MDP's proposals:
`--source nlp` those the actors' stages (refutation, closed-form certificate) leave to the pool, which decides
them with its path LPs or the NLP (sent, as actors send them, marked `closed_form_tried`: the workers skip the
closed-form profiles), `--source recorded` all that pass the endpoint check; the summary's `stages`
says how the pool decided them.

The load generator is the router: its `Dispatcher` runs on the router's own session, so a request crosses one
link each way (generator → worker), as cheap as Zenoh gets. `--via-router` instead gives the generator a client
session of its own, so every request takes two links each way through the router, like an actor's in
`deploy.local`; the difference is the router hop's CPU. The bench process needs CPU either way: on a 2-core
machine two workers plus the bench share the cores (`bench_cpu_ms_per_req`). `--batch B` sends up to B waiting
requests per get (`BusConfig.dispatch_batch`; training sends one), which cuts the generator's per-request CPU.
Other programs loading the machine show up in `other_load_cores`; `--repeat R` keeps the fastest of R replays
per pool size.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from contextlib import nullcontext


from bench.requests import make_requests, nlp_requests, record_requests
from common.bus import Bus, free_endpoint, open_session, router
from common.config import REGIMES, regime_robot
from common.lifecycle import cpu_seconds, machine_busy_seconds
from common.transition import TransitionRequest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def spawn_worker(endpoint: str, run: str, wid: str, quiet: bool = True, regime: str = "default") -> subprocess.Popen:
    """Start `python -m feasibility_workers.worker` (a fresh interpreter: no fork of a Zenoh session)."""
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.DEVNULL if quiet else None
    return subprocess.Popen([sys.executable, "-m", "feasibility_workers.worker", "--endpoint", endpoint,
                             "--run", run, "--id", wid, "--regime", regime], env=env, cwd=ROOT, stdout=out)


def stop_workers(procs: list[subprocess.Popen], timeout: float = 10.0) -> list[int]:
    """SIGTERM each worker, wait, SIGKILL stragglers; returns the exit codes."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    codes = []
    for p in procs:
        try:
            codes.append(p.wait(timeout))
        except subprocess.TimeoutExpired:
            p.kill()
            codes.append(p.wait())
    return codes


def replay(dispatcher, requests: list[TransitionRequest], concurrency: int, closed_form_tried: bool = False
           ) -> tuple[float, dict, dict]:
    """Send every request with at most `concurrency` outstanding; (wall time s, reason counts, stage counts)."""
    t0, nxt, done, reasons, stages = time.perf_counter(), 0, 0, {}, {}
    while done < len(requests):
        while nxt < len(requests) and nxt - done < concurrency:
            dispatcher.submit(nxt, requests[nxt], closed_form_tried)
            nxt += 1
        for _, res in dispatcher.poll(timeout=0.5):
            done += 1
            reasons[res.reason.value] = reasons.get(res.reason.value, 0) + 1
            stages[res.stage.value] = stages.get(res.stage.value, 0) + 1
    return time.perf_counter() - t0, reasons, stages


def bench(endpoint: str, m: int, requests, concurrency: int, repeat: int = 1, hub: Bus | None = None,
          regime: str = "default", closed_form_tried: bool = False, batch: int = 1) -> dict:
    """Start m workers (in `regime`), replay `requests` `repeat` times, keep the fastest replay (others may load
    the CPU). hub: the router's session (listening on `endpoint`) to dispatch from; None: a client session of its
    own. closed_form_tried: send the requests marked so (`FeasibilityRequest.closed_form_tried`). batch: most
    requests per get (`BusConfig.dispatch_batch`)."""
    from actors.dispatcher import Dispatcher

    run = f"bench{m}_{os.getpid()}_{time.monotonic_ns()}"
    procs = [spawn_worker(endpoint, run, f"w{i}", regime=regime) for i in range(m)]
    try:
        with (open_session(endpoint) if hub is None else nullcontext(hub)) as bus, \
                Dispatcher(bus, run, batch=batch) as d:
            if not d.wait_for_workers(m, timeout=60):
                raise RuntimeError(f"only {d.live_workers()} of {m} workers came up")
            replay(d, requests[: 8 * m], concurrency, closed_form_tried)  # warm-up: first solves, connections
            best = None
            for _ in range(repeat):
                cpu0, wcpu0, busy0 = time.process_time(), [cpu_seconds(p.pid) for p in procs], machine_busy_seconds()
                wall, reasons, stages = replay(d, requests, concurrency, closed_form_tried)
                cpu = time.process_time() - cpu0  # this process: dispatcher + router + Zenoh threads
                wcpu = [cpu_seconds(p.pid) - c for p, c in zip(procs, wcpu0)]
                others = machine_busy_seconds() - busy0 - cpu - sum(wcpu)  # everything else on the machine
                if best is None or wall < best[0]:
                    best = (wall, reasons, stages, cpu, wcpu, others)
            wall, reasons, stages, cpu, wcpu, others = best
            st = d.stats()
    finally:
        codes = stop_workers(procs)
    return {"workers": m, "requests": len(requests), "wall_s": wall, "req_s": len(requests) / wall,
            "reasons": reasons, "stages": stages, "retries": st["retries"], "exit_codes": codes,
            "bench_cpu_ms_per_req": 1e3 * cpu / len(requests),
            "worker_cpu_ms_per_req": 1e3 * sum(wcpu) / len(requests),
            "worker_cpu_fraction": [round(c / wall, 3) for c in wcpu],
            "other_load_cores": max(0.0, others / wall),
            "per_worker": {k: v["answered"] for k, v in st["workers"].items()}}


def _router_process(endpoint: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.Popen([sys.executable, "-m", "deploy.router", "--listen", endpoint], env=env, cwd=ROOT,
                         stdout=subprocess.PIPE, text=True)
    p.stdout.readline()  # "router listening on ..."
    return p


def serial_rate(requests, robot=None, closed_form_tried: bool = False) -> float:
    """In-process TFM rate on this core (no bus), for reference: each request checked as a worker checks it."""
    from feasibility_workers.certificate import PATH_PROFILES
    from feasibility_workers.tfm import TFM

    tfm = TFM(robot)
    t0 = time.perf_counter()
    for r in requests:
        tfm.check(r, profiles=PATH_PROFILES if closed_form_tried else None)
    return len(requests) / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.pool", description=__doc__.split("\n\n")[0])
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="pool sizes to measure")
    ap.add_argument("--requests", type=int, default=400, help="requests per measurement")
    ap.add_argument("--concurrency", type=int, default=16, help="requests outstanding (like envs in flight)")
    ap.add_argument("--source", default="nlp", choices=["nlp", "recorded", "synthetic"],
                    help="requests replayed: nlp (default): hard requests the certificate cannot decide, so every "
                         "one costs a solve; recorded: MDP proposals passing the endpoint check (nearly all "
                         "certified on the worker); synthetic: make_requests")
    ap.add_argument("--scale", type=float, default=0.012, help="CoM perturbation (m) of synthetic requests")
    ap.add_argument("--seed", type=int, default=0, help="seed of the request set")
    ap.add_argument("--repeat", type=int, default=1, help="replays per pool size; the fastest is reported")
    ap.add_argument("--serial", action="store_true", help="also measure the in-process TFM rate")
    ap.add_argument("--batch", type=int, default=1,
                    help="most requests per get (BusConfig.dispatch_batch; 1, training's setting, by default)")
    ap.add_argument("--regime", default="default", choices=sorted(REGIMES),
                    help="the robot's regime (common.config.REGIMES) of the workers and of the recorded requests")
    ap.add_argument("--via-router", action="store_true",
                    help="dispatch from a client session of the router (two links each way, like deploy.local)")
    ap.add_argument("--router-process", action="store_true",
                    help="run the router as a subprocess (python -m deploy.router); implies --via-router")
    args = ap.parse_args(argv)
    robot = None if args.regime == "default" else regime_robot(args.regime)
    make = {"nlp": lambda n, seed: nlp_requests(n, seed=seed, robot=robot),
            "recorded": lambda n, seed: record_requests(n, seed=seed, robot=robot),
            "synthetic": lambda n, seed: make_requests(n, seed=seed, scale=args.scale)}[args.source]
    requests = make(args.requests, seed=args.seed)
    endpoint = free_endpoint()
    rows = {}
    hub = _router_process(endpoint) if args.router_process else router(endpoint)
    try:
        for m in args.workers:
            own = None if args.router_process or args.via_router else hub
            rows[m] = bench(endpoint, m, requests, args.concurrency, args.repeat, hub=own, regime=args.regime,
                            closed_form_tried=args.source == "nlp", batch=args.batch)
            print(f"{m} worker(s): {rows[m]['req_s']:.1f} req/s  {rows[m]}", flush=True)
    finally:
        if args.router_process:
            stop_workers([hub])
        else:
            hub.close()
    base = rows.get(1, rows[min(rows)])["req_s"]
    summary = {"req_s": {m: round(r["req_s"], 1) for m, r in rows.items()},
               "ratio": {m: round(r["req_s"] / base, 3) for m, r in rows.items()},
               "requests": args.requests, "concurrency": args.concurrency,
               "reasons": rows[max(rows)]["reasons"], "stages": rows[max(rows)]["stages"],
               "via_router": bool(args.via_router or args.router_process),
               "requests_source": args.source, "regime": args.regime, "batch": args.batch,
               "bench_cpu_ms_per_req": {m: round(r["bench_cpu_ms_per_req"], 3) for m, r in rows.items()},
               "worker_cpu_ms_per_req": {m: round(r["worker_cpu_ms_per_req"], 3) for m, r in rows.items()},
               "other_load_cores": {m: round(r["other_load_cores"], 2) for m, r in rows.items()},
               "load_avg_1min": round(os.getloadavg()[0], 2)}
    if args.serial:
        summary["serial_req_s"] = round(serial_rate(requests[:200], robot, args.source == "nlp"), 1)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
