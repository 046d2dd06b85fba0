//! # hyperpose-model
//!
//! **The model and its run folder: what a trained HyperPosePDF or IPDF network is and computes;
//! training lives in `hyperpose-train`, the CPU kernels in `hyperpose-kernels`.**
//!
//! The HyperPosePDF model (and the Implicit-PDF baseline) in candle: an image goes through a
//! ResNet trunk with torchvision parameter names; the feature vector either *generates* the
//! weights of a small MLP over embedded rotations (HyperPosePDF) or is fed jointly with the
//! embedded rotation through a fixed MLP (IPDF). The MLP's outputs are unnormalised log
//! densities on SO(3); normalised on the Hopf grid they give
//! `log p(R) = logit(R) − logsumexp(grid) + ln N − ln π²`.
//!
//! - [`Model`]: building, features, logits, the training loss, densities on grids,
//!   checkpoint loading ([`Model::load`] reads a run folder);
//! - [`resnet`]: the backbones; [`pool`]: max pooling with an exact gradient;
//! - [`head`]: the two heads and the hypernetwork's initialisation rule;
//! - [`embedding`]: the rotation embeddings as model layers; [`queries`]: the rotations a
//!   training step scores;
//! - [`config`]: the architecture and the run configuration (`config.toml`); [`checkpoint`]:
//!   the run folder's files; [`params`]: the parameter store; [`device`]: CPU or CUDA;
//! - [`bench`]: timings of the grid densities;
//! - [`density`]: the fused CPU kernel for a generated MLP over millions of rotations;
//!   [`ipdf_cpu`]: IPDF's head over them; [`error`]: the error type;
//! - [`predict`]: inference from a run folder ([`predict::Predictor`]): images in, log
//!   densities over SO(3) out, preprocessed exactly as in training.
//!
//! ```
//! use candle_core::{Device, Tensor};
//! use hyperpose_model::{HeadConfig, Model, ModelConfig};
//! use so3_grid::HopfGrid;
//!
//! let cfg = ModelConfig { head: HeadConfig::Hyper { hidden: 32 }, ..ModelConfig::default() };
//! let model = Model::new(&cfg, &Device::Cpu, 0)?;
//! let images = Tensor::zeros((1, 3, 32, 32), candle_core::DType::F32, &Device::Cpu)?;
//! let grid = HopfGrid::new(1)?; // 576 rotations
//! let log_p = model.log_density_on_grid(&images, &grid)?;
//! // A density: Σ p · π²/N = 1.
//! let total: f64 = log_p[0].iter().map(|&l| (l as f64).exp() * grid.cell_volume()).sum();
//! assert!((total - 1.0).abs() < 1e-4);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

#![warn(missing_docs)]

pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod density;
pub mod device;
pub mod embedding;
pub mod error;
pub mod head;
pub mod ipdf_cpu;
mod model;
pub mod params;
pub mod pool;
pub mod predict;
pub mod queries;
pub mod resnet;
pub mod turned_views;

pub use config::{DataFormat, Kernels, ModelConfig, Precision, QueryMode, TrainConfig};
pub use embedding::{EmbeddingConfig, PositionalFormConfig};
pub use error::{ModelError, Result};
pub use head::HeadConfig;
pub use model::{Model, BACKBONE_PREFIX, FEATURE_NORM};
pub use resnet::BackboneKind;
