//! One module per subcommand: each parses its arguments (`Args`) and calls library code (`run`).

pub mod bench;
pub mod data;
pub mod demo;
pub mod eval;
pub mod grid;
pub mod plot;
pub mod predict;
pub mod quality;
pub mod render;
pub mod train;
