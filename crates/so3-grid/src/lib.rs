//! # so3-grid
//!
//! The rotation-group toolkit under HyperPose, usable on its own: rotations and their
//! conversions (quaternions, axis-angle, Euler angles in all 12 orders), geodesic
//! distances, uniform random rotations, the equivolumetric HEALPix/Hopf grid of
//! Implicit-PDF ([`HopfGrid`], identical rotations and index order), the symmetry
//! groups of the SYMSOL solids and a Wigner-D reference.
//!
//! Conventions follow the pose-estimation literature (reference §1): matrices act on
//! column vectors; distances are rotation angles in radians; SO(3) has volume π².
//!
//! ```
//! use so3_grid::{HopfGrid, geodesic_error_deg, uniform_rotations};
//!
//! let grid = HopfGrid::new(2)?;                 // 4 608 rotations, IPDF's training grid
//! assert_eq!(grid.len(), 4608);
//! let r = uniform_rotations(7, 1)[0];
//! let (index, dist) = grid.nearest(&r);
//! assert!((geodesic_error_deg(&grid.rotation(index), &r) - dist.to_degrees()).abs() < 1e-9);
//! assert!(dist.to_degrees() < 15.0);            // level 2 cells are ~15° apart
//! # Ok::<(), so3_grid::GridError>(())
//! ```

#![warn(missing_docs)]

pub mod cells;
pub mod euler;
pub mod grid;
pub mod healpix;
pub mod random;
pub mod rotation;
pub mod symmetry;
pub mod wigner;

pub use cells::{cell_children, cells_at_level, hopf_coordinates, hopf_rotation, rotation_in_cell, TiltCell};
pub use euler::{euler_to_rotation, rotation_to_euler, EulerConvention, EulerOrder};
pub use grid::{GridError, HopfGrid, MAX_LEVEL};
pub use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
pub use random::{uniform_rotation, uniform_rotations};
pub use rotation::{
    check_rotation, from_row_major, from_row_major_f32, geodesic_distance, geodesic_error_deg, min_geodesic_distance,
    project_to_so3, to_row_major, to_row_major_f32, validate_rotation, NotARotation,
};
pub use symmetry::SymmetryGroup;
pub use wigner::{
    wigner_d_complex, wigner_d_real, wigner_d_real_all, wigner_d_real_all_into, wigner_total_len, WignerBufferError,
    WignerRecursion, WignerTerm,
};
