"""The grid and nearest grid points, against the NumPy + healpy reference."""

import numpy as np
import pytest

import hyperpose
from conftest import grid_numpy, random_rotations


@pytest.mark.parametrize("level", [0, 1, 2, 3])
def test_grid_is_ipdfs_index_for_index(level):
    ours = hyperpose.grid(level)
    ref = grid_numpy(level)
    assert ours.shape == ref.shape == (hyperpose.grid_size(level), 3, 3)
    assert ours.dtype == np.float64
    np.testing.assert_allclose(ours, ref, atol=1e-12)


def test_grid_float32_is_the_float64_grid_rounded():
    g64 = hyperpose.grid(2)
    g32 = hyperpose.grid(2, dtype=np.float32)
    assert g32.dtype == np.float32 and g32.flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(g32, g64.astype(np.float32))
    np.testing.assert_array_equal(hyperpose.grid(1, dtype="float32"), hyperpose.grid(1, "f4"))


def test_grid_sizes():
    assert [hyperpose.grid_size(l) for l in range(7)] == [72 * 8**l for l in range(7)]


def test_nearest_finds_grid_points_and_matches_brute_force():
    g = hyperpose.grid(2)
    np.testing.assert_array_equal(hyperpose.nearest(g[::37], 2), np.arange(0, len(g), 37))
    r = random_rotations(300, seed=1)
    idx, dist = hyperpose.nearest(r, 2, return_distance=True)
    assert idx.dtype == np.int64 and idx.shape == (300,)
    # Brute force: the largest trace of RᵀG over the whole grid is the nearest rotation.
    traces = np.einsum("nij,mij->nm", r, g)
    best = traces.max(axis=1)
    chosen = traces[np.arange(300), idx]
    np.testing.assert_allclose(chosen, best, atol=1e-9)
    np.testing.assert_allclose(dist, np.arccos(np.clip((best - 1) / 2, -1, 1)), atol=1e-6)
    # Leading dimensions are kept.
    assert hyperpose.nearest(r.reshape(3, 100, 3, 3), 2).shape == (3, 100)


def test_bad_levels_and_shapes_raise_value_error():
    with pytest.raises(ValueError, match="grid level 7 is out of range"):
        hyperpose.grid(7)
    with pytest.raises(ValueError, match="out of range"):
        hyperpose.grid_size(9)
    with pytest.raises(ValueError, match=r"shape \[\.\.\., 3, 3\]"):
        hyperpose.nearest(np.zeros((4, 9)), 1)
    with pytest.raises(ValueError, match="float64 or float32"):
        hyperpose.grid(1, dtype=np.int32)
