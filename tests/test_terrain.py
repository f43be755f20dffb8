"""Pile fields: counts, bounds, spacing, heights per kind, stairs, determinism."""

import numpy as np
import pytest

from common.config import TerrainConfig
from common.terrain import E4_BOUNDS, make_terrain, stair_height

CFG = TerrainConfig()


def _min_spacing(piles):
    d = np.sqrt(((piles[:, None, :2] - piles[None, :, :2]) ** 2).sum(-1))
    np.fill_diagonal(d, np.inf)
    return d.min()


@pytest.mark.parametrize("kind", ["E1", "E2", "E3"])
@pytest.mark.parametrize("n", [400, 500, 600])
def test_counts_bounds_spacing(kind, n):
    t = make_terrain(kind, n, seed=7)
    assert t.piles.shape == (n, 3)
    assert np.all(t.piles[:, :2] >= 0) and np.all(t.piles[:, :2] <= CFG.field_size)
    assert _min_spacing(t.piles) >= CFG.min_spacing
    # Spread over the whole field, not clumped.
    assert t.piles[:, 0].min() < 0.05 and t.piles[:, 0].max() > 1.15


def test_heights_per_kind():
    e1, e2, e3 = (make_terrain(k, 600, seed=3) for k in ("E1", "E2", "E3"))
    assert np.all(e1.piles[:, 2] == 0)
    assert np.all(np.abs(e2.piles[:, 2]) <= CFG.height_range)
    assert e2.piles[:, 2].std() > 0.01  # roughly uniform in ±30 mm (std 17 mm)
    np.testing.assert_allclose(e3.piles[:, 2], np.floor(e3.piles[:, 0] / 0.14) * 0.025)
    steps = np.unique(np.round(e3.piles[:, 2] / 0.025))
    np.testing.assert_array_equal(steps, np.arange(len(steps)))  # every stair has piles, 25 mm apart


def test_stairs():
    np.testing.assert_allclose(stair_height(np.array([0.0, 0.139, 0.14, 0.29, 1.19]), CFG), [0, 0, 0.025, 0.05, 0.2])


def test_determinism_and_seed_dependence():
    a, b, c = make_terrain("E2", 500, 11), make_terrain("E2", 500, 11), make_terrain("E2", 500, 12)
    np.testing.assert_array_equal(a.piles, b.piles)
    assert not np.allclose(a.piles, c.piles)
    assert not np.allclose(make_terrain("E1", 500, 11).piles[:, :2], make_terrain("E3", 500, 11).piles[:, :2])


def test_e4_is_fixed_course():
    a, b = make_terrain("E4", 400, 1), make_terrain("E4", 600, 2)
    np.testing.assert_array_equal(a.piles, b.piles)
    x0, x1, y0, y1 = E4_BOUNDS
    assert np.all((a.piles[:, 0] >= x0) & (a.piles[:, 0] <= x1) & (a.piles[:, 1] >= y0) & (a.piles[:, 1] <= y1))
    assert set(np.round(a.piles[:, 2] / 0.025).astype(int)) == {0, 1, 2, 3, 4}
    assert _min_spacing(a.piles) > 0.03


def test_nearest_and_knn():
    t = make_terrain("E1", 400, 0)
    p = np.array([0.5, 0.5])
    d = np.linalg.norm(t.piles[:, :2] - p, axis=1)
    np.testing.assert_array_equal(t.nearest(p, 6), np.argsort(d, kind="stable")[:6])
    g = t.knn_graph(5)
    assert g.shape == (400, 5) and not np.any(g == np.arange(400)[:, None])
    d3 = np.linalg.norm(t.piles[:, None] - t.piles[None], axis=-1)
    np.fill_diagonal(d3, np.inf)
    np.testing.assert_allclose(np.take_along_axis(d3, g, 1), np.sort(d3, 1)[:, :5], atol=1e-9)


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown terrain"):
        make_terrain("E9")
    with pytest.raises(ValueError, match="cannot place"):
        make_terrain("E1", 5000, 0)
