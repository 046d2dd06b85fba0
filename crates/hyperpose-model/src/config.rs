//! Model and training configuration (TOML via serde).
//!
//! Every field has a default, so a configuration file names only what it changes; unknown
//! keys are errors (a typo must not silently fall back to a default).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use hyperpose_data::augment::{InPlaneRotation, Mirror};
use serde::{Deserialize, Serialize};

pub use hyperpose_kernels::Kernels;

use crate::embedding::EmbeddingConfig;
use crate::error::{ModelError, Result};
use crate::head::HeadConfig;
use crate::resnet::BackboneKind;

/// The architecture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// The ResNet trunk.
    pub backbone: BackboneKind,
    /// Channels of the trunk's stem and first stage (torchvision's 64); the later stages have
    /// 2×, 4× and 8× as many, so the features are `8 · width` long (`32 · width` for the
    /// bottleneck ResNets). Pretrained torchvision weights need 64; a narrower trunk trains
    /// faster from scratch (a quarter of the width is about a sixteenth of the arithmetic).
    pub backbone_width: usize,
    /// Subtract the ImageNet mean and divide by its standard deviation first (what
    /// torchvision's pretrained weights expect).
    pub imagenet_normalize: bool,
    /// Standardise the pooled features with a batch norm before the head (`head.feature_norm`:
    /// running statistics only, no learnable scale or shift, which the hyper-layer's weights
    /// and biases already provide). After the trunk's last ReLU every feature is positive, so
    /// without it every generated weight is a sum of `F` positive terms and one Adam step on
    /// the hyper-layer moves it about `F` times further than a centred input would. Off by
    /// default: on SYMSOL-lite it cost 0.47 of log likelihood at 1000 iterations
    /// (docs/experiments.md, #25), and checkpoints without it stay loadable.
    pub feature_norm: bool,
    /// The head.
    pub head: HeadConfig,
    /// The query embedding.
    pub embedding: EmbeddingConfig,
    /// Which implementation runs the layers on the CPU (the results agree to float
    /// tolerance; `candle` is the reference the fused kernels are tested against).
    pub kernels: Kernels,
    /// The float type of the weights, activations and gradients in training.
    pub precision: Precision,
}

/// The float type a model trains in.
///
/// f32 is what every published number uses. f64 runs the same code — the fused kernels and
/// candle's ops alike — in double precision: rounding then stays near 1e-16, so two
/// implementations of the network can be compared over a whole training run to rounding
/// level (hyperpose-train's `tests/equivalence.rs`), which f32 cannot show. It is slower
/// (docs/performance.md, "Figures behind the kernels") and takes twice the memory.
/// Evaluation on grids (densities, metrics, plots) always runs in f32.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// Single precision (the default).
    #[default]
    F32,
    /// Double precision (reference checks).
    F64,
}

impl Precision {
    /// The candle dtype.
    pub fn dtype(self) -> candle_core::DType {
        match self {
            Precision::F32 => candle_core::DType::F32,
            Precision::F64 => candle_core::DType::F64,
        }
    }
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            backbone: BackboneKind::Resnet18,
            backbone_width: crate::resnet::TORCHVISION_WIDTH,
            imagenet_normalize: true,
            feature_norm: false,
            head: HeadConfig::default(),
            embedding: EmbeddingConfig::default(),
            kernels: Kernels::default(),
            precision: Precision::default(),
        }
    }
}

/// How training queries are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum QueryMode {
    /// `queries` uniform random rotations per image and step.
    Random,
    /// The Hopf grid whose size is nearest `queries` (log scale), randomly rotated per image.
    Grid,
    /// `queries` uniform random rotations per image and step, all but the last one to four
    /// drawn in Klein groups `{R, diag(1,−1,−1)R, diag(−1,1,−1)R, diag(−1,−1,1)R}`: each
    /// query is still uniform, the four of a group lie a half-turn apart, and with a
    /// positional or Wigner-D embedding the generated MLP's first layer is computed once per group, a
    /// quarter of its multiply-adds ([`hyperpose_kernels::klein`]). The ground truth and up to three
    /// more queries stand alone ([`crate::queries::make_klein_queries`]).
    Klein,
}

/// Everything a training run needs besides the data path.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// The architecture.
    pub model: ModelConfig,
    /// Training iterations.
    pub iterations: u64,
    /// Images per batch.
    pub batch_size: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Linear warm-up iterations before cosine decay (shortened for short runs, see
    /// [`TrainConfig::effective_warmup`]).
    pub warmup: u64,
    /// Where a re-planned schedule picks up, `(step, progress)`: from `step` on the cosine
    /// continues from `progress` (0 to 1) to the end of the run, so that changing the run's
    /// length mid-run ([`TrainConfig::replanned`], the budget planner) keeps the learning rate
    /// continuous. Absent in a run that was never re-planned.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub schedule_from: Option<(u64, f64)>,
    /// Square image size in pixels.
    pub image_size: usize,
    /// Queries per image (the last one is the ground truth).
    pub queries: usize,
    /// Random queries or a rotated grid.
    pub query_mode: QueryMode,
    /// Master seed: initialisation, data order and queries are functions of it and the step.
    pub seed: u64,
    /// Checkpoint every this many iterations (0: only at the end).
    pub checkpoint_every: u64,
    /// Log a metrics line every this many iterations.
    pub log_every: u64,
    /// Pretrained torchvision/timm ResNet weights (safetensors).
    pub backbone_weights: Option<PathBuf>,
    /// SYMSOL shape names to train on (`tet`, `cube`, `icosa`, `cone`, `cyl`, `tetX`, `cylO`, `sphereX`).
    pub shapes: Vec<String>,
    /// Data-loading worker threads.
    pub workers: usize,
    /// Shuffle buffer of the data loader (records).
    pub shuffle_buffer: usize,
    /// `cpu` or `cuda`.
    pub device: String,
    /// Dataset path (SYMSOL TFDS/raw folder or zip, or a Pascal3D+ root); `None`: synthetic
    /// SYMSOL rendered on the fly.
    pub data: Option<PathBuf>,
    /// What `data` holds: `symsol` or `pascal3d`.
    pub data_format: DataFormat,
    /// Pascal3D+ classes to train on (empty: all twelve).
    pub classes: Vec<String>,
    /// Pascal3D+: a RenderForCNN folder of synthetic images to mix in.
    pub synthetic_data: Option<PathBuf>,
    /// Pascal3D+: fraction of real images when `synthetic_data` is given (IPDF: 0.25).
    pub real_fraction: f32,
    /// Every this many iterations, log the mean log likelihood of held-out synthetic
    /// renders to `metrics.jsonl` as `eval_log_likelihood` (0: never). SYMSOL shapes only.
    pub eval_every: u64,
    /// Held-out renders per shape in that evaluation (rendered once, from a seed the
    /// training data never uses).
    pub eval_images_per_shape: usize,
    /// Grid level that normalises that evaluation's densities (3: 36 864 rotations).
    pub eval_grid_level: u32,
    /// Clip the gradient to this global L2 norm (over all trainable parameters) before the
    /// Adam update; `None` (the default, as in the paper) leaves it alone. The norm is
    /// computed every step either way: a non-finite one stops the run.
    pub grad_clip: Option<f64>,
    /// The head's parameters (`head.*`) train at `lr · head_lr_scale`, the backbone at `lr`.
    /// 1 (the default, as in the paper) trains everything alike. Why a knob: a generated
    /// weight is a sum over the F image features, so one Adam step, which moves every
    /// hyper-layer weight by about `lr`, moves a generated weight by up to `F · lr`
    /// (docs/experiments.md, #14 and #16).
    pub head_lr_scale: f64,
    /// SYMSOL shapes drawn more often than the others: each training example of a shape
    /// named here appears this many times per epoch (TOML: `[shape_repeats]` with
    /// `icosa = 2`); unnamed shapes appear once. Why a knob: in one model for five solids the
    /// icosahedron learns last. On SYMSOL I-lite at 30 000 steps, drawing it twice as often
    /// gains it 1.2–1.4 of log likelihood and the average 0.09–0.15 (the other four lose 0.1–0.3
    /// each; docs/experiments.md, #125–#128), so `configs/symsol1-lite-cpu.toml` does; at
    /// 8486 steps of an older recipe the average was level (#30–#32), and at 75 000 steps it
    /// costs 0.07 (#136). Empty (the default, as in the paper): uniform.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub shape_repeats: BTreeMap<String, u32>,
    /// The loss normalises as if this many queries had been drawn (at least `queries`):
    /// the drawn non-ground-truth queries' terms are weighted by `(loss_queries − 1) /
    /// (queries − 1)` ([`crate::Model::loss_weighted`]). Why a knob: the ground truth's own
    /// term caps IPDF's loss at a density of `queries/π²`; with few queries a sharp model's
    /// gradient fades below the density it could reach (docs/experiments.md, #40). On
    /// SYMSOL I-lite, 4096 with 1024 drawn lost 0.32 of log likelihood (#42). `None` (the
    /// default, as in the paper): `queries`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub loss_queries: Option<usize>,
    /// Of each image's drawn queries, this many are drawn near its ground truth instead of
    /// uniformly ([`crate::queries::LocalQueries`]): `R_gt·Exp(σω)`, `ω` standard normal and
    /// `σ` one of [`TrainConfig::local_scales_deg`]; in `query_mode = "klein"` they are the
    /// bases of as many Klein groups. The loss then weighs every query by the density it was
    /// drawn from (importance sampling of the normaliser), so it still estimates
    /// `−log p(R_gt)`. Why a knob: with `N` uniform queries the ground truth's own term caps
    /// the loss at a density of `N/π²` (queries about 12° apart at 1024) and nothing drives a
    /// peak narrower than that; queries near the ground truth measure the peak's own width
    /// (docs/experiments.md, #111). 0 (the default, as in the paper): all uniform.
    #[serde(skip_serializing_if = "is_zero")]
    pub local_queries: usize,
    /// The scales `σ` in degrees that [`TrainConfig::local_queries`] are drawn at, one chosen
    /// uniformly per query (the proposal is their equal mixture).
    #[serde(skip_serializing_if = "is_default_local_scales")]
    pub local_scales_deg: Vec<f64>,
    /// Turn each training image about the camera axis, its label with it
    /// ([`hyperpose_data::augment`]): `"none"`, `"quarter-turns"` (0°, 90°, 180° or 270°, no
    /// resampling), `"uniform"` (any angle, bilinear) or `"uniform:D"` (at most D degrees
    /// either way). SYMSOL data only: the label's turn
    /// assumes a camera whose axis is world z through the image centre, the renderer's frame.
    /// Why a knob: on SYMSOL I-lite the model fits its 4000 images per shape 2 nats better
    /// than the test images (docs/experiments.md, #44), and a turned image is a new view with an
    /// exact label. `"none"` (the default, as in the paper): the images as stored.
    #[serde(with = "in_plane_serde", skip_serializing_if = "is_no_turn")]
    pub in_plane_rotation: InPlaneRotation,
    /// Mirror half of the training images, their labels with them, before any in-plane turn
    /// ([`hyperpose_data::augment::Mirror`]): `"none"`, `"light"` (across the built-in
    /// renderer's light direction on screen, where the mirror image is exactly a render of the
    /// mirrored label, shading included) or `"line:D"` (across the line at D degrees from the
    /// image's x axis). SYMSOL data only: the label is mirrored with the solid's own mirror
    /// symmetry. Why a knob: each mirrored image is a new view with an exact label, which is
    /// what the in-plane turns gained by (docs/experiments.md, #44–#47), without turning the light.
    /// `"none"` (the default, as in the paper): the images as stored.
    #[serde(with = "mirror_serde", skip_serializing_if = "is_no_mirror")]
    pub mirror: Mirror,
    /// Folder and BOP data: the objects to train on: names from `objects.json` /
    /// `annotations.jsonl` (folder), or object ids such as `"5"` (BOP). Empty (the default):
    /// all of them.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub objects: Vec<String>,
    /// BOP data: the split folder to train on (`train_pbr`, `train_real`, …); `None` (the
    /// default): the first of `train_pbr`, `train_real`, `train`, `train_primesense` found.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub data_split: Option<String>,
    /// BOP data: keep object instances with at least this visible fraction (`visib_fract`).
    #[serde(skip_serializing_if = "is_default_visib")]
    pub min_visib_fract: f64,
}

/// [`TrainConfig::local_scales_deg`]'s default: from below the paper's sharpest spread
/// (0.5°–3°) to the spacing of 1024 uniform queries (about 12°).
pub const DEFAULT_LOCAL_SCALES_DEG: [f64; 3] = [1.5, 4.0, 10.0];

fn is_zero(v: &usize) -> bool {
    *v == 0
}

fn is_default_local_scales(v: &[f64]) -> bool {
    v == DEFAULT_LOCAL_SCALES_DEG
}

/// BOP's usual threshold of visibility, [`TrainConfig::min_visib_fract`]'s default.
pub const DEFAULT_MIN_VISIB_FRACT: f64 = 0.1;

fn is_default_visib(v: &f64) -> bool {
    *v == DEFAULT_MIN_VISIB_FRACT
}

fn is_no_mirror(m: &Mirror) -> bool {
    *m == Mirror::None
}

/// [`Mirror`] as its name in TOML.
mod mirror_serde {
    use hyperpose_data::augment::Mirror;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(m: &Mirror, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&m.name())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Mirror, D::Error> {
        let name = String::deserialize(d)?;
        Mirror::from_name(&name)
            .ok_or_else(|| serde::de::Error::custom(format!("unknown mirror `{name}`: expected {}", Mirror::NAMES)))
    }
}

fn is_no_turn(r: &InPlaneRotation) -> bool {
    *r == InPlaneRotation::None
}

/// [`InPlaneRotation`] as its name in TOML.
mod in_plane_serde {
    use hyperpose_data::augment::InPlaneRotation;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(r: &InPlaneRotation, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&r.name())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<InPlaneRotation, D::Error> {
        let name = String::deserialize(d)?;
        InPlaneRotation::from_name(&name).ok_or_else(|| {
            serde::de::Error::custom(format!("unknown in_plane_rotation `{name}`: expected {}", InPlaneRotation::NAMES))
        })
    }
}

/// Kind of dataset at [`TrainConfig::data`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DataFormat {
    /// SYMSOL (TFDS folder, raw folder or raw zip).
    Symsol,
    /// Pascal3D+ 1.1.
    Pascal3d,
    /// A folder of your own objects (`annotations.jsonl`, [`hyperpose_data::folder`]).
    Folder,
    /// The BOP benchmark format ([`hyperpose_data::bop`]).
    Bop,
}

impl DataFormat {
    /// The accepted names, for messages.
    pub const NAMES: &'static str = "symsol, pascal3d, folder or bop";

    /// The format named `name` (`symsol`, `pascal3d`, `folder`, `bop`).
    pub fn from_name(name: &str) -> Option<DataFormat> {
        Some(match name {
            "symsol" => DataFormat::Symsol,
            "pascal3d" => DataFormat::Pascal3d,
            "folder" => DataFormat::Folder,
            "bop" => DataFormat::Bop,
            _ => return None,
        })
    }

    /// The format's name.
    pub fn name(self) -> &'static str {
        match self {
            DataFormat::Symsol => "symsol",
            DataFormat::Pascal3d => "pascal3d",
            DataFormat::Folder => "folder",
            DataFormat::Bop => "bop",
        }
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            model: ModelConfig::default(),
            iterations: 20_000,
            batch_size: 16,
            lr: 1e-4,
            warmup: 1000,
            schedule_from: None,
            image_size: 64,
            queries: 4096,
            query_mode: QueryMode::Random,
            seed: 0,
            checkpoint_every: 1000,
            log_every: 10,
            backbone_weights: None,
            shapes: ["tet", "cube", "icosa", "cone", "cyl"].map(String::from).to_vec(),
            workers: 1,
            shuffle_buffer: 1024,
            device: "cpu".into(),
            data: None,
            data_format: DataFormat::Symsol,
            classes: Vec::new(),
            synthetic_data: None,
            real_fraction: 0.25,
            eval_every: 0,
            eval_images_per_shape: 4,
            eval_grid_level: 3,
            grad_clip: None,
            head_lr_scale: 1.0,
            shape_repeats: BTreeMap::new(),
            loss_queries: None,
            local_queries: 0,
            local_scales_deg: DEFAULT_LOCAL_SCALES_DEG.to_vec(),
            in_plane_rotation: InPlaneRotation::None,
            mirror: Mirror::None,
            objects: Vec::new(),
            data_split: None,
            min_visib_fract: DEFAULT_MIN_VISIB_FRACT,
        }
    }
}

/// Warm-up length relative to the run length below which warm-up is shortened.
const WARMUP_FRACTION: f64 = 0.05;

impl TrainConfig {
    /// Reads and validates a TOML configuration file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::io(path, e))?;
        Self::from_toml(&text, path)
    }

    /// Parses and validates TOML text; `path` names the source in errors.
    pub fn from_toml(text: &str, path: &Path) -> Result<Self> {
        let cfg: TrainConfig = toml::from_str(text)
            .map_err(|e| ModelError::Config { path: path.to_path_buf(), message: e.to_string() })?;
        cfg.validate(path)?;
        Ok(cfg)
    }

    /// The configuration as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a TrainConfig always serialises")
    }

    /// Checks ranges; `path` names the source in errors.
    pub fn validate(&self, path: &Path) -> Result<()> {
        let bad = |message: String| Err(ModelError::Config { path: path.to_path_buf(), message });
        if self.iterations == 0 {
            return bad("iterations must be at least 1".into());
        }
        if self.batch_size == 0 {
            return bad("batch_size must be at least 1".into());
        }
        if self.model.feature_norm && self.batch_size < 2 {
            // One image's batch statistics are the image itself: every feature would be 0.
            return bad("model.feature_norm needs batch_size of at least 2".into());
        }
        if self.eval_grid_level > so3_grid::MAX_LEVEL {
            return bad(format!("eval_grid_level must be 0 to {}, got {}", so3_grid::MAX_LEVEL, self.eval_grid_level));
        }
        if self.eval_every > 0 && self.eval_images_per_shape == 0 {
            return bad("eval_images_per_shape must be at least 1 when eval_every is set".into());
        }
        if self.queries < 2 {
            return bad(format!("queries must be at least 2, got {}", self.queries));
        }
        if let Some((step, progress)) = self.schedule_from {
            if !(0.0..=1.0).contains(&progress) || step > self.iterations {
                return bad(format!(
                    "schedule_from = [{step}, {progress}]: the progress must be 0 to 1 and the step at most iterations ({})",
                    self.iterations
                ));
            }
        }
        if let Some(m) = self.loss_queries {
            if self.query_mode == QueryMode::Grid {
                return bad("loss_queries applies to query_mode = \"random\" or \"klein\" only".into());
            }
            if m < self.queries {
                return bad(format!("loss_queries must be at least queries ({}), got {m}", self.queries));
            }
        }
        if self.local_queries > 0 {
            if self.query_mode == QueryMode::Grid {
                return bad("local_queries applies to query_mode = \"random\" or \"klein\" only".into());
            }
            if self.loss_queries.is_some() {
                return bad("local_queries and loss_queries both lift the loss's cap; set one of them".into());
            }
            let most = match self.query_mode {
                // The Klein groups that fit before the ground truth (`queries::klein_groups`).
                QueryMode::Klein => (self.queries - 1) / hyperpose_kernels::klein::GROUP,
                _ => self.queries - 1,
            };
            if self.local_queries > most {
                return bad(format!(
                    "local_queries must be at most {most} with {} queries in query_mode = \"{}\", got {}",
                    self.queries,
                    if self.query_mode == QueryMode::Klein { "klein" } else { "random" },
                    self.local_queries
                ));
            }
        }
        if self.local_scales_deg.is_empty()
            || self.local_scales_deg.iter().any(|s| !(s.is_finite() && *s > 0.0 && *s <= 45.0))
        {
            return bad(format!("local_scales_deg must list scales in (0°, 45°], got {:?}", self.local_scales_deg));
        }
        if self.in_plane_rotation != InPlaneRotation::None && self.data_format != DataFormat::Symsol {
            // Pascal3D+'s labels are object-to-camera in its own frame; a turn would need
            // its in-plane angle, not ours.
            return bad(format!(
                "in_plane_rotation = \"{}\" applies to SYMSOL data only",
                self.in_plane_rotation.name()
            ));
        }
        if self.mirror != Mirror::None && self.data_format != DataFormat::Symsol {
            return bad(format!(
                "mirror = \"{}\" applies to SYMSOL data only: mirroring a {} image needs each object's mirror \
                 symmetry, which the dataset does not give",
                self.mirror.name(),
                self.data_format.name()
            ));
        }
        if !self.objects.is_empty() && !matches!(self.data_format, DataFormat::Folder | DataFormat::Bop) {
            return bad("objects applies to folder and BOP data only (Pascal3D+ uses classes)".into());
        }
        if self.data_format == DataFormat::Bop {
            if let Some(o) = self.objects.iter().find(|o| o.parse::<u32>().is_err()) {
                return bad(format!("objects: BOP objects are ids such as \"5\", got \"{o}\""));
            }
        }
        if !(0.0..=1.0).contains(&self.min_visib_fract) {
            return bad(format!("min_visib_fract must be in [0, 1], got {}", self.min_visib_fract));
        }
        if self.image_size < 32 {
            return bad(format!("image_size must be at least 32 pixels, got {}", self.image_size));
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad(format!("lr must be a positive number, got {}", self.lr));
        }
        if let Some(c) = self.grad_clip {
            if !(c.is_finite() && c > 0.0) {
                return bad(format!("grad_clip must be a positive number (or left out), got {c}"));
            }
        }
        if !(self.head_lr_scale.is_finite() && self.head_lr_scale > 0.0) {
            return bad(format!("head_lr_scale must be a positive number, got {}", self.head_lr_scale));
        }
        if self.log_every == 0 {
            return bad("log_every must be at least 1".into());
        }
        if self.shapes.is_empty() && self.data_format == DataFormat::Symsol {
            return bad("shapes must name at least one SYMSOL shape".into());
        }
        for s in &self.shapes {
            if hyperpose_data::Shape::from_name(s).is_none() {
                return bad(format!("unknown SYMSOL shape `{s}` (tet, cube, icosa, cone, cyl, tetX, cylO, sphereX)"));
            }
        }
        if !self.shape_repeats.is_empty() && self.data_format != DataFormat::Symsol {
            return bad("shape_repeats applies to SYMSOL data only".into());
        }
        for (s, &r) in &self.shape_repeats {
            if hyperpose_data::Shape::from_name(s).is_none() {
                return bad(format!("shape_repeats: unknown SYMSOL shape `{s}`"));
            }
            if r == 0 {
                return bad(format!("shape_repeats.{s} must be at least 1 (leave the shape out of `shapes` instead)"));
            }
            if r > hyperpose_data::loader::MAX_LABEL_REPEAT {
                return bad(format!(
                    "shape_repeats.{s} is {r}, above the limit of {}",
                    hyperpose_data::loader::MAX_LABEL_REPEAT
                ));
            }
        }
        if !(0.0..=1.0).contains(&self.real_fraction) {
            return bad(format!("real_fraction must be in [0, 1], got {}", self.real_fraction));
        }
        if self.device != "cpu" && self.device != "cuda" {
            return bad(format!("device must be `cpu` or `cuda`, got `{}`", self.device));
        }
        if self.model.backbone_width == 0 {
            return bad("backbone_width must be at least 1".into());
        }
        if self.model.head.width() == 0 {
            return bad("head width must be at least 1".into());
        }
        if let Err(m) = self.model.embedding.validate() {
            return bad(format!("embedding: {m}"));
        }
        Ok(())
    }

    /// The weight of each non-ground-truth query's term in the loss's normaliser
    /// ([`TrainConfig::loss_queries`]): `(loss_queries − 1) / (queries − 1)`, 1 without it.
    pub fn negative_weight(&self) -> f64 {
        match self.loss_queries {
            Some(m) if m != self.queries => (m - 1) as f64 / (self.queries - 1) as f64,
            _ => 1.0,
        }
    }

    /// Warm-up actually used: the configured one, or 5 % of the run if that is shorter, so
    /// that a short run keeps the paper's shape (1000 of 200 000 iterations is 0.5 %; a
    /// 2000-iteration run with 1000 warm-up iterations would spend half its time warming up).
    pub fn effective_warmup(&self) -> u64 {
        let cap = (self.iterations as f64 * WARMUP_FRACTION).round() as u64;
        self.warmup.min(cap)
    }

    /// Learning rate of iteration `step` (0-based): linear warm-up, then cosine decay to 0.
    pub fn lr_at(&self, step: u64) -> f64 {
        let w = self.effective_warmup();
        let anchored = self.schedule_from.is_some_and(|(s, _)| step >= s);
        if step < w && !anchored {
            return self.lr * (step + 1) as f64 / w as f64;
        }
        self.lr * 0.5 * (1.0 + (std::f64::consts::PI * self.cosine_progress(step)).cos())
    }

    /// How far iteration `step` is through the cosine decay, 0 to 1.
    fn cosine_progress(&self, step: u64) -> f64 {
        if let Some((s, p)) = self.schedule_from.filter(|&(s, _)| step >= s) {
            let span = self.iterations.saturating_sub(s).max(1) as f64;
            return (p + (1.0 - p) * ((step - s) as f64 / span)).min(1.0);
        }
        let w = self.effective_warmup();
        let span = (self.iterations - w).max(1) as f64;
        (step.saturating_sub(w) as f64 / span).min(1.0)
    }

    /// This configuration with the run's length changed to `iterations` at iteration `step`,
    /// the learning rate continuous: the warm-up keeps its length, and from `step` on the
    /// cosine continues from where it was to the new end (instead of jumping to where the new
    /// length would have put it). Between the warm-up and `step` the returned schedule is the
    /// new length's; those iterations are done when a run re-plans.
    pub fn replanned(&self, step: u64, iterations: u64) -> TrainConfig {
        let w = self.effective_warmup();
        let mut next = TrainConfig { iterations, warmup: w, ..self.clone() };
        next.schedule_from = (step >= w).then(|| (step, self.cosine_progress(step)));
        next
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_replanned_schedule_keeps_the_learning_rate_continuous() {
        let cfg = TrainConfig { iterations: 4000, warmup: 100, lr: 1e-3, ..TrainConfig::default() };
        for (at, new_len) in [(600, 3000), (600, 6000), (2500, 2600), (3999, 8000)] {
            let re = cfg.replanned(at, new_len);
            // Continuous at the re-plan: one step's change, as in the old schedule.
            let jump = (re.lr_at(at) - cfg.lr_at(at)).abs();
            let step = (cfg.lr_at(at) - cfg.lr_at(at + 1)).abs().max(re.lr_at(at) - re.lr_at(at + 1)).abs();
            assert!(jump <= 1e-15, "re-plan at {at} to {new_len}: lr {} then {}", cfg.lr_at(at), re.lr_at(at));
            assert!(step < 1e-5);
            // Still decays monotonically to zero at the new end.
            assert!((at..new_len).step_by(97).all(|k| re.lr_at(k + 1) <= re.lr_at(k) + 1e-18));
            assert!(re.lr_at(new_len - 1) < 1e-3 * 1e-3 + re.lr * 1e-5, "{}", re.lr_at(new_len - 1));
            assert!(re.lr_at(new_len) == 0.0);
            // A second re-plan composes.
            let again = re.replanned(at + 100, new_len + 500);
            assert!((again.lr_at(at + 100) - re.lr_at(at + 100)).abs() <= 1e-15);
        }
        // The warm-up keeps its length, and the re-planned schedule survives the config file.
        let re = cfg.replanned(600, 3000);
        assert_eq!(re.effective_warmup(), cfg.effective_warmup());
        assert_eq!(
            (0..100).map(|k| re.lr_at(k)).collect::<Vec<_>>(),
            (0..100).map(|k| cfg.lr_at(k)).collect::<Vec<_>>()
        );
        let back: TrainConfig = toml::from_str(&toml::to_string(&re).unwrap()).unwrap();
        assert_eq!(back.lr_at(1234), re.lr_at(1234));
        // The old behaviour, for the record: setting the length jumps by a large fraction.
        let naive = TrainConfig { iterations: 3000, ..cfg.clone() };
        assert!((naive.lr_at(600) - cfg.lr_at(600)).abs() > 1e-5);
    }

    #[test]
    fn schedule_warms_up_then_decays() {
        let cfg = TrainConfig { iterations: 200_000, ..TrainConfig::default() };
        assert_eq!(cfg.effective_warmup(), 1000);
        assert!((cfg.lr_at(0) - 1e-7).abs() < 1e-12);
        assert!((cfg.lr_at(999) - 1e-4).abs() < 1e-12);
        assert!((cfg.lr_at(1000) - 1e-4).abs() < 1e-12);
        assert!(cfg.lr_at(100_500) < 0.51e-4 && cfg.lr_at(100_500) > 0.49e-4);
        let short = TrainConfig { iterations: 2000, ..TrainConfig::default() };
        assert_eq!(short.effective_warmup(), 100);
    }

    #[test]
    fn unknown_keys_and_bad_values_name_the_file() {
        let p = Path::new("bad.toml");
        let e = TrainConfig::from_toml("iterashuns = 5\n", p).unwrap_err().to_string();
        assert!(e.contains("bad.toml") && e.contains("iterashuns"), "{e}");
        let e = TrainConfig::from_toml("batch_size = 0\n", p).unwrap_err().to_string();
        assert!(e.contains("bad.toml") && e.contains("batch_size"), "{e}");
        let e = TrainConfig::from_toml("batch_size = 1\n[model]\nfeature_norm = true\n", p).unwrap_err().to_string();
        assert!(e.contains("bad.toml") && e.contains("feature_norm needs batch_size"), "{e}");
        assert!(TrainConfig::from_toml("batch_size = 2\n[model]\nfeature_norm = true\n", p).is_ok());
        let e = TrainConfig::from_toml("[model]\nbackbone_width = 0\n", p).unwrap_err().to_string();
        assert!(e.contains("bad.toml") && e.contains("backbone_width"), "{e}");
        let e = TrainConfig::from_toml("[model]\nprecision = \"f16\"\n", p).unwrap_err().to_string();
        assert!(e.contains("bad.toml") && e.contains("f16"), "{e}");
        let ok = TrainConfig::from_toml("[model]\nprecision = \"f64\"\nbackbone_width = 16\n", p).unwrap();
        assert_eq!((ok.model.precision, ok.model.backbone_width), (Precision::F64, 16));
        let e = TrainConfig::from_toml("[model]\nbackbone = \"resnet7\"\n", p).unwrap_err().to_string();
        assert!(e.contains("resnet7"), "{e}");
        let e = TrainConfig::from_toml("grad_clip = -1.0\n", p).unwrap_err().to_string();
        assert!(e.contains("bad.toml") && e.contains("grad_clip"), "{e}");
        let e = TrainConfig::from_toml("grad_clip = nan\n", p).unwrap_err().to_string();
        assert!(e.contains("grad_clip"), "{e}");
        let e = TrainConfig::from_toml("grad_clipp = 1.0\n", p).unwrap_err().to_string();
        assert!(e.contains("grad_clipp"), "{e}");
        assert_eq!(TrainConfig::from_toml("grad_clip = 2.5\n", p).unwrap().grad_clip, Some(2.5));
        assert_eq!(TrainConfig::from_toml("", p).unwrap().head_lr_scale, 1.0);
        assert_eq!(TrainConfig::from_toml("head_lr_scale = 0.25\n", p).unwrap().head_lr_scale, 0.25);
        for bad in ["0.0", "-1.0", "nan", "inf"] {
            let e = TrainConfig::from_toml(&format!("head_lr_scale = {bad}\n"), p).unwrap_err().to_string();
            assert!(e.contains("bad.toml") && e.contains("head_lr_scale must be a positive number"), "{bad}: {e}");
        }
    }

    #[test]
    fn shape_repeats_parse_validate_and_round_trip() {
        let p = Path::new("w.toml");
        let cfg = TrainConfig::from_toml("[shape_repeats]\nicosa = 2\ntet = 1\n", p).unwrap();
        assert_eq!(cfg.shape_repeats, BTreeMap::from([("icosa".to_string(), 2), ("tet".to_string(), 1)]));
        assert_eq!(TrainConfig::from_toml(&cfg.to_toml(), p).unwrap(), cfg);
        // Unweighted configs write no table, so their saved config.toml is unchanged.
        assert!(!TrainConfig::default().to_toml().contains("shape_repeats"));
        let e = TrainConfig::from_toml("[shape_repeats]\nicosahedron = 2\n", p).unwrap_err().to_string();
        assert!(e.contains("w.toml") && e.contains("unknown SYMSOL shape `icosahedron`"), "{e}");
        let e = TrainConfig::from_toml("[shape_repeats]\ncube = 0\n", p).unwrap_err().to_string();
        assert!(e.contains("shape_repeats.cube must be at least 1"), "{e}");
        let e = TrainConfig::from_toml("[shape_repeats]\ncube = 1001\n", p).unwrap_err().to_string();
        assert!(e.contains("shape_repeats.cube is 1001, above the limit of 1000"), "{e}");
        let e = TrainConfig::from_toml("data_format = \"pascal3d\"\n[shape_repeats]\ncube = 2\n", p).unwrap_err();
        assert!(e.to_string().contains("SYMSOL data only"), "{e}");
    }

    #[test]
    fn local_queries_parse_validate_and_round_trip() {
        let p = Path::new("n.toml");
        let text = "query_mode = \"klein\"\nqueries = 1024\nlocal_queries = 32\nlocal_scales_deg = [2.0, 8.0]\n";
        let cfg = TrainConfig::from_toml(text, p).unwrap();
        assert_eq!((cfg.local_queries, cfg.local_scales_deg.clone()), (32, vec![2.0, 8.0]));
        assert_eq!(TrainConfig::from_toml(&cfg.to_toml(), p).unwrap(), cfg);
        // Configs without them write nothing, so their saved config.toml is unchanged.
        let plain = TrainConfig::default().to_toml();
        assert!(!plain.contains("local_queries") && !plain.contains("local_scales_deg"), "{plain}");
        let e = TrainConfig::from_toml("query_mode = \"klein\"\nqueries = 1024\nlocal_queries = 256\n", p).unwrap_err();
        assert!(
            e.to_string()
                .contains("local_queries must be at most 255 with 1024 queries in query_mode = \"klein\", got 256"),
            "{e}"
        );
        let e = TrainConfig::from_toml("queries = 16\nlocal_queries = 16\n", p).unwrap_err().to_string();
        assert!(e.contains("at most 15 with 16 queries in query_mode = \"random\""), "{e}");
        let e = TrainConfig::from_toml("query_mode = \"grid\"\nlocal_queries = 4\n", p).unwrap_err().to_string();
        assert!(e.contains("local_queries applies to query_mode = \"random\" or \"klein\" only"), "{e}");
        let e = TrainConfig::from_toml("local_queries = 4\nloss_queries = 8192\n", p).unwrap_err().to_string();
        assert!(e.contains("set one of them"), "{e}");
        for scales in ["[]", "[0.0]", "[50.0]", "[2.0, nan]"] {
            let e = TrainConfig::from_toml(&format!("local_scales_deg = {scales}\n"), p).unwrap_err().to_string();
            assert!(
                e.contains("n.toml") && e.contains("local_scales_deg must list scales in (0°, 45°]"),
                "{scales}: {e}"
            );
        }
    }

    #[test]
    fn loss_queries_parse_validate_and_weight_the_negatives() {
        let p = Path::new("l.toml");
        let cfg =
            TrainConfig::from_toml("queries = 1024\nloss_queries = 4096\n[shape_repeats]\nicosa = 2\n", p).unwrap();
        assert_eq!(cfg.loss_queries, Some(4096));
        assert_eq!(cfg.negative_weight(), 4095.0 / 1023.0);
        assert_eq!(TrainConfig::from_toml(&cfg.to_toml(), p).unwrap(), cfg);
        let same = TrainConfig::from_toml("queries = 1024\nloss_queries = 1024\n", p).unwrap();
        assert_eq!(same.negative_weight(), 1.0);
        // Configs without it write nothing, so their saved config.toml is unchanged.
        assert_eq!(TrainConfig::default().negative_weight(), 1.0);
        assert!(!TrainConfig::default().to_toml().contains("loss_queries"));
        let e = TrainConfig::from_toml("queries = 1024\nloss_queries = 512\n", p).unwrap_err().to_string();
        assert!(e.contains("l.toml") && e.contains("loss_queries must be at least queries (1024), got 512"), "{e}");
        let e = TrainConfig::from_toml("query_mode = \"grid\"\nloss_queries = 8192\n", p).unwrap_err().to_string();
        assert!(e.contains("\"random\" or \"klein\" only"), "{e}");
        let klein = TrainConfig::from_toml("query_mode = \"klein\"\nqueries = 1024\nloss_queries = 4096\n", p).unwrap();
        assert_eq!(klein.query_mode, QueryMode::Klein);
        assert_eq!(TrainConfig::from_toml(&klein.to_toml(), p).unwrap(), klein);
    }

    #[test]
    fn in_plane_rotation_parses_validates_and_round_trips() {
        let p = Path::new("r.toml");
        for (name, want) in [
            ("none", InPlaneRotation::None),
            ("quarter-turns", InPlaneRotation::QuarterTurns),
            ("uniform", InPlaneRotation::Uniform { max_deg: 180.0 }),
            ("uniform:30", InPlaneRotation::Uniform { max_deg: 30.0 }),
        ] {
            let cfg = TrainConfig::from_toml(&format!("in_plane_rotation = \"{name}\"\n"), p).unwrap();
            assert_eq!(cfg.in_plane_rotation, want);
            assert_eq!(TrainConfig::from_toml(&cfg.to_toml(), p).unwrap(), cfg);
        }
        assert!(TrainConfig::default().to_toml().find("in_plane_rotation").is_none());
        let turned =
            TrainConfig { in_plane_rotation: InPlaneRotation::Uniform { max_deg: 180.0 }, ..TrainConfig::default() };
        assert!(turned.to_toml().contains("in_plane_rotation = \"uniform\""));
        let e = TrainConfig::from_toml("in_plane_rotation = \"quarter\"\n", p).unwrap_err().to_string();
        assert!(e.contains("r.toml") && e.contains("expected none, quarter-turns, uniform or uniform:DEGREES"), "{e}");
        let e = TrainConfig::from_toml("in_plane_rotation = \"uniform:200\"\n", p).unwrap_err().to_string();
        assert!(e.contains("uniform:200"), "{e}");
        let e = TrainConfig::from_toml("data_format = \"pascal3d\"\nin_plane_rotation = \"uniform\"\n", p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("r.toml") && e.contains("SYMSOL data only"), "{e}");
    }

    #[test]
    fn mirror_parses_validates_and_round_trips() {
        let p = Path::new("m.toml");
        for (name, want) in [("none", Mirror::None), ("light", Mirror::Light), ("line:20", Mirror::Line { deg: 20.0 })]
        {
            let cfg = TrainConfig::from_toml(&format!("mirror = \"{name}\"\n"), p).unwrap();
            assert_eq!(cfg.mirror, want);
            assert_eq!(TrainConfig::from_toml(&cfg.to_toml(), p).unwrap().mirror, want);
        }
        assert!(TrainConfig::default().to_toml().find("mirror").is_none(), "old configs stay as they were");
        let e = TrainConfig::from_toml("mirror = \"flip\"\n", p).unwrap_err().to_string();
        assert!(e.contains("m.toml") && e.contains("flip") && e.contains("light"), "{e}");
        let e = TrainConfig::from_toml("data_format = \"pascal3d\"\nmirror = \"light\"\n", p).unwrap_err().to_string();
        assert!(e.contains("m.toml") && e.contains("SYMSOL data only"), "{e}");
    }

    #[test]
    fn toml_round_trips() {
        let cfg = TrainConfig {
            model: ModelConfig {
                head: HeadConfig::Ipdf { width: 64, layers: 2 },
                embedding: EmbeddingConfig::Gaussian { features: 16, sigma: 2.0, seed: 3 },
                ..ModelConfig::default()
            },
            grad_clip: Some(1.0),
            ..TrainConfig::default()
        };
        let back = TrainConfig::from_toml(&cfg.to_toml(), Path::new("x.toml")).unwrap();
        assert_eq!(back, cfg);
    }

    #[test]
    fn a_concatenated_embedding_reads_from_toml_tables() {
        let text =
            "[model.embedding]\nkind = \"concat\"\n\n[[model.embedding.parts]]\nkind = \"wigner\"\nmax_degree = 3\n\n\
                    [[model.embedding.parts]]\nkind = \"positional\"\nfrequencies = 4\nform = \"paper\"\n";
        let cfg = TrainConfig::from_toml(text, Path::new("c.toml")).unwrap();
        let want = EmbeddingConfig::Concat {
            parts: vec![
                EmbeddingConfig::Wigner { max_degree: 3 },
                EmbeddingConfig::Positional { frequencies: 4, form: crate::PositionalFormConfig::Paper },
            ],
        };
        assert_eq!(cfg.model.embedding, want);
        assert_eq!(cfg.model.embedding.dim(), 84 + 72);
        assert_eq!(TrainConfig::from_toml(&cfg.to_toml(), Path::new("c.toml")).unwrap(), cfg);
    }
}
