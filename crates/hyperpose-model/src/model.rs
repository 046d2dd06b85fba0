//! The model: backbone + head + embedding, with densities on grids.

use std::path::Path;

use candle_core::{DType, Device, Tensor, D};
use nalgebra::Rotation3;
use so3_grid::HopfGrid;

use crate::checkpoint::{write_checkpoint, CheckpointState, WEIGHTS_FILE};
use crate::config::{ModelConfig, TrainConfig};
use crate::density::{logsumexp, mlp_logits, CpuMlp};
use crate::embedding::Embedding;
use crate::error::{ModelError, Result};
use crate::head::Head;
use crate::params::ParamStore;
use crate::resnet::{load_torchvision, BatchNorm2d, ResNet};
use hyperpose_kernels::klein::{FeatureClass, GROUP};

/// Prefix of the backbone's parameters in our checkpoints (the rest is torchvision's name).
pub const BACKBONE_PREFIX: &str = "backbone.";

/// Name of the feature batch norm's running statistics ([`ModelConfig::feature_norm`]).
pub const FEATURE_NORM: &str = "head.feature_norm";

/// Rotations per chunk of the generic (candle-op) grid evaluation: `[chunk × 256]` hidden
/// activations are 16 MB.
const GENERIC_CHUNK: usize = 16_384;

/// A HyperPosePDF or IPDF model.
#[derive(Debug)]
pub struct Model {
    cfg: ModelConfig,
    params: ParamStore,
    backbone: ResNet,
    feature_norm: Option<BatchNorm2d>,
    head: Head,
    embedding: Embedding,
    /// [`Embedding::klein_classes`], worked out once: probing an embedding costs 64 of its
    /// evaluations, and every Klein step needs the classes.
    klein_classes: Option<Vec<FeatureClass>>,
}

fn ln_pi2() -> f64 {
    (std::f64::consts::PI * std::f64::consts::PI).ln()
}

impl Model {
    /// A freshly initialised model (seeded: the same seed gives the same weights).
    pub fn new(cfg: &ModelConfig, device: &Device, seed: u64) -> Result<Self> {
        cfg.embedding.validate().map_err(|m| ModelError::Invalid(format!("embedding: {m}")))?;
        let mut params = ParamStore::with_dtype(device, seed, cfg.precision.dtype());
        let backbone = ResNet::new(
            &mut params,
            BACKBONE_PREFIX,
            cfg.backbone,
            cfg.backbone_width,
            cfg.imagenet_normalize,
            cfg.kernels,
        )?;
        let embedding = Embedding::new(&mut params, &cfg.embedding)?;
        let feat_dim = cfg.backbone.feature_dim_at(cfg.backbone_width);
        let head = Head::new(&mut params, &cfg.head, feat_dim, embedding.dim(), cfg.kernels)?;
        // Created last: it draws nothing from the seeded generator, and models without it
        // keep their exact initial weights.
        let feature_norm = match cfg.feature_norm {
            true => Some(BatchNorm2d::standardize(&mut params, FEATURE_NORM, feat_dim)?),
            false => None,
        };
        let klein_classes = embedding.klein_classes();
        Ok(Model { cfg: cfg.clone(), params, backbone, feature_norm, head, embedding, klein_classes })
    }

    /// Loads a run folder written by training: its `state.json` (configuration) and
    /// `weights.safetensors`. Returns the model on the CPU and the run's configuration.
    pub fn load(run_dir: &Path) -> Result<(Model, TrainConfig)> {
        Self::load_on(run_dir, &Device::Cpu)
    }

    /// [`Model::load`] onto a chosen device.
    pub fn load_on(run_dir: &Path, device: &Device) -> Result<(Model, TrainConfig)> {
        let state = CheckpointState::read(run_dir)?;
        let model = Model::new(&state.config.model, device, state.config.seed)?;
        model.load_weights(&run_dir.join(WEIGHTS_FILE))?;
        Ok((model, state.config))
    }

    /// Writes this model as a run folder that [`Model::load`] and the predictor read: its
    /// weights and a `state.json` of `cfg` at step 0, with no optimiser state (so the run
    /// cannot be resumed). `cfg.model` must be this model's configuration.
    pub fn save_run(&self, run_dir: &Path, cfg: &TrainConfig) -> Result<()> {
        if cfg.model != self.cfg {
            return Err(ModelError::Invalid("save_run: the configuration's model is not this model's".into()));
        }
        std::fs::create_dir_all(run_dir).map_err(|e| ModelError::io(run_dir, e))?;
        let state = CheckpointState {
            version: 1,
            config: cfg.clone(),
            step: 0,
            adam_step: 0,
            rng_seed: cfg.seed,
            seconds: 0.0,
            log_loss_sum: 0.0,
            log_loss_count: 0,
        };
        let save_weights = |path: &Path| self.save_weights(path);
        write_checkpoint(run_dir, &state, &[(WEIGHTS_FILE, &save_weights)])
    }

    /// The architecture.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// All parameters and buffers.
    pub fn params(&self) -> &ParamStore {
        &self.params
    }

    /// The embedding of query rotations.
    pub fn embedding(&self) -> &Embedding {
        &self.embedding
    }

    /// [`Head::defer_weight_grad`]: from now on the hyper-layer's weight gradient is left in
    /// the returned slot, for the optimiser to take after each backward pass.
    pub fn defer_hyper_weight_grad(
        &mut self,
    ) -> Option<(candle_core::TensorId, hyperpose_kernels::deferred_grad::DeferredGrad)> {
        self.head.defer_weight_grad()
    }

    /// The device the model runs on.
    pub fn device(&self) -> &Device {
        self.params.device()
    }

    /// Writes every parameter to a safetensors file (atomically).
    pub fn save_weights(&self, path: &Path) -> Result<()> {
        self.params.save(path)
    }

    /// Loads a file written by [`Model::save_weights`]; a file of another architecture fails
    /// naming the first missing, unexpected or mis-shaped tensor.
    pub fn load_weights(&self, path: &Path) -> Result<()> {
        self.params.load_strict(path)
    }

    /// Loads a torchvision/timm ResNet safetensors file into the backbone.
    pub fn load_backbone_weights(&self, path: &Path) -> Result<()> {
        load_torchvision(&self.params, BACKBONE_PREFIX, path)
    }

    /// Images `[B, 3, H, W]` in `[0, 1]` from a plain NCHW buffer.
    pub fn images_tensor(&self, images: &[f32], batch: usize, height: usize, width: usize) -> Result<Tensor> {
        if images.len() != batch * 3 * height * width || batch == 0 {
            return Err(ModelError::Invalid(format!(
                "image buffer of {} floats is not {batch}×3×{height}×{width}",
                images.len()
            )));
        }
        Ok(Tensor::from_slice(images, (batch, 3, height, width), self.device())?)
    }

    /// Feature vectors `[B, F]` in evaluation mode (batch norm with running statistics).
    pub fn features(&self, images: &Tensor) -> Result<Tensor> {
        self.features_t(images, false)
    }

    /// Feature vectors `[B, F]`; `train` selects batch statistics in batch norm.
    pub fn features_t(&self, images: &Tensor, train: bool) -> Result<Tensor> {
        let dims = images.dims();
        if dims.len() != 4 || dims[1] != 3 || dims[0] == 0 {
            return Err(ModelError::Invalid(format!("images must be [B, 3, H, W], got {dims:?}")));
        }
        let f = self.backbone.forward(&images.to_dtype(self.params.dtype())?, train)?;
        match &self.feature_norm {
            Some(bn) => {
                let (b, c) = f.dims2()?;
                Ok(bn.forward_k(&f.reshape((b, c, 1, 1))?, train, self.cfg.kernels)?.reshape((b, c))?)
            }
            None => Ok(f),
        }
    }

    /// The embedded queries in the model's float type (the embeddings compute in f32).
    fn embed(&self, rotations: &[[f32; 9]], shape: &[usize]) -> candle_core::Result<Tensor> {
        self.embedding.embed(rotations, shape, self.device())?.to_dtype(self.params.dtype())
    }

    /// Logits `[B, Q]` of `B·Q` row-major query rotations (image-major) given features `[B, F]`.
    pub fn logits(&self, features: &Tensor, queries: &[[f32; 9]]) -> Result<Tensor> {
        let b = features.dim(0)?;
        if b == 0 || queries.len() % b != 0 {
            return Err(ModelError::Invalid(format!("{} queries for {b} images", queries.len())));
        }
        let q = queries.len() / b;
        let emb = hyperpose_kernels::profile::time("phase.embedding", || self.embed(queries, &[b, q]))?;
        let _g = hyperpose_kernels::profile::scope("phase.head_forward");
        Ok(self.head.logits(features, &emb)?)
    }

    /// Training loss: the mean over images of −log softmax of the **last** query of each
    /// image, which the caller has made the ground truth (IPDF's loss).
    pub fn loss(&self, images: &Tensor, queries: &[[f32; 9]]) -> Result<Tensor> {
        self.loss_weighted(images, queries, 1.0)
    }

    /// [`Model::loss`] with the other queries' terms of the normaliser multiplied by
    /// `negative_weight`: per image `−f_gt + log(e^{f_gt} + k·Σ_{q≠gt} e^{f_q})`. With `k =
    /// (M−1)/(N−1)` this is the loss of `M` queries whose extra `M−N` fall where the `N−1`
    /// drawn ones do. Why: the ground truth's own term caps the loss's density estimate at
    /// `N/π²`, so once the model is sharp its gradient fades at a density the data would still
    /// support ([`crate::TrainConfig::loss_queries`]). `k = 1` is [`Model::loss`], bit for bit.
    pub fn loss_weighted(&self, images: &Tensor, queries: &[[f32; 9]], negative_weight: f64) -> Result<Tensor> {
        self.loss_klein(images, queries, 0, negative_weight)
    }

    /// Logits `[B, Q]` as [`Model::logits`], where each image's first `4·groups` queries are
    /// Klein groups: query `4g + k` is `diag(KLEIN[k])` times query `4g` (two of its rows
    /// negated, [`hyperpose_kernels::klein`]), as [`crate::queries::make_klein_queries`] draws them.
    /// The hypernetwork head on the CPU with an embedding that has Klein classes
    /// ([`Embedding::klein_classes`]: positional, Wigner-D, concatenations of them) then embeds
    /// one query per group and computes the generated MLP's first layer once per group;
    /// everywhere else the queries are embedded one by one, with the same values.
    pub fn logits_klein(&self, features: &Tensor, queries: &[[f32; 9]], groups: usize) -> Result<Tensor> {
        let b = features.dim(0)?;
        if b == 0 || queries.len() % b != 0 || queries.len() / b < GROUP * groups {
            return Err(ModelError::Invalid(format!(
                "{} queries for {b} images in {groups} Klein groups each",
                queries.len()
            )));
        }
        let q = queries.len() / b;
        let (Some(classes), true) = (&self.klein_classes, groups > 0 && self.head.fuses_klein(features)) else {
            return self.logits(features, queries);
        };
        let plain = q - GROUP * groups;
        let (base, alone): (Vec<[f32; 9]>, Vec<[f32; 9]>) = {
            let mut base = Vec::with_capacity(b * groups);
            let mut alone = Vec::with_capacity(b * plain);
            for image in queries.chunks_exact(q) {
                base.extend(image[..GROUP * groups].iter().step_by(GROUP));
                alone.extend_from_slice(&image[GROUP * groups..]);
            }
            (base, alone)
        };
        let embedded = hyperpose_kernels::profile::time("phase.embedding", || -> candle_core::Result<_> {
            Ok((self.embed(&base, &[b, groups])?, self.embed(&alone, &[b, plain])?))
        })?;
        let _g = hyperpose_kernels::profile::scope("phase.head_forward");
        Ok(self.head.logits_klein(features, &embedded.0, classes, &embedded.1)?)
    }

    /// [`Model::loss_weighted`] on queries whose first `4·groups` per image are Klein groups
    /// ([`Model::logits_klein`]); the last query is the ground truth.
    pub fn loss_klein(
        &self,
        images: &Tensor,
        queries: &[[f32; 9]],
        groups: usize,
        negative_weight: f64,
    ) -> Result<Tensor> {
        self.loss_klein_offsets(images, queries, groups, negative_weight, None)
    }

    /// [`Model::loss_klein`] with `offsets` (one per query, image after image) added to the
    /// logits before the softmax: the importance weights of queries drawn near the ground
    /// truth ([`crate::queries::LocalQueries::offsets`]). `None` is [`Model::loss_klein`].
    pub fn loss_klein_offsets(
        &self,
        images: &Tensor,
        queries: &[[f32; 9]],
        groups: usize,
        negative_weight: f64,
        offsets: Option<&[f32]>,
    ) -> Result<Tensor> {
        if !(negative_weight.is_finite() && negative_weight > 0.0) {
            return Err(ModelError::Invalid(format!("negative_weight must be positive, got {negative_weight}")));
        }
        if let Some(o) = offsets {
            if o.len() != queries.len() || o.iter().any(|v| !v.is_finite()) {
                return Err(ModelError::Invalid(format!(
                    "{} loss offsets for {} queries, or one not finite",
                    o.len(),
                    queries.len()
                )));
            }
        }
        let f = hyperpose_kernels::profile::time("phase.trunk_forward", || self.features_t(images, true))?;
        let logits = self.logits_klein(&f, queries, groups)?;
        let _g = hyperpose_kernels::profile::scope("phase.loss");
        let (b, q) = logits.dims2()?;
        let logits = if negative_weight == 1.0 {
            logits
        } else {
            // Adding ln k to a logit multiplies its term of the normaliser by k.
            let mut shift = vec![negative_weight.ln() as f32; q];
            shift[q - 1] = 0.0;
            let shift = Tensor::from_vec(shift, (1, q), logits.device())?.to_dtype(logits.dtype())?;
            logits.broadcast_add(&shift)?
        };
        let logits = match offsets {
            None => logits,
            Some(o) => {
                let o = Tensor::from_slice(o, (b, q), logits.device())?.to_dtype(logits.dtype())?;
                (logits + o)?
            }
        };
        let lsm = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
        Ok(lsm.narrow(1, q - 1, 1)?.mean_all()?.neg()?)
    }

    /// The generated MLPs of the images, on the CPU (hypernetwork head only).
    pub fn generated_mlps(&self, features: &Tensor) -> Result<Option<Vec<CpuMlp>>> {
        let Some(g) = self.head.generate(features)? else { return Ok(None) };
        let b = features.dim(0)?;
        let w1: Vec<Vec<Vec<f32>>> = g.w1.to_device(&Device::Cpu)?.to_dtype(DType::F32)?.to_vec3()?;
        let b1: Vec<Vec<f32>> = g.b1.to_device(&Device::Cpu)?.to_dtype(DType::F32)?.to_vec2()?;
        let w2: Vec<Vec<f32>> = g.w2.to_device(&Device::Cpu)?.to_dtype(DType::F32)?.to_vec2()?;
        let b2: Vec<Vec<f32>> = g.b2.to_device(&Device::Cpu)?.to_dtype(DType::F32)?.to_vec2()?;
        Ok(Some(
            (0..b).map(|i| CpuMlp { w1: w1[i].concat(), b1: b1[i].clone(), w2: w2[i].clone(), b2: b2[i][0] }).collect(),
        ))
    }

    /// The embedding as plain CPU code (benchmarks).
    pub(crate) fn embedding_snapshot(&self) -> Result<crate::embedding::CpuEmbedding<'_>> {
        Ok(self.embedding.cpu_snapshot()?)
    }

    /// Raw logits of every image at `rotations` (row-major). Uses the fused CPU kernel for
    /// the hypernetwork head on the CPU, chunked candle ops otherwise.
    pub fn logits_at(&self, features: &Tensor, rotations: &[[f32; 9]]) -> Result<Vec<Vec<f32>>> {
        if self.device().is_cpu() {
            if let Some(mlps) = self.generated_mlps(features)? {
                let emb = self.embedding.cpu_snapshot()?;
                return Ok(mlps.iter().map(|m| mlp_logits(m, &emb, rotations)).collect());
            }
            if let Some(mlps) = self.head.ipdf_cpu(features)? {
                let emb = self.embedding.cpu_snapshot()?;
                return Ok(mlps.iter().map(|m| m.logits(&emb, rotations)).collect());
            }
        }
        self.logits_at_generic(features, rotations)
    }

    /// Raw logits of every image on every rotation of `grid` (`rotations` are the grid's, in
    /// index order). On the CPU with the hypernetwork head and a positional encoding this uses
    /// the grid-structured kernel ([`crate::density`]), otherwise [`Model::logits_at`].
    pub fn logits_on_grid(&self, features: &Tensor, grid: &HopfGrid, rotations: &[[f32; 9]]) -> Result<Vec<Vec<f32>>> {
        if rotations.len() != grid.len() {
            return Err(ModelError::Invalid(format!("{} rotations for a grid of {}", rotations.len(), grid.len())));
        }
        if self.device().is_cpu() {
            if let crate::embedding::CpuEmbedding::Positional { freqs, sin_first } = self.embedding.cpu_snapshot()? {
                if let Some(mlps) = self.generated_mlps(features)? {
                    return Ok(mlps
                        .iter()
                        .map(|m| crate::density::mlp_logits_grid(m, &freqs, sin_first, grid, rotations))
                        .collect());
                }
            }
        }
        self.logits_at(features, rotations)
    }

    /// One image (features `[1, F]`) prepared for repeated queries: the generated MLP is
    /// copied to the CPU once (hypernetwork head on the CPU).
    pub fn prepare(&self, features: &Tensor) -> Result<crate::density::PreparedImage> {
        if features.rank() != 2 || features.dim(0)? != 1 {
            return Err(ModelError::Invalid(format!(
                "prepare takes one image's features [1, F], got {:?}",
                features.dims()
            )));
        }
        let mlp = if self.device().is_cpu() {
            self.generated_mlps(features)?.and_then(|m| m.into_iter().next())
        } else {
            None
        };
        Ok(crate::density::PreparedImage { features: features.clone(), mlp })
    }

    /// [`Model::logits_at`] of a prepared image.
    pub fn prepared_logits_at(
        &self,
        image: &crate::density::PreparedImage,
        rotations: &[[f32; 9]],
    ) -> Result<Vec<f32>> {
        match &image.mlp {
            Some(mlp) => Ok(mlp_logits(mlp, &self.embedding.cpu_snapshot()?, rotations)),
            None => Ok(self.logits_at(&image.features, rotations)?.swap_remove(0)),
        }
    }

    /// [`Model::logits_on_grid`] of a prepared image.
    pub fn prepared_logits_on_grid(
        &self,
        image: &crate::density::PreparedImage,
        grid: &HopfGrid,
        rotations: &[[f32; 9]],
    ) -> Result<Vec<f32>> {
        if rotations.len() != grid.len() {
            return Err(ModelError::Invalid(format!("{} rotations for a grid of {}", rotations.len(), grid.len())));
        }
        if let Some(mlp) = &image.mlp {
            if let crate::embedding::CpuEmbedding::Positional { freqs, sin_first } = self.embedding.cpu_snapshot()? {
                return Ok(crate::density::mlp_logits_grid(mlp, &freqs, sin_first, grid, rotations));
            }
        }
        self.prepared_logits_at(image, rotations)
    }

    /// [`Model::logits_at`] with candle ops only (any device, any head).
    pub fn logits_at_generic(&self, features: &Tensor, rotations: &[[f32; 9]]) -> Result<Vec<Vec<f32>>> {
        let b = features.dim(0)?;
        let mut out = vec![Vec::with_capacity(rotations.len()); b];
        for chunk in rotations.chunks(GENERIC_CHUNK) {
            let emb = self.embed(chunk, &[1, chunk.len()])?;
            for (i, o) in out.iter_mut().enumerate() {
                let f = features.narrow(0, i, 1)?;
                let l = self.head.logits(&f, &emb)?.squeeze(0)?.to_device(&Device::Cpu)?;
                o.extend(l.to_dtype(DType::F32)?.to_vec1::<f32>()?);
            }
        }
        Ok(out)
    }

    /// Log densities `log p = logit − logsumexp(grid) + ln N − ln π²` of every image
    /// (`[B, 3, H, W]`) on every grid rotation, in grid index order (one `[N]` vector per
    /// image). Evaluation mode; memory is bounded (chunks), besides the `N×9` rotations.
    pub fn log_density_on_grid(&self, images: &Tensor, grid: &HopfGrid) -> Result<Vec<Vec<f32>>> {
        let rotations = grid.rotations_row_major_f32();
        let f = self.features(images)?;
        let n = rotations.len() as f64;
        let mut logits = self.logits_on_grid(&f, grid, &rotations)?;
        for l in &mut logits {
            let shift = (n.ln() - ln_pi2() - logsumexp(l)) as f32;
            l.iter_mut().for_each(|v| *v += shift);
        }
        Ok(logits)
    }

    /// Exact log densities of one image (`[3, H, W]` or `[1, 3, H, W]`) at the given rotations:
    /// the MLP evaluated at each rotation, normalised with the logsumexp over `grid` (so the
    /// values agree with [`Model::log_density_on_grid`] at grid points).
    pub fn log_density_at(&self, image: &Tensor, rotations: &[Rotation3<f64>], grid: &HopfGrid) -> Result<Vec<f32>> {
        let image = if image.rank() == 3 { image.unsqueeze(0)? } else { image.clone() };
        if image.dim(0)? != 1 {
            return Err(ModelError::Invalid("log_density_at takes one image".into()));
        }
        let f = self.features(&image)?;
        let grid_rot = grid.rotations_row_major_f32();
        let lse = logsumexp(&self.logits_on_grid(&f, grid, &grid_rot)?[0]);
        drop(grid_rot);
        let q: Vec<[f32; 9]> = rotations.iter().map(so3_grid::to_row_major_f32).collect();
        let shift = ((grid.len() as f64).ln() - ln_pi2() - lse) as f32;
        let mut l = self.logits_at(&f, &q)?.swap_remove(0);
        l.iter_mut().for_each(|v| *v += shift);
        Ok(l)
    }

    /// Both at once, with one grid pass per image: for every image of `images`
    /// (`[B, 3, H, W]`), its grid log densities (as [`Model::log_density_on_grid`]) and the
    /// exact log densities at `rotations[b]` (as [`Model::log_density_at`]).
    pub fn log_density_on_grid_and_at(
        &self,
        images: &Tensor,
        grid: &HopfGrid,
        rotations: &[Vec<Rotation3<f64>>],
    ) -> Result<Vec<(Vec<f32>, Vec<f32>)>> {
        let f = self.features(images)?;
        let b = f.dim(0)?;
        if rotations.len() != b {
            return Err(ModelError::Invalid(format!("{} rotation lists for {b} images", rotations.len())));
        }
        let grid_rot = grid.rotations_row_major_f32();
        let logits = self.logits_on_grid(&f, grid, &grid_rot)?;
        drop(grid_rot);
        let n = grid.len() as f64;
        let mut out = Vec::with_capacity(b);
        for (i, mut l) in logits.into_iter().enumerate() {
            let shift = (n.ln() - ln_pi2() - logsumexp(&l)) as f32;
            l.iter_mut().for_each(|v| *v += shift);
            let q: Vec<[f32; 9]> = rotations[i].iter().map(so3_grid::to_row_major_f32).collect();
            let mut at = self.logits_at(&f.narrow(0, i, 1)?, &q)?.swap_remove(0);
            at.iter_mut().for_each(|v| *v += shift);
            out.push((l, at));
        }
        Ok(out)
    }
}
