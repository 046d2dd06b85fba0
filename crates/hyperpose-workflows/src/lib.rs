//! # hyperpose-workflows
//!
//! The workflows behind the `hyperpose` command, as a library: evaluate a run on a dataset
//! ([`eval::evaluate`]), predict images ([`predict::predict`]), draw figures ([`plot`]),
//! start or resume a training run ([`train::train`]), render SYMSOL ([`render::render`]),
//! list datasets ([`data`]), write the grid ([`grid::write_grid`]), run the demo
//! ([`demo::run_demo`]) and the SYMSOL-lite benchmark ([`quality::run_benchmark`]), and the
//! timings of `hyperpose bench` ([`bench`]). Each takes a plain options struct whose
//! defaults are the command's; the binary in `crates/hyperpose` only turns flags into those
//! structs and prints what comes back. The numerical work lives in the crates below:
//! `hyperpose-data` (datasets), `hyperpose-model` (the model and
//! [`hyperpose_model::predict::Predictor`]), `hyperpose-train` (training),
//! `hyperpose-kernels` (the CPU kernels), `hyperpose-metrics` and `hyperpose-viz`.
//!
//! ```
//! use hyperpose_workflows::{eval, grid};
//! use hyperpose_model::{HeadConfig, ModelConfig, TrainConfig};
//! use hyperpose_train::Trainer;
//!
//! // `hyperpose grid --level 0 --dtype f32 --out grid.npy`, called as a function.
//! let dir = tempfile::tempdir()?;
//! let written = grid::write_grid(0, grid::Dtype::F32, &dir.path().join("grid.npy"))?;
//! assert_eq!(written.rotations, 72);
//!
//! // `hyperpose eval` of a run folder (an untrained one here) on held-out renders.
//! let run = dir.path().join("run");
//! let cfg = TrainConfig {
//!     image_size: 32,
//!     shapes: vec!["cube".into()],
//!     model: ModelConfig { head: HeadConfig::Hyper { hidden: 8 }, ..ModelConfig::default() },
//!     ..TrainConfig::default()
//! };
//! std::fs::create_dir_all(&run)?;
//! Trainer::new(cfg)?.checkpoint(&run)?;
//! let request = eval::EvalRequest {
//!     grid_level: 1,
//!     synthetic_per_shape: 2,
//!     quiet: true,
//!     ..eval::EvalRequest::new(&run, dir.path().join("eval.json"))
//! };
//! let evaluation = eval::evaluate(&request)?;
//! assert_eq!(evaluation.images, 2);
//! assert!(evaluation.report.mean.log_likelihood.is_finite());
//! # Ok::<(), anyhow::Error>(())
//! ```

#![warn(missing_docs)]

pub mod bench;
pub mod common;
pub mod data;
pub mod demo;
pub mod eval;
pub mod grid;
pub mod mesh;
pub mod plot;
pub mod predict;
pub mod quality;
pub mod render;
pub mod train;
