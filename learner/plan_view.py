"""A picture of what the policy does, for TensorBoard: the plan of the current deterministic policy on one fixed
validation field (the Fig. 1c style of actors.render), every TrainConfig.plan_every updates (issue 16).

The episode is `PileMDP.reset(PLAN_SEED)` on the run's terrain at its largest Np, decided by the run's own
in-process checker (actors.env.make_checker), so the picture and its scalars (plan/success, plan/steps,
plan/accepted) show the policy the evaluation protocol would see, without sampling noise.
"""

from __future__ import annotations

import copy
import io

import numpy as np

PLAN_SEED = 20_000_000
"""Reset seed of the pictured episode: apart from deploy.evaluate's (10_000_000 + 1000 S + i, S < 10_000) and
bench.reach's (50_000_000 + ...); training draws from [0, 2^63)."""


def log_plan(view: "PlanView", writer, step: int, actor) -> None:
    """`view.log`, reporting instead of raising: a picture must never stop a training run."""
    try:
        view.log(writer, step, actor)
    except Exception as exc:  # noqa: BLE001 - matplotlib, a degenerate episode, ...: logged, training goes on
        print(f"[plan] picture at step {step} failed: {type(exc).__name__}: {exc}", flush=True)


class PlanView:
    def __init__(self, env_cfg):
        """The validation field of a run's environment (`EnvConfig`; with a density draw, its largest Np). Cheap:
        the MDP, its checker (a CasADi build) and the field are made at the first `run`."""
        import dataclasses

        self.cfg = dataclasses.replace(env_cfg, piles_draw=())
        self.mdp = self.checker = self.start = None

    def _build(self) -> None:
        from actors.env import make_checker
        from actors.mdp import PileMDP

        self.mdp = PileMDP(self.cfg)
        self.checker = make_checker(self.cfg)
        self.start = self.mdp.reset(PLAN_SEED)

    def run(self, actor) -> tuple[np.ndarray, dict]:
        """(RGB image (H, W, 3) uint8, {success, steps, accepted}) of one deterministic episode of `actor` (a copy
        is used: the field cache must not see weights change)."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.image as mpimg

        from actors.episode import module_policy, record_episode
        from actors.render import plot_episode, summary

        if self.mdp is None:
            self._build()
        act = module_policy(copy.deepcopy(actor), deterministic=True)
        records = record_episode(self.mdp, self.start, act, self.checker)
        info = summary(records)
        title = (f"{self.cfg.kind}, {self.start.episode.terrain.n} piles, validation field: "
                 + (f"reached in {info['steps']} steps" if info["success"]
                    else f"{info['accepted']}/{info['steps']} accepted, not reached"))
        buf = io.BytesIO()
        plot_episode(self.mdp, records, buf, title)
        buf.seek(0)
        img = mpimg.imread(buf, format="png")[..., :3]
        img = (img * 255).astype(np.uint8) if img.dtype != np.uint8 else img
        return img, {"success": float(info["success"]), "steps": float(info["steps"]),
                     "accepted": float(info["accepted"])}

    def log(self, writer, step: int, actor) -> dict:
        """Add the picture ("plan/deterministic") and its scalars to a SummaryWriter at `step`."""
        img, info = self.run(actor)
        writer.add_image("plan/deterministic", img, step, dataformats="HWC")
        for k, v in info.items():
            writer.add_scalar(f"plan/{k}", v, step)
        return info
