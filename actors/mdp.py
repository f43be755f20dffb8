"""The pile MDP of §3.2 in plain numpy, with the step split in two phases for asynchronous feasibility checks.

    proposal = mdp.propose(state, action)          # the candidate s'_{t+1} and the TFM request
    result   = tfm.check(proposal.request)         # in process, or on a remote worker, later
    step     = mdp.commit(state, proposal, result) # s_{t+1}, r_t, terminated, truncated

Both phases are pure functions of (state, action, result): a `State` is immutable and shares its episode's
field, so a result arriving later from another process replays exactly. `PileMDP.step` composes them with an
in-process checker; `actors.env.PileEnv` wraps the same core for TorchRL.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from actors.reach import ReachSearch
from common.config import EnvConfig
from common.observation import HEIGHT_SCALE, KNN, POSITION_SCALE, REJECTIONS_CAP, REJECTIONS_SCALE
from common.robot import TRIPODS, Hexapod, abs_max3, euler_to_matrix, plane_attitude, rotation_view
from common.rollout import BOUNDARY
from common.terrain import Terrain, make_terrain
from common.transition import FeasibilityResult, Reason, TransitionRequest

SELECTOR_MAPPINGS = ("reachable", "all")
SELECTOR_RANKINGS = ("intended", "reached")
MAX_RESETS = 1000
STANCE_BISECTIONS = 7
"""Resolution of the stance projection: 1/128 of the move (0.3 mm of a 40 mm step)."""
SLIDE_FACE = 0.05
"""A stance box face counts as met by the shortened move when the foot is within this (box units) of it."""
STALL_MOVE = 1e-3
"""An accepted step whose CoM moved less than this (m) is a stall (EnvConfig.count_stalls)."""
REPAIR_MARGIN = 0.9
"""Fraction of the friction bound a substituted move may use (EnvConfig.reach_within_friction): the bound is
reached only by impulsive pushes, so moves at it rarely pass the whole NLP."""
CANDIDATE_POOL = 32
"""Box-metric candidates are ranked among this many horizontally nearest piles (a box half-length, 91 mm, holds
~10 piles of a 600-pile field in each direction along it; 32 reach ~150 mm)."""


@dataclass(frozen=True)
class Episode:
    """What is fixed for a whole episode: the field, its pile graph and padded observation arrays, the task."""

    terrain: Terrain
    field_id: int
    target: np.ndarray  # (2,) centre of the target area
    start: np.ndarray  # (2,) initial CoM xy, p_initial of eq. (5)
    piles_obs: np.ndarray = field(repr=False)  # (P, 3) float32
    pile_mask: np.ndarray = field(repr=False)  # (P,) bool
    knn: np.ndarray = field(repr=False)  # (P, KNN) int64

    @property
    def start_target_dist(self) -> float:
        return float(np.linalg.norm(self.target - self.start))


@dataclass(frozen=True)
class State:
    episode: Episode
    com: np.ndarray  # (3,) world
    euler: np.ndarray  # (3,) roll, pitch, yaw
    feet: np.ndarray  # (6, 3) last foothold of every leg; the stance tripod's rows are the contacts p^c
    tripod: int  # c: 0 → legs 1, 3, 5 in stance
    step: int = 0
    rejections: int = 0  # steps since the body last moved: rejected ones (and stalls, EnvConfig.count_stalls)
    refused: int = 0  # consecutive rejections for the dynamics (EnvConfig.dynamics_backoff)

    @property
    def stance_legs(self) -> np.ndarray:
        return TRIPODS[self.tripod]

    @property
    def swing_legs(self) -> np.ndarray:
        return TRIPODS[1 - self.tripod]


@dataclass(frozen=True)
class Proposal:
    """The undetermined next state s'_{t+1} and the request the TFM must decide (None: CoM left the field)."""

    request: TransitionRequest | None
    com: np.ndarray
    euler: np.ndarray
    swing_piles: np.ndarray  # (3,) pile indices chosen for the swing legs (-1 when request is None)
    repaired: bool = False  # the reach search replaced the body move (EnvConfig.reach_projection, stall_escape)
    relanded: bool = False  # best_landing replaced the selectors' footholds (stall_escape, cramped_landing)
    swing_blocked: bool = False  # request None: a swing leg has no clear path to any candidate (swing_path)


@dataclass(frozen=True)
class StepResult:
    state: State
    reward: float
    terminated: bool
    truncated: bool
    accepted: bool
    reason: str  # one of common.rollout.REASON_CODES
    success: bool


class PileMDP:
    """Reset, propose, commit and observe for one pile environment. Holds no per-episode mutable state."""

    def __init__(self, cfg: EnvConfig | None = None, robot: Hexapod | None = None):
        self.cfg = cfg or EnvConfig()
        if self.cfg.feasibility not in ("tfm", "kinematic"):
            raise ValueError(f"feasibility must be 'tfm' or 'kinematic', got {self.cfg.feasibility!r}")
        if self.cfg.candidate_metric not in ("box", "euclidean"):
            raise ValueError(f"candidate_metric must be 'box' or 'euclidean', got {self.cfg.candidate_metric!r}")
        if self.cfg.selector_mapping not in SELECTOR_MAPPINGS:
            raise ValueError(f"selector_mapping must be one of {SELECTOR_MAPPINGS}, got {self.cfg.selector_mapping!r}")
        if self.cfg.selector_ranking not in SELECTOR_RANKINGS:
            raise ValueError(f"selector_ranking must be one of {SELECTOR_RANKINGS}, got {self.cfg.selector_ranking!r}")
        if not 0.0 <= self.cfg.dynamics_backoff < 1.0:
            raise ValueError(f"dynamics_backoff must be in [0, 1), got {self.cfg.dynamics_backoff!r}")
        self.robot = robot or Hexapod(self.cfg.robot)
        c = self.cfg
        self.scale = np.array([c.max_dcom_xy, c.max_dcom_xy, c.max_dcom_z, c.max_datt, c.max_datt])
        self.reach = ReachSearch(self.robot, self.scale, self._repair_reach())
        # the reset's test of the first step: within the robot's friction reach whatever the checker, so both
        # checkers draw the same episodes and no start needs a first move the dynamics rule out
        self.start_reach = ReachSearch(self.robot, self.scale, self._friction_reach())

    def _friction_reach(self) -> float:
        """The friction bound of one step along x and y (m; feasibility_workers.refutation.friction_reach): no
        move beyond it passes the TFM. ~0.35 m at the default robot (beyond the action scale), 6.1 mm in the
        dynamic regime (with the inscribed pyramid and its margin, common.robot.pyramid_friction)."""
        from common.robot import pyramid_friction
        from feasibility_workers.refutation import friction_reach

        r, t = self.cfg.robot, self.cfg.tfm
        return friction_reach(r.step_duration, pyramid_friction(r), t.n_intervals, r.gravity, t.check_tol)

    def _repair_reach(self) -> float:
        """How far along x and y a move the MDP substitutes may go (EnvConfig.reach_within_friction): a fraction
        REPAIR_MARGIN of the friction bound of one step (`_friction_reach`) when the TFM decides the steps, else
        unbounded."""
        c = self.cfg
        if not (c.reach_within_friction and c.feasibility == "tfm"):
            return np.inf
        return REPAIR_MARGIN * self._friction_reach()

    # ----- reset (§4.2) ----------------------------------------------------------------------------------------
    def reset(self, seed: int) -> State:
        """A new field, start and target drawn from `seed`; resampled until the initial stance is kinematic (and,
        with reach_projection, until the first step is possible: some move within the friction reach gives every
        swing leg a pile)."""
        rng = np.random.default_rng(seed)
        c = self.cfg
        n_piles = int(rng.choice(c.piles_draw)) if c.piles_draw else c.n_piles
        terrain = make_terrain(c.kind, n_piles, int(rng.integers(2**31)), c.terrain)
        if terrain.n > c.max_piles:
            raise ValueError(f"field has {terrain.n} piles but max_piles is {c.max_piles}")
        x0, x1, y0, y1 = terrain.bounds
        m = c.start_margin
        lo, hi = np.array([x0 + m, y0 + m]), np.array([x1 - m, y1 - m])
        for _ in range(MAX_RESETS):
            start, target = rng.uniform(lo, hi), rng.uniform(lo, hi)
            pose = self._initial_pose(terrain, start)
            if pose is not None and np.linalg.norm(target - pose[0][:2]) >= max(c.min_start_target, c.target_radius):
                if not c.reach_projection or self._can_step(terrain, pose):
                    break
        else:
            raise RuntimeError(f"no kinematically valid start found in {MAX_RESETS} draws on {c.kind}")
        com, euler, feet = pose
        episode = self._episode(terrain, int(rng.integers(1, 2**62)), target, com[:2].copy())
        return State(episode, com, euler, feet, tripod=0)

    def start_state(self, terrain: Terrain, start, target, field_id: int | None = None) -> State | None:
        """The first state of an episode on a given field (a planner's request): the reset's stance at `start`
        (xy), heading for `target` (xy); None if that stance is not kinematic or (with reach_projection) no
        first step is possible. field_id: the policy's id of the field (default terrain.seed)."""
        if terrain.n > self.cfg.max_piles:
            raise ValueError(f"field has {terrain.n} piles but max_piles is {self.cfg.max_piles}")
        try:
            pose = self._initial_pose(terrain, np.asarray(start, dtype=float)[:2])
        except np.linalg.LinAlgError:  # far from the piles, or on a line of them: legs share piles, no plane
            pose = None
        if pose is None or (self.cfg.reach_projection and not self._can_step(terrain, pose)):
            return None
        com, euler, feet = pose
        fid = int(terrain.seed if field_id is None else field_id) % (2**62) or 1
        return State(self._episode(terrain, fid, target, com[:2].copy()), com, euler, feet, tripod=0)

    def _initial_pose(self, terrain: Terrain, start: np.ndarray):
        """Stance feet on the rank-0 candidates (`candidates`); attitude parallel to their plane; None if invalid."""
        robot, legs = self.robot, TRIPODS[0]
        near = terrain.piles[terrain.nearest(start, 1)[0], 2]
        com = np.array([start[0], start[1], near - robot.box_center[0, 2]])
        euler = np.zeros(3)
        feet = np.zeros((6, 3))
        for _ in range(2):  # feet → attitude → feet again at the tilted pose
            feet = terrain.piles[self.candidates(terrain, np.arange(6), com, euler, 1)[:, 0]]
            euler = plane_attitude(feet[legs])
            com = self._centre_stance(com, euler, feet[legs], legs)
        if not robot.reachable(legs, feet[legs], com, euler).all():
            return None
        return com, euler, feet

    def _can_step(self, terrain: Terrain, pose) -> bool:
        """Some move of the reach search gives every swing leg a pile: the start is not a trap."""
        com, euler, feet = pose
        return self.start_reach.repair(terrain, State(None, com, euler, feet, tripod=0), np.zeros(5)) is not None

    def _centre_stance(self, com, euler, feet, legs) -> np.ndarray:
        """Shift the CoM (least squares) so that the stance feet sit as near their box centres as they can.

        Box coordinates are affine in the CoM at a fixed attitude: u(com + δ) = u(com) + J δ with
        J_i = -R_leg_i Rᵀ / b, so one linear solve centres the stance. Without it the nearest piles leave the feet
        near a box edge on average and the first step can hardly move."""
        u = self.robot.box_coords(legs, feet, com, euler).ravel()
        rt = euler_to_matrix(euler).T
        jac = -np.concatenate([self.robot.leg_rot[i] @ rt / self.robot.box_half[:, None] for i in legs])
        delta = np.linalg.lstsq(jac, -u, rcond=None)[0]
        return com + delta

    def _episode(self, terrain: Terrain, field_id: int, target, start) -> Episode:
        c = self.cfg
        half = POSITION_SCALE
        centre = np.array([0.5 * (terrain.bounds[0] + terrain.bounds[1]), 0.5 * (terrain.bounds[2] + terrain.bounds[3])])
        piles = np.zeros((c.max_piles, 3), dtype=np.float32)
        piles[: terrain.n, :2] = (terrain.piles[:, :2] - centre) / half
        piles[: terrain.n, 2] = terrain.piles[:, 2] / HEIGHT_SCALE
        mask = np.zeros(c.max_piles, dtype=bool)
        mask[: terrain.n] = True
        knn = np.tile(np.arange(c.max_piles)[:, None], (1, KNN))
        knn[: terrain.n] = terrain.knn_graph(KNN)
        return Episode(terrain, field_id, np.asarray(target, float), np.asarray(start, float), piles, mask, knn)

    # ----- the two-phase step ----------------------------------------------------------------------------------
    def propose(self, state: State, action) -> Proposal:
        """Scale the action, move the body, pick the swing footholds by eq. (3)."""
        a = np.clip(np.asarray(action, dtype=float).reshape(-1), -1.0, 1.0)
        if a.shape != (8,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 8 finite values, got {action!r}")
        intended = a[:5] * self.scale
        if self.cfg.dynamics_backoff and state.refused:
            intended[:3] *= self.cfg.dynamics_backoff ** state.refused
        d = self._stance_move(state, intended) if self.cfg.stance_projection else intended
        terrain, swing = state.episode.terrain, state.swing_legs
        com, euler = state.com + d[:3], state.euler + np.array([d[3], d[4], 0.0])
        if not terrain.contains(com):
            return Proposal(None, com, euler, np.full(3, -1))
        cands, inside, ranked = self._candidates_ranked(terrain, swing, com, euler)
        repaired = None
        if self.cfg.reach_projection and not inside.any(axis=1).all():
            repaired = self.reach.repair(terrain, state, d)
            if repaired is not None:
                com, euler = state.com + repaired[:3], state.euler + np.array([repaired[3], repaired[4], 0.0])
                cands, inside, ranked = self._candidates_ranked(terrain, swing, com, euler)
        moved = com - state.com
        stalled = self.cfg.stall_escape and np.linalg.norm(moved) < STALL_MOVE <= np.linalg.norm(intended[:3])
        if stalled:  # asked to move, boxed in: the nearest searched move that shifts the body, if any
            escaped = self.reach.repair(terrain, state, intended, min_move=STALL_MOVE)
            if escaped is not None:
                repaired = escaped
                com, euler = state.com + escaped[:3], state.euler + np.array([escaped[3], escaped[4], 0.0])
                cands, inside, ranked = self._candidates_ranked(terrain, swing, com, euler)
                moved, stalled = com - state.com, False
        if self.cfg.selector_ranking == "intended" and np.linalg.norm(moved - intended[:3]) >= STALL_MOVE:
            cands, inside = self._candidates_intended(terrain, swing, com, euler, state, intended, ranked)
        picks = np.empty(3, dtype=np.int64)
        mapping = self.cfg.selector_mapping
        for j, cand in enumerate(cands):
            if mapping != "all" and inside[j].any():
                cand = cand[inside[j]]
            k = min(int(np.floor(len(cand) * (a[5 + j] + 1.0) / 2.0)), len(cand) - 1)
            picks[j] = cand[k]
        asked, reached = float(np.linalg.norm(intended[:2])), float(np.linalg.norm(moved[:2]))
        cramped = asked >= STALL_MOVE and reached < self.cfg.cramped_landing * asked
        relanded = False
        if stalled or cramped:  # the body is boxed in: land where the next step can move
            options = [c[i] if i.any() else c[:1] for c, i in zip(cands, inside)]
            better = self.reach.best_landing(terrain, state, com, euler, options, intended[:2])
            if better is not None:
                relanded, picks = not np.array_equal(better, picks), better
        swing_nodes = None
        if self.cfg.swing_path:
            chosen = self._clear_picks(state, com, euler, cands, inside, picks)
            if chosen is None:
                return Proposal(None, com, euler, np.full(3, -1), repaired is not None, relanded, swing_blocked=True)
            picks, swing_nodes = chosen
        request = TransitionRequest(
            com0=state.com, euler0=state.euler, com1=com, euler1=euler,
            stance_feet=state.feet[state.stance_legs], swing_feet=terrain.piles[picks],
            stance_tripod=state.tripod, duration=self.cfg.robot.step_duration,
            leg_wrench=self._leg_wrench(state, com, euler, terrain.piles[picks], swing_nodes),
        )  # fmt: skip
        return Proposal(request, com, euler, picks, repaired is not None, relanded)

    def _leg_wrench(self, state: State, com, euler, targets, swing_nodes=None) -> np.ndarray | None:
        """The legs' wrench on the trunk along the step's nominal motion (common.plan.nominal_leg_wrench; the swing
        feet at the nodes as `_clear_picks` found them, if given), None for massless legs (RobotConfig.leg_mass 0)."""
        if self.cfg.robot.leg_mass == 0.0:
            return None
        from common.plan import nominal_leg_wrench

        c = self.cfg
        return nominal_leg_wrench(self.robot, c.tfm.n_intervals, c.robot.step_duration, state.com, state.euler, com,
                                  euler, state.stance_legs, state.feet[state.stance_legs], state.swing_legs,
                                  state.feet[state.swing_legs], targets, state.episode.terrain.piles,
                                  None if swing_nodes is None else np.stack(swing_nodes, axis=1))

    def _clear_picks(self, state: State, com, euler, cands, inside, picks):
        """EnvConfig.swing_path: (`picks` with each swing leg whose pick has no clear swing path moved to the
        nearest (in rank) of its other in-box candidates that has one, each swing leg's foot at the nodes on its
        path); None if a leg has none. The body moves on the certificate's sine profile
        (common.leg_dynamics.nominal_motion)."""
        from common.leg_dynamics import nominal_motion
        from common.plan import swing_choice

        t, path_com, path_euler = nominal_motion(self.cfg.tfm.n_intervals, self.cfg.robot.step_duration, state.com,
                                                 state.euler, com, euler)
        piles, out, nodes = state.episode.terrain.piles, picks.copy(), []
        for j, leg in enumerate(state.swing_legs):
            options = cands[j][inside[j]] if inside[j].any() else cands[j]
            at = np.flatnonzero(options == picks[j])
            k = int(at[0]) if len(at) else 0
            order = sorted(range(len(options)), key=lambda i: (abs(i - k), i))
            if options[k] != picks[j]:  # a pick from elsewhere (best_landing): tried first
                options, order = np.concatenate([[picks[j]], options]), [0] + [i + 1 for i in order]
            for i in order:
                clear, path = swing_choice(self.robot, int(leg), state.feet[leg], piles[options[i]], piles, t,
                                           path_com, path_euler)
                if clear:
                    out[j] = options[i]
                    nodes.append(path)
                    break
            else:
                return None
        return out, nodes

    def _candidates_ranked(self, terrain: Terrain, legs, com, euler):
        """The n_p candidates of each swing leg at a pose, whether each lies inside the leg's box there, and the
        ranking (`_ranked`) they were cut from, which `_candidates_intended` reuses at the same pose. With the box
        metric the ranking's metric is the in-box test (Hexapod.reachable)."""
        n_p = self.cfg.n_candidates
        ranked = idx, metric = self._ranked(terrain, legs, com, euler, n_p)
        cands = idx[:, :n_p]
        if metric is None:
            inside = self.robot.reachable(np.repeat(legs, cands.shape[1]), terrain.piles[cands.ravel()], com, euler)
            return cands, inside.reshape(cands.shape), ranked
        return cands, metric[:, :n_p] <= 1.0, ranked

    def _candidates_intended(self, terrain: Terrain, legs, com, euler, state: State, intended: np.ndarray,
                             ranked=None):
        """EnvConfig.selector_ranking "intended": the n_p candidates, ranked first by whether they lie inside the
        leg's box at the pose reached (com, euler), then by the box metric at the pose the action asked for
        (state moved by `intended`), among the 3 n_p box-nearest piles at the pose reached. `ranked`: `_ranked`
        at (com, euler), used when its pool is the one 3 n_p candidates are cut from."""
        n_p = self.cfg.n_candidates
        if ranked is None or ranked[0].shape[1] != self._pool_size(3 * n_p, terrain.n):
            ranked = self._ranked(terrain, legs, com, euler, 3 * n_p)
        idx, metric = ranked
        pool = idx[:, : 3 * n_p]
        n = pool.shape[1]  # fewer on a field of fewer piles
        rows, flat = np.arange(len(legs))[:, None], terrain.piles[pool.ravel()]
        if metric is None:
            inside = self.robot.reachable(np.repeat(legs, n), flat, com, euler).reshape(pool.shape)
        else:
            inside = metric[:, : 3 * n_p] <= 1.0
        com_i, euler_i = state.com + intended[:3], state.euler + np.array([intended[3], intended[4], 0.0])
        there = self.robot.box_metric(np.repeat(legs, n), flat, com_i, euler_i)
        order = np.lexsort((there.reshape(pool.shape), ~inside), axis=1)[:, :n_p]
        return pool[rows, order], inside[rows, order]

    def _stance_fraction(self, state: State, d: np.ndarray, base: np.ndarray | None = None,
                         holding: np.ndarray | None = None) -> float:
        """The largest t in [0, 1] (bisection, 1/2^STANCE_BISECTIONS) with every stance foot inside one box of
        its leg at both the current pose and the pose moved by base + t·d (see EnvConfig.stance_projection; the
        endpoint check's stance rows); the pose moved by `base` (default: the current pose) passes. `holding`:
        the stance rows of Hexapod.in_boxes at the current pose, when the caller has them."""
        legs, feet = state.stance_legs, state.feet[state.stance_legs]
        base = np.zeros(5) if base is None else base
        robot = self.robot
        if holding is None:
            holding = robot.in_boxes(legs, feet, state.com, state.euler)  # (n_boxes, 3) at the current pose
        lin, off = robot._box_rows_all(legs)  # Hexapod.in_boxes, inlined

        def inside(t: float) -> bool:
            m = base + t * d
            com = state.com + m[:3]
            euler = state.euler + np.array([m[3], m[4], 0.0])
            u = np.einsum("zkab,kb->zka", lin, (feet - com) @ rotation_view(euler)) - off
            return bool(((abs_max3(u) <= 1.0) & holding).any(axis=0).all())

        if inside(1.0):
            return 1.0
        lo, hi = 0.0, 1.0
        for _ in range(STANCE_BISECTIONS):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if inside(mid) else (lo, mid)
        return lo

    def _stance_move(self, state: State, d: np.ndarray) -> np.ndarray:
        """EnvConfig.stance_projection and stance_slide: d shortened to the stance boxes' edge, then the rest of
        its CoM part slid along the box faces it met (their normals removed), at most twice more."""
        legs, feet = state.stance_legs, state.feet[state.stance_legs]
        holding = self.robot.in_boxes(legs, feet, state.com, state.euler)  # (n_boxes, 3) at the current pose
        t = self._stance_fraction(state, d, holding=holding)
        move = d * t
        if t >= 1.0 or not self.cfg.stance_slide:
            return move
        rest = np.zeros(5)
        rest[:3] = (1.0 - t) * d[:3]  # the attitude change stays shortened
        for _ in range(2):
            euler = state.euler + np.array([move[3], move[4], 0.0])
            both = holding & self.robot.in_boxes(legs, feet, state.com + move[:3], euler)  # Hexapod.common_box:
            boxes = np.where(both.any(axis=0), np.argmax(both, axis=0), 0)  # the box each stance foot keeps (or 0)
            u = self.robot.box_coords(legs, feet, state.com + move[:3], euler, boxes)  # (3, 3), in the box kept
            jac = -(self.robot._lin_b[boxes, legs] @ rotation_view(euler).T)  # ∂u/∂com, (3, 3, 3)
            du = jac @ rest[:3]
            binding = (np.abs(u) > 1.0 - SLIDE_FACE) & (np.sign(u) * du > 0)
            if not binding.any():
                break
            normals = (np.sign(u)[..., None] * jac)[binding]  # (k, 3) outward normals in CoM space
            rest[:3] -= np.linalg.pinv(normals) @ (normals @ rest[:3])
            if np.linalg.norm(rest[:3]) < 1e-6:
                break
            s = self._stance_fraction(state, rest, move, holding)
            move, rest = move + s * rest, (1.0 - s) * rest
            if s >= 1.0:
                break
        return move

    def candidates(self, terrain: Terrain, legs, com, euler, n: int) -> np.ndarray:
        """The n piles "nearest" to each leg's box centre at pose (com, euler), nearest first, by
        EnvConfig.candidate_metric: (len(legs), n) indices, or (n,) for one leg given as a scalar. All legs in one
        vectorised pass (twice per env step: the proposal's footholds and the next observation's local graph)."""
        idx = self._ranked(terrain, np.atleast_1d(legs), com, euler, n)[0][:, :n]
        return idx[0] if np.ndim(legs) == 0 else idx

    def _pool_size(self, n: int, n_piles: int) -> int:
        """How many horizontally nearest piles `_ranked` ranks for n candidates."""
        return min(max(n, CANDIDATE_POOL) if self.cfg.candidate_metric == "box" else n, n_piles)

    def _ranked(self, terrain: Terrain, legs: np.ndarray, com, euler, n: int) -> tuple[np.ndarray, np.ndarray | None]:
        """The whole ranking `candidates` cuts its first n from: (len(legs), `_pool_size`) pile indices, and
        with the box metric their Hexapod.box_metric in the same order (None for the euclidean metric)."""
        centres = self.robot.box_center_world(legs, com, euler)
        piles = terrain.piles
        dx, dy = piles[:, 0] - centres[:, 0, None], piles[:, 1] - centres[:, 1, None]
        d = dx * dx + dy * dy  # (L, P) squared horizontal distances
        k = self._pool_size(n, terrain.n)
        if k < terrain.n:
            idx = np.argpartition(d, k - 1, axis=1)[:, :k]
        else:
            idx = np.tile(np.arange(terrain.n), (len(legs), 1))
        rows = np.arange(len(legs))[:, None]  # fancy indexing: take_along_axis without its per-call overhead
        idx = idx[rows, np.lexsort((idx, d[rows, idx]))]  # by distance, ties by index
        if self.cfg.candidate_metric != "box":
            return idx, None
        u = self.robot.box_metric(np.repeat(legs, k), piles[idx.ravel()], com, euler).reshape(len(legs), k)
        order = np.argsort(u, axis=1, kind="stable")
        return idx[rows, order], u[rows, order]

    def commit(self, state: State, proposal: Proposal, result: FeasibilityResult | None) -> StepResult:
        """Apply the verdict: feasible → s'_{t+1}, tripods swap; otherwise the state stays. Rewards eq. (4)–(5)."""
        c = self.cfg
        if proposal.request is None and proposal.swing_blocked:
            accepted, reason, penalty = False, Reason.SWING_PATH.value, c.reward_kinematic
        elif proposal.request is None:
            accepted, reason, penalty = False, BOUNDARY, c.reward_boundary
        elif result is None:
            raise ValueError("a proposal with a request needs a feasibility result")
        elif result.feasible:
            accepted, reason, penalty = True, "ok", 0.0
        else:
            reason = result.reason.value
            kinematic = result.reason.kinematic or result.reason is Reason.INVALID_INPUT
            accepted, penalty = False, (c.reward_kinematic if kinematic else c.reward_feasibility)
        if accepted:
            feet = state.feet.copy()
            feet[state.swing_legs] = proposal.request.swing_feet
            stalled = c.count_stalls and np.linalg.norm(proposal.com - state.com) < STALL_MOVE
            nxt = State(state.episode, proposal.com, proposal.euler, feet, 1 - state.tripod, state.step + 1,
                        state.rejections + 1 if stalled else 0)
        else:
            refused = state.refused + 1 if reason == Reason.DYNAMICS.value else 0
            nxt = replace(state, step=state.step + 1, rejections=state.rejections + 1, refused=refused)
        success = self.reached(nxt)
        reward = penalty + self.distance_reward(nxt) + (c.reward_goal if success else 0.0)
        truncated = (not success) and nxt.step >= c.max_steps
        return StepResult(nxt, float(reward), success, truncated, accepted, reason, success)

    def step(self, state: State, action, checker) -> tuple[StepResult, Proposal, FeasibilityResult | None]:
        """propose → checker(request) → commit, for in-process use."""
        proposal = self.propose(state, action)
        result = None if proposal.request is None else checker(proposal.request)
        return self.commit(state, proposal, result), proposal, result

    # ----- rewards and termination -----------------------------------------------------------------------------
    def distance_reward(self, state: State) -> float:
        """Eq. (5) on the horizontal plane: -|r_B - p_target|² / |p_initial - p_target|²."""
        ep = state.episode
        return -float(np.sum((state.com[:2] - ep.target) ** 2) / np.sum((ep.start - ep.target) ** 2))

    def reached(self, state: State) -> bool:
        return bool(np.linalg.norm(state.com[:2] - state.episode.target) <= self.cfg.target_radius)

    # ----- observation (eq. 1) ---------------------------------------------------------------------------------
    def observe(self, state: State) -> dict[str, np.ndarray]:
        """The fixed-size observation of common/observation.py (episode arrays are shared, not copied)."""
        ep, robot, c = state.episode, self.robot, self.cfg
        terrain = ep.terrain
        x0, x1, y0, y1 = terrain.bounds
        half = POSITION_SCALE
        centre = np.array([0.5 * (x0 + x1), 0.5 * (y0 + y1)])
        swing = state.swing_legs
        local_idx = self.candidates(terrain, swing, state.com, state.euler, c.n_local)
        local_box = robot.box_coords(np.repeat(swing, c.n_local), terrain.piles[local_idx.ravel()], state.com, state.euler)
        stance = state.feet[state.stance_legs]
        com_n = np.array([(state.com[0] - centre[0]) / half, (state.com[1] - centre[1]) / half, state.com[2] / HEIGHT_SCALE])
        to_target = ep.target - state.com[:2]
        proprio = np.concatenate([
            com_n, state.euler, to_target / half, [np.linalg.norm(to_target) / ep.start_target_dist],
            ((stance - state.com) / 0.3).ravel(),
            robot.box_coords(state.stance_legs, stance, state.com, state.euler).ravel(),
            [state.tripod],
            np.array([state.com[0] - x0, x1 - state.com[0], state.com[1] - y0, y1 - state.com[1]]) / half,
            [state.step / c.max_steps],
            [min(state.rejections / REJECTIONS_SCALE, REJECTIONS_CAP)],
        ])  # fmt: skip
        return {
            "piles": ep.piles_obs,
            "pile_mask": ep.pile_mask,
            "knn": ep.knn,
            "field_id": np.array([ep.field_id], dtype=np.int64),
            "local_idx": local_idx.astype(np.int64),
            "local_rel": local_box.reshape(3, c.n_local, 3).astype(np.float32),
            "proprio": proprio.astype(np.float32),
        }
