"""Learning curves (the paper's Fig. 5) from the TensorBoard events of training runs (`python -m deploy.curves`).

    python -m deploy.curves runs/E1_tfm_600_s0 [runs/E1_kinematic_600_s0 ...] --out curves.png \\
        [--json curves.json] [--smooth 0.6]

Three panels against environment steps: episode reward (tag train/episode_reward, mean of the episodes that
ended in a batch), success rate (train/success_rate_100ep, the last 100 episodes; train/success_rate, the
batch's episodes, for runs without it) and AES (train/aes: steps / start–target distance in mm). deploy.serial
and the distributed learner write these tags (learner.metrics.SCALARS) at step = environment steps. Several runs
overlay, each labelled by its directory name. --smooth w draws TensorBoard's debiased exponential moving average
of weight w over the raw curve. --json writes {run: {panel: {"tag", "points": [[step, value], ...]}}} (raw).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

PANELS: dict[str, tuple[str, tuple[str, ...]]] = {
    "episode_reward": ("episode reward", ("train/episode_reward",)),
    "success_rate": ("success rate", ("train/success_rate_100ep", "train/success_rate")),
    "aes": ("AES (steps / mm)", ("train/aes",)),
}
"""Panel key -> (axis label, TensorBoard tags in order of preference)."""


def _points(events) -> list[tuple[int, float]]:
    """(step, value) sorted by step, the last value written for a step winning (a resumed run rewrites steps)."""
    by_step: dict[int, float] = {}
    for e in events:
        step, value = (e.step, e.value) if hasattr(e, "step") else (e[0], e[1])
        by_step[int(step)] = float(value)
    return sorted(by_step.items())


def load_run(run_dir: str) -> dict[str, dict]:
    """{panel: {"tag", "points"}} for the panels whose tags the run has."""
    from learner.metrics import read_scalars

    scalars = read_scalars(run_dir)
    out = {}
    for key, (_, tags) in PANELS.items():
        tag = next((t for t in tags if scalars.get(t)), None)
        if tag is not None:
            out[key] = {"tag": tag, "points": [list(p) for p in _points(scalars[tag])]}
    return out


def smooth(values: np.ndarray, weight: float) -> np.ndarray:
    """TensorBoard's smoothing: debiased EMA with `weight` (0: none)."""
    if weight <= 0 or len(values) == 0:
        return values
    out, last = np.empty(len(values)), 0.0
    for i, v in enumerate(values):
        last = weight * last + (1 - weight) * v
        out[i] = last / (1 - weight ** (i + 1))
    return out


def run_labels(run_dirs: list[str]) -> list[str]:
    names = [os.path.basename(os.path.normpath(d)) for d in run_dirs]
    return [n if names.count(n) == 1 else os.path.normpath(d) for n, d in zip(names, run_dirs)]


def plot(runs: dict[str, dict], out: str, weight: float = 0.0) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(PANELS), figsize=(5 * len(PANELS), 4))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (key, (label, _)) in zip(axes, PANELS.items()):
        for i, (name, panels) in enumerate(runs.items()):
            if key not in panels:
                continue
            pts = np.asarray(panels[key]["points"], dtype=float)
            c = colours[i % len(colours)]
            if weight > 0:
                ax.plot(pts[:, 0], pts[:, 1], color=c, alpha=0.25, lw=0.8)
            ax.plot(pts[:, 0], smooth(pts[:, 1], weight), color=c, lw=1.5, label=name)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
    if axes[0].get_legend_handles_labels()[0]:  # a run without scalars yet (deploy.ship of a fresh run) has none
        axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.curves", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="a run directory with TensorBoard event files")
    ap.add_argument("--out", default="curves.png", help="PNG to write (default %(default)s)")
    ap.add_argument("--json", default=None, help="also write the raw curves as JSON")
    ap.add_argument("--smooth", type=float, default=0.0, help="EMA weight in [0, 1) (TensorBoard's slider)")
    a = ap.parse_args(argv)
    if not 0.0 <= a.smooth < 1.0:
        ap.error("--smooth must be in [0, 1)")
    runs: dict[str, dict] = {}
    for d, name in zip(a.run_dirs, run_labels(a.run_dirs)):
        if not os.path.isdir(d):
            print(f"deploy.curves: error: not a directory: {d}", file=sys.stderr)
            return 2
        panels = load_run(d)
        if not panels:
            print(f"[curves] warning: no learning-curve scalars in {d}", file=sys.stderr)
            continue
        runs[name] = panels
    if not runs:
        print("deploy.curves: error: no run has learning-curve scalars", file=sys.stderr)
        return 2
    for path in (a.out, a.json):
        if path:
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    plot(runs, a.out, a.smooth)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(runs, f, indent=1)
    summary = {name: {k: {"tag": p["tag"], "points": len(p["points"]),
                          "last": p["points"][-1] if p["points"] else None} for k, p in panels.items()}
               for name, panels in runs.items()}
    print(json.dumps({"out": a.out, "json": a.json, "runs": summary}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
