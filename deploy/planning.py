"""Plan on a given pile field: the shipped policy walks it, the TFM checks every transition, search within a budget.

`Planner.plan(field, start, target)` is what `deploy.plan` (CLI) and `deploy.planner` (the Zenoh service) run:

1. Validate: the field (`common.field`), the start (inside the bounds, a kinematic stance there whose first step
   is possible: the reset's rule, `PileMDP.start_state`), the target (inside the bounds, radius > 0, not already
   reached). Invalid input gives status invalid_field / invalid_start / invalid_target and no plan.
2. Choose the policy (`choose_policy`) unless one is given: flat / uneven / stairs by the pile heights, the
   shipped TFM policy of that terrain in the regime.
3. The deterministic rollout (the policy's mean, as `deploy.evaluate`; with search to come, paused after
   FIRST_PATIENCE steps without getting closer, and continued by the search's "continue" turns, so it loses
   nothing: it is deterministic). If it reaches the target area: ok.
4. Search, while the budget lasts (`search`), cycling through SEARCH_MODES: "continue" (the paused
   deterministic rollout, another FIRST_PATIENCE steps), and rollouts whose actions are sampled from the
   policy's own Gaussian (torch seeded per rollout: a request's result is reproducible given its timing):
   "sample" (from the start) and "branch" (from a state on the best rollout so far, a few accepted steps before
   it came closest). A sampled rollout that wanders (SEARCH_PATIENCE steps without getting closer) is stopped.
   The in-process TFM decides every transition, as in evaluation. (A third mode, the mean action resampled
   only after a rejection, rescued 1 of the validation seed's 13 failures where "sample" and "branch" rescued
   12: dropped.)
   The search ends at the first rollout that reaches the target (latency matters more than a few steps).
   The best rollout: the successful one (the shortest, fewest accepted transitions, if several), else the one
   that came closest to the target, its plan ending at that closest approach (walking on only walks away).
5. The plan of the best rollout (`deploy.export.build_plan`: schema 2 with in-step motion, `check_plan`'s
   report) with a status: ok (reaches the target area), partial (ends closer to the target than the start by
   at least PROGRESS), no_solution (no rollout got that far), timeout (the budget ended during the first
   rollout, before any search; the plan holds the walk so far).

A rollout stops when the target is reached, at max_steps MDP steps, after STUCK_LIMIT consecutive steps
without moving the body (rejected or stalled: the policy is not getting anywhere), or at the search deadline.
The search deadline leaves time to build the plan (`Budget`: BUILD_S_PER_STEP per transition up to its closest
approach, at most BUILD_SHARE of the budget); a plan longer than the time left can build is cut to its first
transitions (status timeout, the reason says so). So a request ends within its budget plus the build's spread
(measured in bench.planner).

Feasibility checks run on the planner's own in-process TFM, not the worker pool: each step of a rollout waits
for the verdict of the previous one, the certificate decides nearly every default-regime step in ~1 ms, and
a pool round trip costs about as much as that; planners scale out as processes instead (`deploy.planner`).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import os
import time
from dataclasses import dataclass, field

import numpy as np

from common.config import EnvConfig, regime_robot, with_switches
from common.protocol import PLAN_INVALID, PLAN_STATUSES
from common.terrain import Terrain

STATUSES, INVALID = PLAN_STATUSES, PLAN_INVALID
CHECKPOINTS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "checkpoints")
SHIPPED = {
    ("default", "E1"): "E1_tfm", ("default", "E2"): "E2_tfm", ("default", "E3"): "E3_tfm",
    ("dynamic", "E1"): "dynamic/E1_tfm", ("dynamic", "E2"): "dynamic/E2_tfm", ("dynamic", "E3"): "dynamic/E3_tfm",
}
"""(regime, terrain class) → shipped TFM policy under checkpoints/. A regime without a policy for a class would
give its field the stairs policy (the choice says so)."""
FLAT_SPREAD = 0.002
"""A field whose pile heights span at most this (m) is flat (E1's policy)."""
LEVEL_GAP = 0.004
"""Heights more than this apart (m) start a new level; a field of at most MAX_LEVELS levels, each no wider than
LEVEL_GAP, is a stair field (E3's policy); anything else is uneven (E2's policy)."""
MAX_LEVELS = 16
PROGRESS = 0.01
"""A plan is partial rather than no_solution if it ends at least this much (m) closer to the target than the
start."""
STUCK_LIMIT = 40
"""Consecutive steps without body motion that end a rollout (the observation's rejection count saturates at 30:
a deterministic policy then repeats itself)."""
SEARCH_MODES = ("continue", "sample", "branch")
SEARCH_PATIENCE = 30
"""A search rollout stops after this many steps without coming PROGRESS closer to the target (it wanders)."""
FIRST_PATIENCE = 60
"""The same for the deterministic rollout when search follows (without search it runs to the end)."""
BRANCH_BACK = 6
"""A branch starts from one of the last BRANCH_BACK accepted states before the best rollout came closest."""
BUILD_SHARE = 0.3
"""Most of a budget kept back for building the plan; a longer plan is cut to what can be built in time (a
successful one then has status timeout)."""
BUILD_S_PER_STEP = 0.04
"""Reserve for building the plan, per accepted transition (measured 20 ms on E1, 33 ms on E3, default regime:
mostly the swing paths' lift rule)."""


# ----- the policy for a field ---------------------------------------------------------------------------------
def terrain_class(terrain: Terrain) -> tuple[str, str]:
    """(E1 | E2 | E3, why) from the pile heights: flat, stairs (a few flat levels) or uneven."""
    z = np.sort(terrain.piles[:, 2])
    spread = float(z[-1] - z[0])
    if spread <= FLAT_SPREAD:
        return "E1", f"flat: pile heights span {spread * 1e3:.1f} mm (at most {FLAT_SPREAD * 1e3:.0f} mm)"
    breaks = np.flatnonzero(np.diff(z) > LEVEL_GAP)
    levels = np.split(z, breaks + 1)
    widest = max(float(lv[-1] - lv[0]) for lv in levels)
    if len(levels) <= MAX_LEVELS and widest <= LEVEL_GAP:
        tops = ", ".join(f"{lv.mean() * 1e3:.0f}" for lv in levels[:6]) + (", ..." if len(levels) > 6 else "")
        return "E3", f"stairs: {len(levels)} flat height levels ({tops} mm)"
    return "E2", f"uneven: pile heights spread over {spread * 1e3:.0f} mm, not in a few flat levels"


def choose_policy(terrain: Terrain, regime: str = "default", root: str = CHECKPOINTS) -> tuple[str, str, str]:
    """(checkpoint directory, terrain class, why) of the shipped policy for a field."""
    kind, why = terrain_class(terrain)
    name = SHIPPED.get((regime, kind))
    if name is None:
        name = SHIPPED[(regime, "E3")]
        why += f"; the {regime} regime has no {kind} policy, so its stairs policy"
    return os.path.join(root, name), kind, why


# ----- rollouts -----------------------------------------------------------------------------------------------
@dataclass
class Rollout:
    records: list
    complete: bool
    """False: cut by the deadline."""
    paused: bool
    """Stopped for making no progress (its patience), not by the episode's end: it could go on."""
    mode: str
    target: np.ndarray
    ended: float = field(default_factory=time.monotonic)
    """time.monotonic() when it ended."""

    @property
    def success(self) -> bool:
        return bool(self.records and self.records[-1].step.success)

    @functools.cached_property
    def plan_records(self) -> list:
        """The records a plan of it holds: all of a successful one, else up to its closest approach (a partial
        plan that walks on past its nearest point to the target only walks away)."""
        if self.success or not self.records:
            return self.records
        return self.records[: _closest(self.records, self.target) + 1]

    @property
    def accepted(self) -> int:
        """Accepted transitions of its plan."""
        return sum(r.step.accepted for r in self.plan_records)

    @property
    def dist(self) -> float:
        """Distance (m) from the target where its plan ends (inf without records)."""
        recs = self.plan_records
        return float(np.linalg.norm(recs[-1].step.state.com[:2] - self.target)) if recs else float("inf")

    def key(self) -> tuple:
        """Sort key, best first: successful and short, else close."""
        return (0, self.accepted, len(self.records)) if self.success else (1, self.dist, self.accepted)


def _closest(records: list, target) -> int:
    return int(np.argmin([np.sum((r.step.state.com[:2] - target) ** 2) for r in records]))


@dataclass(frozen=True)
class Budget:
    """A request's time: its deadline (time.monotonic()) and the most of it kept back for building the plan."""

    deadline: float
    build_cap_s: float

    @classmethod
    def of(cls, seconds: float) -> "Budget":
        return cls(time.monotonic() + seconds, BUILD_SHARE * seconds)

    def reserve(self, steps: int) -> float:
        """Seconds kept for building a plan of `steps` accepted transitions (at most build_cap_s)."""
        return 0.1 + min(BUILD_S_PER_STEP * steps, self.build_cap_s)  # 50 ms over what `buildable` needs

    def search_left(self, steps: int) -> float:
        """Seconds left for rollouts when the plan to build may have `steps` transitions."""
        return self.deadline - self.reserve(steps) - time.monotonic()

    def buildable(self) -> int:
        """Transitions a plan built now can hold and finish by the deadline (at least 1)."""
        return max(1, int((self.deadline - time.monotonic() - 0.05) / BUILD_S_PER_STEP))


def rollout(mdp, state, act, checker, max_steps: int, budget: Budget, prefix: list | None = None,
            reserve_steps: int = 0, patience: int | None = None) -> tuple[list, bool, bool]:
    """(records, complete, paused) stepping `act(obs, state)` from `state` (after `prefix`'s records) until the episode
    ends, STUCK_LIMIT steps without motion, `patience` steps without coming PROGRESS closer to the target than
    before, or the budget's deadline less the time to build a plan of max(reserve_steps, the accepted steps up
    to its closest approach so far) transitions."""
    from actors.episode import StepRecord

    out, target = list(prefix or []), state.episode.target
    accepted = sum(r.step.accepted for r in out)
    near = (np.sum((state.com[:2] - target) ** 2), accepted)  # closest approach so far: (distance², accepted)
    gained = (np.sqrt(near[0]), state.step)  # the last approach by PROGRESS: (distance, step)
    while state.step < max_steps:
        if budget.search_left(max(reserve_steps, near[1] + 1)) <= 0:
            return out, False, False
        action = np.asarray(act(mdp.observe(state), state), dtype=np.float32)
        step, proposal, result = mdp.step(state, action, checker)
        out.append(StepRecord(state, action, proposal, result, step))
        state, accepted = step.state, accepted + step.accepted
        d2 = np.sum((state.com[:2] - target) ** 2)
        if d2 < near[0]:
            near = (d2, accepted)
        if np.sqrt(d2) <= gained[0] - PROGRESS:
            gained = (np.sqrt(d2), state.step)
        if step.terminated or step.truncated or state.rejections >= STUCK_LIMIT:
            break
        if patience is not None and state.step - gained[1] >= patience:
            return out, True, True
    return out, True, False


# ----- the planner --------------------------------------------------------------------------------------------
@dataclass
class _Policy:
    path: str
    mdp_cfg: EnvConfig
    mean: object
    sample: object
    robot: object


@dataclass
class PlanResult:
    status: str
    reason: str
    plan: dict | None = None
    summary: dict = field(default_factory=dict)


class PlanningError(RuntimeError):
    """The planner failed on valid input (a bug): e.g. the best plan fails its own motion check."""


class Planner:
    """Plans on given fields with shipped or given policies; policies, robots and TFMs are built once and kept.

    regime: the robot's regime (common.config.REGIMES). checkpoint: one policy for every request (default: the
    shipped policy by terrain class, `choose_policy`). max_steps: MDP steps per rollout (the paper's 300).
    """

    def __init__(self, regime: str = "default", checkpoint: str | None = None, max_steps: int = 300):
        regime_robot(regime)
        self.regime, self.checkpoint, self.max_steps = regime, checkpoint, max_steps
        self._policies: dict[str, _Policy] = {}
        self._tfms: dict = {}

    # ----- building blocks (cached) -----
    def policy(self, path: str, kind: str) -> _Policy:
        from actors.episode import module_policy
        from common import checkpoint as ckpt
        from common.policy import load_checkpoint_actor
        from common.robot import Hexapod
        from deploy.evaluate import mdp_switches

        resolved = ckpt.resolve(path)
        p = self._policies.get(resolved)
        if p is None:
            actor = load_checkpoint_actor(resolved)
            cfg = with_switches(EnvConfig(kind=kind, feasibility="tfm", max_steps=self.max_steps,
                                          robot=regime_robot(self.regime)), mdp_switches(resolved))
            p = _Policy(resolved, cfg, module_policy(actor, True), module_policy(actor, False), Hexapod(cfg.robot))
            self._policies[resolved] = p
        return p

    def tfm(self, cfg: EnvConfig, bounds=None):
        """The TFM of `cfg`'s robot (built once), validating positions against `bounds` (default the rectangle
        of cfg.terrain's generated fields)."""
        from feasibility_workers.tfm import TFM, field_bounds

        key = (cfg.robot, cfg.tfm)
        if key not in self._tfms:
            self._tfms[key] = TFM(cfg.robot, cfg.tfm)
        return self._tfms[key].on_field(field_bounds(cfg.terrain) if bounds is None else bounds)

    def evaluation_episode(self, checkpoint: str, env: str, piles: int, seed: int, i: int,
                           switches: dict | None = None):
        """(mdp, state, policy, tfm) of deploy.evaluate's episode i of evaluation seed `seed` (the same reset seed,
        field, start and target) on terrain `env` at Np `piles`, under the checkpoint's MDP switches and then
        `switches`: for measuring the planner on evaluation episodes (bench.search, deploy.generalisation)."""
        from actors.mdp import PileMDP
        from common.config import env_piles
        from deploy.evaluate import episode_seed

        pol = self.policy(checkpoint, env)
        cfg = with_switches(dataclasses.replace(pol.mdp_cfg, kind=env, **env_piles(piles)), switches or {})
        mdp = PileMDP(cfg, robot=pol.robot)
        return mdp, mdp.reset(episode_seed(seed, i)), pol, self.tfm(cfg)

    def warm(self) -> None:
        """Load every policy this planner may choose (a service does it before it says ready)."""
        paths = [(self.checkpoint, "E1")] if self.checkpoint else [
            (os.path.join(CHECKPOINTS, name), kind) for (reg, kind), name in SHIPPED.items() if reg == self.regime]
        for path, kind in paths:
            self.tfm(self.policy(path, kind).mdp_cfg)

    # ----- one request -----
    def plan(self, terrain: Terrain, start, target, radius: float | None = None, budget_s: float = 10.0,
             search: bool = True, seed: int = 0, source: dict | None = None) -> PlanResult:
        """Plan on `terrain` (a validated field) from `start` (x, y) to the area of `radius` (m; default
        EnvConfig.target_radius) around `target` (x, y) within `budget_s` seconds."""
        from actors.mdp import PileMDP

        if self.checkpoint:
            path, kind, why = self.checkpoint, terrain_class(terrain)[0], "given with --checkpoint"
        else:
            path, kind, why = choose_policy(terrain, self.regime)
        pol = self.policy(path, kind)  # loaded once per planner (Planner.warm), not counted in the budget
        cfg = dataclasses.replace(pol.mdp_cfg, kind=kind, max_steps=self.max_steps,
                                  max_piles=max(EnvConfig.max_piles, terrain.n))
        tfm = self.tfm(cfg, terrain.bounds)
        t0, budget = time.monotonic(), Budget.of(budget_s)
        radius = pol.mdp_cfg.target_radius if radius is None else float(radius)
        choice = {"checkpoint": pol.path, "terrain_class": kind, "why": why}
        bad = _check_task(terrain, start, target, radius)
        if bad is not None:
            return PlanResult(bad[0], bad[1], None, {"policy": choice})
        cfg = dataclasses.replace(cfg, target_radius=radius)
        mdp = PileMDP(cfg, robot=pol.robot)
        state = mdp.start_state(terrain, start, target)
        if state is None:
            return PlanResult("invalid_start", f"no kinematic stance at start {_floats(start)}: the legs "
                              "cannot reach piles there, or no first step is possible", None, {"policy": choice})
        target = state.episode.target
        first, tried = self.walk(mdp, state, pol, tfm, budget, search, seed)
        best = min(tried, key=Rollout.key)
        t_search = time.monotonic() - t0
        records, fits = best.plan_records, budget.buildable()
        status, reason = _status(best, tried, state, target)
        if best.accepted > fits:  # not enough time left to build all of it: its first transitions
            n = [i for i, r in enumerate(records) if r.step.accepted][fits - 1]
            records = records[: n + 1]
            status = "timeout" if status == "ok" else status
            reason += (f"; the budget leaves time to build only the first {fits} of its {best.accepted} "
                       "transitions: ask for more time")
        plan = self._build(mdp, records, state, tfm, {**(source or {}), "policy": choice, "regime": self.regime})
        summary = {"policy": choice, "rollouts": len(tried), "modes": [r.mode for r in tried],
                   "first_success": first.success, "best_mode": best.mode, "search_s": t_search,
                   "build_s": time.monotonic() - t0 - t_search}
        plan["status"], plan["status_reason"], plan["planning"] = status, reason, summary
        return PlanResult(status, reason, plan, summary)

    def walk(self, mdp, state, pol: _Policy, tfm, budget: Budget, search: bool = True,
             seed: int = 0) -> tuple[Rollout, list[Rollout]]:
        """(the deterministic rollout, every rollout tried) from `state`: steps 3 and 4 of the module docstring."""
        target = state.episode.target
        first = Rollout(*rollout(mdp, state, pol.mean, tfm.check, self.max_steps, budget,
                                 patience=FIRST_PATIENCE if search else None), "mean", target)
        tried = [first]
        if search and not first.success and first.complete:
            self.search(mdp, state, pol, tfm, tried, budget, seed)
        return tried[0], tried

    def search(self, mdp, state, pol: _Policy, tfm, tried: list[Rollout], budget: Budget, seed: int) -> None:
        """Rollouts (module docstring, step 4) appended to `tried` until one succeeds or the deadline less the
        build reserve; "continue" extends tried[0], the deterministic rollout, in place."""
        import torch

        target = state.episode.target
        best = min(tried, key=Rollout.key)
        for i in itertools.count():
            if budget.search_left(best.accepted + 1) <= 0:
                return
            mode = SEARCH_MODES[i % len(SEARCH_MODES)]
            torch.manual_seed((seed * 100_003 + i + 1) % 2**63)
            if mode == "continue":
                mean = tried[0]
                if not mean.paused:
                    continue
                r = Rollout(*rollout(mdp, mean.records[-1].step.state, pol.mean, tfm.check, self.max_steps, budget,
                                     mean.records, best.accepted, FIRST_PATIENCE), "mean", target)
                tried[0] = r
            else:
                prefix = _branch_prefix(best, np.random.default_rng([seed, i])) if mode == "branch" else []
                start = prefix[-1].step.state if prefix else state
                r = Rollout(*rollout(mdp, start, pol.sample, tfm.check, self.max_steps, budget, prefix, best.accepted,
                                     SEARCH_PATIENCE), mode, target)
                tried.append(r)
            if r.key() < best.key():
                best = r
            if r.success:  # the first plan that reaches the target is returned: latency over length
                return

    def _build(self, mdp, records: list, state, tfm, source: dict) -> dict:
        from deploy.export import build_plan

        plan = build_plan(mdp, records, source, tfm, first=state)
        if not plan["motion_check"]["ok"]:
            raise PlanningError("the plan fails its motion check: " + "; ".join(plan["motion_check"]["failures"][:3]))
        return plan


def _branch_prefix(best: Rollout, rng) -> list:
    """The records of `best` up to one of its last BRANCH_BACK accepted steps before its closest approach."""
    recs = best.plan_records
    accepted = [i for i, r in enumerate(recs) if r.step.accepted][-BRANCH_BACK:]
    return recs[: int(rng.choice(accepted)) + 1] if accepted else []


def _status(best: Rollout, tried: list[Rollout], state, target) -> tuple[str, str]:
    start_d = float(np.linalg.norm(state.com[:2] - target))
    end_d = min(best.dist, start_d)
    if best.success:
        return "ok", f"reaches the target area in {best.accepted} transitions"
    if len(tried) == 1 and not tried[0].complete:
        return "timeout", (f"the budget ended during the first rollout, {end_d * 1e3:.0f} mm from the target "
                           f"(started {start_d * 1e3:.0f} mm away)")
    if start_d - end_d >= PROGRESS:
        return "partial", f"best plan ends {end_d * 1e3:.0f} mm from the target (started {start_d * 1e3:.0f} mm away)"
    return "no_solution", f"no rollout got closer to the target than {start_d * 1e3:.0f} mm"


def _check_task(terrain: Terrain, start, target, radius: float) -> tuple[str, str] | None:
    """(status, reason) of an invalid start or target (field-independent checks), else None."""
    s, t = np.asarray(start, dtype=float), np.asarray(target, dtype=float)
    x0, x1, y0, y1 = terrain.bounds
    if s.shape != (2,) or not np.isfinite(s).all():
        return "invalid_start", f"start must be two finite numbers x, y (m), got {start!r}"
    if t.shape != (2,) or not np.isfinite(t).all():
        return "invalid_target", f"target must be two finite numbers x, y (m), got {target!r}"
    if not (np.isfinite(radius) and radius > 0):
        return "invalid_target", f"target radius must be a positive number of metres, got {radius!r}"
    if not terrain.contains(s):
        return "invalid_start", f"start {s.tolist()} is outside the field's bounds {_floats(terrain.bounds)}"
    if not terrain.contains(t):
        return "invalid_target", f"target {t.tolist()} is outside the field's bounds {_floats(terrain.bounds)}"
    if np.linalg.norm(s - t) <= radius:
        return "invalid_target", (f"the start is already inside the target area ({np.linalg.norm(s - t) * 1e3:.0f} "
                                  f"mm from its centre, radius {radius * 1e3:.0f} mm)")
    return None


def _floats(values) -> list[float]:
    return [round(float(v), 4) for v in values]


def summary_line(result: PlanResult, planning_s: float) -> dict:
    """The one-line JSON summary (deploy.plan's last stdout line, the service's reply)."""
    plan = result.plan
    out = {"status": result.status, "reason": result.reason, "planning_s": round(planning_s, 4),
           "steps": len(plan["steps"]) if plan else 0, "mdp_steps": plan["mdp_steps"] if plan else 0,
           "final_dist_mm": None, "start_target_mm": None}
    if plan:
        final = plan["steps"][-1]["com"] if plan["steps"] else plan["start"]["com"]
        out["final_dist_mm"] = round(float(np.linalg.norm(np.subtract(final[:2], plan["target"]["xy"]))) * 1e3, 1)
        out["start_target_mm"] = round(plan["start_target_distance"] * 1e3, 1)
        out["motion_check_ok"] = plan["motion_check"]["ok"]
        out["swing_failed_steps"] = sum(not s["motion"]["swing_ok"] for s in plan["steps"])
    policy = result.summary.get("policy") or {}
    out.update({"policy": policy.get("checkpoint"), "policy_class": policy.get("terrain_class"),
                "policy_why": policy.get("why")})
    for k in ("rollouts", "best_mode", "first_success"):
        if k in result.summary:
            out[k] = result.summary[k]
    return out
