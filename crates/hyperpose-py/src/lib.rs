//! The `hyperpose` Python package: the SO(3) grid, geodesics, rotation conversions, Fourier
//! embeddings, the SYMSOL metrics and trained HyperPose runs, over NumPy arrays.
//!
//! This crate is the compiled module `hyperpose._hyperpose`; `python/hyperpose` re-exports it
//! with type stubs. Build and install it with `pip install ./crates/hyperpose-py` (maturin is
//! the build backend). Every function here is a thin layer over the workspace's libraries
//! (`so3-grid`, `so3-fourier`, `hyperpose-metrics`, `hyperpose-model`), so Python and the
//! `hyperpose` command compute the same numbers; the GIL is released while they run.
//!
//! From Python:
//!
//! ```python
//! import hyperpose
//! g = hyperpose.grid(2)                  # [4608, 3, 3] float64
//! i = hyperpose.nearest(g[17:18], 2)     # array([17])
//! ```
//!
//! From Rust (an embedded interpreter, as a test of the module itself):
//!
//! ```
//! use pyo3::prelude::*;
//! Python::initialize();
//! Python::attach(|py| -> PyResult<()> {
//!     let m = pyo3::types::PyModule::new(py, "hyperpose")?;
//!     _hyperpose::register(&m)?;
//!     let n: usize = m.getattr("grid_size")?.call1((2,))?.extract()?;
//!     assert_eq!(n, 4608);
//!     assert!(m.getattr("grid_size")?.call1((9,)).is_err(), "level 9 is refused");
//!     Ok(())
//! })
//! .unwrap();
//! ```

mod arrays;
mod mesh;
mod metrics;
mod model;
mod rotations;

use pyo3::prelude::*;

/// Adds every function and class of the package to `m`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    rotations::register(m)?;
    metrics::register(m)?;
    mesh::register(m)?;
    model::register(m)?;
    Ok(())
}

/// The extension module.
#[pymodule]
fn _hyperpose(m: &Bound<'_, PyModule>) -> PyResult<()> {
    register(m)
}
