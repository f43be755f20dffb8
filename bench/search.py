"""What search at planning time buys (deploy.planning): ASR of the deterministic rollout alone and with search
within a budget, on the same episodes, on cells harder than training (`python -m bench.search`).

    python -m bench.search [--cells E3:250,E3:300,E2:300,dynamic/E1:400] [--episodes 50] [--seed 7]
        [--budget-s 10] [--workers 2] [--out search.json]

Episode i of a cell is deploy.evaluate's episode i of evaluation seed --seed (the same reset seed, field, start
and target; the shipped TFM policy of the cell's terrain and regime; the in-process TFM). The deterministic
figure is the planner without search and without a budget (deploy.evaluate's deterministic episode, except that
it stops after deploy.planning.STUCK_LIMIT steps without motion); the search figure is the planner with search
within --budget-s (its deterministic rollout included, paused and continued). Per cell: ASR without and with search, the
episodes search rescued (by the mode whose rollout was best), the seconds to a successful plan (median, p95;
search and the first rollout, not building the plan), and the seconds spent on episodes that stayed failed
(the whole budget, less the build reserve). Progress on stderr; the last stdout line is the JSON result.
"""

from __future__ import annotations

from common.threads import one_thread

one_thread()

import argparse  # noqa: E402
import json  # noqa: E402
import multiprocessing  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

DEFAULT_CELLS = "E3:250,E3:300,E2:300,dynamic/E1:400"
_CTX: dict = {}


def parse_cell(text: str) -> tuple[str, str, int]:
    """"[regime/]ENV:NP" → (regime, env, Np)."""
    regime, _, rest = text.rpartition("/")
    env, _, piles = rest.partition(":")
    return regime or "default", env, int(piles)


def _episode(task) -> dict:
    from deploy.planning import CHECKPOINTS, SHIPPED, Budget, Planner

    cell, seed, i, budget = task
    regime, env, piles = parse_cell(cell)
    planner = _CTX.setdefault(regime, Planner(regime))
    mdp, state, pol, tfm = planner.evaluation_episode(f"{CHECKPOINTS}/{SHIPPED[(regime, env)]}", env, piles, seed, i)
    t0 = time.monotonic()
    alone, _ = planner.walk(mdp, state, pol, tfm, Budget.of(3600.0), search=False)
    det_s, t0 = time.monotonic() - t0, time.monotonic()
    _, tried = planner.walk(mdp, state, pol, tfm, Budget.of(budget), search=True, seed=i)
    win = next((r for r in tried if r.success), None)
    best = min(tried, key=lambda r: r.key())
    return {"cell": cell, "episode": i, "deterministic": alone.success, "deterministic_s": det_s,
            "search": win is not None, "rollouts": len(tried), "best_mode": best.mode,
            "to_success_s": (win.ended - t0) if win else None, "wall_s": time.monotonic() - t0,
            "final_dist_mm": best.dist * 1e3}


def _init() -> None:
    import torch

    torch.set_num_threads(1)


def summarise(rows: list[dict]) -> dict:
    n = len(rows)
    ok = [r["to_success_s"] for r in rows if r["search"]]
    failed = [r["wall_s"] for r in rows if not r["search"]]
    rescued = [r for r in rows if r["search"] and not r["deterministic"]]
    pct = lambda xs, q: float(np.percentile(xs, q)) if xs else None  # noqa: E731
    return {"episodes": n, "ASR_deterministic": sum(r["deterministic"] for r in rows) / n,
            "ASR_search": sum(r["search"] for r in rows) / n, "rescued": len(rescued),
            "rescued_by_mode": {m: sum(r["best_mode"] == m for r in rescued) for m in sorted({r["best_mode"] for r in rescued})},
            "to_success_s_p50": pct(ok, 50), "to_success_s_p95": pct(ok, 95),
            "rescued_to_success_s_p50": pct([r["to_success_s"] for r in rescued], 50),
            "failed_wall_s_mean": float(np.mean(failed)) if failed else None,
            "rollouts_mean": float(np.mean([r["rollouts"] for r in rows]))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.search", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", default=DEFAULT_CELLS, help="[regime/]ENV:NP,... (default %(default)s)")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=7, help="evaluation seed (deploy.evaluate's episodes)")
    ap.add_argument("--budget-s", type=float, default=10.0, help="planning budget per episode (s)")
    ap.add_argument("--workers", type=int, default=2, help="processes (one episode each at a time)")
    ap.add_argument("--out", default=None, help="also write the rows and the summary to this JSON")
    a = ap.parse_args(argv)
    try:
        cells = [c for c in a.cells.split(",") if c]
        for c in cells:
            regime, env, _ = parse_cell(c)
            from deploy.planning import SHIPPED

            if (regime, env) not in SHIPPED:
                raise ValueError(f"no shipped policy for {c!r}")
    except ValueError as exc:
        ap.error(f"--cells: {exc}")
    tasks = [(c, a.seed, i, a.budget_s) for c in cells for i in range(a.episodes)]
    rows, t0 = [], time.monotonic()
    with multiprocessing.get_context("spawn").Pool(a.workers, initializer=_init) as pool:
        for row in pool.imap_unordered(_episode, tasks):
            rows.append(row)
            el = time.monotonic() - t0
            print(f"[search] {len(rows)}/{len(tasks)} | {row['cell']} ep {row['episode']}: det "
                  f"{row['deterministic']} search {row['search']} ({row['wall_s']:.1f} s) | "
                  f"ETA {el / len(rows) * (len(tasks) - len(rows)):.0f} s", file=sys.stderr, flush=True)
    result = {"config": {"cells": cells, "episodes": a.episodes, "seed": a.seed, "budget_s": a.budget_s,
                         "workers": a.workers, "wall_s": time.monotonic() - t0},
              "cells": {c: summarise([r for r in rows if r["cell"] == c]) for c in cells}}
    if a.out:
        with open(a.out, "w") as f:
            json.dump({**result, "rows": sorted(rows, key=lambda r: (r["cell"], r["episode"]))}, f, indent=1)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
