"""Metrics from log densities, against a NumPy computation of the same definitions."""

import numpy as np
import pytest

import hyperpose
from conftest import random_rotations


def numpy_metrics(log_density, annotations, grid):
    """IPDF's definitions: the nearest grid point's log density (volume π²) averaged over the
    annotations, the spread Σ p·min distance, and the argmax's error."""
    n = grid.shape[0]
    out = {"ll": [], "spread": [], "err": []}
    for row, ann in zip(log_density, annotations):
        row = row.astype(np.float64)
        lse = np.log(np.exp(row - row.max()).sum()) + row.max()
        log_p = row - lse + np.log(n) - np.log(np.pi**2)
        p = np.exp(row - lse)
        tr = np.einsum("nij,kij->nk", grid, ann)
        nearest = tr.argmax(axis=0)
        out["ll"].append(log_p[nearest].mean())
        dist = np.arccos(np.clip((tr.max(axis=1) - 1) / 2, -1, 1))
        out["spread"].append(np.degrees((p * dist).sum()))
        out["err"].append(np.degrees(dist[row.argmax()]))
    return {k: np.array(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def case():
    level = 2
    grid = hyperpose.grid(level)
    rng = np.random.default_rng(0)
    cube = hyperpose.symmetry_group("cube")
    truth = random_rotations(6, 20)
    annotations = [t @ cube for t in truth]
    # Densities peaked near the truth, plus noise: a plausible model output.
    log_density = np.stack(
        [30 * np.cos(hyperpose.min_geodesic_distance(grid, a)) + rng.normal(0, 0.5, len(grid)) for a in annotations]
    ).astype(np.float32)
    return grid, log_density, annotations, numpy_metrics(log_density, annotations, grid)


def test_metrics_match_numpy(case):
    grid, log_density, annotations, ref = case
    np.testing.assert_allclose(hyperpose.log_likelihood(log_density, annotations), ref["ll"], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(hyperpose.spread_deg(log_density, annotations), ref["spread"], atol=1e-5)
    np.testing.assert_allclose(hyperpose.errors_deg(log_density, annotations), ref["err"], atol=1e-6)
    for deg in (5.0, 15.0, 30.0):
        assert hyperpose.acc_at(log_density, annotations, deg) == pytest.approx(np.mean(ref["err"] <= deg))
    assert hyperpose.median_error_deg(log_density, annotations) == pytest.approx(np.median(ref["err"]), abs=1e-6)
    e = hyperpose.evaluate(log_density, annotations)
    assert e["count"] == 6
    assert e["log_likelihood"] == pytest.approx(ref["ll"].mean(), abs=1e-6)
    assert e["acc15"] == pytest.approx(np.mean(ref["err"] <= 15))
    np.testing.assert_allclose(e["spreads_deg"], ref["spread"], atol=1e-5)


def test_one_image_and_stacked_annotations(case):
    grid, log_density, annotations, ref = case
    one = hyperpose.log_likelihood(log_density[2], annotations[2])
    assert isinstance(one, float) and one == pytest.approx(ref["ll"][2], abs=1e-6)
    stacked = hyperpose.log_likelihood(log_density, np.stack(annotations))
    np.testing.assert_allclose(stacked, ref["ll"], atol=1e-6)
    # A single annotation per image as [B, 3, 3], and float64 log densities.
    firsts = np.stack([a[0] for a in annotations])
    single = hyperpose.log_likelihood(log_density.astype(np.float64), firsts)
    np.testing.assert_allclose(single, numpy_metrics(log_density, [a[:1] for a in annotations], grid)["ll"], atol=1e-5)


def test_bad_metric_inputs_raise_value_error(case):
    grid, log_density, annotations, _ = case
    with pytest.raises(ValueError, match="not the size of a grid level"):
        hyperpose.log_likelihood(log_density[:, :100], annotations)
    with pytest.raises(ValueError, match="5 sets for 6 images"):
        hyperpose.spread_deg(log_density, annotations[:5])
    bad = list(annotations)
    bad[4] = bad[4] * 2
    with pytest.raises(ValueError, match=r"annotations\[4\]: matrix 0 \(of 24\) is not a rotation"):
        hyperpose.evaluate(log_density, bad)
    nan = log_density.copy()
    nan[1, 7] = np.nan
    with pytest.raises(ValueError, match="image 1"):
        hyperpose.log_likelihood(nan, annotations)
    with pytest.raises(ValueError, match=r"shape \[N\] or \[B, N\]"):
        hyperpose.log_likelihood(log_density[None], annotations)
