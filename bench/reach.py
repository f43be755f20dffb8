"""The reachability ceiling of each Table 2 cell, before any training (`python -m bench.reach`).

    python -m bench.reach [--cells E1:600,E2:400,...] [--poses 200] [--episodes 40] [--seed 7]
                          [--box-min-height 0.04] [--box-count 1] [--no-stall-escape] [--no-cramped-landing]
                          [--out reach.json]

For every cell (terrain, Np), on fresh reset poses (seeds disjoint from evaluation and training):
  zero_move_share     every swing leg has a pile inside its box at the current pose (a zero move could step)
  some_move_share     some body move of actors.reach's search (the proposed move shortened, a 9 × 9 × 5 ΔCoM grid
                      within the action scale, with and without attitude change) gives every swing leg one
  piles_per_leg       mean piles inside a swing leg's box at the current pose
and for a scripted walker that heads straight for the target at full speed, rank-0 footholds, with the MDP's
reach projection on and the endpoint (kinematic) check deciding:
  walker_success      share of episodes reaching the target within the 300-step cap
  walker_trapped      share of episodes that ended in a state where no searched move works (the repair failed)
  walker_stalled      share of episodes that reached the cap stepping in place (the body unmoved for its last
                      20 steps or more: boxed in by its stance feet, see EnvConfig.stall_escape)
  walker_steps        mean steps of its successful episodes
The walker is not a planner: it is a floor for what a policy can reach on that cell with the current box model.
Prints one JSON line per cell and a final JSON object; --out writes it.
"""

from __future__ import annotations

from common.threads import one_thread

one_thread()

import argparse
import json
import sys
import time
from dataclasses import replace

import numpy as np

from actors.env import make_checker
from actors.mdp import PileMDP
from common.config import EnvConfig, RobotConfig

CELLS = tuple(f"{k}:{n}" for k in ("E1", "E2", "E3") for n in (600, 500, 400))
STALLED_RUN = 20
"""A walker episode that reaches the cap with the body unmoved for this many steps counts as stalled."""
SEED_BASE = 50_000_000
"""Reset seeds SEED_BASE + 1000 seed + i: apart from deploy.evaluate's (10_000_000 + 1000 S + i)."""


def pose_stats(mdp: PileMDP, seeds) -> dict:
    zero = some = 0
    piles = []
    for s in seeds:
        st = mdp.reset(int(s))
        terrain = st.episode.terrain
        pools = mdp.reach.pools(terrain, st.swing_legs, st.com, st.euler)
        inside = mdp.robot.reachable(np.repeat(st.swing_legs, pools.shape[1]), terrain.piles[pools.ravel()],
                                     st.com, st.euler)
        per_leg = inside.reshape(pools.shape).sum(axis=1)
        piles.extend(per_leg.tolist())
        zero += bool(np.all(per_leg > 0))
        some += mdp.reach.repair(terrain, st, np.zeros(5)) is not None
    n = len(seeds)
    return {"zero_move_share": zero / n, "some_move_share": some / n, "piles_per_leg": float(np.mean(piles))}


def walker_stats(mdp: PileMDP, seeds, max_steps: int) -> dict:
    check = make_checker(replace(mdp.cfg, feasibility="kinematic"))  # the endpoint check decides
    success = trapped = stalled = 0
    steps = []
    for s in seeds:
        st = mdp.reset(int(s))
        for _ in range(max_steps):
            to = st.episode.target - st.com[:2]
            a = np.concatenate([np.clip(to / mdp.cfg.max_dcom_xy, -1, 1), [0.0, 0.0, 0.0], -np.ones(3)])
            res, prop, _ = mdp.step(st, a, check)
            st = res.state
            if res.success:
                success += 1
                steps.append(st.step)
                break
            if res.terminated or res.truncated:
                stalled += res.truncated and st.rejections >= STALLED_RUN
                break
            if not res.accepted and mdp.reach.repair(st.episode.terrain, st, np.zeros(5)) is None:
                trapped += 1
                break
    n = len(seeds)
    return {"walker_success": success / n, "walker_trapped": trapped / n, "walker_stalled": stalled / n,
            "walker_steps": float(np.mean(steps)) if steps else None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.reach", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", default=",".join(CELLS), help="comma-separated KIND:NP (default: the 9 of Table 2)")
    ap.add_argument("--poses", type=int, default=200, help="reset poses per cell (default %(default)s)")
    ap.add_argument("--episodes", type=int, default=40, help="walker episodes per cell (default %(default)s)")
    ap.add_argument("--seed", type=int, default=7, help="seed S of the reset seeds")
    ap.add_argument("--max-steps", type=int, default=300, help="walker episode cap")
    ap.add_argument("--box-min-height", type=float, default=RobotConfig().box_min_height,
                    help="RobotConfig.box_min_height of the kinematic box (m; default %(default)s)")
    ap.add_argument("--box-count", type=int, default=RobotConfig().box_count,
                    help="RobotConfig.box_count, kinematic boxes per leg (default %(default)s)")
    ap.add_argument("--no-stall-escape", action="store_true",
                    help="EnvConfig.stall_escape off (a body boxed in by its stance feet steps in place)")
    ap.add_argument("--no-cramped-landing", action="store_true",
                    help="EnvConfig.cramped_landing 0 (a body whose move is cut lands where the selectors say)")
    ap.add_argument("--out", default="", help="also write the JSON here")
    a = ap.parse_args(argv)
    robot = RobotConfig(box_min_height=a.box_min_height, box_count=a.box_count)
    switches = {"stall_escape": not a.no_stall_escape,
                "cramped_landing": 0.0 if a.no_cramped_landing else EnvConfig().cramped_landing}
    out = {"box_min_height": a.box_min_height, "box_count": a.box_count, **switches, "cells": {}}
    for cell in a.cells.split(","):
        kind, _, n = cell.partition(":")
        t0 = time.perf_counter()
        mdp = PileMDP(EnvConfig(kind=kind, n_piles=int(n or 600), robot=robot, **switches))
        base = SEED_BASE + 1000 * a.seed
        row = {**pose_stats(mdp, range(base, base + a.poses)),
               **walker_stats(mdp, range(base + 500, base + 500 + a.episodes), a.max_steps),
               "wall_s": round(time.perf_counter() - t0, 1)}
        out["cells"][cell] = row
        print(json.dumps({"cell": cell, **row}), flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
