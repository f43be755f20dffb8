"""The transfer table: plans executed in MuJoCo, with and without the TFM (`python -m deploy.transfer`).

    python -m deploy.transfer [--checkpoints checkpoints] [--episodes 100] [--seed 7] [--workers K] \\
        [--envs E1,E2,E3] [--piles 600,400] [--regimes default,dynamic] [--out-md docs/physics.md] \\
        [--out-json transfer.json] [--png transfer.png] [--set physics.FIELD=V ...] [--perturb NAME] \
        [--modes tfm,kinematic]

Grid: terrain × Np × regime, and in each cell the policy trained with the TFM (planning with the TFM) and the
kinematics-only policy (planning with the endpoint check), both executed the same way (deploy.simulate.simulate:
the same seeds and protocol as deploy.evaluate). This is the physical version of the paper's ATR column: the
share of episodes whose plan a simulated robot actually carries out (PTR), next to the planner's own success
(ASR) and, for kinematics-only plans, the share of their transitions the TFM accepts (ATR).
Policies: <checkpoints>/<ENV>_<tfm|kinematic> (default regime) and <checkpoints>/dynamic/<ENV>_<tfm|kinematic>
(dynamic regime); a missing one leaves its entries "—" with a note.

--perturb NAME executes every plan under one perturbation the planner does not know (PERTURBATIONS: what a real
robot meets), for the robustness table of docs/physics.md; it is shorthand for its --set items.

Writes the Markdown table (--out-md), a JSON file and a PNG bar chart; prints the Markdown and, on the last line,
a JSON summary.
"""

from __future__ import annotations

from common.threads import one_thread

one_thread()

import argparse
import json
import os
import sys

from common.config import REGIMES
from deploy.table2 import PAPER

ENVS = ("E1", "E2", "E3")
PILES = (600, 400)
MODES = ("tfm", "kinematic")
PERTURBATIONS = {
    "friction-20%": ("physics.friction_scale=0.8",),
    "legs+50%": ("physics.link_mass=0.045,0.045,0.0225",),
    "piles+-3mm": ("physics.pile_height_noise=0.003",),
    "kp-30%": ("physics.kp=70",),
    "latency+1tick": ("controller.latency_ticks=1",),
}
"""--perturb: name → the deploy.simulate settings it stands for. The piles' Coulomb μ 20 % lower; every leg 50 %
heavier (the trunk lighter by as much); each pile top up to 3 mm off its mapped height; the servos' stiffness
30 % lower; every command one control tick late."""


def checkpoint_path(root: str, env: str, mode: str, regime: str) -> str:
    """Where the policy of (env, mode) in a regime lives: <root>[/<regime>]/<ENV>_<mode>/checkpoint.pt."""
    base = root if regime == "default" else os.path.join(root, regime)
    return os.path.join(base, f"{env}_{mode}", "checkpoint.pt")


def run_grid(root: str, episodes: int, seed: int, workers: int | None, envs, piles_grid, regimes,
             settings: dict, modes=MODES) -> dict:
    from deploy.simulate import simulate

    cells, notes = [], []
    for regime in regimes:
        for env in envs:
            for mode in modes:
                path = checkpoint_path(root, env, mode, regime)
                if not os.path.isfile(path):
                    notes.append(f"{env} {regime} {mode}: no policy (no {path})")
                    path = None
                for piles in piles_grid:
                    cell = {"env": env, "piles": piles, "regime": regime, "mode": mode, "checkpoint": path,
                            "ours": None, "episodes": []}
                    if path is not None:
                        print(f"[transfer] {env}/{piles} {regime} {mode}: {path}", file=sys.stderr, flush=True)
                        r = simulate(path, env, piles, episodes, seed, mode, workers, regime, settings)
                        cell["ours"] = r["aggregate"]
                        cell["episodes"] = [{**row, "events": row["events"][:5]} for row in r["episodes"]]
                    cells.append(cell)
    return {"config": {"checkpoints": root, "episodes": episodes, "seed": seed, "envs": list(envs),
                       "piles": list(piles_grid), "regimes": list(regimes), "settings": settings},
            "cells": cells, "notes": notes}


def _pct(v) -> str:
    return "—" if v is None else f"{100 * v:.0f}%"


def _find(result: dict, env: str, piles: int, regime: str, mode: str) -> dict | None:
    for c in result["cells"]:
        if (c["env"], c["piles"], c["regime"], c["mode"]) == (env, piles, regime, mode):
            return c["ours"]
    return None


def _taxonomy(agg: dict | None) -> str:
    if agg is None:
        return "no policy"
    return " · ".join(f"{k} {100 * v:.0f}%" for k, v in agg["outcomes"].items() if v > 0)


def markdown(result: dict) -> str:
    cfg = result["config"]
    lines = [f"Physical transfer: {cfg['episodes']} episodes per entry, evaluation seed {cfg['seed']} "
             f"(`python -m deploy.transfer --episodes {cfg['episodes']} --seed {cfg['seed']}`). Each entry: "
             "PTR (ASR); kinematics-only entries add the TFM's acceptance of their transitions (ATR; paper's ATR "
             "in brackets).", "",
             "| cell | with TFM, PTR (ASR) | without TFM, PTR (ASR) · ATR [paper] |",
             "| --- | --- | --- |"]
    for regime in cfg["regimes"]:
        for env in cfg["envs"]:
            for piles in cfg["piles"]:
                t, k = (_find(result, env, piles, regime, m) for m in MODES)
                paper = PAPER.get((piles, env, "kinematic"), {}).get("ATR")
                tfm = "no policy" if t is None else f"{_pct(t['PTR'])} ({_pct(t['ASR'])})"
                kin = "no policy" if k is None else f"{_pct(k['PTR'])} ({_pct(k['ASR'])}) · {_pct(k['ATR'])}"
                lines.append(f"| {env}/{piles} {regime} | {tfm} | {kin} [{_pct(paper)}] |")
    lines += ["", "Outcomes per entry (share of episodes), the largest stance-foot slide (over the episodes, and its "
              "median), CoM tracking error, the share of steps with a swing that has no clear path "
              "(`swing_ok: false`):", "",
              "| cell | policy | outcomes | slip max / median (mm) | CoM rms (mm) | blocked swings | rtf |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for c in result["cells"]:
        a = c["ours"]
        if a is None:
            lines.append(f"| {c['env']}/{c['piles']} {c['regime']} | {c['mode']} | no policy | | | | |")
            continue
        lines.append(f"| {c['env']}/{c['piles']} {c['regime']} | {c['mode']} | {_taxonomy(a)} | "
                     f"{a['slip_max_mm']:.1f} / {a['slip_median_mm']:.1f} | {a['com_rms_mm']:.1f} | "
                     f"{100 * a['swing_failed_share']:.1f}% | {a['rtf']:.1f} |")
    if result["notes"]:
        lines += ["", *[f"- {n}" for n in result["notes"]]]
    return "\n".join(lines) + "\n"


def plot(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    cfg = result["config"]
    labels = [f"{e}/{p}\n{r}" for r in cfg["regimes"] for e in cfg["envs"] for p in cfg["piles"]]
    keys = [(e, p, r) for r in cfg["regimes"] for e in cfg["envs"] for p in cfg["piles"]]
    x = np.arange(len(keys))
    fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(keys)), 3.8))
    for i, (mode, colour) in enumerate((("tfm", "C0"), ("kinematic", "C3"))):
        vals = [(_find(result, e, p, r, mode) or {}).get("PTR") for e, p, r in keys]
        ax.bar(x + (i - 0.5) * 0.38, [np.nan if v is None else 100 * v for v in vals], 0.38, color=colour,
               label=f"{'with' if mode == 'tfm' else 'without'} TFM")
        for xi, v in zip(x, vals):
            ax.text(xi + (i - 0.5) * 0.38, 2 if v is None else 100 * v + 1, "n/a" if v is None else f"{100 * v:.0f}",
                    ha="center", fontsize=7, rotation=90 if v is None else 0)
    ax.set_xticks(x, labels, fontsize=8)
    ax.set_ylabel("physical transfer rate (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8)
    ax.set_title(f"Plans executed in MuJoCo ({cfg['episodes']} episodes per bar, seed {cfg['seed']})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from deploy.simulate import parse_settings

    ap = argparse.ArgumentParser(prog="python -m deploy.transfer", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoints", default="checkpoints", help="policy directory (default %(default)s)")
    ap.add_argument("--episodes", type=int, default=100, help="episodes per entry (default %(default)s)")
    ap.add_argument("--seed", type=int, default=7, help="evaluation seed (default %(default)s)")
    ap.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    ap.add_argument("--envs", default=",".join(ENVS), help="terrains (default %(default)s)")
    ap.add_argument("--piles", default=",".join(map(str, PILES)), help="Np values (default %(default)s)")
    ap.add_argument("--regimes", default="default,dynamic", help="regimes (default %(default)s)")
    ap.add_argument("--set", nargs="*", default=[], metavar="SECTION.FIELD=V", help="as in deploy.simulate")
    ap.add_argument("--out-md", default="transfer.md", help="Markdown table (default %(default)s)")
    ap.add_argument("--out-json", default="transfer.json", help="JSON with every entry (default %(default)s)")
    ap.add_argument("--png", default="transfer.png", help="bar chart of PTR (default %(default)s)")
    ap.add_argument("--perturb", default=None, choices=sorted(PERTURBATIONS),
                    help="execute under one perturbation the planner does not know (PERTURBATIONS)")
    ap.add_argument("--modes", default=",".join(MODES), help="policies per cell (default %(default)s)")
    a = ap.parse_args(argv)
    try:
        envs = [e for e in a.envs.split(",") if e]
        piles = [int(p) for p in a.piles.split(",") if p]
        regimes = [r for r in a.regimes.split(",") if r]
        bad = [r for r in regimes if r not in REGIMES] + [e for e in envs if e not in ENVS]
        if bad or not envs or not piles or not regimes or a.episodes < 1:
            raise ValueError(f"bad grid: unknown {bad}" if bad else "empty grid or --episodes < 1")
        modes = [m for m in a.modes.split(",") if m]
        if not modes or any(m not in MODES for m in modes):
            raise ValueError(f"--modes must name some of {list(MODES)}, got {a.modes!r}")
        settings = parse_settings(list(a.set) + list(PERTURBATIONS.get(a.perturb, ())))
        if not os.path.isdir(a.checkpoints):
            raise FileNotFoundError(f"no checkpoint directory {a.checkpoints}")
        result = run_grid(a.checkpoints, a.episodes, a.seed, a.workers, envs, piles, regimes, settings, modes)
        result["config"]["perturb"] = a.perturb
    except (ValueError, FileNotFoundError) as exc:
        print(f"deploy.transfer: error: {exc}", file=sys.stderr)
        return 2
    md = markdown(result)
    for path, text in ((a.out_md, md), (a.out_json, json.dumps(result, indent=1))):
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as f:
            f.write(text)
    plot(result, a.png)
    print(md)
    print(json.dumps({"cells": [{k: c[k] for k in ("env", "piles", "regime", "mode")} |
                                ({"PTR": c["ours"]["PTR"], "ASR": c["ours"]["ASR"]} if c["ours"] else {})
                                for c in result["cells"]], "notes": result["notes"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
