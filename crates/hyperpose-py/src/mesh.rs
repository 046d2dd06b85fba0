//! A mesh's rotation symmetry group from NumPy vertices, faces and colours.

use numpy::{PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::arrays::{float_output, Dtype};

/// `numpy.ascontiguousarray(x, dtype=dtype)` as a 2-D array with `cols` columns.
fn matrix<'py, T: numpy::Element>(
    x: &Bound<'py, PyAny>,
    dtype: &str,
    cols: usize,
    what: &str,
) -> PyResult<PyReadonlyArray2<'py, T>> {
    let np = x.py().import("numpy")?;
    let a = np.call_method1("ascontiguousarray", (x, dtype))?;
    let a: PyReadonlyArray2<'py, T> =
        a.extract().map_err(|_| PyValueError::new_err(format!("{what} must be a 2-D array [N, {cols}]")))?;
    if a.shape()[1] != cols {
        return Err(PyValueError::new_err(format!("{what} has shape {:?}; expected [N, {cols}]", a.shape())));
    }
    Ok(a)
}

/// The proper rotation symmetry group of a triangle mesh, float64 `[K, 3, 3]`, identity
/// first, in the mesh's frame about its area centroid (`R @ group` are the poses equivalent to
/// `R`), as `hyperpose render --symmetry auto` finds it: `vertices` `[N, 3]`, `faces` `[M, 3]`
/// vertex indices, `colors` optional `[N, 3]` (floats in [0, 1] or integers 0–255) that can
/// break a geometric symmetry; `tolerance` is a fraction of the diameter. A continuous symmetry
/// is listed at 1° (360 rotations, 720 with the flip).
#[pyfunction]
#[pyo3(signature = (vertices, faces, colors = None, tolerance = 0.01))]
fn symmetry_of_mesh<'py>(
    py: Python<'py>,
    vertices: &Bound<'py, PyAny>,
    faces: &Bound<'py, PyAny>,
    colors: Option<&Bound<'py, PyAny>>,
    tolerance: f64,
) -> PyResult<Bound<'py, PyAny>> {
    let v = matrix::<f64>(vertices, "float64", 3, "vertices")?;
    let f = matrix::<i64>(faces, "int64", 3, "faces")?;
    let n = v.shape()[0];
    let positions: Vec<[f64; 3]> = v.as_slice()?.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let mut triangles = Vec::with_capacity(f.shape()[0]);
    for (t, c) in f.as_slice()?.chunks_exact(3).enumerate() {
        if let Some(&bad) = c.iter().find(|&&i| i < 0 || i as usize >= n) {
            return Err(PyValueError::new_err(format!("faces[{t}] uses vertex {bad}, but there are {n} vertices")));
        }
        triangles.push([c[0] as u32, c[1] as u32, c[2] as u32]);
    }
    let colors = match colors.filter(|c| !c.is_none()) {
        None => None,
        Some(c) => {
            let np = py.import("numpy")?;
            let integer: bool =
                np.call_method1("asarray", (c,))?.getattr("dtype")?.getattr("kind")?.extract::<String>()? != "f";
            let a = matrix::<f64>(c, "float64", 3, "colors")?;
            if a.shape()[0] != n {
                return Err(PyValueError::new_err(format!("colors has {} rows for {n} vertices", a.shape()[0])));
            }
            let scale = if integer { 1.0 / 255.0 } else { 1.0 };
            Some(
                a.as_slice()?
                    .chunks_exact(3)
                    .map(|c| [(c[0] * scale) as f32, (c[1] * scale) as f32, (c[2] * scale) as f32])
                    .collect(),
            )
        }
    };
    let mesh = hyperpose_mesh::Mesh { positions, triangles, colors, ..hyperpose_mesh::Mesh::default() };
    let options = hyperpose_mesh::symmetry::SymmetryOptions { tolerance, ..Default::default() };
    let found = py
        .detach(|| hyperpose_mesh::symmetry::find_symmetry(&mesh, &options))
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    let values: Vec<f64> = found.elements.iter().flat_map(so3_grid::to_row_major).collect();
    float_output(py, values, &[found.elements.len(), 3, 3], Dtype::F64)
}

/// Adds the mesh functions to `m`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(symmetry_of_mesh, m)?)
}
