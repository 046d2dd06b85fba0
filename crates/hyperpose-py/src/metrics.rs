//! The metrics of `hyperpose eval`, from log densities on a grid and annotation sets.

use hyperpose_metrics::{evaluate_image, AnnotationLikelihood, AnnotationSet, ClassMetrics, GridDensity, ImageMetrics};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};
use so3_grid::HopfGrid;

use crate::arrays::{float_output, Dtype, FloatArray, Rotations};
use crate::rotations::cached_grid;

/// Densities of one or more images on one grid.
struct Densities {
    /// One row per image.
    rows: Vec<GridDensity>,
    /// `log_density` was one image `[N]` rather than `[B, N]`.
    single: bool,
    grid: &'static HopfGrid,
}

fn densities(log_density: &Bound<'_, PyAny>) -> PyResult<Densities> {
    let array = FloatArray::extract(log_density, "log_density")?;
    let shape = array.shape();
    let (single, b, n) = match shape[..] {
        [n] => (true, 1, n),
        [b, n] => (false, b, n),
        _ => {
            return Err(PyValueError::new_err(format!(
                "log_density: expected shape [N] or [B, N] over a grid, got {shape:?}"
            )))
        }
    };
    let level = HopfGrid::level_of_size(n).ok_or_else(|| {
        PyValueError::new_err(format!(
            "log_density: {n} values per image is not the size of a grid level (72·8^level: 72, 576, 4608, …)"
        ))
    })?;
    let grid = cached_grid(level)?;
    let values = array.to_f32();
    let rows = (0..b)
        .map(|i| {
            GridDensity::from_logits(values[i * n..(i + 1) * n].to_vec())
                .map_err(|e| PyValueError::new_err(format!("log_density of image {i}: {e}")))
        })
        .collect::<PyResult<Vec<_>>>()?;
    Ok(Densities { rows, single, grid })
}

/// One annotation set from `[K, 3, 3]` or `[3, 3]`.
fn annotation_set(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<AnnotationSet> {
    let array = FloatArray::extract(obj, what)?;
    let r = Rotations::new(&array, what)?;
    if r.lead.len() > 1 {
        return Err(PyValueError::new_err(format!(
            "{what}: expected [K, 3, 3] or [3, 3] for one image, got {:?}",
            array.shape()
        )));
    }
    AnnotationSet::new(r.to_vec()).map_err(|e| PyValueError::new_err(format!("{what}: {e}")))
}

/// The annotation sets of `count` images: for one image `[K, 3, 3]` or `[3, 3]`; for a
/// batch a list of those, or one array `[B, 3, 3]` or `[B, K, 3, 3]`.
fn annotation_sets(obj: &Bound<'_, PyAny>, single: bool, count: usize) -> PyResult<Vec<AnnotationSet>> {
    if single {
        return Ok(vec![annotation_set(obj, "annotations")?]);
    }
    let sets = if obj.is_instance_of::<PyList>() || obj.is_instance_of::<PyTuple>() {
        let items: Vec<Bound<'_, PyAny>> = obj.try_iter()?.collect::<PyResult<_>>()?;
        items
            .iter()
            .enumerate()
            .map(|(i, a)| annotation_set(a, &format!("annotations[{i}]")))
            .collect::<PyResult<Vec<_>>>()?
    } else {
        let array = FloatArray::extract(obj, "annotations")?;
        let r = Rotations::new(&array, "annotations")?;
        let per = match r.lead[..] {
            [_] => 1,
            [_, k] => k,
            _ => {
                return Err(PyValueError::new_err(format!(
                    "annotations: expected a list of [K, 3, 3] arrays, or [B, 3, 3] or [B, K, 3, 3], got {:?}",
                    array.shape()
                )))
            }
        };
        let all = r.to_vec();
        all.chunks(per.max(1))
            .enumerate()
            .map(|(i, c)| {
                AnnotationSet::new(c.to_vec()).map_err(|e| PyValueError::new_err(format!("annotations[{i}]: {e}")))
            })
            .collect::<PyResult<Vec<_>>>()?
    };
    if sets.len() != count {
        return Err(PyValueError::new_err(format!(
            "annotations: {} sets for {count} images (one set per row of log_density)",
            sets.len()
        )));
    }
    Ok(sets)
}

/// The per-image metrics of every image, as `hyperpose eval --likelihood nearest-grid` computes
/// them (the estimate is the grid argmax).
fn per_image(
    py: Python<'_>,
    log_density: &Bound<'_, PyAny>,
    annotations: &Bound<'_, PyAny>,
) -> PyResult<(Vec<ImageMetrics>, bool)> {
    let d = densities(log_density)?;
    let sets = annotation_sets(annotations, d.single, d.rows.len())?;
    let metrics = py.detach(|| {
        d.rows
            .iter()
            .zip(&sets)
            .enumerate()
            .map(|(i, (density, set))| {
                let estimate = d.grid.rotation(density.argmax());
                evaluate_image(d.grid, density, set, AnnotationLikelihood::NearestGrid, &estimate)
                    .map_err(|e| format!("image {i}: {e}"))
            })
            .collect::<Result<Vec<_>, String>>()
    });
    Ok((metrics.map_err(PyValueError::new_err)?, d.single))
}

/// A per-image result: a float for one image, an array `[B]` for a batch.
fn per_image_output<'py>(py: Python<'py>, values: Vec<f64>, single: bool) -> PyResult<Bound<'py, PyAny>> {
    if single {
        Ok(values[0].into_pyobject(py)?.into_any())
    } else {
        let n = values.len();
        float_output(py, values, &[n], Dtype::F64)
    }
}

/// One per-image metric of every image ([`per_image`], [`per_image_output`]).
fn per_image_column<'py>(
    py: Python<'py>,
    log_density: &Bound<'py, PyAny>,
    annotations: &Bound<'py, PyAny>,
    metric: fn(&ImageMetrics) -> f64,
) -> PyResult<Bound<'py, PyAny>> {
    let (m, single) = per_image(py, log_density, annotations)?;
    per_image_output(py, m.iter().map(metric).collect(), single)
}

/// The log likelihood of the annotations under each density, read at each annotation's
/// nearest grid point (IPDF's reading) and averaged over the annotation set; the density's
/// volume is π² (a uniform density has log likelihood −ln π² ≈ −2.29).
///
/// `log_density`: `[N]` for one image or `[B, N]` (any logits: each row is normalised here);
/// `annotations`: `[K, 3, 3]` for one image, or a list of them, or `[B, K, 3, 3]`.
/// Returns a float for one image, `[B]` for a batch.
#[pyfunction]
fn log_likelihood<'py>(
    py: Python<'py>,
    log_density: &Bound<'py, PyAny>,
    annotations: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    per_image_column(py, log_density, annotations, |m| m.log_likelihood)
}

/// The spread in degrees: the expected distance of a rotation drawn from the density to the
/// nearest annotation (IPDF's spread). Shapes as for `log_likelihood`.
#[pyfunction]
fn spread_deg<'py>(
    py: Python<'py>,
    log_density: &Bound<'py, PyAny>,
    annotations: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    per_image_column(py, log_density, annotations, |m| m.spread_deg)
}

/// The error in degrees of each density's single estimate (the grid argmax) against the
/// nearest annotation. Shapes as for `log_likelihood`.
#[pyfunction]
fn errors_deg<'py>(
    py: Python<'py>,
    log_density: &Bound<'py, PyAny>,
    annotations: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    per_image_column(py, log_density, annotations, |m| m.error_deg)
}

/// The fraction of images whose estimate (the grid argmax) is within `deg` degrees of an
/// annotation (Acc@15 and Acc@30 for `deg` = 15, 30).
#[pyfunction]
fn acc_at(py: Python<'_>, log_density: &Bound<'_, PyAny>, annotations: &Bound<'_, PyAny>, deg: f64) -> PyResult<f64> {
    if !deg.is_finite() {
        return Err(PyValueError::new_err(format!("deg must be a finite angle in degrees, got {deg}")));
    }
    let (m, _) = per_image(py, log_density, annotations)?;
    Ok(m.iter().filter(|m| m.error_deg <= deg).count() as f64 / m.len() as f64)
}

/// The median over images of the estimate's error in degrees.
#[pyfunction]
fn median_error_deg(py: Python<'_>, log_density: &Bound<'_, PyAny>, annotations: &Bound<'_, PyAny>) -> PyResult<f64> {
    let (m, _) = per_image(py, log_density, annotations)?;
    let e: Vec<f64> = m.iter().map(|m| m.error_deg).collect();
    hyperpose_metrics::estimate::median(&e).map_err(|e| PyValueError::new_err(e.to_string()))
}

/// Every metric at once, as one class of `hyperpose eval --likelihood nearest-grid`'s report: a
/// dict with `log_likelihood`, `spread_deg`, `acc15`, `acc30`, `median_deg` and `count`, plus
/// the per-image arrays `log_likelihoods`, `spreads_deg` and `errors_deg`.
#[pyfunction]
fn evaluate<'py>(
    py: Python<'py>,
    log_density: &Bound<'py, PyAny>,
    annotations: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyDict>> {
    let (m, _) = per_image(py, log_density, annotations)?;
    let c = ClassMetrics::from_images(&m).map_err(|e| PyValueError::new_err(e.to_string()))?;
    let d = PyDict::new(py);
    d.set_item("log_likelihood", c.log_likelihood)?;
    d.set_item("spread_deg", c.spread_deg)?;
    d.set_item("acc15", c.acc15)?;
    d.set_item("acc30", c.acc30)?;
    d.set_item("median_deg", c.median_deg)?;
    d.set_item("count", c.count)?;
    let n = m.len();
    let column = |f: fn(&ImageMetrics) -> f64| float_output(py, m.iter().map(f).collect(), &[n], Dtype::F64);
    d.set_item("log_likelihoods", column(|m| m.log_likelihood)?)?;
    d.set_item("spreads_deg", column(|m| m.spread_deg)?)?;
    d.set_item("errors_deg", column(|m| m.error_deg)?)?;
    Ok(d)
}

/// Adds this module's functions to `m`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(log_likelihood, m)?)?;
    m.add_function(wrap_pyfunction!(spread_deg, m)?)?;
    m.add_function(wrap_pyfunction!(errors_deg, m)?)?;
    m.add_function(wrap_pyfunction!(acc_at, m)?)?;
    m.add_function(wrap_pyfunction!(median_error_deg, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    Ok(())
}
