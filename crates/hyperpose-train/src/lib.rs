//! # hyperpose-train
//!
//! **Training: how a model's weights come from data; what the model is and computes is
//! `hyperpose-model`'s, the kernels `hyperpose-kernels`'.**
//!
//! - [`train`]: the training loop ([`Trainer`]), its run folder, checkpoints and exact resume;
//! - [`adam`]: the fused in-place Adam, which forms the hyper-layer's deferred gradient inside
//!   its update;
//! - [`budget`]: runs planned to, and stopped at, a wall-clock budget;
//! - [`bench`]: timings of a training step and of its parts (`hyperpose bench`).
//!
//! ```
//! use hyperpose_model::{HeadConfig, ModelConfig, TrainConfig};
//! use hyperpose_train::{train::TrainOptions, Trainer};
//!
//! let dir = tempfile::tempdir()?;
//! let cfg = TrainConfig {
//!     image_size: 32,
//!     batch_size: 2,
//!     queries: 16,
//!     iterations: 2,
//!     model: ModelConfig { head: HeadConfig::Hyper { hidden: 8 }, ..ModelConfig::default() },
//!     ..TrainConfig::default()
//! };
//! let mut trainer = Trainer::new(cfg)?;
//! let summary = trainer.run(dir.path(), &TrainOptions::default())?;
//! assert_eq!(summary.step, 2);
//! assert!(summary.losses.iter().all(|l| l.is_finite()));
//! // The run folder is what `hyperpose predict` and `hyperpose_model::Model::load` read.
//! let (model, _cfg) = hyperpose_model::Model::load(dir.path())?;
//! assert_eq!(model.config().head, HeadConfig::Hyper { hidden: 8 });
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

#![warn(missing_docs)]

pub mod adam;
pub mod bench;
pub mod budget;
pub mod train;

pub use adam::{Adam, AdamConfig};
pub use train::Trainer;
