//! NumPy arrays in and out: float arrays of either precision, stacks of rotation matrices,
//! and results that keep the caller's precision.

use std::borrow::Cow;

use numpy::{PyArray1, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use rayon::prelude::*;
use so3_grid::{Matrix3, Rotation3};

/// The floating-point precision of an input, which results keep.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    /// `numpy.float64`.
    F64,
    /// `numpy.float32`.
    F32,
}

impl Dtype {
    /// `None`, `"float64"`, `"float32"`, `numpy.float32`, `numpy.dtype("f4")`, …
    pub fn parse(dtype: Option<&Bound<'_, PyAny>>) -> PyResult<Dtype> {
        let Some(dtype) = dtype else { return Ok(Dtype::F64) };
        if dtype.is_none() {
            return Ok(Dtype::F64);
        }
        let np = dtype.py().import("numpy")?;
        let name: String = np
            .getattr("dtype")?
            .call1((dtype,))
            .and_then(|d| d.getattr("name"))
            .and_then(|n| n.extract())
            .map_err(|_| PyValueError::new_err(format!("dtype {dtype}: expected float64 or float32")))?;
        match name.as_str() {
            "float64" => Ok(Dtype::F64),
            "float32" => Ok(Dtype::F32),
            other => Err(PyValueError::new_err(format!("dtype {other}: expected float64 or float32"))),
        }
    }

    /// The precision of the result of an operation on two inputs.
    pub fn join(self, other: Dtype) -> Dtype {
        if self == Dtype::F32 && other == Dtype::F32 {
            Dtype::F32
        } else {
            Dtype::F64
        }
    }
}

/// A float array as given: float64 and float32 arrays are borrowed, anything else (lists,
/// integers) goes through `numpy.asarray(x, dtype=float64)`.
pub enum FloatArray<'py> {
    /// A float64 array.
    F64(PyReadonlyArrayDyn<'py, f64>),
    /// A float32 array.
    F32(PyReadonlyArrayDyn<'py, f32>),
}

impl<'py> FloatArray<'py> {
    /// Reads `obj`; `what` names the argument in errors.
    pub fn extract(obj: &Bound<'py, PyAny>, what: &str) -> PyResult<FloatArray<'py>> {
        let borrow_error = |e: numpy::BorrowError| PyValueError::new_err(format!("{what}: {e}"));
        if let Ok(a) = obj.cast::<PyArrayDyn<f64>>() {
            return Ok(FloatArray::F64(a.try_readonly().map_err(borrow_error)?));
        }
        if let Ok(a) = obj.cast::<PyArrayDyn<f32>>() {
            return Ok(FloatArray::F32(a.try_readonly().map_err(borrow_error)?));
        }
        let np = obj.py().import("numpy")?;
        let converted = np
            .call_method1("asarray", (obj, "float64"))
            .map_err(|e| PyValueError::new_err(format!("{what}: not an array of numbers ({e})")))?;
        let a = converted.cast_into::<PyArrayDyn<f64>>().map_err(|e| PyValueError::new_err(format!("{what}: {e}")))?;
        Ok(FloatArray::F64(a.try_readonly().map_err(borrow_error)?))
    }

    /// The array's shape.
    pub fn shape(&self) -> Vec<usize> {
        match self {
            FloatArray::F64(a) => a.shape().to_vec(),
            FloatArray::F32(a) => a.shape().to_vec(),
        }
    }

    /// The array's precision.
    pub fn dtype(&self) -> Dtype {
        match self {
            FloatArray::F64(_) => Dtype::F64,
            FloatArray::F32(_) => Dtype::F32,
        }
    }

    /// The values in C order as float64: borrowed from a C-contiguous float64 array.
    pub fn to_f64(&self) -> Cow<'_, [f64]> {
        match self {
            FloatArray::F64(a) => match a.as_slice() {
                Ok(s) => Cow::Borrowed(s),
                Err(_) => Cow::Owned(a.as_array().iter().copied().collect()),
            },
            FloatArray::F32(a) => Cow::Owned(a.as_array().iter().map(|&v| f64::from(v)).collect()),
        }
    }

    /// The values in C order as float32 (the precision the models and embeddings use).
    pub fn to_f32(&self) -> Cow<'_, [f32]> {
        match self {
            FloatArray::F32(a) => match a.as_slice() {
                Ok(s) => Cow::Borrowed(s),
                Err(_) => Cow::Owned(a.as_array().iter().copied().collect()),
            },
            FloatArray::F64(a) => Cow::Owned(a.as_array().iter().map(|&v| v as f32).collect()),
        }
    }
}

/// How far from a rotation a matrix may be: float32 storage rounds at about 1e-7 per entry,
/// and quaternions converted in float32 lose a little more.
fn tolerance(dtype: Dtype) -> f64 {
    match dtype {
        Dtype::F64 => 1e-5,
        Dtype::F32 => 1e-3,
    }
}

/// A stack `[..., 3, 3]` of rotation matrices, checked to be rotations.
pub struct Rotations<'a> {
    /// The shape before the trailing `3, 3`.
    pub lead: Vec<usize>,
    /// The input's precision.
    pub dtype: Dtype,
    data: Cow<'a, [f64]>,
}

impl<'a> Rotations<'a> {
    /// Reads and checks `array` (`what` names it in errors): every matrix must be orthogonal
    /// with determinant +1 within 1e-5 (float64) or 1e-3 (float32).
    pub fn new(array: &'a FloatArray<'_>, what: &str) -> PyResult<Rotations<'a>> {
        let shape = array.shape();
        if shape.len() < 2 || shape[shape.len() - 2..] != [3, 3] {
            return Err(PyValueError::new_err(format!(
                "{what}: expected rotation matrices of shape [..., 3, 3], got shape {shape:?}"
            )));
        }
        let r = Rotations { lead: shape[..shape.len() - 2].to_vec(), dtype: array.dtype(), data: array.to_f64() };
        let tol = tolerance(r.dtype);
        let bad = r.data.par_chunks_exact(9).enumerate().find_map_first(|(i, m)| {
            so3_grid::validate_rotation(&Matrix3::from_row_slice(m), tol).err().map(|e| (i, e))
        });
        if let Some((i, e)) = bad {
            return Err(PyValueError::new_err(format!("{what}: matrix {i} (of {}) is not a rotation: {e}", r.len())));
        }
        Ok(r)
    }

    /// Number of matrices.
    pub fn len(&self) -> usize {
        self.data.len() / 9
    }

    /// True when there are none.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Matrix `i`, row-major.
    pub fn row_major(&self, i: usize) -> &[f64] {
        &self.data[9 * i..9 * i + 9]
    }

    /// Matrix `i` as a rotation (taken as given, not re-orthonormalised).
    pub fn get(&self, i: usize) -> Rotation3<f64> {
        Rotation3::from_matrix_unchecked(Matrix3::from_row_slice(self.row_major(i)))
    }

    /// All of them, in order.
    pub fn to_vec(&self) -> Vec<Rotation3<f64>> {
        (0..self.len()).into_par_iter().map(|i| self.get(i)).collect()
    }
}

/// `values` (C order) as an array of `shape` in the precision `dtype`, without a copy for
/// float64.
pub fn float_output<'py>(
    py: Python<'py>,
    values: Vec<f64>,
    shape: &[usize],
    dtype: Dtype,
) -> PyResult<Bound<'py, PyAny>> {
    match dtype {
        Dtype::F64 => Ok(PyArray1::from_vec(py, values).reshape(shape.to_vec())?.into_any()),
        Dtype::F32 => {
            let v: Vec<f32> = values.into_iter().map(|v| v as f32).collect();
            Ok(PyArray1::from_vec(py, v).reshape(shape.to_vec())?.into_any())
        }
    }
}

/// A float32 result of `shape`, without a copy.
pub fn f32_output<'py>(py: Python<'py>, values: Vec<f32>, shape: &[usize]) -> PyResult<Bound<'py, PyAny>> {
    Ok(PyArray1::from_vec(py, values).reshape(shape.to_vec())?.into_any())
}

/// An int64 result of `shape`, without a copy.
pub fn index_output<'py>(py: Python<'py>, values: Vec<i64>, shape: &[usize]) -> PyResult<Bound<'py, PyAny>> {
    Ok(PyArray1::from_vec(py, values).reshape(shape.to_vec())?.into_any())
}

/// `shape` with `tail` appended.
pub fn with_tail(lead: &[usize], tail: &[usize]) -> Vec<usize> {
    lead.iter().chain(tail).copied().collect()
}
