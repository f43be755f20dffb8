"""The candidate transition (what the TFM is asked) and its verdict: the small interface between the pile MDP and
the transition feasibility model, in process or across the bus."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np


class Reason(str, enum.Enum):
    """Why a transition was accepted or rejected."""

    OK = "ok"
    KINEMATIC_START = "kinematic_start"
    """A stance foot is outside its box at t = 0."""
    KINEMATIC_END = "kinematic_end"
    """A stance foot is outside its box at t = T."""
    SWING_UNREACHABLE = "swing_unreachable"
    """A swing target is outside its box at t = T."""
    DYNAMICS = "dynamics"
    """Endpoints are kinematically valid, but no force/state trajectory satisfies the SRBD, the stance boxes along
    the horizon, unilateral forces and the friction cones (or the solver could not prove one)."""
    TIME_LIMIT = "time_limit"
    """The solver hit its CPU- or wall-time cap (or no worker answered); classified infeasible."""
    INVALID_INPUT = "invalid_input"
    """NaN, wrong shape or positions far outside the field; the solver was not called."""
    SWING_PATH = "swing_path"
    """A swing foot cannot get from its foothold to the chosen pile over the piles between within its leg's
    workspace (the MDP's EnvConfig.swing_path; the TFM never sees such a transition)."""

    @property
    def kinematic(self) -> bool:
        return self in (Reason.KINEMATIC_START, Reason.KINEMATIC_END, Reason.SWING_UNREACHABLE, Reason.SWING_PATH)


class Stage(str, enum.Enum):
    """Which stage of the TFM decided a request (cheapest first)."""

    NONE = "none"
    """Not decided by a TFM (e.g. the dispatcher gave up on it)."""
    INPUT = "input"
    """Input validation: malformed request."""
    ENDPOINT = "endpoint"
    """The endpoint kinematic check (boxes at t = 0 and t = T): rejected, or accepted by the kinematic baseline."""
    CERTIFICATE = "certificate"
    """A closed-form witness satisfied every NLP row: feasible without a solve."""
    NLP = "nlp"
    """The Ipopt solve."""
    REFUTATION = "refutation"
    """A closed-form bound proved that no point satisfies the NLP's rows: infeasible without a solve (last, so
    the rollouts' stage codes of the others do not move)."""


STAGE_CODES: tuple[str, ...] = tuple(s.value for s in Stage)
"""Integer code of every stage, as written in the rollouts' "stage" entry."""


def stage_and_time(result: "FeasibilityResult | None") -> tuple[int, float]:
    """(STAGE_CODES index, check time s) of a step's verdict; (0, 0.0) for a step no TFM saw (boundary)."""
    return (0, 0.0) if result is None else (STAGE_CODES.index(result.stage.value), float(result.solve_time))


@dataclass(frozen=True)
class TransitionRequest:
    """Everything the TFM needs to decide one tripod transition. Start and target are at rest (§3.2)."""

    com0: np.ndarray
    """(3,) CoM at t = 0, world frame."""
    euler0: np.ndarray
    """(3,) (roll, pitch, yaw) at t = 0."""
    com1: np.ndarray
    """(3,) CoM at t = T."""
    euler1: np.ndarray
    """(3,) (roll, pitch, yaw) at t = T."""
    stance_feet: np.ndarray
    """(3, 3) footholds of the stance tripod, in the order of `common.robot.TRIPODS[stance_tripod]`."""
    swing_feet: np.ndarray
    """(3, 3) swing targets, in the order of `TRIPODS[1 - stance_tripod]`."""
    stance_tripod: int
    """c of §3.2: 0 → legs 1, 3, 5 in stance; 1 → legs 2, 4, 6."""
    duration: float
    """T (s)."""
    leg_wrench: np.ndarray | None = None
    """(N, 9) per interval of the TFM's N: the wrench the moving legs put on the trunk along the step's nominal
    motion (common.leg_dynamics: ΔF, τ0, S, world frame), or None / (0, 9) for massless legs."""

    def as_dict(self) -> dict:
        """The wire form: float64 arrays (ARRAY_SHAPES; leg_wrench (0, 9) when None), an int and a float."""
        legs = np.zeros((0, 9)) if self.leg_wrench is None else self.leg_wrench
        return {**{k: np.asarray(getattr(self, k), dtype=np.float64) for k in ARRAY_SHAPES},
                "stance_tripod": int(self.stance_tripod), "duration": float(self.duration),
                "leg_wrench": np.asarray(legs, dtype=np.float64)}

    @classmethod
    def from_dict(cls, d: dict) -> "TransitionRequest":
        """Build from a decoded mapping; arrays become float64. Shapes are checked by the TFM, not here."""
        legs = np.asarray(d["leg_wrench"], dtype=np.float64)
        return cls(**{k: np.asarray(d[k], dtype=np.float64) for k in ARRAY_SHAPES},
                   stance_tripod=int(d["stance_tripod"]), duration=float(d["duration"]),
                   leg_wrench=legs if legs.size else None)


ARRAY_SHAPES: dict[str, tuple[int, ...]] = {
    "com0": (3,), "euler0": (3,), "com1": (3,), "euler1": (3,), "stance_feet": (3, 3), "swing_feet": (3, 3),
}
"""The array fields of a `TransitionRequest` and their shapes (the wire check of common.protocol uses them)."""


@dataclass
class FeasibilityResult:
    """The TFM's verdict on one TransitionRequest."""

    feasible: bool
    reason: Reason
    solve_time: float = 0.0
    """Wall time of the whole check (s), endpoint check included."""
    iterations: int = 0
    """Ipopt iterations (0 when the NLP was not reached)."""
    message: str = ""
    """Solver status or the description of an invalid input."""
    stage: Stage = Stage.NONE
    """The stage that decided."""
    margin: float | None = None
    """Certificate stage: the witness's smallest inequality slack (scaled units); None otherwise."""
    trajectory: dict | None = field(default=None, repr=False)
    """Optional: {"t": (N+1,), "x": (N+1, 12), "f": (N, 3, 3)} for plots."""

    def as_dict(self) -> dict:
        return {
            "feasible": bool(self.feasible),
            "reason": self.reason.value,
            "solve_time": float(self.solve_time),
            "iterations": int(self.iterations),
            "message": self.message,
            "stage": self.stage.value,
            "margin": None if self.margin is None else float(self.margin),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "FeasibilityResult":
        return cls(bool(d["feasible"]), Reason(d["reason"]), float(d["solve_time"]), int(d["iterations"]),
                   str(d.get("message", "")), Stage(d.get("stage", "none")),
                   None if d.get("margin") is None else float(d["margin"]))
