"""The shipped TFM policies on fields none of them trained on (`python -m deploy.generalisation`).

    python -m deploy.generalisation [--episodes 100] [--seed 7] [--cells density,size,rough,E4] \\
        [--search-budget-s 10] [--workers K] [--out-md docs/generalisation.md] [--out-json generalisation.json]

Cells (CELLS; each evaluated with the shipped TFM policy of its terrain, checkpoints/<E1|E2|E3>_tfm, E4 with
E3's; deterministic, deploy.evaluate's protocol and seeds, MDP switches `--set env.…` as listed):
  density  Np 250, 300, 800, 1000 on the 1.2 m field (training: 400–600)
  size     a 2.4 × 2.4 m field at the training density (Np 2,000; training 1.2 m), and long traverses there
           (start–target ≥ 1.5 m, env.min_start_target=1.5)
  rough    E2 heights ±45 mm (training ±30); E3 stair rises of 35 mm (25) and widths of 100 mm (140)
  E4       the fixed real-world-like stair course
Per cell: ASR, AES, the repaired and relanded shares, the failure taxonomy (deploy.evaluate), `policy_alone`
(the same episodes with the MDP's repairs off) and, for the episodes the deterministic policy fails, whether
planning-time search (deploy.planning, --search-budget-s per episode) finds a plan: ASR with search.
Writes the Markdown table and the JSON; the last stdout line is a JSON summary.
"""

from __future__ import annotations

from common.threads import one_thread

one_thread()

import argparse  # noqa: E402
import json  # noqa: E402
import multiprocessing  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

from deploy.planning import CHECKPOINTS  # noqa: E402

LONG = {"terrain.field_size": 2.4, "min_start_target": 1.5}
BIG = {"terrain.field_size": 2.4}
CELLS = {  # name → (group, env, Np, MDP switches)
    **{f"{e}/{n}": ("density", e, n, {}) for e in ("E1", "E2", "E3") for n in (250, 300, 800, 1000)},
    **{f"{e} 2.4 m/2000": ("size", e, 2000, BIG) for e in ("E1", "E2", "E3")},
    **{f"{e} 2.4 m/2000 ≥1.5 m": ("size", e, 2000, LONG) for e in ("E1", "E2", "E3")},
    "E2 ±45 mm/500": ("rough", "E2", 500, {"terrain.height_range": 0.045}),
    "E3 rise 35 mm/500": ("rough", "E3", 500, {"terrain.stair_height": 0.035}),
    "E3 width 100 mm/500": ("rough", "E3", 500, {"terrain.stair_width": 0.10}),
    "E4": ("E4", "E4", 600, {}),
}
GOAL = 0.95


def policy_of(env: str) -> str:
    return os.path.join(CHECKPOINTS, f"{'E3' if env == 'E4' else env}_tfm")


_PLANNER: dict = {}


def search_episode(task) -> dict:
    """Planning-time search on one episode the deterministic policy failed: (cell, seed, episode) → row."""
    from deploy.planning import Budget, Planner

    name, seed, i, budget = task
    _, env, piles, switches = CELLS[name]
    planner = _PLANNER.setdefault("p", Planner())
    mdp, state, pol, tfm = planner.evaluation_episode(policy_of(env), env, piles, seed, i, switches)
    t0 = time.monotonic()
    _, tried = planner.walk(mdp, state, pol, tfm, Budget.of(budget), search=True, seed=i)
    return {"cell": name, "episode": i, "search": any(r.success for r in tried), "wall_s": time.monotonic() - t0}


def _init() -> None:
    import torch

    torch.set_num_threads(1)


def run(names, episodes: int, seed: int, budget: float, workers: int) -> dict:
    from deploy.evaluate import evaluate

    cells = {}
    for name in names:
        group, env, piles, switches = CELLS[name]
        t0 = time.monotonic()
        res = evaluate(policy_of(env), env, piles, episodes, seed, workers=workers, switches=switches,
                       policy_alone=True, progress=False)
        agg = res["aggregate"]
        failed = [r["episode"] for r in res["episodes"] if not r["success"]]
        cells[name] = {"group": group, "env": env, "piles": piles, "switches": switches, "aggregate": agg,
                       "failed": failed, "wall_s": time.monotonic() - t0}
        print(f"[generalisation] {name}: ASR {agg['ASR']:.2f} alone {agg['policy_alone']['ASR']:.2f} repaired "
              f"{agg['repaired']:.2f} ({cells[name]['wall_s']:.0f} s)", file=sys.stderr, flush=True)
    tasks = [(n, seed, i, budget) for n, c in cells.items() for i in c["failed"]]
    if budget > 0 and tasks:
        with multiprocessing.get_context("spawn").Pool(workers, initializer=_init) as pool:
            for row in pool.imap_unordered(search_episode, tasks):
                if row["search"]:
                    cells[row["cell"]].setdefault("rescued", []).append(row["episode"])
                print(f"[generalisation] search {row['cell']} ep {row['episode']}: {row['search']} "
                      f"({row['wall_s']:.1f} s)", file=sys.stderr, flush=True)
    for c in cells.values():
        c["ASR_search"] = c["aggregate"]["ASR"] + len(c.get("rescued", [])) / episodes if budget > 0 else None
    return cells


def _pct(x) -> str:
    return "—" if x is None else f"{100 * x:.0f} %"


def markdown(cells: dict, episodes: int, seed: int, budget: float) -> str:
    lines = [f"Evaluation seed {seed}, {episodes} episodes per cell, deterministic; search: planning-time search "
             f"(deploy.planning) within {budget:g} s on the episodes the policy failed. Goal: ≥ {100 * GOAL:.0f} % "
             "deterministically.", "",
             "| cell | group | ASR | with search | policy alone | AES | repaired | relanded | failures |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, c in cells.items():
        a = c["aggregate"]
        fails = ", ".join(f"{k} {_pct(v)}" for k, v in a["outcomes"].items() if k != "success" and v > 0) or "none"
        mark = "" if a["ASR"] >= GOAL else " ✗"
        lines.append(f"| {name} | {c['group']} | {_pct(a['ASR'])}{mark} | {_pct(c['ASR_search'])} | "
                     f"{_pct(a['policy_alone']['ASR'])} | {a['AES']:.3f} | {a['repaired']:.2f} | "
                     f"{a['relanded']:.2f} | {fails} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.generalisation", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=7, help="evaluation seed (deploy.evaluate)")
    ap.add_argument("--cells", default="density,size,rough,E4",
                    help="groups and/or cell names, comma-separated (default: all)")
    ap.add_argument("--search-budget-s", type=float, default=10.0, help="0: no search column")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out-md", default=None, help="the Markdown table")
    ap.add_argument("--out-json", default=None, help="every cell's aggregate and failed episodes")
    a = ap.parse_args(argv)
    wanted = [w.strip() for w in a.cells.split(",") if w.strip()]
    names = [n for n, (g, *_rest) in CELLS.items() if n in wanted or g in wanted]
    unknown = [w for w in wanted if w not in CELLS and w not in {c[0] for c in CELLS.values()}]
    if unknown or not names:
        ap.error(f"--cells: unknown {unknown}; groups {sorted({c[0] for c in CELLS.values()})}, cells {list(CELLS)}")
    if a.episodes < 1 or a.workers < 1:
        ap.error("--episodes and --workers must be at least 1")
    t0 = time.monotonic()
    cells = run(names, a.episodes, a.seed, a.search_budget_s, a.workers)
    md = markdown(cells, a.episodes, a.seed, a.search_budget_s)
    print(md)
    for path, text in ((a.out_md, md), (a.out_json, json.dumps({"episodes": a.episodes, "seed": a.seed,
                                                                "search_budget_s": a.search_budget_s,
                                                                "cells": cells}, indent=1))):
        if path:
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
            with open(path, "w") as f:
                f.write(text)
    below = [n for n, c in cells.items() if c["aggregate"]["ASR"] < GOAL]
    print(json.dumps({"cells": len(cells), "below_goal": below, "wall_s": time.monotonic() - t0,
                      "ASR": {n: c["aggregate"]["ASR"] for n, c in cells.items()},
                      "ASR_search": {n: c["ASR_search"] for n, c in cells.items()},
                      "policy_alone": {n: c["aggregate"]["policy_alone"]["ASR"] for n, c in cells.items()}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
