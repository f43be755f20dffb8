"""Where each policy puts its legs: the paper's Fig. 6 and its remark on legs 2 and 5 (`python -m deploy.legs`).

    python -m deploy.legs --checkpoint checkpoints/E3_tfm checkpoints/E3_kinematic --env E3 --piles 600 \\
        --episodes 20 --seed 2 [--regime dynamic] --out-json legs.json --out-png legs.png

Each checkpoint walks the same evaluation episodes (deploy.evaluate's protocol: deterministic actions, its
run's MDP switches, the seeds of `episode_seed`), decided the way it was trained (a TFM policy by the TFM, a
kinematic-only one by the endpoint check; `--feasibility` overrides both). At every state an episode passes
through, each stance foot is taken in the body frame: its coxa angle (joint 1 of `Hexapod.joint_angles`, whose
range is ±45°), and its offset from the leg's neutral foothold (the centre of its first kinematic box) along
body x (`fore`) and along the way from the start to the target (`ahead`; positive: towards the target). The
paper (§4.3, Fig. 6): with the TFM the coxa angles stay within their range, and on stairs (E3, E4) legs 2 and 5,
the middle pair, are placed to the rear for stability.

Prints per policy and leg the mean and spread of both, and the extreme coxa angle, as JSON (last line); the PNG
shows every stance foothold in the body frame, one panel per policy (the coxa angles along one plan, Fig. 6
itself, are deploy.export's --png).
"""

from __future__ import annotations

from common.threads import one_thread

one_thread()

import argparse
import json
import sys

import numpy as np

from common.config import REGIMES

LEG_COLOURS = ("tab:red", "tab:orange", "tab:olive", "tab:green", "tab:cyan", "tab:purple")


def stance_samples(mdp, records) -> list[tuple[int, float, np.ndarray, float]]:
    """(leg, coxa angle, foot in body frame, offset from the box centre along the way to the target) of every
    stance foot at every distinct state of an episode (the body never yaws, so the way to the target, start to
    target centre, is one body-frame direction per episode up to the small roll and pitch)."""
    from common.robot import euler_to_matrix

    states = [records[0].state] + [r.step.state for r in records if r.step.accepted]
    ep = states[0].episode
    way = np.append(ep.target - ep.start, 0.0)
    way /= np.linalg.norm(way)
    out = []
    for s in states:
        q = mdp.robot.joint_angles(s.feet, s.com, s.euler)
        rot = euler_to_matrix(s.euler)
        body = (s.feet - s.com) @ rot
        ahead = (body - mdp.robot.box_center) @ (way @ rot)
        for leg in s.stance_legs:
            out.append((int(leg), float(q[leg, 0]), body[leg], float(ahead[leg])))
    return out


def policy_legs(checkpoint: str, env: str, piles: int, episodes: int, seed: int, regime: str,
                feasibility: str | None) -> dict:
    """Walk `episodes` evaluation episodes with one checkpoint; per-leg statistics and the raw samples."""
    from actors.episode import record_episode
    from common import checkpoint as ckpt
    from deploy.evaluate import build_context, episode_seed, validate

    path, _ = validate(checkpoint, env, piles, episodes, feasibility or "tfm", 1, 300)  # ValueError if unusable
    trained = ckpt.load(path).get("extra", {}).get("train", {}).get("feasibility", "tfm")
    mode = feasibility or trained
    ctx = build_context(path, env, piles, mode, 300, regime=regime)
    mdp, samples, successes = ctx["mdp"], [], 0
    for i in range(episodes):
        records = record_episode(mdp, mdp.reset(episode_seed(seed, i)), ctx["act"], ctx["checker"], 300)
        successes += bool(records[-1].step.success)
        samples += stance_samples(mdp, records)
    legs = {}
    neutral = mdp.robot.box_center
    for leg in range(6):
        rows = [(q, b, w) for lg, q, b, w in samples if lg == leg]
        q = np.degrees([r[0] for r in rows])
        fore = np.array([r[1][0] - neutral[leg, 0] for r in rows]) * 1e3
        ahead = np.array([r[2] for r in rows]) * 1e3
        legs[str(leg + 1)] = {"samples": len(rows), "coxa_deg_mean": float(np.nanmean(q)),
                              "coxa_deg_std": float(np.nanstd(q)), "coxa_deg_max_abs": float(np.nanmax(np.abs(q))),
                              "coxa_out_of_range": int(np.sum(~np.isfinite(q))),
                              "fore_mm_mean": float(fore.mean()), "fore_mm_std": float(fore.std()),
                              "ahead_mm_mean": float(ahead.mean()), "ahead_mm_std": float(ahead.std()),
                              "behind_share": float(np.mean(ahead < 0))}
    return {"checkpoint": path, "feasibility": mode, "trained_with": trained, "episodes": episodes,
            "success_rate": successes / episodes, "legs": legs, "_samples": samples, "_robot": mdp.robot}


def plot(results: dict, out: str, title: str) -> None:
    """One panel per policy: every stance foothold in the body frame, coloured by leg, with each leg's mean."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    fig, axes = plt.subplots(1, len(names), figsize=(5.5 * len(names), 5.6), squeeze=False)
    for ax, name in zip(axes[0], names):
        res, robot = results[name], results[name]["_robot"]
        for leg in range(6):
            b = np.array([b for lg, _, b, _ in res["_samples"] if lg == leg]) * 1e3
            if len(b):
                ax.scatter(b[:, 1], b[:, 0], s=3, alpha=0.25, color=LEG_COLOURS[leg])
                m = b.mean(axis=0)
                ax.plot(m[1], m[0], "k+", ms=10)
                ax.annotate(f"{leg + 1}: {res['legs'][str(leg + 1)]['ahead_mm_mean']:+.0f} mm", (m[1], m[0]),
                            fontsize=8, xytext=(4, 4), textcoords="offset points")
        ax.plot(robot.hip_position[:, 1] * 1e3, robot.hip_position[:, 0] * 1e3, "ks", ms=4, label="hips")
        ax.plot(robot.box_center[:, 1] * 1e3, robot.box_center[:, 0] * 1e3, "kx", ms=6, label="box centres")
        ax.set_aspect("equal")
        ax.invert_xaxis()  # body +y (left) drawn on the left, forward up
        ax.set_xlabel("body y (mm, left ←)")
        ax.set_ylabel("body x (mm, forward ↑)")
        legs = res["legs"].values()
        spread = np.mean([v["coxa_deg_std"] for v in legs])
        widest = max(v["coxa_deg_max_abs"] for v in legs)
        ax.set_title(f"{name} ({res['feasibility']} checks), ASR {res['success_rate']:.2f}\n"
                     f"coxa angle: std {spread:.1f}° (mean over legs), largest |angle| {widest:.1f}°\n"
                     "stance footholds; number: mean offset from the box centre towards the target", fontsize=9)
        ax.legend(fontsize=7, loc="center")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.legs", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", nargs="+", required=True, help="checkpoint files or run directories")
    ap.add_argument("--env", default="E3", choices=["E1", "E2", "E3", "E4"], help="terrain (default %(default)s)")
    ap.add_argument("--piles", type=int, default=600, help="Np (default %(default)s)")
    ap.add_argument("--episodes", type=int, default=20, help="episodes per policy (default %(default)s)")
    ap.add_argument("--seed", type=int, default=2, help="evaluation seed, as in deploy.evaluate (default %(default)s)")
    ap.add_argument("--regime", default="default", choices=sorted(REGIMES), help="robot regime (default %(default)s)")
    ap.add_argument("--feasibility", choices=["tfm", "kinematic"], default=None,
                    help="decide every policy's steps this way (default: the way each was trained)")
    ap.add_argument("--out-json", default="", help="write the statistics here")
    ap.add_argument("--out-png", default="", help="write the picture here")
    a = ap.parse_args(argv)
    if a.episodes < 1 or a.piles < 10:
        ap.error("--episodes must be at least 1 and --piles at least 10")
    results = {}
    try:
        for ck in a.checkpoint:
            name = ck.rstrip("/").removesuffix("/checkpoint.pt")
            results[name] = policy_legs(ck, a.env, a.piles, a.episodes, a.seed, a.regime, a.feasibility)
            print(f"[legs] {name}: ASR {results[name]['success_rate']:.2f}", file=sys.stderr, flush=True)
    except (OSError, ValueError) as e:
        print(f"deploy.legs: {e}", file=sys.stderr)
        return 2
    summary = {"env": a.env, "piles": a.piles, "episodes": a.episodes, "seed": a.seed, "regime": a.regime,
               "policies": {k: {kk: vv for kk, vv in v.items() if not kk.startswith("_")} for k, v in results.items()}}
    if a.out_png:
        plot(results, a.out_png,
             f"{a.env}, Np {a.piles}, {a.regime} regime, seed {a.seed}, {a.episodes} episodes per policy")
    if a.out_json:
        with open(a.out_json, "w") as f:
            json.dump(summary, f, indent=1)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
