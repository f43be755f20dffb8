"""Reachability of the next tripod step: which body moves leave every swing leg a pile inside its box.

A rejected step leaves the state unchanged, so a deterministic policy whose move leaves some swing leg without a
pile in its kinematic box (eq. 7) proposes the same unreachable foothold until the episode cap (issue 16: every
failed evaluation episode of the first shipped policies). `ReachSearch` answers, for one state and a set of
candidate body moves at once, which moves keep the stance feet inside their boxes, the CoM inside the field and
at least one pile inside every swing leg's box at the end pose. `PileMDP` uses it to repair a move that fails
(EnvConfig.reach_projection); bench.reach uses it to measure the ceiling of a terrain (how often no move works).

All checks are the endpoint rows of the TFM (feasibility_workers.tfm.endpoint_check: with RobotConfig.box_count
> 1 a stance foot must stay in one box of its leg, a swing foot lie in any) evaluated for many poses in one
vectorised pass; the TFM still decides every proposal.

With `max_move_xy` (PileMDP passes the friction bound of a TFM-checked step, EnvConfig.reach_within_friction)
every move the search substitutes stays that far along x and y: its grid spans ±max_move_xy instead of the
action scale, and shortened moves beyond it are not tried.
"""

from __future__ import annotations

import numpy as np

from common.robot import Hexapod, abs_max3, euler_to_matrix
from common.terrain import Terrain

GRID_XY = np.linspace(-1.0, 1.0, 9)
"""ΔCoM x and y of the search grid, in action units (fractions of EnvConfig.max_dcom_xy, or of max_move_xy
when that is smaller): 10 mm apart at the default scale."""
GRID_Z = np.array([-1.0, -0.5, 0.0, 0.5, 1.0])
"""ΔCoM z of the search grid, in action units."""
SHRINK = (0.75, 0.5, 0.25)
"""Fractions of the proposed move tried before the grid (the policy's own direction, shortened). Not 0: a zero
move steps in place, and a deterministic policy then alternates between two states until the cap; the grid
(nearest to the proposed move first) holds the zero move for when nothing nearer works."""
POOL = 48
"""Piles per swing leg considered: the horizontally nearest to its box centre at the current pose (a box
half-length, 91 mm, plus the longest move, 57 mm, holds ~25 piles of a 600-pile field)."""
FIRST_CHUNK = 32
"""Poses the reach repair tests at once before the next (doubling) chunk: its first passing move is usually
among the first few dozen of a grid group."""
LANDING_OPTIONS = 4
"""In-box candidates per swing leg that `best_landing` weighs (at most 4³ = 64 landings)."""


class ReachSearch:
    """Vectorised endpoint kinematics of one state over many body moves."""

    def __init__(self, robot: Hexapod, scale: np.ndarray, max_move_xy: float = np.inf):
        self.robot = robot
        self.scale = np.array(scale, dtype=float)  # grid units → (dx, dy, dz, droll, dpitch)
        self.max_move_xy = float(max_move_xy)
        self.scale[:2] = np.minimum(self.scale[:2], self.max_move_xy)
        gx, gy, gz = np.meshgrid(GRID_XY, GRID_XY, GRID_Z, indexing="ij")
        self.grid = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)  # (G, 3) action units

    def ok(self, terrain: Terrain, stance_legs, stance_feet, holding, swing_legs, pools, com, euler,
           first: bool = False) -> np.ndarray:
        """(M,) bool for poses com (M, 3) at one attitude `euler` (3,): every stance foot inside one of the boxes
        `holding` (n_boxes, 3) says hold it now, CoM in the field, every swing leg with a pile of its pool
        (pools (3, K) pile indices) inside some box. With `first`, the poses after the first that passes are
        left False (untested).

        At a fixed attitude a box coordinate is affine in the CoM, u = A p − A r − o with A = B R_leg Rᵀ, so all
        poses cost one broadcast subtraction. The swing test runs only for the poses the stance test passes."""
        r_t = euler_to_matrix(euler).T
        kept = self._inside(stance_legs, np.asarray(stance_feet)[:, None], com, r_t)[:, :, 0] & holding[..., None]
        stance = kept.any(axis=0).all(axis=0)
        return stance & self._swing_ok(terrain, swing_legs, pools, com, r_t, stance, first)

    def _inside(self, legs, feet, com, r_t) -> np.ndarray:
        """(n_boxes, L, O, M) bool: foot o of leg l (feet (L, O, 3)) inside box b of the leg at pose m
        (com (M, 3))."""
        legs = np.asarray(legs)
        a = self.robot._lin_b[:, legs].reshape(-1, 3, 3) @ r_t  # (B·L, 3, 3), box-major
        feet = np.tile(np.asarray(feet), (self.robot.n_boxes, 1, 1))
        ap = np.einsum("lab,lob->loa", a, feet) - self.robot._off_b[:, legs].reshape(-1, 3)[:, None]  # (B·L, O, 3)
        ar = np.einsum("lab,mb->lma", a, com)  # (B·L, M, 3)
        inside = abs_max3(ap[:, :, None] - ar[:, None]) <= 1.0
        return inside.reshape(self.robot.n_boxes, len(legs), *inside.shape[1:])

    def _swing_ok(self, terrain: Terrain, swing_legs, pools, com, r_t, only=None, first: bool = False) -> np.ndarray:
        """(M,) bool: CoM in the field and every swing leg with a pile of its pool inside some box. `only` (M,)
        bool: test just those poses (the others come out False). `first`: test the poses in order, in chunks
        (FIRST_CHUNK, doubling), and stop after the chunk where one passes (the later poses come out False).

        A pile outside [lo − 1, hi + 1] (lo, hi: its box coordinate's range over all M poses) is inside at no
        pose; the few piles left, of all boxes and legs, are tested against the poses in one broadcast."""
        n_boxes, legs = self.robot.n_boxes, np.asarray(swing_legs)
        n_legs = len(legs)
        a = self.robot._lin_b[:, legs].reshape(-1, 3, 3) @ r_t  # (B·3, 3, 3), box-major
        piles = np.tile(terrain.piles[pools], (n_boxes, 1, 1))  # (B·3, K, 3)
        ap = np.einsum("lab,lkb->lka", a, piles) - self.robot._off_b[:, legs].reshape(-1, 3)[:, None]
        ar = np.einsum("lab,mb->mla", a, com)  # (M, B·3, 3)
        lo, hi = ar.min(axis=0), ar.max(axis=0)
        x0, x1, y0, y1 = terrain.bounds
        good = (com[:, 0] >= x0) & (com[:, 0] <= x1) & (com[:, 1] >= y0) & (com[:, 1] <= y1)
        if only is not None:
            good &= only
        near = (ap >= (lo - 1.0)[:, None]) & (ap <= (hi + 1.0)[:, None])
        near = near[..., 0] & near[..., 1] & near[..., 2]  # (B·3, K)
        # the near piles, leg by leg: (leg, box, pile) in row-major order
        leg, box, k = np.nonzero(near.reshape(n_boxes, n_legs, -1).transpose(1, 0, 2))
        counts = np.bincount(leg, minlength=n_legs)
        out = np.zeros(len(com), dtype=bool)
        if not counts.all() or not good.any():  # a leg with no pile near any pose, or no pose to test
            return out
        rows = box * n_legs + leg
        pts = ap[rows, k].T[:, :, None]  # (3, N, 1): coordinate-major, so each test is one contiguous pass
        starts = np.concatenate([[0], np.cumsum(counts[:-1])])

        def test(p: np.ndarray) -> np.ndarray:  # (len(p),) at the poses p
            far = np.ascontiguousarray(ar[p].transpose(2, 1, 0))[:, rows]  # (3, N, len(p))
            diff = np.subtract(pts[0], far[0])
            hit = np.abs(diff, out=diff) <= 1.0
            for c in (1, 2):
                hit &= np.abs(np.subtract(pts[c], far[c], out=diff), out=diff) <= 1.0
            return np.logical_or.reduceat(hit, starts, axis=0).all(axis=0)

        poses = np.flatnonzero(good)
        if not first:
            out[poses] = test(poses)
            return out
        done, size = 0, FIRST_CHUNK
        while done < len(poses):
            p = poses[done : done + size]
            out[p] = passed = test(p)
            if passed.any():
                break
            done, size = done + size, 2 * size
        return out

    def pools(self, terrain: Terrain, swing_legs, com, euler) -> np.ndarray:
        centres = self.robot.box_center_world(swing_legs, com, euler)
        k = min(POOL, terrain.n)
        d = np.sum((terrain.piles[None, :, :2] - centres[:, None, :2]) ** 2, axis=-1)
        return np.argpartition(d, k - 1, axis=1)[:, :k] if k < terrain.n else np.tile(np.arange(terrain.n), (3, 1))

    def candidate_moves(self, d: np.ndarray) -> list[np.ndarray]:
        """Groups of moves (M, 5) in physical units, tried in order: the proposed move shortened (SHRINK); the
        grid with d's attitude change; the grid with none. Within a group, nearest to d (action units) first."""
        a = d / self.scale
        order = np.argsort(np.sum((self.grid - a[:3]) ** 2, axis=1), kind="stable")
        grid = self.grid[order]
        shrunk = np.array(SHRINK)[:, None] * d[None]
        return [shrunk[np.all(np.abs(shrunk[:, :2]) <= self.max_move_xy, axis=1)],
                np.hstack([grid, np.broadcast_to(a[3:], (len(grid), 2))]) * self.scale,
                np.hstack([grid, np.zeros((len(grid), 2))]) * self.scale]

    def repair(self, terrain: Terrain, state, d: np.ndarray, min_move: float = 0.0) -> np.ndarray | None:
        """`d` if every swing leg can reach a pile after it, else the first move of `candidate_moves` after which
        they can; None if none can (the state is trapped for this search). With `min_move`, only moves that shift
        the CoM at least that far count."""
        context = self._context(terrain, state)
        for moves in [d[None]] + self.candidate_moves(d):
            moves = moves[np.linalg.norm(moves[:, :3], axis=1) >= min_move]
            hit = np.flatnonzero(self.feasible(terrain, state, moves, context, first=True))
            if len(hit):
                return moves[hit[0]]
        return None

    def best_landing(self, terrain: Terrain, state, com, euler, options, direction) -> np.ndarray | None:
        """For a step that leaves the body where it is: of the swing landings `options` (one array of in-box pile
        indices per swing leg, best first), the one after which the *next* step can move the body furthest along
        `direction` (xy), over the search grid without attitude change; if no landing allows a move along it,
        the one that allows the longest move at all. None if no landing lets the next step move (a tenth of the
        grid spacing)."""
        moves = self.grid * self.scale[:3]  # (G, 3), the next step's ΔCoM
        unit = np.asarray(direction, dtype=float) / max(float(np.linalg.norm(direction)), 1e-9)
        gains = np.stack([moves[:, :2] @ unit, np.linalg.norm(moves[:, :2], axis=1)])  # (2, G)
        options = [np.asarray(o)[:LANDING_OPTIONS] for o in options]
        if not all(len(o) for o in options):  # a leg with nowhere to land
            return None
        poses, r_t = com[None] + moves, euler_to_matrix(euler).T
        n = max(len(o) for o in options)
        feet = np.stack([terrain.piles[np.pad(o, (0, n - len(o)), mode="edge")] for o in options])  # (3, n, 3)
        legs = np.repeat(state.swing_legs, n)
        landed = self.robot.in_boxes(legs, feet.reshape(-1, 3), com, euler)  # (n_boxes, 3 n)
        kept = self._inside(state.swing_legs, feet, poses, r_t) & landed.reshape(-1, 3, n)[..., None]
        held = kept.any(axis=0)  # (3, n, G): in one box at the landing and after the next move
        swing_ok = self._swing_ok(terrain, state.stance_legs, self.pools(terrain, state.stance_legs, com, euler),
                                  poses, r_t, held.any(axis=1).all(axis=0))  # the next step's swing legs: today's
        inside = held & swing_ok  # stance legs, tested only at the moves after which every landing leg holds
        ok = inside[0][:, None, None] & inside[1][None, :, None] & inside[2][None, None, :]  # (n, n, n, G)
        floor = 0.1 * float(np.min(np.diff(GRID_XY))) * float(self.scale[0])
        for gain in gains:  # along the direction first, else the longest move at all
            best = np.where(ok, gain, -np.inf).max(axis=-1)  # (n, n, n); the first of equal landings wins
            flat = int(np.argmax(best))
            if best.ravel()[flat] > floor:
                return np.array([o[min(i, len(o) - 1)] for o, i in zip(options, np.unravel_index(flat, best.shape))])
        return None

    def _context(self, terrain: Terrain, state) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What `feasible` needs of the state whatever the moves: (swing pools, stance feet, stance `holding`)."""
        pools = self.pools(terrain, state.swing_legs, state.com, state.euler)
        stance_feet = state.feet[state.stance_legs]
        holding = self.robot.in_boxes(state.stance_legs, stance_feet, state.com, state.euler)  # (n_boxes, 3)
        return pools, stance_feet, holding

    def feasible(self, terrain: Terrain, state, moves: np.ndarray, context=None, first: bool = False) -> np.ndarray:
        """(M,) bool of `ok` for the state moved by each of moves (M, 5). `context`: `_context(terrain, state)`,
        when the caller tests several groups of moves of one state. `first`: only the first move that passes is
        sure to come out True (`ok`'s `first` per attitude; the earliest of those is the first of all)."""
        pools, stance_feet, holding = context or self._context(terrain, state)
        out = np.zeros(len(moves), dtype=bool)
        for att, rows in _attitude_groups(moves[:, 3:5]):  # a handful: the shrunk moves' and the grid's two
            euler = state.euler + np.array([att[0], att[1], 0.0])
            out[rows] = self.ok(terrain, state.stance_legs, stance_feet, holding, state.swing_legs, pools,
                                state.com[None] + moves[rows, :3], euler, first)
        return out


def _attitude_groups(att: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The moves (rows of `att`, their (droll, dpitch)) grouped by equal attitude: [(attitude, row indices)] in
    order of first appearance. What np.unique(axis=0) groups, at a fraction of its cost on a whole grid group,
    whose rows share one attitude."""
    if len(att) and (att == att[0]).all():
        return [(att[0], np.arange(len(att)))]
    groups: dict[tuple, list[int]] = {}
    for i, key in enumerate(map(tuple, att.tolist())):
        groups.setdefault(key, []).append(i)
    return [(np.array(key), np.array(rows)) for key, rows in groups.items()]
