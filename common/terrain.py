"""Plum-blossom pile fields (§4.1): E1 flat, E2 random heights, E3 random stairs, E4 a fixed stair course.

A field is a set of pile tops (x, y, z) in metres; pile tops are horizontal, so every contact normal is +z.
`make_terrain(kind, n_piles, seed)` is deterministic in its arguments.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.config import TerrainConfig

KINDS = ("E1", "E2", "E3", "E4")

E4_BOUNDS = (0.0, 1.2, 0.3, 0.9)
"""E4 is a 1.2 m long, 0.6 m wide course (a lab-sized version of E3)."""
E4_PITCH = 0.05
"""E4 piles stand on a hexagonal lattice of this pitch, jittered by ±5 mm with a fixed seed."""
E4_STEPS = (0.30, 0.44, 0.58, 0.72)
"""E4: x positions where the course rises by one stair height (four steps up, then a flat top)."""


@dataclass(frozen=True)
class Terrain:
    kind: str
    seed: int
    piles: np.ndarray
    """(n, 3) pile-top positions, world frame, metres."""
    bounds: tuple[float, float, float, float]
    """(x_min, x_max, y_min, y_max) of the field; the CoM must stay inside."""

    @property
    def n(self) -> int:
        return len(self.piles)

    def nearest(self, point, k: int) -> np.ndarray:
        """Indices of the k piles nearest to `point` in the horizontal plane, nearest first (ties by index)."""
        d = np.sum((self.piles[:, :2] - np.asarray(point, dtype=float)[:2]) ** 2, axis=1)
        k = min(k, self.n)
        idx = np.argpartition(d, k - 1)[:k] if k < self.n else np.arange(self.n)
        return idx[np.lexsort((idx, d[idx]))]

    def knn_graph(self, k: int = 5) -> np.ndarray:
        """(n, k) indices of each pile's k nearest other piles (3-D distance), nearest first."""
        sq = np.sum(self.piles**2, axis=1)
        d = sq[:, None] + sq[None, :] - 2.0 * self.piles @ self.piles.T
        np.fill_diagonal(d, np.inf)
        idx = np.argpartition(d, k - 1, axis=1)[:, :k]
        order = np.argsort(np.take_along_axis(d, idx, axis=1), axis=1, kind="stable")
        return np.take_along_axis(idx, order, axis=1)

    def contains(self, xy) -> bool:
        x0, x1, y0, y1 = self.bounds
        return bool(x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1)


def make_terrain(kind: str, n_piles: int = 600, seed: int = 0, cfg: TerrainConfig | None = None) -> Terrain:
    """Build a field. E4 ignores n_piles and seed: it is one fixed course."""
    cfg = cfg or TerrainConfig()
    if kind not in KINDS:
        raise ValueError(f"unknown terrain kind {kind!r}; expected one of {KINDS}")
    if kind == "E4":
        return _e4(cfg)
    if n_piles < 10:
        raise ValueError(f"n_piles must be at least 10, got {n_piles}")
    rng = np.random.default_rng([seed, KINDS.index(kind)])
    bounds = (0.0, cfg.field_size, 0.0, cfg.field_size)
    xy = _scatter(rng, n_piles, bounds, cfg.min_spacing)
    z = np.zeros(n_piles)
    if kind == "E2":
        z = rng.uniform(-cfg.height_range, cfg.height_range, n_piles)
    elif kind == "E3":
        z = stair_height(xy[:, 0], cfg)
    return Terrain(kind, seed, np.column_stack([xy, z]), bounds)


def stair_height(x: np.ndarray, cfg: TerrainConfig) -> np.ndarray:
    """E3's standard stair: a step of cfg.stair_height every cfg.stair_width along x, from 0 at x = 0."""
    return np.floor(np.asarray(x) / cfg.stair_width) * cfg.stair_height


def _scatter(rng: np.random.Generator, n: int, bounds, spacing: float, max_rounds: int = 200) -> np.ndarray:
    """Random sequential placement of n points in bounds with pairwise distance ≥ spacing (cell-hash check).

    Plain Python floats in the inner loop: it runs ~1,000 times per field and numpy's per-call cost dominates."""
    x0, x1, y0, y1 = bounds
    cell, s2 = spacing, spacing * spacing
    grid: dict[tuple[int, int], list[tuple[float, float]]] = {}
    pts: list[tuple[float, float]] = []
    for _ in range(max_rounds):
        for x, y in rng.uniform((x0, y0), (x1, y1), size=(2 * n, 2)).tolist():
            i, j = int((x - x0) / cell), int((y - y0) / cell)
            if any(
                (x - u) ** 2 + (y - v) ** 2 < s2
                for a in (i - 1, i, i + 1)
                for b in (j - 1, j, j + 1)
                for u, v in grid.get((a, b), ())
            ):
                continue
            grid.setdefault((i, j), []).append((x, y))
            pts.append((x, y))
            if len(pts) == n:
                return np.array(pts)
    raise ValueError(f"cannot place {n} piles {spacing * 1e3:.0f} mm apart in the field; lower the spacing")


def _e4(cfg: TerrainConfig) -> Terrain:
    x0, x1, y0, y1 = E4_BOUNDS
    rng = np.random.default_rng(2021)
    rows = []
    dy = E4_PITCH * np.sqrt(3) / 2
    for r, y in enumerate(np.arange(y0 + 0.01, y1 - 0.005, dy)):
        xs = np.arange(x0 + 0.01 + (E4_PITCH / 2) * (r % 2), x1 - 0.005, E4_PITCH)
        rows.append(np.column_stack([xs, np.full_like(xs, y)]))
    xy = np.vstack(rows)
    xy += rng.uniform(-0.005, 0.005, xy.shape)
    xy[:, 0] = np.clip(xy[:, 0], x0, x1)
    xy[:, 1] = np.clip(xy[:, 1], y0, y1)
    z = np.searchsorted(np.asarray(E4_STEPS), xy[:, 0]) * cfg.stair_height
    return Terrain("E4", 0, np.column_stack([xy, z.astype(float)]), E4_BOUNDS)
