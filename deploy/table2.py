"""The paper's Table 2, re-measured next to the published numbers (`python -m deploy.table2`).

    python -m deploy.table2 [--checkpoints checkpoints] [--episodes 100] [--seed 1] \\
        [--out-md table2.md] [--out-json table2.json] [--workers K] [--max-steps 300] [--regime dynamic] \
        [--piles 600,500,400]

Grid: E1, E2, E3 × Np 600 / 500 / 400 (or the --piles rows) × policy trained with / without the TFM, plus E4
(its one fixed course).
Each cell is `deploy.evaluate.evaluate` (same protocol and seeds). The policy of a cell is
<checkpoints>/<ENV>_<tfm|kinematic>/checkpoint.pt, one per environment and training mode, evaluated at every Np.
A TFM-trained policy is evaluated with the TFM; a kinematic-trained one with the kinematic model, and its ATR
(share of its accepted transitions the full TFM accepts) is reported. E4 uses the E3 checkpoint when there is
no E4 one (the paper gives no E4 numbers). A missing checkpoint leaves its cells "—" with a note.

Writes the Markdown table (each cell: ours (paper)) and a JSON file; prints the Markdown, and on the last line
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
from deploy.evaluate import evaluate, mdp_switches

ENVS = ("E1", "E2", "E3")
PILES = (600, 500, 400)
MODES = ("tfm", "kinematic")
METRICS = ("AER", "AES", "ASR", "ATR")
MODE_LABEL = {"tfm": "with TFM", "kinematic": "without TFM"}

_P = {  # Table 2 of the seed paper: Np -> metric -> (E1 with, E1 without, E2 with, E2 without, E3 with, E3 without)
    600: {"AER": (2.085, 8.285, 1.137, 7.213, 0.466, 6.592), "AES": (0.035, 0.009, 0.041, 0.052, 0.081, 0.092),
          "ASR": (1.00, 1.00, 1.00, 1.00, 0.99, 1.00), "ATR": (None, 0.42, None, 0.36, None, 0.37)},
    500: {"AER": (1.723, 7.982, 1.077, 6.514, -0.890, 6.558), "AES": (0.047, 0.010, 0.061, 0.093, 0.148, 0.114),
          "ASR": (1.00, 1.00, 1.00, 1.00, 0.95, 0.99), "ATR": (None, 0.35, None, 0.29, None, 0.31)},
    400: {"AER": (0.683, 7.234, -0.103, 6.125, -2.358, 5.918), "AES": (0.112, 0.031, 0.174, 0.104, 0.270, 0.113),
          "ASR": (0.99, 1.00, 0.97, 0.99, 0.92, 0.98), "ATR": (None, 0.28, None, 0.30, None, 0.26)},
}
PAPER: dict[tuple[int, str, str], dict[str, float | None]] = {
    (np_, env, mode): {m: _P[np_][m][2 * e + k] for m in METRICS}
    for np_ in PILES for e, env in enumerate(ENVS) for k, mode in enumerate(MODES)
}
"""(Np, env, "tfm" | "kinematic") -> {AER, AES, ASR, ATR} of the paper's Table 2 (shares as fractions)."""


def checkpoint_for(root: str, env: str, mode: str) -> tuple[str | None, str, str]:
    """(path or None, environment the policy was trained on, note) for `env` in `mode`; E4 falls back to E3."""
    path = os.path.join(root, f"{env}_{mode}", "checkpoint.pt")
    if os.path.isfile(path):
        return path, env, ""
    if env == "E4":
        e3 = os.path.join(root, f"E3_{mode}", "checkpoint.pt")
        if os.path.isfile(e3):
            return e3, "E3", f"E4 {MODE_LABEL[mode]}: no {path}, evaluated the E3 policy {e3}"
    return None, env, f"{env} {MODE_LABEL[mode]}: no checkpoint {path}"


def run_grid(root: str, episodes: int, seed: int, workers: int | None, max_steps: int,
             sample: bool = False, regime: str = "default", piles_grid: tuple[int, ...] = PILES,
             policy_alone: bool = False) -> dict:
    cells, notes = [], []
    for env in (*ENVS, "E4"):
        for mode in MODES:
            path, policy_env, note = checkpoint_for(root, env, mode)
            if note:
                notes.append(note)
            switches = mdp_switches(path) if path is not None else None
            for piles in (piles_grid if env != "E4" else (600,)):
                cell = {"env": env, "piles": piles if env != "E4" else None, "trained": mode, "evaluated": mode,
                        "policy_env": policy_env, "checkpoint": path, "paper": PAPER.get((piles, env, mode)),
                        "switches": switches, "ours": None}
                if path is not None:
                    where = f"Np={piles}" if env != "E4" else "fixed course"
                    print(f"[table2] {env} {where} {MODE_LABEL[mode]}: {path}", file=sys.stderr, flush=True)
                    try:
                        cell["ours"] = evaluate(path, env, piles, episodes, seed, mode, workers, max_steps,
                                                sample=sample, regime=regime, policy_alone=policy_alone)["aggregate"]
                    except (ValueError, FileNotFoundError) as exc:
                        notes.append(f"{env} {where} {MODE_LABEL[mode]}: evaluation failed: {exc}")
                cells.append(cell)
    config = {"checkpoints": root, "episodes": episodes, "seed": seed, "max_steps": max_steps,
              "sample": sample, "regime": regime, "piles": list(piles_grid)}
    return {"config": config, "cells": cells, "notes": notes}


def _fmt(metric: str, v: float | None) -> str:
    if v is None:
        return "–"
    if metric in ("ASR", "ATR", "acceptance"):
        return f"{100 * v:.0f}%"
    return f"{v:.1f}" if metric == "mean_steps" else f"{v:.3f}"


def _cell(metric: str, cell: dict | None) -> str:
    if cell is None:
        return ""
    paper = cell["paper"][metric] if cell["paper"] else None
    ours = "—" if cell["ours"] is None else _fmt(metric, cell["ours"][metric])
    return f"{ours} ({_fmt(metric, paper)})" if cell["paper"] else ours


def _taxonomy(cell: dict | None) -> str:
    """"success 95% · stuck 3% · wandering 2%" (shares of zero left out); — without a result."""
    out = (cell or {}).get("ours") or {}
    if "outcomes" not in out:
        return "—"
    parts = [f"{k} {100 * v:.0f}%" for k, v in out["outcomes"].items() if v > 0]
    reasons = out.get("stuck_reasons") or {}
    if reasons:
        parts.append("stuck on " + ", ".join(f"{r} ×{n}" for r, n in sorted(reasons.items())))
    return " · ".join(parts)


def _alone(cell: dict | None) -> str:
    out = (cell or {}).get("ours") or {}
    if "policy_alone" not in out:
        return ""
    return f"{100 * out['policy_alone']['ASR']:.0f}% · {out['repaired']:.2f}"


def markdown(result: dict) -> str:
    c = result["config"]
    find = {(x["env"], x["piles"], x["trained"]): x for x in result["cells"]}
    cols = [(env, mode) for env in ENVS for mode in MODES]
    grid = c.get("piles", PILES)
    lines = [
        f"# Table 2: ours (paper)\n\n{c['episodes']} episodes per cell, evaluation seed {c['seed']}, "
        f"{'sampled actions (not the paper protocol)' if c.get('sample') else 'deterministic policy'}, "
        f"{c['max_steps']}-step cap; checkpoints under `{c['checkpoints']}`"
        f"{'' if c.get('regime', 'default') == 'default' else ', robot regime ' + repr(c['regime'])}. AES = steps / start–target "
        "distance (mm); ATR = share of accepted transitions the full TFM accepts (policies trained without it). "
        "— : no checkpoint; – : not applicable.\n",
        "| Np | Metric | " + " | ".join(f"{e} {MODE_LABEL[m]}" for e, m in cols) + " |",
        "|---|---|" + "---|" * len(cols),
    ]
    for piles in grid:
        for metric in METRICS:
            row = [_cell(metric, find.get((e, piles, m))) for e, m in cols]
            lines.append(f"| {piles if metric == 'AER' else ''} | {metric} | " + " | ".join(row) + " |")
    lines += ["", "## Failure taxonomy (share of episodes; deploy.evaluate's `outcomes`)", "",
              "stuck: >= 20 consecutive rejections with one reason (or none accepted); stalled: the cap reached "
              "stepping in place (the body unmoved for the last 20 steps, each accepted); wandering: the cap reached "
              "while moving; boundary: stuck on leaving the field.", "",
              "| Np | " + " | ".join(f"{e} {MODE_LABEL[m]}" for e, m in cols) + " |", "|---|" + "---|" * len(cols)]
    for piles in grid:
        lines.append(f"| {piles} | " + " | ".join(_taxonomy(find.get((e, piles, m))) for e, m in cols) + " |")
    if any((x["ours"] or {}).get("policy_alone") for x in result["cells"]):
        lines += ["", "## The policy alone (`--policy-alone`: the same episodes with the MDP's repairs off)", "",
                  "ASR with the repairs off · share of steps the repairs changed with them on (`repaired`).", "",
                  "| Np | " + " | ".join(f"{e} {MODE_LABEL[m]}" for e, m in cols) + " |", "|---|" + "---|" * len(cols)]
        for piles in grid:
            lines.append(f"| {piles} | " + " | ".join(_alone(find.get((e, piles, m))) for e, m in cols) + " |")
    lines += ["", "## E4 (fixed course; the paper gives no numbers)", "",
              "| Metric | " + " | ".join(MODE_LABEL[m] for m in MODES) + " |", "|---|" + "---|" * len(MODES)]
    e4 = [find[("E4", None, m)] for m in MODES]
    lines.append("| policy | " + " | ".join(f"{x['policy_env']} {MODE_LABEL[x['trained']]}" if x["checkpoint"] else "—"
                                          for x in e4) + " |")
    for metric in (*METRICS, "AES_success", "mean_steps", "acceptance"):
        ours = [find[("E4", None, m)]["ours"] for m in MODES]
        lines.append(f"| {metric} | " + " | ".join("—" if o is None else _fmt(metric, o[metric]) for o in ours) + " |")
    lines.append("| outcomes | " + " | ".join(_taxonomy(x) for x in e4) + " |")
    if any((x["ours"] or {}).get("policy_alone") for x in e4):
        lines.append("| policy alone · repaired | " + " | ".join(_alone(x) for x in e4) + " |")
    trained = {}
    for x in result["cells"]:
        if x["checkpoint"] and x.get("switches") is not None:
            trained.setdefault(x["checkpoint"], x["switches"])
    if trained:
        lines += ["", "## MDP switches each checkpoint trained under (and was evaluated in)", "",
                  "Besides the defaults of common.config.EnvConfig / RobotConfig; `robot.box_count` is the number of "
                  "kinematic boxes per leg (1: eq. 7's one box).", "", "| checkpoint | switches |", "|---|---|"]
        lines += [f"| `{path}` | " + (", ".join(f"{k}={v}" for k, v in sorted(sw.items())) or "defaults") + " |"
                  for path, sw in trained.items()]
    if result["notes"]:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in result["notes"]]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.table2", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoints", default="checkpoints", help="root holding <ENV>_<tfm|kinematic>/checkpoint.pt")
    ap.add_argument("--episodes", type=int, default=100, help="episodes per cell (default %(default)s)")
    ap.add_argument("--seed", type=int, default=1,
                    help="evaluation seed S, as in deploy.evaluate (default %(default)s)")
    ap.add_argument("--out-md", default="table2.md", help="Markdown table beside the paper's numbers")
    ap.add_argument("--out-json", default="table2.json", help="every cell's metrics as JSON")
    ap.add_argument("--workers", type=int, default=None, help="evaluation processes (default: os.cpu_count())")
    ap.add_argument("--max-steps", type=int, default=300, help="episode cap (the paper's 300)")
    ap.add_argument("--sample", action="store_true", help="sampled instead of deterministic actions (deploy.evaluate)")
    ap.add_argument("--regime", default="default", choices=sorted(REGIMES),
                    help="the robot's regime (common.config.REGIMES): evaluate checkpoints trained in it")
    ap.add_argument("--piles", default=",".join(map(str, PILES)),
                    help="the Np rows to evaluate, a subset of %(default)s (E4 has its one course)")
    ap.add_argument("--policy-alone", action="store_true",
                    help="also evaluate every cell with the MDP's repairs off (deploy.evaluate --policy-alone)")
    a = ap.parse_args(argv)
    if a.episodes < 1:
        ap.error("--episodes must be at least 1")
    try:
        grid = tuple(int(x) for x in a.piles.split(","))
    except ValueError:
        grid = ()
    if not grid or any(n not in PILES for n in grid):
        ap.error(f"--piles must list values among {','.join(map(str, PILES))}, got {a.piles!r}")
    result = run_grid(a.checkpoints, a.episodes, a.seed, a.workers, a.max_steps, a.sample, a.regime, grid,
                      a.policy_alone)
    md = markdown(result)
    for path, text in ((a.out_md, md), (a.out_json, json.dumps(result, indent=1))):
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as f:
            f.write(text)
    print(md)
    evaluated = sum(c["ours"] is not None for c in result["cells"])
    print(json.dumps({"out_md": a.out_md, "out_json": a.out_json, "cells": len(result["cells"]),
                      "evaluated": evaluated, "notes": result["notes"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
