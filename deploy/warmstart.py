"""Start a training run from another run's policy, its body moves scaled down or its MDP switched
(`python -m deploy.warmstart`).

    python -m deploy.warmstart --from checkpoints/E1_tfm --to runs/E1_dynamic --move-scale 0.1 --log-std-xy -2.3
    python -m deploy.local --name E1_dynamic --resume --regime dynamic ...   # the run's own MDP switches
    python -m deploy.warmstart --from checkpoints/dynamic/E2_tfm --to runs/E2_dyn5 --set env.robot.box_count=5
    python -m deploy.local --name E2_dyn5 --resume --regime dynamic --set env.robot.box_count=5 ...

For a regime whose dynamics allow much shorter steps than the policy learned (issue 13: ~9 mm per step in
`--regime dynamic` against the ~36 mm of a default-regime step), a policy that proposes only refuted moves
gets no learning signal: every step is rejected alike. This writes <to>/checkpoint.pt, the source checkpoint
with the pre-tanh means of ΔCoM x and y multiplied by --move-scale (the O1 rows scaled, FC4's columns for them
divided by it, so the foothold selectors see the same input) and, with --log-std-xy, their exploration log σ
set; everything else (weights, optimizer state, counters: the env steps so far count towards the budget) is
kept. `deploy.local --resume` with the same --name then continues it; the run keeps the MDP switches the
source was trained under (--set env. must repeat them, as for any resume).

`--set env.FIELD=VALUE ...` changes the MDP switches the new run is recorded as training under (those of the
source it does not name are kept; common.config.parse_overrides). A resume refuses a run whose switches differ
from its checkpoint's, so this is how a policy continues training in a changed MDP, e.g. with more kinematic
boxes per leg (issue 29). Evaluating the written checkpoint uses the new switches: train it under them first.
"""

from __future__ import annotations

import argparse
import os
import sys

from common import checkpoint as ckpt
from common.config import checkpoint_env, env_switches
from common.policy import N_MOTION

PREFIX = "module.0.module."
"""Parameter prefix of the policy network inside the actor's state dict (common.policy.make_actor)."""


def scale_moves(state: dict, move_scale: float, log_std_xy: float | None) -> dict:
    """The checkpoint state with the ΔCoM x, y means scaled (in place) and, optionally, their log σ set."""
    actor = state["actor"]
    o1w, o1b, fc4w = (PREFIX + "net.o1.weight", PREFIX + "net.o1.bias", PREFIX + "net.fc4.0.weight")
    if actor[o1w].shape[0] != N_MOTION:
        raise ValueError(f"O1 has {actor[o1w].shape[0]} outputs, expected {N_MOTION}: not a common.policy actor")
    width = actor[o1w].shape[1]  # FC4's input: [FC3 output (width), O1 output (N_MOTION), leg features]
    actor[o1w][:2] *= move_scale
    actor[o1b][:2] *= move_scale
    actor[fc4w][:, width:width + 2] /= move_scale
    if log_std_xy is not None:
        actor[PREFIX + "scale.state_independent_scale"][:2] = log_std_xy
    return state


def switch_mdp(state: dict, switches: dict) -> dict:
    """The checkpoint state (in place) recorded as trained under its MDP switches updated by `switches`."""
    extra = state.setdefault("extra", {})
    extra["env"] = {**checkpoint_env(state), **switches}
    return state


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.warmstart", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--from", dest="src", required=True, help="checkpoint file or run directory to start from")
    ap.add_argument("--to", dest="dst", required=True, help="run directory to write checkpoint.pt into")
    ap.add_argument("--move-scale", type=float, default=1.0, help="factor on the ΔCoM x, y means, in (0, 1] "
                    "(default 1: unchanged)")
    ap.add_argument("--log-std-xy", type=float, default=None, help="log σ of ΔCoM x, y exploration (default: kept)")
    ap.add_argument("--set", nargs="*", default=[], metavar="env.FIELD=VALUE",
                    help="MDP switches the new run trains under, on top of the source's")
    ap.add_argument("--force", action="store_true", help="overwrite an existing <to>/checkpoint.pt")
    a = ap.parse_args(argv)
    if not 0.0 < a.move_scale <= 1.0:
        ap.error(f"--move-scale must be in (0, 1], got {a.move_scale}")
    try:
        switches = env_switches(a.set)
    except ValueError as e:
        ap.error(str(e))
    out = os.path.join(a.dst, "checkpoint.pt")
    if os.path.exists(out) and not a.force:
        print(f"deploy.warmstart: {out} exists (a run to resume?); --force overwrites it", file=sys.stderr)
        return 2
    try:
        src = ckpt.resolve(a.src)
        state = switch_mdp(scale_moves(ckpt.load(src), a.move_scale, a.log_std_xy), switches)
    except (OSError, ValueError, KeyError) as e:
        print(f"deploy.warmstart: cannot use {a.src}: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    ckpt.save_atomic(state, out)
    print(f"deploy.warmstart: wrote {out} from {src} (ΔCoM x, y means × {a.move_scale:g}"
          + ("" if a.log_std_xy is None else f", log σ {a.log_std_xy:g}")
          + (f", MDP switches {checkpoint_env(state)}" if switches else "") + ")")
    return 0


if __name__ == "__main__":
    sys.exit(main())
