"""Geodesics, conversions, random rotations, symmetry groups and embeddings."""

import numpy as np
import pytest

import hyperpose
from conftest import random_rotations

scipy_rotation = pytest.importorskip("scipy.spatial.transform").Rotation


def angle(a, b):
    return np.arccos(np.clip((np.einsum("...ij,...ij->...", a, b) - 1) / 2, -1, 1))


def test_geodesic_distance_against_numpy():
    a, b = random_rotations(500, 1), random_rotations(500, 2)
    np.testing.assert_allclose(hyperpose.geodesic_distance(a, b), angle(a, b), atol=1e-7)
    # One single rotation against many, and float32 in gives float32 out.
    d = hyperpose.geodesic_distance(a[0], b)
    np.testing.assert_allclose(d, angle(a[0][None], b), atol=1e-7)
    d32 = hyperpose.geodesic_distance(a.astype(np.float32), b.astype(np.float32))
    assert d32.dtype == np.float32
    np.testing.assert_allclose(d32, angle(a, b), atol=2e-3)
    # Small angles are exact where arccos of the trace is not.
    eps = hyperpose.axis_angle_to_matrix(np.array([1e-7, 0, 0]))
    assert abs(float(hyperpose.geodesic_distance(eps, np.eye(3))) - 1e-7) < 1e-12


def test_min_geodesic_distance_against_brute_force():
    r, s = random_rotations(200, 3), random_rotations(50, 4)
    d, i = hyperpose.min_geodesic_distance(r, s, return_index=True)
    all_d = angle(r[:, None], s[None])
    np.testing.assert_allclose(d, all_d.min(axis=1), atol=1e-7)
    np.testing.assert_array_equal(i, all_d.argmin(axis=1))


def test_quaternions_and_axis_angles_match_scipy():
    r = random_rotations(100, 5)
    q = hyperpose.matrix_to_quaternion(r)
    ref = scipy_rotation.from_matrix(r).as_quat()  # x, y, z, w
    ref = np.concatenate([ref[:, 3:], ref[:, :3]], axis=1)
    ref *= np.where(ref[:, :1] < 0, -1, 1)
    np.testing.assert_allclose(q, ref, atol=1e-10)
    np.testing.assert_allclose(hyperpose.quaternion_to_matrix(3 * q), r, atol=1e-10)
    v = hyperpose.matrix_to_axis_angle(r)
    np.testing.assert_allclose(v, scipy_rotation.from_matrix(r).as_rotvec(), atol=1e-8)
    np.testing.assert_allclose(hyperpose.axis_angle_to_matrix(v), r, atol=1e-10)


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX", "XYX", "XZX", "YXY", "YZY", "ZXZ", "ZYZ"])
@pytest.mark.parametrize("extrinsic", [False, True])
def test_euler_in_every_order_matches_scipy(order, extrinsic):
    seq = order.lower() if extrinsic else order
    rng = np.random.default_rng(6)
    angles = rng.uniform(-150, 150, size=(50, 3))
    angles[:, 1] = rng.uniform(5, 85, size=50) if order[0] != order[2] else rng.uniform(5, 175, size=50)
    ours = hyperpose.euler_to_matrix(angles, seq, degrees=True)
    np.testing.assert_allclose(ours, scipy_rotation.from_euler(seq, angles, degrees=True).as_matrix(), atol=1e-10)
    back = hyperpose.matrix_to_euler(ours, seq, degrees=True)
    np.testing.assert_allclose(hyperpose.euler_to_matrix(back, seq, degrees=True), ours, atol=1e-9)


def test_random_rotations_are_seeded_rotations():
    a = hyperpose.random_rotations(2000, seed=7)
    np.testing.assert_array_equal(a, hyperpose.random_rotations(2000, seed=7))
    assert not np.array_equal(a, hyperpose.random_rotations(2000, seed=8))
    np.testing.assert_allclose(np.einsum("nji,njk->nik", a, a), np.broadcast_to(np.eye(3), a.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(a), 1, atol=1e-12)
    # Haar measure: E[R] = 0, each entry's variance is 1/3.
    assert np.abs(a.mean(axis=0)).max() < 0.05
    assert abs(np.mean(a**2) - 1 / 3) < 0.01
    assert hyperpose.random_rotations(3, dtype=np.float32).dtype == np.float32


@pytest.mark.parametrize("name,order", [("tet", 12), ("cube", 24), ("icosa", 60), ("cone", 360), ("cyl", 720), ("tetX", 1)])
def test_symmetry_groups_are_groups(name, order):
    g = hyperpose.symmetry_group(name)
    assert g.shape == (order, 3, 3)
    if order <= 60:
        # Closed under products: every product lies in the group.
        prod = np.einsum("aij,bjk->abik", g, g).reshape(-1, 3, 3)
        assert hyperpose.min_geodesic_distance(prod, g).max() < 1e-9
    with pytest.raises(ValueError, match="unknown symmetry"):
        hyperpose.symmetry_group("dodecahedron")


def test_positional_embedding_against_numpy():
    r = random_rotations(64, 9)
    m = 4
    e = hyperpose.embed(r, kind="positional", frequencies=m)
    assert e.dtype == np.float32 and e.shape == (64, 18 * m)
    flat = r.reshape(64, 9).astype(np.float32)
    blocks = []
    for j in range(m):
        f = np.float32(np.pi * 2 ** (j / m))
        blocks += [np.cos(f * flat), np.sin(f * flat)]
    np.testing.assert_allclose(e, np.concatenate(blocks, axis=1), atol=2e-6)
    ipdf = hyperpose.embed(r, kind="positional", frequencies=3, form="ipdf")
    ref = np.concatenate([fn(2.0**k * flat) for k in range(3) for fn in (np.sin, np.cos)], axis=1)
    np.testing.assert_allclose(ipdf, ref, atol=2e-6)


def test_other_embeddings_have_their_widths():
    r = random_rotations(10, 10)
    assert hyperpose.embed(r, kind="gaussian", features=32, sigma=2.0).shape == (10, 64)
    np.testing.assert_array_equal(hyperpose.embed(r, kind="gaussian", seed=1), hyperpose.embed(r, kind="gaussian", seed=1))
    assert hyperpose.embed(r, kind="wigner", max_degree=2).shape == (10, 1 + 9 + 25)
    np.testing.assert_allclose(hyperpose.embed(r, kind="identity"), r.reshape(10, 9), atol=1e-7)
    with pytest.raises(ValueError, match="kind `fourier`"):
        hyperpose.embed(r, kind="fourier")
    with pytest.raises(ValueError, match="sigma"):
        hyperpose.embed(r, kind="gaussian", sigma=-1.0)


def test_bad_rotations_raise_value_error_not_a_crash():
    good = random_rotations(5, 11)
    bad = good.copy()
    bad[3] *= 1.5
    with pytest.raises(ValueError, match=r"matrix 3 \(of 5\) is not a rotation: matrix is not orthogonal"):
        hyperpose.geodesic_distance(bad, good)
    reflection = good.copy()
    reflection[1, :, 0] *= -1
    with pytest.raises(ValueError, match="reflection"):
        hyperpose.nearest(reflection, 1)
    nan = good.copy()
    nan[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        hyperpose.matrix_to_quaternion(nan)
    with pytest.raises(ValueError, match="zero"):
        hyperpose.quaternion_to_matrix(np.zeros(4))
    with pytest.raises(ValueError, match=r"shape \[\.\.\., 4\]"):
        hyperpose.quaternion_to_matrix(np.ones((2, 3)))
    with pytest.raises(ValueError, match="not an array of numbers"):
        hyperpose.geodesic_distance("cube", good)
    with pytest.raises(ValueError, match="upper case"):
        hyperpose.euler_to_matrix(np.zeros(3), "Zyx")
    with pytest.raises(ValueError, match="shapes"):
        hyperpose.geodesic_distance(good, good[:2])
