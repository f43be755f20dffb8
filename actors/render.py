"""Plan pictures in the style of the paper's Fig. 1c.

    python -m actors.render --env E3 --piles 600 --seed 3 --out plan.png [--policy random|greedy|CHECKPOINT]

Piles coloured by height, the start (green square) and target area (red circle), the CoM path, each leg's
footholds, the body outline at every accepted step, and the CoM of every rejected proposal (crosses, coloured
by reason).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from actors.episode import StepRecord, checkpoint_policy, greedy_policy, random_policy, record_episode
from actors.mdp import BOUNDARY, PileMDP
from common.config import REGIMES, EnvConfig, checkpoint_env, env_piles, env_switches, regime_robot, with_switches
from common.robot import euler_to_matrix

LEG_COLOURS = ("tab:red", "tab:orange", "tab:olive", "tab:green", "tab:cyan", "tab:purple")
REJECT_COLOURS = {BOUNDARY: "black", "dynamics": "magenta"}


def plot_episode(mdp: PileMDP, records: list[StepRecord], out: str, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Polygon, Rectangle

    ep = records[0].state.episode
    piles = ep.terrain.piles
    x0, x1, y0, y1 = ep.terrain.bounds
    fig, ax = plt.subplots(figsize=(8, 8 * (y1 - y0) / (x1 - x0) + 0.6))
    sc = ax.scatter(piles[:, 0], piles[:, 1], c=piles[:, 2] * 1e3, s=9, cmap="YlOrBr", zorder=1)
    fig.colorbar(sc, ax=ax, fraction=0.035, label="pile height (mm)")
    ax.add_patch(Rectangle(ep.start - 0.02, 0.04, 0.04, color="green", zorder=3, label="start"))
    ax.add_patch(Circle(ep.target, mdp.cfg.target_radius, fill=False, color="red", lw=2, zorder=3, label="target area"))

    states = [records[0].state] + [r.step.state for r in records if r.step.accepted]
    com = np.array([s.com for s in states])
    ax.plot(com[:, 0], com[:, 1], "-o", color="red", ms=3, lw=1, zorder=5, label="CoM")
    hips = mdp.robot.hip_position
    for s in states:
        outline = s.com + hips @ euler_to_matrix(s.euler).T
        ax.add_patch(Polygon(outline[:, :2], closed=True, fill=False, ec="tab:blue", lw=0.6, zorder=4))
        for leg in s.stance_legs:
            ax.plot(*s.feet[leg, :2], "o", ms=4, color=LEG_COLOURS[leg], zorder=6)
    for leg in range(6):
        ax.plot([], [], "o", color=LEG_COLOURS[leg], label=f"leg {leg + 1} foothold")
    shown = set()
    for r in records:
        if not r.step.accepted:
            colour = REJECT_COLOURS.get(r.step.reason, "grey")
            label = None if r.step.reason in shown else f"rejected: {r.step.reason}"
            shown.add(r.step.reason)
            ax.plot(*r.proposal.com[:2], "x", ms=4, color=colour, alpha=0.6, zorder=2, label=label)
    field_axes(ax, ep.terrain.bounds)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def field_axes(ax, bounds) -> None:
    """A top view's limits (the field's bounds and 2 cm), equal aspect, metre labels, the legend."""
    x0, x1, y0, y1 = bounds
    ax.set_xlim(x0 - 0.02, x1 + 0.02)
    ax.set_ylim(y0 - 0.02, y1 + 0.02)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper left", fontsize=7, framealpha=0.8)


def summary(records: list[StepRecord]) -> dict:
    last = records[-1].step
    reasons: dict[str, int] = {}
    for r in records:
        reasons[r.step.reason] = reasons.get(r.step.reason, 0) + 1
    ep = records[0].state.episode
    return {
        "steps": len(records),
        "accepted": sum(r.step.accepted for r in records),
        "success": last.success,
        "episode_reward": float(sum(r.step.reward for r in records)),
        "start_target_mm": ep.start_target_dist * 1e3,
        "reasons": reasons,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="E1", choices=["E1", "E2", "E3", "E4"], help="terrain (default %(default)s)")
    ap.add_argument("--piles", type=int, default=600, help="Np (default %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="reset seed of the episode drawn (default %(default)s)")
    ap.add_argument("--feasibility", default="tfm", choices=["tfm", "kinematic"],
                    help="how transitions are decided (default %(default)s)")
    ap.add_argument("--policy", default="random",
                    help="random, greedy (sampling baseline) or a checkpoint path (its run's MDP switches apply)")
    ap.add_argument("--deterministic", action="store_true", help="checkpoint policy: mean actions, not samples")
    ap.add_argument("--steps", type=int, default=300, help="episode cap (default %(default)s)")
    ap.add_argument("--regime", default="default", choices=sorted(REGIMES),
                    help="the robot's regime (common.config.REGIMES; default %(default)s)")
    ap.add_argument("--out", default="plan.png", help="PNG to write (default %(default)s)")
    ap.add_argument("--set", nargs="*", default=[], metavar="env.FIELD=VALUE",
                    help="MDP switches over the checkpoint's, e.g. env.terrain.field_size=2.4")
    args = ap.parse_args(argv)
    try:
        extra = env_switches(args.set)
    except ValueError as exc:
        ap.error(str(exc))

    from actors.env import make_checker

    switches = {}
    if args.policy not in ("random", "greedy"):  # the MDP the checkpoint's run trained under
        from common import checkpoint as ckpt

        switches = checkpoint_env(ckpt.load(args.policy))
    cfg = with_switches(EnvConfig(kind=args.env, feasibility=args.feasibility, robot=regime_robot(args.regime),
                                  **env_piles(args.piles)), {**switches, **extra})
    mdp = PileMDP(cfg)
    checker = make_checker(cfg)
    if args.policy == "random":
        act = random_policy(args.seed)
    elif args.policy == "greedy":
        act = greedy_policy(mdp, checker, args.seed)
    else:
        act = checkpoint_policy(args.policy, deterministic=args.deterministic)
    records = record_episode(mdp, mdp.reset(args.seed), act, checker, args.steps)
    info = summary(records)
    regime = "" if args.regime == "default" else f", {args.regime} regime"
    title = f"{args.env}, {args.piles} piles{regime}, seed {args.seed}, {args.policy} policy: " + (
        f"reached in {info['steps']} steps" if info["success"] else f"{info['accepted']}/{info['steps']} accepted"
    )
    plot_episode(mdp, records, args.out, title)
    print(json.dumps({**info, "out": args.out}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
