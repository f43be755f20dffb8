"""How long a malformed feasibility query waits for its answer while the worker is busy solving NLPs.

    python -m bench.malformed --good 200 --bad 100

Starts a router in this process and one `python -m feasibility_workers.worker`, keeps `--queue-depth` requests
that need the NLP (`bench.requests.nlp_requests`) outstanding on it, and meanwhile sends `--bad` malformed
queries (garbage, oversize, wrong type, in turn) one at a time. Reports the reply latency of each kind side by
side: median and p95 of the malformed ones, median of the good ones, and their ratio. The worker answers
malformed queries on Zenoh's thread, so they should not wait behind the solves queued ahead of them. The last
line is JSON.
"""

from __future__ import annotations

import argparse
import json
import threading
import time

import numpy as np
from zenoh.handlers import Callback

from bench.pool import spawn_worker, stop_workers
from bench.requests import nlp_requests
from common import protocol as P
from common.bus import free_endpoint, router

BAD = (b"\x93not msgpack", bytes(P.MAX_BYTES["feas_req"] + 1), P.encode(P.Status("x", "y", 0.0, "s")))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.malformed", description=__doc__.split("\n\n")[0])
    ap.add_argument("--good", type=int, default=200, help="requests that need the NLP, sent to keep the worker busy")
    ap.add_argument("--bad", type=int, default=100, help="malformed queries, sent one at a time meanwhile")
    ap.add_argument("--queue-depth", type=int, default=4, help="good requests outstanding on the worker")
    a = ap.parse_args(argv)
    requests = nlp_requests(a.good)
    endpoint, run = free_endpoint(), "bench_malformed"
    with router(endpoint) as hub:
        proc = spawn_worker(endpoint, run, "w0")
        key = P.keys.worker(run, "w0")
        try:
            deadline = time.monotonic() + 60
            while not hub.alive(P.keys.workers_liveliness(run)) and time.monotonic() < deadline:
                time.sleep(0.2)
            slots, good_lat, bad_lat = threading.Semaphore(a.queue_depth), [], []

            def ask(payload, out: list, release=None):
                t0, done = time.perf_counter(), threading.Event()

                def end():
                    out.append(time.perf_counter() - t0)
                    done.set()
                    if release:
                        release()
                hub.get(key, Callback(lambda r: None, end), payload=payload, timeout=30.0)
                return done

            def feed():
                for i, r in enumerate(requests):
                    slots.acquire()
                    ask(P.encode(P.FeasibilityRequest.of(i, r)), good_lat, slots.release)

            feeder = threading.Thread(target=feed, daemon=True)
            feeder.start()
            time.sleep(0.5)  # the worker's queue fills
            for i in range(a.bad):
                if not feeder.is_alive():
                    break
                ask(BAD[i % len(BAD)], bad_lat).wait(30)
                time.sleep(0.02)
            feeder.join(300)
            while len(good_lat) < len(requests) and time.monotonic() < deadline + 300:
                time.sleep(0.05)
        finally:
            stop_workers([proc])
    bad, good = np.asarray(bad_lat), np.asarray(good_lat)
    out = {"bad_sent": len(bad), "good_sent": len(good), "bad_median_s": float(np.median(bad)),
           "bad_p95_s": float(np.percentile(bad, 95)), "good_median_s": float(np.median(good)),
           "good_over_bad_median": float(np.median(good) / np.median(bad))}
    print(f"malformed queries: median {out['bad_median_s'] * 1e3:.2f} ms, p95 {out['bad_p95_s'] * 1e3:.2f} ms; "
          f"good (queued behind {a.queue_depth}): median {out['good_median_s'] * 1e3:.1f} ms "
          f"({out['good_over_bad_median']:.0f}x)")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
