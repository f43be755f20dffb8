"""Copy a finished training run into the repository's `checkpoints/` (`python -m deploy.ship`).

    python -m deploy.ship runs/E1_tfm checkpoints/E1_tfm [--note "…"]

Writes into the destination directory:
- checkpoint.pt — the run's checkpoint without the optimizer state (a third of the size). It loads everywhere a
  checkpoint does (deploy.evaluate, deploy.export, actors.render --policy); `--resume` from it restarts Adam's
  moment estimates, everything else (model, counters, RNG, configs) is kept.
- config.json — the run's train / policy / PPO configuration.
- training.json — env steps, PPO updates, wall time and episodes of the run, the final training statistics
  (from local_summary.json when the run was a deploy.local one) and the note.
- curves.png — its learning curves (deploy.curves).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys

from common import checkpoint as ckpt


def ship(run_dir: str, dest: str, note: str = "") -> dict:
    src = os.path.join(run_dir, "checkpoint.pt")
    if not os.path.isfile(src):
        raise FileNotFoundError(f"no checkpoint in {run_dir}")
    state = ckpt.load(src)
    state["optim"] = None
    os.makedirs(dest, exist_ok=True)
    ckpt.save_atomic(state, os.path.join(dest, "checkpoint.pt"))
    shutil.copyfile(os.path.join(run_dir, "config.json"), os.path.join(dest, "config.json"))
    counters = state["extra"].get("counters", {})
    info = {
        "run": os.path.basename(os.path.normpath(run_dir)),
        "env_steps": int(counters.get("env_steps", state["counters"]["frames"])),
        "updates": int(state["counters"]["updates"]),
        "episodes": int(counters.get("episodes", 0)),
        "wall_s": round(float(counters.get("wall", 0.0)), 1),
        "note": note,
    }
    summary = os.path.join(run_dir, "local_summary.json")
    if os.path.isfile(summary):
        with open(summary) as f:
            s = json.load(f)
        keep = ("success_rate", "episode_reward", "policy_lag_mean", "dropped_lag", "train_steps_s")
        info["last_stats"] = {k: s["learner"].get(k) for k in keep}
        info["launcher"] = {k: s.get(k) for k in ("actors", "workers", "feasibility")}
    with open(os.path.join(dest, "training.json"), "w") as f:
        json.dump(info, f, indent=1)
    from deploy.curves import load_run, plot

    plot({info["run"]: load_run(run_dir)}, os.path.join(dest, "curves.png"), 0.6)
    return info


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.ship", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", help="a training run directory (holds checkpoint.pt and config.json)")
    ap.add_argument("dest", help="destination, e.g. checkpoints/E1_tfm")
    ap.add_argument("--note", default="", help="free text kept in training.json (lineage, caveats)")
    a = ap.parse_args(argv)
    try:
        info = ship(a.run_dir, a.dest, a.note)
    except (FileNotFoundError, KeyError) as exc:
        print(f"deploy.ship: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(info))
    return 0


if __name__ == "__main__":
    sys.exit(main())
