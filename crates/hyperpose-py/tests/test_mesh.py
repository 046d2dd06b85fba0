"""symmetry_of_mesh against known groups, and on a trimesh mesh when trimesh is installed."""

import numpy as np
import pytest

import hyperpose


def box(sx=1.0, sy=1.0, sz=1.0):
    v = np.array([[(i & 1) - 0.5, ((i >> 1) & 1) - 0.5, ((i >> 2) & 1) - 0.5] for i in range(8)]) * [sx, sy, sz]
    quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]]
    f = np.array([t for q in quads for t in ([q[0], q[1], q[2]], [q[0], q[2], q[3]])])
    return v, f


def test_cube_box_and_colours():
    v, f = box()
    g = hyperpose.symmetry_of_mesh(v, f)
    assert g.shape == (24, 3, 3) and g.dtype == np.float64
    assert np.allclose(g[0], np.eye(3))
    # Every element maps the vertex set onto itself (to the search's precision, ~0.05°).
    for s in g:
        moved = v @ s.T
        assert np.abs(moved[:, None, :] - v[None, :, :]).sum(-1).min(1).max() < 2e-3
    v2, f2 = box(1.5, 1.0, 0.6)
    assert hyperpose.symmetry_of_mesh(v2, f2).shape == (4, 3, 3)
    # Vertex colours: the +z corners red break the cube down to the four turns about z.
    colors = np.where(v[:, 2:] > 0, [255, 0, 0], [255, 255, 255]).astype(np.uint8)
    assert hyperpose.symmetry_of_mesh(v, f, colors).shape == (4, 3, 3)


def test_bad_input_is_a_value_error():
    v, f = box()
    with pytest.raises(ValueError, match="uses vertex 8"):
        hyperpose.symmetry_of_mesh(v, np.array([[0, 1, 8]]))
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        hyperpose.symmetry_of_mesh(v[:, :2], f)
    with pytest.raises(ValueError, match="not finite"):
        hyperpose.symmetry_of_mesh(np.where(v == 0.5, np.nan, v), f)


def test_a_trimesh_cylinder_is_continuous():
    trimesh = pytest.importorskip("trimesh")
    m = trimesh.creation.cylinder(radius=1.0, height=3.0, sections=96)
    g = hyperpose.symmetry_of_mesh(m.vertices, m.faces)
    assert g.shape == (720, 3, 3)
