//! `hyperpose.Model`: a trained run over images given as arrays or files.

use std::path::{Path, PathBuf};

use hyperpose_metrics::DensityModel;
use hyperpose_model::predict::Predictor;
use hyperpose_model::turned_views::TurnedViewsDensity;
use hyperpose_model::ModelError;
use numpy::{PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::{PyFileNotFoundError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyString, PyTuple};
use so3_grid::Rotation3;

use crate::arrays::{f32_output, float_output, with_tail, Dtype, FloatArray, Rotations};
use crate::rotations::cached_grid;

/// Images as given: one or a batch.
struct Images {
    images: Vec<image::RgbImage>,
    /// Where each came from, for messages.
    names: Vec<String>,
    single: bool,
}

fn is_path(obj: &Bound<'_, PyAny>) -> bool {
    obj.is_instance_of::<PyString>() || obj.hasattr("__fspath__").unwrap_or(false)
}

fn load_file(obj: &Bound<'_, PyAny>) -> PyResult<(image::RgbImage, String)> {
    let path: PathBuf = obj.extract()?;
    if !path.is_file() {
        return Err(PyFileNotFoundError::new_err(format!("image {}: no such file", path.display())));
    }
    let img = hyperpose_data::pascal3d::load_image(&path).map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok((img, path.display().to_string()))
}

/// `[H, W, 3]` uint8 as an image (copied into the image's own buffer).
fn from_array(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<image::RgbImage>> {
    let Ok(a) = obj.cast::<PyArrayDyn<u8>>() else {
        let dtype = obj.getattr("dtype").map(|d| d.to_string()).unwrap_or_else(|_| obj.get_type().to_string());
        return Err(PyValueError::new_err(format!(
            "{what}: expected uint8 RGB images [H, W, 3] or [B, H, W, 3] or file paths, got {dtype}"
        )));
    };
    let shape = a.shape().to_vec();
    let (b, h, w) = match shape[..] {
        [h, w, 3] => (1, h, w),
        [b, h, w, 3] => (b, h, w),
        _ => {
            return Err(PyValueError::new_err(format!(
                "{what}: expected uint8 RGB images [H, W, 3] or [B, H, W, 3], got shape {shape:?}"
            )))
        }
    };
    if h == 0 || w == 0 {
        return Err(PyValueError::new_err(format!("{what}: images are empty ({w}×{h})")));
    }
    let r = a.try_readonly().map_err(|e| PyValueError::new_err(format!("{what}: {e}")))?;
    let pixels: Vec<u8> = match r.as_slice() {
        Ok(s) => s.to_vec(),
        Err(_) => r.as_array().iter().copied().collect(),
    };
    let size = h * w * 3;
    Ok(pixels
        .chunks_exact(size)
        .take(b)
        .map(|p| image::RgbImage::from_raw(w as u32, h as u32, p.to_vec()).expect("the buffer holds H·W·3 bytes"))
        .collect())
}

fn images(obj: &Bound<'_, PyAny>) -> PyResult<Images> {
    if is_path(obj) {
        let (img, name) = load_file(obj)?;
        return Ok(Images { images: vec![img], names: vec![name], single: true });
    }
    if obj.is_instance_of::<PyList>() || obj.is_instance_of::<PyTuple>() {
        let mut out = Images { images: Vec::new(), names: Vec::new(), single: false };
        for (i, item) in obj.try_iter()?.enumerate() {
            let item = item?;
            if is_path(&item) {
                let (img, name) = load_file(&item)?;
                out.images.push(img);
                out.names.push(name);
            } else {
                let mut imgs = from_array(&item, &format!("images[{i}]"))?;
                if imgs.len() != 1 {
                    return Err(PyValueError::new_err(format!("images[{i}]: a list holds single images [H, W, 3]")));
                }
                out.images.push(imgs.remove(0));
                out.names.push(format!("images[{i}]"));
            }
        }
        if out.images.is_empty() {
            return Err(PyValueError::new_err("images: the list is empty"));
        }
        return Ok(out);
    }
    let single = obj.getattr("ndim").and_then(|n| n.extract::<usize>()).map(|n| n == 3).unwrap_or(false);
    let imgs = from_array(obj, "images")?;
    let names = (0..imgs.len()).map(|i| format!("images[{i}]")).collect();
    Ok(Images { images: imgs, names, single })
}

/// `None`, one box `[x0, y0, x1, y1]` for every image, or one per image `[B, 4]`.
fn boxes(obj: Option<&Bound<'_, PyAny>>, imgs: &Images) -> PyResult<Vec<Option<[f64; 4]>>> {
    let n = imgs.images.len();
    let Some(obj) = obj.filter(|o| !o.is_none()) else { return Ok(vec![None; n]) };
    let array = FloatArray::extract(obj, "bbox")?;
    let v = array.to_f64();
    let shape = array.shape();
    let per: Vec<[f64; 4]> = match shape[..] {
        [4] => vec![[v[0], v[1], v[2], v[3]]; n],
        [b, 4] if b == n => v.chunks_exact(4).map(|c| [c[0], c[1], c[2], c[3]]).collect(),
        _ => {
            return Err(PyValueError::new_err(format!(
                "bbox: expected [4] or [{n}, 4] (x0, y0, x1, y1 in pixels), got {shape:?}"
            )))
        }
    };
    per.into_iter()
        .zip(imgs.images.iter().zip(&imgs.names))
        .map(|(b, (img, name))| {
            hyperpose_data::objects::check_bbox(b, img.width(), img.height())
                .map_err(|e| PyValueError::new_err(format!("bbox for {name}: {e}")))?;
            Ok(Some(b))
        })
        .collect()
}

/// A trained HyperPose run (the folder `hyperpose train --out` writes), ready to turn images
/// into log densities over SO(3).
///
/// Images are uint8 RGB arrays `[H, W, 3]` or `[B, H, W, 3]`, file paths, or lists of
/// either; each is preprocessed exactly as training did (the whole image resized, or with
/// `bbox` the box enlarged by 1.1667, cropped and resized). A single image gives one row,
/// a batch `[B, ...]`. The GIL is released while the model runs.
#[pyclass(module = "hyperpose", name = "Model", frozen)]
pub struct Model {
    predictor: Predictor,
    run_dir: PathBuf,
    device: String,
}

impl Model {
    /// The turns of `n` views for this run ([`hyperpose_model::turned_views::view_angles`]).
    fn view_angles(&self, n: usize) -> PyResult<Vec<f64>> {
        hyperpose_model::turned_views::view_angles(self.predictor.config(), n)
            .map_err(|e| PyValueError::new_err(format!("turned_views={n}: {e}")))
    }

    fn prepared(&self, imgs: &Images, bbox: &[Option<[f64; 4]>]) -> Vec<image::RgbImage> {
        imgs.images.iter().zip(bbox).map(|(img, b)| self.predictor.preprocess(img, *b)).collect()
    }

    /// `f` on each image of `images`, cropped to `bbox` as training crops, without holding the
    /// GIL; an error names its image. Also says whether one image (not a batch) was given.
    fn each_image<T: Send>(
        &self,
        py: Python<'_>,
        images: &Bound<'_, PyAny>,
        bbox: Option<&Bound<'_, PyAny>>,
        f: impl Fn(&image::RgbImage) -> hyperpose_model::Result<T> + Sync,
    ) -> PyResult<(Vec<T>, bool)> {
        let imgs = self::images(images)?;
        let b = boxes(bbox, &imgs)?;
        let crops = self.prepared(&imgs, &b);
        let out = py
            .detach(|| {
                crops
                    .iter()
                    .zip(&imgs.names)
                    .map(|(c, name)| f(c).map_err(|e| format!("{name}: {e}")))
                    .collect::<Result<Vec<_>, String>>()
            })
            .map_err(PyValueError::new_err)?;
        Ok((out, imgs.single))
    }
}

fn rows_output<'py>(py: Python<'py>, mut rows: Vec<Vec<f32>>, single: bool) -> PyResult<Bound<'py, PyAny>> {
    let (b, n) = (rows.len(), rows.first().map_or(0, Vec::len));
    let shape = if single { vec![n] } else { vec![b, n] };
    // One row is handed over as it is; a batch is joined once.
    let values = if b == 1 { rows.pop().unwrap_or_default() } else { rows.concat() };
    f32_output(py, values, &shape)
}

#[pymethods]
impl Model {
    /// Loads the run folder `run_dir` onto `device` ("cpu", or "cuda" in a build with CUDA).
    /// Raises FileNotFoundError when the folder or its state.json / weights.safetensors is
    /// missing, ValueError when they do not make a model.
    #[staticmethod]
    #[pyo3(signature = (run_dir, device = "cpu"))]
    fn load(py: Python<'_>, run_dir: PathBuf, device: &str) -> PyResult<Model> {
        let dev = hyperpose_model::device::device_for(device).map_err(|e| PyValueError::new_err(e.to_string()))?;
        let predictor = py.detach(|| Predictor::load(&run_dir, &dev)).map_err(|e| match e {
            ModelError::NotFound { .. } => PyFileNotFoundError::new_err(e.to_string()),
            e => PyValueError::new_err(format!("cannot load the run {}: {e}", run_dir.display())),
        })?;
        Ok(Model { predictor, run_dir, device: device.to_string() })
    }

    /// The side in pixels of the square images the model takes.
    #[getter]
    fn image_size(&self) -> usize {
        self.predictor.image_size()
    }

    /// The run folder.
    #[getter]
    fn run_dir(&self) -> &Path {
        &self.run_dir
    }

    /// The run's training configuration, as a dict (the run's config.toml and state.json).
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let text = serde_json::to_string(self.predictor.config()).map_err(|e| PyValueError::new_err(e.to_string()))?;
        py.import("json")?.call_method1("loads", (text,))
    }

    /// Log densities (volume π²) over the grid of `level`, float32: `[N]` for one image,
    /// `[B, N]` for a batch, in grid index order (`hyperpose.grid(level)`), the same values as
    /// `hyperpose predict --density-out`. With `turned_views=N` (N > 1) each image's density is
    /// the average over N views of it turned about the camera axis within the turns the run was
    /// trained with, as `hyperpose predict --turned-views N` (each view costs 4-5 plain ones).
    #[pyo3(signature = (images, level = 5, bbox = None, turned_views = 1))]
    fn predict<'py>(
        &self,
        py: Python<'py>,
        images: &Bound<'py, PyAny>,
        level: u32,
        bbox: Option<&Bound<'py, PyAny>>,
        turned_views: usize,
    ) -> PyResult<Bound<'py, PyAny>> {
        let grid = cached_grid(level)?;
        let angles = self.view_angles(turned_views)?;
        let (rows, single) = self.each_image(py, images, bbox, |c| {
            if turned_views == 1 {
                self.predictor.log_density(c, grid)
            } else {
                Ok(TurnedViewsDensity::prepare(&self.predictor, c, &angles, grid)?.grid_log_density().to_vec())
            }
        })?;
        rows_output(py, rows, single)
    }

    /// Log densities at any `rotations` (`[M, 3, 3]`, the same for every image), normalised
    /// over the grid of `level` so that at grid points they equal `predict`'s: `[M]` for one
    /// image, `[B, M]` for a batch; `turned_views` as in `predict`.
    #[pyo3(signature = (images, rotations, level = 5, bbox = None, turned_views = 1))]
    fn log_density<'py>(
        &self,
        py: Python<'py>,
        images: &Bound<'py, PyAny>,
        rotations: &Bound<'py, PyAny>,
        level: u32,
        bbox: Option<&Bound<'py, PyAny>>,
        turned_views: usize,
    ) -> PyResult<Bound<'py, PyAny>> {
        let angles = self.view_angles(turned_views)?;
        let grid = cached_grid(level)?;
        let array = FloatArray::extract(rotations, "rotations")?;
        let r = Rotations::new(&array, "rotations")?;
        if r.lead.len() != 1 {
            return Err(PyValueError::new_err(format!("rotations: expected [M, 3, 3], got {:?}", array.shape())));
        }
        let rs: Vec<Rotation3<f64>> = r.to_vec();
        let rows: Vec<[f32; 9]> = rs.iter().map(so3_grid::to_row_major_f32).collect();
        let (rows, single) = self.each_image(py, images, bbox, |c| {
            if turned_views == 1 {
                self.predictor.log_density_at(c, &rs, grid)
            } else {
                let views = TurnedViewsDensity::prepare(&self.predictor, c, &angles, grid)?;
                TurnedViewsDensity(self.predictor.model()).logits(&views, &rows)
            }
        })?;
        rows_output(py, rows, single)
    }

    /// The `k` most probable grid cells of `level` that are more than `min_separation_deg`
    /// apart (greedy non-maximum suppression, as `hyperpose predict`'s top modes): for each
    /// image a dict with `rotations` `[k, 3, 3]`, `log_density` `[k]`, `probability` `[k]`
    /// (the cell's mass) and `index` `[k]` (grid indices). One dict for one image, a list for a
    /// batch.
    ///
    /// With `fast=True` the modes come from the coarse-to-fine density down to `level` (3 to
    /// 7: the level-2 grid, then only the children of the 256 most probable cells of each
    /// level, as `hyperpose predict --fast-level`); `index` is then on the grid of the mode's
    /// cell's level.
    #[pyo3(signature = (images, k = 5, level = 4, min_separation_deg = 30.0, bbox = None, fast = false))]
    #[allow(clippy::too_many_arguments)]
    fn modes<'py>(
        &self,
        py: Python<'py>,
        images: &Bound<'py, PyAny>,
        k: usize,
        level: u32,
        min_separation_deg: f64,
        bbox: Option<&Bound<'py, PyAny>>,
        fast: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        if !(min_separation_deg.is_finite() && min_separation_deg >= 0.0) {
            return Err(PyValueError::new_err(format!(
                "min_separation_deg must be a non-negative angle, got {min_separation_deg}"
            )));
        }
        let grid = if fast { None } else { Some(cached_grid(level)?) };
        let c2f = hyperpose_metrics::CoarseToFine { level, ..hyperpose_metrics::CoarseToFine::default() };
        let (found, single) = self.each_image(py, images, bbox, |c| match grid {
            Some(grid) => self.predictor.modes(c, grid, k, min_separation_deg),
            None => self.predictor.coarse_to_fine(c, &c2f).and_then(|d| {
                d.top_modes(k, min_separation_deg.to_radians())
                    .map_err(|e| hyperpose_model::ModelError::Invalid(e.to_string()))
            }),
        })?;
        let dicts = found
            .into_iter()
            .map(|modes| {
                let d = PyDict::new(py);
                let n = modes.len();
                let rot: Vec<f64> = modes.iter().flat_map(|m| so3_grid::to_row_major(&m.rotation)).collect();
                d.set_item("rotations", float_output(py, rot, &with_tail(&[n], &[3, 3]), Dtype::F64)?)?;
                d.set_item(
                    "log_density",
                    float_output(py, modes.iter().map(|m| m.log_density).collect(), &[n], Dtype::F64)?,
                )?;
                d.set_item(
                    "probability",
                    float_output(py, modes.iter().map(|m| m.probability).collect(), &[n], Dtype::F64)?,
                )?;
                let idx: Vec<i64> = modes.iter().map(|m| m.index as i64).collect();
                d.set_item("index", crate::arrays::index_output(py, idx, &[n])?)?;
                Ok(d.into_any())
            })
            .collect::<PyResult<Vec<_>>>()?;
        if single {
            Ok(dicts.into_iter().next().expect("one image"))
        } else {
            Ok(PyList::new(py, dicts)?.into_any())
        }
    }

    /// `n` rotations drawn from each image's density over the grid of `level` (a cell by its
    /// mass, then a uniform rotation inside it: continuous, not grid points), reproducibly from
    /// `seed`, as `hyperpose predict --samples`: `[n, 3, 3]` float64 for one image,
    /// `[B, n, 3, 3]` for a batch. With `fast=True` from the coarse-to-fine density down to
    /// `level` (3 to 7) instead of the whole grid.
    #[pyo3(signature = (images, n, seed = 0, level = 5, bbox = None, fast = false))]
    #[allow(clippy::too_many_arguments)]
    fn sample<'py>(
        &self,
        py: Python<'py>,
        images: &Bound<'py, PyAny>,
        n: usize,
        seed: u64,
        level: u32,
        bbox: Option<&Bound<'py, PyAny>>,
        fast: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let grid = if fast { None } else { Some(cached_grid(level)?) };
        let c2f = hyperpose_metrics::CoarseToFine { level, ..hyperpose_metrics::CoarseToFine::default() };
        let (drawn, single) = self.each_image(py, images, bbox, |c| match grid {
            Some(grid) => self.predictor.sample(c, grid, n, seed),
            None => self.predictor.coarse_to_fine(c, &c2f).map(|d| {
                let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(seed);
                d.sample(n, &mut rng)
            }),
        })?;
        let b = drawn.len();
        let values: Vec<f64> = drawn.iter().flatten().flat_map(so3_grid::to_row_major).collect();
        let lead: Vec<usize> = if single { vec![n] } else { vec![b, n] };
        float_output(py, values, &with_tail(&lead, &[3, 3]), Dtype::F64)
    }

    fn __repr__(&self) -> String {
        format!(
            "hyperpose.Model({:?}, device={:?}, image_size={})",
            self.run_dir.display().to_string(),
            self.device,
            self.predictor.image_size()
        )
    }
}

/// Adds the class to `m`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Model>()
}
