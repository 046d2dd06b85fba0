"""Rotation densities on SO(3) from one image, after HyperPosePDF.

The Hopf grid, geodesics and conversions, the SYMSOL symmetry groups, the rotation
embeddings, the metrics of ``hyperpose eval`` and trained HyperPose runs, over NumPy arrays.
Rotations are ``[..., 3, 3]`` matrices; float64 and float32 inputs give results of the same
precision. The work runs in Rust threads with the GIL released.

>>> import numpy as np, hyperpose
>>> g = hyperpose.grid(1)
>>> g.shape, g.dtype
((576, 3, 3), dtype('float64'))
>>> int(hyperpose.nearest(g[40], 1))
40
>>> cube = hyperpose.symmetry_group("cube")
>>> r = hyperpose.random_rotations(1, seed=3)[0]
>>> annotations = r @ cube                      # the 24 equivalent poses of a cube at r
>>> float(hyperpose.min_geodesic_distance(r @ cube[5], annotations)) < 1e-6
True
>>> uniform = np.zeros(hyperpose.grid_size(2))  # any logits; each row is normalised
>>> round(float(hyperpose.log_likelihood(uniform, annotations)), 4)    # -ln(pi^2)
-2.2895
"""

from ._hyperpose import (
    Model,
    __version__,
    acc_at,
    axis_angle_to_matrix,
    embed,
    errors_deg,
    euler_to_matrix,
    evaluate,
    geodesic_distance,
    grid,
    grid_size,
    log_likelihood,
    matrix_to_axis_angle,
    matrix_to_euler,
    matrix_to_quaternion,
    median_error_deg,
    min_geodesic_distance,
    nearest,
    quaternion_to_matrix,
    random_rotations,
    spread_deg,
    symmetry_group,
    symmetry_of_mesh,
)

__all__ = [
    "Model",
    "__version__",
    "acc_at",
    "axis_angle_to_matrix",
    "embed",
    "errors_deg",
    "euler_to_matrix",
    "evaluate",
    "geodesic_distance",
    "grid",
    "grid_size",
    "log_likelihood",
    "matrix_to_axis_angle",
    "matrix_to_euler",
    "matrix_to_quaternion",
    "median_error_deg",
    "min_geodesic_distance",
    "nearest",
    "quaternion_to_matrix",
    "random_rotations",
    "spread_deg",
    "symmetry_group",
    "symmetry_of_mesh",
]
