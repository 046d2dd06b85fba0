//! # hyperpose-cli
//!
//! The workflows behind the `hyperpose` command, as a library: one module per subcommand, each
//! with its options (`Args`, the flags the command exposes, built with clap's derive) and its
//! `run`. The binary in `crates/hyperpose` only parses the command line and calls these; a test,
//! a notebook driver or another program can call the same workflows with options built in code.
//! The numerical work itself lives in the crates below: `hyperpose-data` (datasets),
//! `hyperpose-model` (the model, training, `predict::Predictor`), `hyperpose-metrics` and
//! `hyperpose-viz`.
//!
//! ```
//! // `hyperpose grid --level 0 --out grid.npy`, called as a function.
//! let dir = tempfile::tempdir()?;
//! let out = dir.path().join("grid.npy");
//! hyperpose_cli::grid::run(hyperpose_cli::grid::Args {
//!     level: 0,
//!     out: out.clone(),
//!     dtype: hyperpose_cli::grid::Dtype::F32,
//!     quiet: true,
//! })?;
//! assert_eq!(std::fs::metadata(&out)?.len(), 128 + 72 * 9 * 4);
//! # Ok::<(), anyhow::Error>(())
//! ```

#![warn(missing_docs)]

pub mod bench;
pub mod common;
pub mod data;
pub mod demo;
pub mod eval;
pub mod grid;
pub mod plot;
pub mod predict;
pub mod quality;
pub mod render;
pub mod train;
