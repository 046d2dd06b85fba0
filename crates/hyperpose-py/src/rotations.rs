//! The SO(3) functions: the Hopf grid, nearest grid points, geodesics, conversions, random
//! rotations, the SYMSOL symmetry groups and the rotation embeddings.

use std::sync::OnceLock;

use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use rayon::prelude::*;
use so3_fourier::{EmbeddingConfig, PositionalForm};
use so3_grid::Vector3;
use so3_grid::{EulerConvention, EulerOrder, HopfGrid, Rotation3, SymmetryGroup, MAX_LEVEL};

use crate::arrays::{f32_output, float_output, index_output, with_tail, Dtype, FloatArray, Rotations};

static GRIDS: [OnceLock<HopfGrid>; MAX_LEVEL as usize + 1] = [const { OnceLock::new() }; MAX_LEVEL as usize + 1];

/// The grid of `level`, built once per process.
pub fn cached_grid(level: u32) -> PyResult<&'static HopfGrid> {
    let Some(cell) = GRIDS.get(level as usize) else {
        return Err(PyValueError::new_err(format!("grid level {level} is out of range: use 0 to {MAX_LEVEL}")));
    };
    if let Some(g) = cell.get() {
        return Ok(g);
    }
    let g = HopfGrid::new(level).map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok(cell.get_or_init(|| g))
}

/// The rotations of the equivolumetric Hopf grid of `level` (0 to 6) as an `[N, 3, 3]`
/// array, N = 72·8^level, index for index the grid of `hyperpose grid` and of Implicit-PDF's
/// `generate_healpix_grid` (RING pixel order, tilt-major).
#[pyfunction]
#[pyo3(signature = (level, dtype = None))]
fn grid<'py>(py: Python<'py>, level: u32, dtype: Option<&Bound<'py, PyAny>>) -> PyResult<Bound<'py, PyAny>> {
    let dtype = Dtype::parse(dtype)?;
    let g = cached_grid(level)?;
    let shape = [g.len(), 3, 3];
    match dtype {
        Dtype::F64 => {
            let v = py.detach(|| {
                let mut v = vec![0f64; 9 * g.len()];
                g.write_row_major_f64(&mut v);
                v
            });
            float_output(py, v, &shape, Dtype::F64)
        }
        Dtype::F32 => {
            let v = py.detach(|| {
                let mut v = vec![0f32; 9 * g.len()];
                g.write_row_major_f32(&mut v);
                v
            });
            f32_output(py, v, &shape)
        }
    }
}

/// Number of rotations of the grid of `level`: 72·8^level (72, 576, 4608, … 2 359 296 at 5).
#[pyfunction]
fn grid_size(level: u32) -> PyResult<usize> {
    if level > MAX_LEVEL {
        return Err(PyValueError::new_err(format!("grid level {level} is out of range: use 0 to {MAX_LEVEL}")));
    }
    Ok(HopfGrid::size_of_level(level))
}

/// Index of the grid rotation of `level` nearest to each of `rotations` (`[..., 3, 3]`), as
/// int64 of shape `[...]`: IPDF's nearest-grid-point rule, exact. With
/// `return_distance=True`, also the geodesic distances in radians (float64).
#[pyfunction]
#[pyo3(signature = (rotations, level, return_distance = false))]
fn nearest<'py>(
    py: Python<'py>,
    rotations: &Bound<'py, PyAny>,
    level: u32,
    return_distance: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let array = FloatArray::extract(rotations, "rotations")?;
    let r = Rotations::new(&array, "rotations")?;
    let g = cached_grid(level)?;
    let (idx, dist): (Vec<i64>, Vec<f64>) =
        py.detach(|| (0..r.len()).into_par_iter().map(|i| g.nearest(&r.get(i))).map(|(k, d)| (k as i64, d)).unzip());
    let idx = index_output(py, idx, &r.lead)?;
    if return_distance {
        let dist = float_output(py, dist, &r.lead, Dtype::F64)?;
        Ok((idx, dist).into_pyobject(py)?.into_any())
    } else {
        Ok(idx)
    }
}

/// The angle in radians of the rotation between `a` and `b` (`[..., 3, 3]` each, of the same
/// shape, or either a single `[3, 3]`): `arccos((tr(aᵀb) − 1) / 2)`, evaluated stably.
#[pyfunction]
fn geodesic_distance<'py>(
    py: Python<'py>,
    a: &Bound<'py, PyAny>,
    b: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    let (aa, ba) = (FloatArray::extract(a, "a")?, FloatArray::extract(b, "b")?);
    let (ra, rb) = (Rotations::new(&aa, "a")?, Rotations::new(&ba, "b")?);
    let lead = if ra.lead == rb.lead || rb.lead.is_empty() {
        ra.lead.clone()
    } else if ra.lead.is_empty() {
        rb.lead.clone()
    } else {
        return Err(PyValueError::new_err(format!(
            "a and b: shapes {:?} and {:?} differ (give equal shapes, or one single [3, 3])",
            with_tail(&ra.lead, &[3, 3]),
            with_tail(&rb.lead, &[3, 3])
        )));
    };
    let n = ra.len().max(rb.len());
    let pick = |r: &Rotations, i: usize| if r.len() == 1 { r.get(0) } else { r.get(i) };
    let d: Vec<f64> = py
        .detach(|| (0..n).into_par_iter().map(|i| so3_grid::geodesic_distance(&pick(&ra, i), &pick(&rb, i))).collect());
    float_output(py, d, &lead, ra.dtype.join(rb.dtype))
}

/// For each of `rotations` (`[..., 3, 3]`), the geodesic distance in radians to the nearest
/// member of `set` (`[K, 3, 3]`, K ≥ 1), e.g. the error against a symmetric annotation set.
/// With `return_index=True`, also which member (int64).
#[pyfunction]
#[pyo3(signature = (rotations, set, return_index = false))]
fn min_geodesic_distance<'py>(
    py: Python<'py>,
    rotations: &Bound<'py, PyAny>,
    set: &Bound<'py, PyAny>,
    return_index: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let (qa, sa) = (FloatArray::extract(rotations, "rotations")?, FloatArray::extract(set, "set")?);
    let (q, s) = (Rotations::new(&qa, "rotations")?, Rotations::new(&sa, "set")?);
    if s.is_empty() {
        return Err(PyValueError::new_err("set: the set of rotations is empty"));
    }
    let set =
        hyperpose_metrics::AnnotationSet::new(s.to_vec()).map_err(|e| PyValueError::new_err(format!("set: {e}")))?;
    let (d, idx): (Vec<f64>, Vec<i64>) = py.detach(|| {
        (0..q.len())
            .into_par_iter()
            .map(|i| {
                let (k, d) = set.nearest(&q.get(i));
                (d, k as i64)
            })
            .unzip()
    });
    let d = float_output(py, d, &q.lead, q.dtype.join(s.dtype))?;
    if return_index {
        Ok((d, index_output(py, idx, &q.lead)?).into_pyobject(py)?.into_any())
    } else {
        Ok(d)
    }
}

/// Applies `f` to every matrix of `rotations` and returns `[..., width]`.
fn from_matrices<'py>(
    py: Python<'py>,
    rotations: &Bound<'py, PyAny>,
    width: usize,
    f: impl Fn(&Rotation3<f64>, &mut [f64]) + Sync,
) -> PyResult<Bound<'py, PyAny>> {
    let array = FloatArray::extract(rotations, "rotations")?;
    let r = Rotations::new(&array, "rotations")?;
    let mut out = vec![0f64; width * r.len()];
    py.detach(|| out.par_chunks_mut(width.max(1)).enumerate().for_each(|(i, o)| f(&r.get(i), o)));
    float_output(py, out, &with_tail(&r.lead, &[width]), r.dtype)
}

/// Applies `f` to every `[..., width]` vector of `values` and returns `[..., 3, 3]`.
fn to_matrices<'py>(
    py: Python<'py>,
    values: &Bound<'py, PyAny>,
    what: &str,
    width: usize,
    f: impl Fn(&[f64]) -> Result<Rotation3<f64>, String> + Sync,
) -> PyResult<Bound<'py, PyAny>> {
    let array = FloatArray::extract(values, what)?;
    let shape = array.shape();
    if shape.last() != Some(&width) {
        return Err(PyValueError::new_err(format!("{what}: expected shape [..., {width}], got {shape:?}")));
    }
    let v = array.to_f64();
    let result: Result<Vec<[f64; 9]>, (usize, String)> = py.detach(|| {
        v.par_chunks_exact(width)
            .enumerate()
            .map(|(i, c)| {
                if c.iter().any(|x| !x.is_finite()) {
                    return Err((i, "has NaN or infinite entries".to_string()));
                }
                f(c).map(|r| so3_grid::to_row_major(&r)).map_err(|e| (i, e))
            })
            .collect()
    });
    let m = result.map_err(|(i, e)| PyValueError::new_err(format!("{what}: entry {i} {e}")))?;
    float_output(py, m.into_flattened(), &with_tail(&shape[..shape.len() - 1], &[3, 3]), array.dtype())
}

/// Unit quaternions `[..., 4]` in (w, x, y, z) order with w ≥ 0.
#[pyfunction]
fn matrix_to_quaternion<'py>(py: Python<'py>, rotations: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
    from_matrices(py, rotations, 4, |r, o| o.copy_from_slice(&so3_grid::rotation::to_quaternion_wxyz(r)))
}

/// Rotation matrices `[..., 3, 3]` of quaternions `[..., 4]` in (w, x, y, z) order; they are
/// normalised here and must not be zero.
#[pyfunction]
fn quaternion_to_matrix<'py>(py: Python<'py>, quaternions: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
    to_matrices(py, quaternions, "quaternions", 4, |q| {
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if norm < 1e-12 {
            return Err("is zero, not a rotation".into());
        }
        Ok(so3_grid::rotation::from_quaternion_wxyz([q[0], q[1], q[2], q[3]]))
    })
}

/// Axis-angle vectors `[..., 3]`: the unit axis times the angle in radians, angle in [0, π].
#[pyfunction]
fn matrix_to_axis_angle<'py>(py: Python<'py>, rotations: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
    from_matrices(py, rotations, 3, |r, o| o.copy_from_slice(so3_grid::rotation::to_axis_angle(r).as_slice()))
}

/// Rotation matrices `[..., 3, 3]` of axis-angle vectors `[..., 3]` (the rotation by |v|
/// radians about v/|v|, right-handed).
#[pyfunction]
fn axis_angle_to_matrix<'py>(py: Python<'py>, vectors: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
    to_matrices(py, vectors, "vectors", 3, |v| Ok(so3_grid::rotation::from_axis_angle(&Vector3::new(v[0], v[1], v[2]))))
}

/// SciPy's reading of an order: upper case intrinsic, lower case extrinsic.
fn euler_order(order: &str) -> PyResult<(EulerOrder, EulerConvention)> {
    let convention = if order.chars().all(|c| c.is_ascii_uppercase()) {
        EulerConvention::Intrinsic
    } else if order.chars().all(|c| c.is_ascii_lowercase()) {
        EulerConvention::Extrinsic
    } else {
        return Err(PyValueError::new_err(format!(
            "order `{order}`: write it all upper case (intrinsic, e.g. \"ZYX\") or all lower case (extrinsic, \"zyx\")"
        )));
    };
    let o = EulerOrder::from_name(order).ok_or_else(|| {
        PyValueError::new_err(format!("order `{order}`: expected three of x, y, z with no axis twice in a row"))
    })?;
    Ok((o, convention))
}

/// Rotation matrices `[..., 3, 3]` of Euler angles `[..., 3]` in any of the 12 orders, read as
/// SciPy reads them: upper case `"ZYX"` intrinsic (axes of the rotated frame,
/// R = R₁(α)R₂(β)R₃(γ)), lower case `"zyx"` extrinsic (fixed axes).
#[pyfunction]
#[pyo3(signature = (angles, order, degrees = false))]
fn euler_to_matrix<'py>(
    py: Python<'py>,
    angles: &Bound<'py, PyAny>,
    order: &str,
    degrees: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let (o, c) = euler_order(order)?;
    let scale = if degrees { std::f64::consts::PI / 180.0 } else { 1.0 };
    to_matrices(py, angles, "angles", 3, |a| {
        Ok(so3_grid::euler_to_rotation(o, c, [a[0] * scale, a[1] * scale, a[2] * scale]))
    })
}

/// Euler angles `[..., 3]` in `order` (as for `euler_to_matrix`): the first and last in
/// (−π, π], the middle in [−π/2, π/2] (Tait–Bryan) or [0, π] (proper); at gimbal lock the
/// last angle is set to zero.
#[pyfunction]
#[pyo3(signature = (rotations, order, degrees = false))]
fn matrix_to_euler<'py>(
    py: Python<'py>,
    rotations: &Bound<'py, PyAny>,
    order: &str,
    degrees: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let (o, c) = euler_order(order)?;
    let scale = if degrees { 180.0 / std::f64::consts::PI } else { 1.0 };
    from_matrices(py, rotations, 3, |r, out| {
        let a = so3_grid::rotation_to_euler(r, o, c);
        out.iter_mut().zip(a).for_each(|(o, a)| *o = a * scale);
    })
}

/// `n` rotations drawn uniformly (Haar measure) from a seeded ChaCha8 generator, `[n, 3, 3]`:
/// the same seed gives the same rotations on every machine.
#[pyfunction]
#[pyo3(signature = (n, seed = 0, dtype = None))]
fn random_rotations<'py>(
    py: Python<'py>,
    n: usize,
    seed: u64,
    dtype: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let dtype = Dtype::parse(dtype)?;
    let v: Vec<f64> =
        py.detach(|| so3_grid::uniform_rotations(seed, n).iter().flat_map(so3_grid::to_row_major).collect());
    float_output(py, v, &[n, 3, 3], dtype)
}

/// The rotations `[K, 3, 3]` of a SYMSOL solid's symmetry group in IPDF's frames: `tet` (12),
/// `cube` (24), `icosa` (60), `cone` (`steps` turns about z), `cyl` (2·`steps`: the turns and
/// their flips), and the identity for the marked solids `tetX`, `cylO`, `sphereX`. The group
/// names `tetrahedral`, `octahedral`, `icosahedral` and `identity` work too. An object seen
/// at rotation R is annotated with R·S for every S of its group (`R @ group`).
#[pyfunction]
#[pyo3(signature = (name, steps = 360))]
fn symmetry_group<'py>(py: Python<'py>, name: &str, steps: usize) -> PyResult<Bound<'py, PyAny>> {
    let group = match name {
        "cone" => SymmetryGroup::Cone { steps },
        "cyl" | "cylinder" => SymmetryGroup::Cylinder { steps },
        "tetrahedral" => SymmetryGroup::Tetrahedral,
        "octahedral" => SymmetryGroup::Octahedral,
        "icosahedral" => SymmetryGroup::Icosahedral,
        "identity" => SymmetryGroup::Identity,
        other => SymmetryGroup::symsol(other).ok_or_else(|| {
            PyValueError::new_err(format!(
                "unknown symmetry `{other}`: expected tet, cube, icosa, cone, cyl, tetX, cylO, sphereX, \
                 tetrahedral, octahedral, icosahedral or identity"
            ))
        })?,
    };
    if matches!(group, SymmetryGroup::Cone { .. } | SymmetryGroup::Cylinder { .. }) && steps == 0 {
        return Err(PyValueError::new_err("steps must be at least 1"));
    }
    let elements = group.elements();
    let v: Vec<f64> = elements.iter().flat_map(so3_grid::to_row_major).collect();
    float_output(py, v, &[elements.len(), 3, 3], Dtype::F64)
}

/// The rotation embeddings of the models, float32 `[..., D]`:
/// - `"positional"`: `frequencies` frequencies m of the flattened matrix, D = 18m;
///   `form="paper"` (HyperPosePDF: π·2^(j/m), cosines then sines) or `"ipdf"` (Implicit-PDF:
///   2^k, sines then cosines); m = 0 gives the matrix itself;
/// - `"gaussian"`: random Fourier features with a seeded `features × 9` matrix of standard
///   deviation `sigma` (D = 2·features);
/// - `"wigner"`: every real Wigner-D entry of degrees 0 to `max_degree`;
/// - `"identity"`: the nine entries (D = 9).
#[pyfunction]
#[pyo3(signature = (rotations, kind = "positional", frequencies = 4, form = "paper", features = 64, sigma = 2.0, seed = 0, max_degree = 2))]
#[allow(clippy::too_many_arguments)]
fn embed<'py>(
    py: Python<'py>,
    rotations: &Bound<'py, PyAny>,
    kind: &str,
    frequencies: usize,
    form: &str,
    features: usize,
    sigma: f64,
    seed: u64,
    max_degree: usize,
) -> PyResult<Bound<'py, PyAny>> {
    let config = match kind {
        "positional" => EmbeddingConfig::Positional {
            frequencies,
            form: match form {
                "paper" => PositionalForm::Paper,
                "ipdf" => PositionalForm::Ipdf,
                other => return Err(PyValueError::new_err(format!("form `{other}`: expected paper or ipdf"))),
            },
        },
        "gaussian" => EmbeddingConfig::Gaussian { features, sigma, seed },
        "wigner" => EmbeddingConfig::WignerD { max_degree },
        "identity" => EmbeddingConfig::Identity,
        other => {
            return Err(PyValueError::new_err(format!(
                "kind `{other}`: expected positional, gaussian, wigner or identity"
            )))
        }
    };
    config.validate().map_err(|e| PyValueError::new_err(e.to_string()))?;
    let array = FloatArray::extract(rotations, "rotations")?;
    let r = Rotations::new(&array, "rotations")?;
    let m: Vec<[f32; 9]> = (0..r.len()).map(|i| std::array::from_fn(|k| r.row_major(i)[k] as f32)).collect();
    let e = config.build();
    let out = py.detach(|| e.embed(&m));
    f32_output(py, out, &with_tail(&r.lead, &[config.dim()]))
}

/// Adds this module's functions to `m`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(grid, m)?)?;
    m.add_function(wrap_pyfunction!(grid_size, m)?)?;
    m.add_function(wrap_pyfunction!(nearest, m)?)?;
    m.add_function(wrap_pyfunction!(geodesic_distance, m)?)?;
    m.add_function(wrap_pyfunction!(min_geodesic_distance, m)?)?;
    m.add_function(wrap_pyfunction!(matrix_to_quaternion, m)?)?;
    m.add_function(wrap_pyfunction!(quaternion_to_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(matrix_to_axis_angle, m)?)?;
    m.add_function(wrap_pyfunction!(axis_angle_to_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(euler_to_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(matrix_to_euler, m)?)?;
    m.add_function(wrap_pyfunction!(random_rotations, m)?)?;
    m.add_function(wrap_pyfunction!(symmetry_group, m)?)?;
    m.add_function(wrap_pyfunction!(embed, m)?)?;
    Ok(())
}
