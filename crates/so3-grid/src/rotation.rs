//! Rotation matrices: geodesic distances, conversions to and from flat row-major
//! arrays, validation and projection onto SO(3).
//!
//! Conventions (reference §1): matrices act on column vectors (active rotations);
//! the geodesic distance is the rotation angle of `AᵀB`, in radians, in `[0, π]`.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion};
use std::fmt;

/// Default tolerance of [`check_rotation`]: the largest accepted entry of `MᵀM − I`
/// and deviation of `det M` from 1. Loose enough for matrices stored as f32.
pub const DEFAULT_TOLERANCE: f64 = 1e-4;

/// Geodesic distance between two rotations: the angle of `AᵀB` in radians,
/// `arccos(clamp((tr(AᵀB) − 1)/2, −1, 1))`.
///
/// This is what the literature reports; the HyperPosePDF paper writes
/// `‖log(A Bᵀ)‖_F`, which is √2 times larger.
pub fn geodesic_distance(a: &Rotation3<f64>, b: &Rotation3<f64>) -> f64 {
    geodesic_distance_matrices(a.matrix(), b.matrix())
}

/// [`geodesic_distance`] on raw matrices (assumed to be rotations).
pub fn geodesic_distance_matrices(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    // arccos of the trace alone loses half the digits near 0 and π (an error of
    // 1e-16 in cos θ is 1e-8 in θ); atan2 of the skew and symmetric parts of AᵀB
    // keeps full precision everywhere.
    let m = a.transpose() * b;
    let sin2 = nalgebra::Vector3::new(m[(2, 1)] - m[(1, 2)], m[(0, 2)] - m[(2, 0)], m[(1, 0)] - m[(0, 1)]).norm();
    let cos2 = m.trace() - 1.0;
    sin2.atan2(cos2)
}

/// Rotation angle (radians) of a rotation matrix with trace `tr`, clamped so that
/// rounding never produces NaN. About 1e-8 rad absolute precision near 0 and π;
/// use [`geodesic_distance`] where that matters.
pub fn angle_from_trace(tr: f64) -> f64 {
    let c = ((tr - 1.0) * 0.5).clamp(-1.0, 1.0);
    c.acos()
}

/// Geodesic error in degrees, as tables in the literature report it.
pub fn geodesic_error_deg(a: &Rotation3<f64>, b: &Rotation3<f64>) -> f64 {
    geodesic_distance(a, b).to_degrees()
}

/// The member of `set` closest to `r` and its geodesic distance (radians);
/// `None` for an empty set. A linear scan: use [`crate::HopfGrid::nearest`] for grids.
pub fn min_geodesic_distance(r: &Rotation3<f64>, set: &[Rotation3<f64>]) -> Option<(usize, f64)> {
    // Maximising the trace is the same as minimising the angle and avoids acos per element.
    let (mut best, mut best_tr) = (None, f64::NEG_INFINITY);
    for (i, s) in set.iter().enumerate() {
        let tr = r.matrix().component_mul(s.matrix()).sum();
        if tr > best_tr {
            best_tr = tr;
            best = Some(i);
        }
    }
    best.map(|i| (i, angle_from_trace(best_tr)))
}

/// The matrix as 9 numbers in row-major order (`r[0][0], r[0][1], …`), the layout of
/// SYMSOL's `rotation` feature and of NumPy's C order.
pub fn to_row_major(r: &Rotation3<f64>) -> [f64; 9] {
    let m = r.matrix();
    std::array::from_fn(|k| m[(k / 3, k % 3)])
}

/// [`to_row_major`] rounded to f32.
pub fn to_row_major_f32(r: &Rotation3<f64>) -> [f32; 9] {
    to_row_major(r).map(|v| v as f32)
}

/// A matrix from 9 row-major numbers.
pub fn from_row_major(m: &[f64; 9]) -> Matrix3<f64> {
    Matrix3::from_row_slice(m)
}

/// A matrix from 9 row-major f32 numbers.
pub fn from_row_major_f32(m: &[f32; 9]) -> Matrix3<f64> {
    Matrix3::from_fn(|i, j| f64::from(m[3 * i + j]))
}

/// Why a matrix is not a rotation.
#[derive(Debug, Clone, PartialEq)]
pub enum NotARotation {
    /// Some entry is NaN or infinite.
    NotFinite,
    /// `MᵀM` differs from the identity by more than the tolerance (largest entry given).
    NotOrthogonal {
        /// Largest absolute entry of `MᵀM − I`.
        error: f64,
        /// The tolerance that was exceeded.
        tolerance: f64,
    },
    /// Orthogonal but with determinant −1: a reflection, not a rotation.
    Reflection {
        /// The determinant.
        det: f64,
    },
}

impl fmt::Display for NotARotation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            NotARotation::NotFinite => write!(f, "matrix has NaN or infinite entries"),
            NotARotation::NotOrthogonal { error, tolerance } => write!(
                f,
                "matrix is not orthogonal: largest entry of MᵀM − I is {error:.3e} (tolerance {tolerance:.1e})"
            ),
            NotARotation::Reflection { det } => {
                write!(f, "matrix has determinant {det:.6} (a reflection, not a rotation)")
            }
        }
    }
}

impl std::error::Error for NotARotation {}

/// Checks that `m` is a rotation within `tol` and returns it re-orthonormalised.
///
/// The returned rotation is [`project_to_so3`] of `m`, so downstream code always sees
/// an exact rotation even when the input was stored in f32.
pub fn check_rotation(m: &Matrix3<f64>, tol: f64) -> Result<Rotation3<f64>, NotARotation> {
    validate_rotation(m, tol)?;
    Ok(project_to_so3(m))
}

/// The test of [`check_rotation`] without its projection: for callers that take the matrix
/// as given (an SVD per matrix would cost more than the work on a million of them).
pub fn validate_rotation(m: &Matrix3<f64>, tol: f64) -> Result<(), NotARotation> {
    if m.iter().any(|v| !v.is_finite()) {
        return Err(NotARotation::NotFinite);
    }
    let err = (m.transpose() * m - Matrix3::identity()).abs().max();
    if err > tol {
        return Err(NotARotation::NotOrthogonal { error: err, tolerance: tol });
    }
    let det = m.determinant();
    if (det - 1.0).abs() > tol {
        return Err(NotARotation::Reflection { det });
    }
    Ok(())
}

/// The rotation nearest to `m` in the Frobenius norm (`U diag(1,1,det(UVᵀ)) Vᵀ` from the SVD).
///
/// The sign fix makes the result a proper rotation even for a reflection or a
/// degenerate input.
pub fn project_to_so3(m: &Matrix3<f64>) -> Rotation3<f64> {
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u.expect("u requested"), svd.v_t.expect("v_t requested"));
    let d = (u * v_t).determinant().signum();
    let fix = Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, 1.0, if d == 0.0 { 1.0 } else { d }));
    Rotation3::from_matrix_unchecked(u * fix * v_t)
}

/// A rotation as a unit quaternion in `[w, x, y, z]` order (scalar first, as
/// tensorflow-graphics' `[x, y, z, w]` reordered), with `w ≥ 0`.
pub fn to_quaternion_wxyz(r: &Rotation3<f64>) -> [f64; 4] {
    let q = UnitQuaternion::from_rotation_matrix(r);
    let c = q.into_inner().coords; // nalgebra stores [x, y, z, w]
    let s = if c.w < 0.0 { -1.0 } else { 1.0 };
    [s * c.w, s * c.x, s * c.y, s * c.z]
}

/// The rotation of a quaternion `[w, x, y, z]`; it need not be normalised
/// (it is normalised here), but must not be zero.
pub fn from_quaternion_wxyz(q: [f64; 4]) -> Rotation3<f64> {
    let uq = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
    uq.to_rotation_matrix()
}

/// The rotation as an axis-angle vector (axis × angle, radians, angle in `[0, π]`).
pub fn to_axis_angle(r: &Rotation3<f64>) -> nalgebra::Vector3<f64> {
    r.scaled_axis()
}

/// The rotation by `|v|` radians about `v/|v|` (right-hand rule).
pub fn from_axis_angle(v: &nalgebra::Vector3<f64>) -> Rotation3<f64> {
    Rotation3::from_scaled_axis(*v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distance_is_rotation_angle() {
        let a = Rotation3::from_euler_angles(0.1, 0.2, 0.3);
        let b = a * Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), 0.7);
        assert!((geodesic_distance(&a, &b) - 0.7).abs() < 1e-12);
        assert!((geodesic_error_deg(&a, &b) - 0.7f64.to_degrees()).abs() < 1e-9);
    }
}
