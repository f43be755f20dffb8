"""The planner service under load (`python -m bench.planner`): 1 and 2 planner processes (deploy.planner) on a
loopback router, 1–8 concurrent clients (deploy.planner_client), E1/600 and E3/400 fields.

    python -m bench.planner [--planners 1,2] [--clients 1,2,4,8] [--requests 16] [--fields E1:600,E3:400]
        [--search] [--budget-s 30] [--out planner.json]

Every configuration sends the same requests: request j of a kind is the field, start and target of
`PileMDP.reset(90_000_000 + j)` (the evaluation protocol's draw, on seeds of its own), so a configuration differs from another only
in planners and clients. Requests are deterministic plans (search off) unless --search. Each client is a thread
with its own PlannerClient, taking the next request when its last one is answered. Per configuration: plans/s
(requests / wall time), latency p50/p95 (client side: request sent → plan received, s), errors (PlannerError),
lost (requests that neither returned nor raised: must be 0), statuses, and the planners each was served by. The
summary adds, per field and client count ≥ 2, the 2-planner / 1-planner plans/s ratio (target ≥ 1.8 on 2 cores)
and the p50 latency of one client on one planner (target ≤ 0.5 s for E1/600). The last stdout line is the JSON.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time

import numpy as np

RUN = "benchplanner"


def make_requests(kind: str, n_piles: int, count: int, search: bool, budget: float) -> list:
    from actors.mdp import PileMDP
    from common import protocol as P
    from common.config import EnvConfig, env_piles

    mdp = PileMDP(EnvConfig(kind=kind, **env_piles(n_piles)))
    out = []
    for j in range(count):
        state = mdp.reset(90_000_000 + j)  # the reset's start and target on its own field
        t = state.episode.terrain
        out.append(P.PlanRequest(f"{kind}-{j}", t.piles, list(t.bounds), [float(v) for v in state.episode.start],
                                 [float(v) for v in state.episode.target], budget, search, j))
    return out


def start_planners(endpoint: str, n: int) -> list[subprocess.Popen]:
    procs = [subprocess.Popen([sys.executable, "-m", "deploy.planner", "--endpoint", endpoint, "--run", RUN,
                               "--id", f"p{i}"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
             for i in range(n)]
    for p in procs:
        line = p.stdout.readline()
        if not line.startswith("ready"):
            raise RuntimeError(f"a planner did not start: {line!r}")
    return procs


def run_config(bus, requests: list, clients: int) -> dict:
    from deploy.planner_client import PlannerClient, PlannerError

    todo = list(enumerate(requests))
    lock = threading.Lock()
    rows: list[dict] = []

    def client():
        with PlannerClient(bus, RUN) as c:
            c.wait_for_planners(1)
            while True:
                with lock:
                    if not todo:
                        return
                    i, req = todo.pop(0)
                t0 = time.monotonic()
                try:
                    rep = c.plan(req)
                    row = {"i": i, "status": rep.status, "planner": rep.planner_id, "steps": rep.summary.get("steps")}
                except PlannerError as e:
                    row = {"i": i, "status": "error", "error": str(e)}
                row["latency_s"] = time.monotonic() - t0
                with lock:
                    rows.append(row)

    threads = [threading.Thread(target=client, daemon=True) for _ in range(clients)]
    t0 = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=600)
    wall = time.monotonic() - t0
    lat = [r["latency_s"] for r in rows]
    return {"clients": clients, "requests": len(requests), "wall_s": wall, "plans_s": len(rows) / wall,
            "latency_p50": float(np.percentile(lat, 50)), "latency_p95": float(np.percentile(lat, 95)),
            "errors": sum(r["status"] == "error" for r in rows), "lost": len(requests) - len(rows),
            "statuses": {s: sum(r["status"] == s for r in rows) for s in sorted({r["status"] for r in rows})},
            "served_by": {p: sum(r.get("planner") == p for r in rows) for p in sorted({r.get("planner") for r in rows} - {None})}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.planner", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--planners", default="1,2", help="planner process counts (default %(default)s)")
    ap.add_argument("--clients", default="1,2,4,8", help="concurrent client counts (default %(default)s)")
    ap.add_argument("--requests", type=int, default=16, help="requests per configuration (default %(default)s)")
    ap.add_argument("--fields", default="E1:600,E3:400", help="KIND:NP,... (default %(default)s)")
    ap.add_argument("--search", action="store_true", help="search when the deterministic rollout fails")
    ap.add_argument("--budget-s", type=float, default=30.0, help="budget per request (default %(default)s)")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    a = ap.parse_args(argv)
    from common.bus import free_endpoint, open_session, router

    planners = [int(x) for x in a.planners.split(",")]
    clients = [int(x) for x in a.clients.split(",")]
    fields = [(k, int(n)) for k, _, n in (f.partition(":") for f in a.fields.split(","))]
    requests = {f"{k}/{n}": make_requests(k, n, a.requests, a.search, a.budget_s) for k, n in fields}
    results = []
    endpoint = free_endpoint()
    with router(endpoint), open_session(endpoint) as bus:
        for n in planners:
            procs = start_planners(endpoint, n)
            try:
                for name, reqs in requests.items():
                    for c in clients:
                        r = {"planners": n, "field": name, **run_config(bus, reqs, c)}
                        results.append(r)
                        print(f"[planner] {n} planner(s) {name} {c} client(s): {r['plans_s']:.2f} plans/s, p50 "
                              f"{r['latency_p50']:.2f} s, p95 {r['latency_p95']:.2f} s, errors {r['errors']}, lost "
                              f"{r['lost']}, {r['statuses']}", file=sys.stderr, flush=True)
            finally:
                for p in procs:
                    p.terminate()
                for p in procs:
                    p.wait(timeout=30)
    by = {(r["planners"], r["field"], r["clients"]): r for r in results}
    summary = {"lost": sum(r["lost"] for r in results), "errors": sum(r["errors"] for r in results)}
    for name in requests:
        one = by.get((1, name, 1))
        if one:
            summary[f"{name}_p50_1client_s"] = one["latency_p50"]
        for c in clients:
            if c >= 2 and (1, name, c) in by and (2, name, c) in by:
                summary[f"{name}_speedup_2v1_c{c}"] = by[(2, name, c)]["plans_s"] / by[(1, name, c)]["plans_s"]
    out = {"config": {"planners": planners, "clients": clients, "requests": a.requests, "fields": list(requests),
                      "search": a.search, "budget_s": a.budget_s}, "results": results, "summary": summary}
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
