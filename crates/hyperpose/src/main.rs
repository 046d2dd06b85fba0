//! `hyperpose`: estimate, train and inspect probability distributions over 3D
//! rotations from images (HyperPosePDF). This binary only parses arguments and prints
//! results; the work lives in the library crates (`hyperpose-workflows` and below).

/// One module per subcommand: its flags (clap) and the library call they become.
mod cmd {
    pub mod bench;
    pub mod data;
    pub mod demo;
    pub mod eval;
    pub mod grid;
    pub mod plot;
    pub mod predict;
    pub mod quality;
    pub mod render;
    pub mod serve;
    pub mod train;
}

use clap::{Parser, Subcommand};

const ENV_HELP: &str =
    "Environment:\n  HYPERPOSE_SUBNORMALS=keep   compute subnormal floats as IEEE 754 says instead of \
flushing them to zero (the default, as TensorFlow does: a sharp model's gradients are full of \
them, and kept they slow a CPU training step by up to 1.7x; docs/performance.md)\n  \
CANDLE_NUM_THREADS=N        run candle's element-wise ops on N threads instead of the \
calling one alone (the default: its pool's spinning workers take the cores that the matrix \
products need, 14% of a step on 2 cores; docs/performance.md)\n  \
HYPERPOSE_KERNELS=portable  run the fused CPU kernels' portable code instead of their AVX2/AVX-512 \
code, as an ARM machine does (the default, auto, detects the CPU; docs/platforms.md)";

/// HyperPose: full probability distributions over 3D rotations from one RGB image.
#[derive(Parser)]
#[command(name = "hyperpose", version, about, long_about = None, propagate_version = true, after_help = ENV_HELP)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Render, train, evaluate and plot in one go on built-in data: the first thing to run.
    Demo(cmd::demo::Args),
    /// Write the equivolumetric SO(3) grid of Implicit-PDF as a NumPy .npy array [N, 3, 3].
    Grid(cmd::grid::Args),
    /// Train a HyperPosePDF or IPDF model (or resume a run).
    Train(Box<cmd::train::Args>),
    /// Time a training step or a grid density (one JSON line).
    Bench(cmd::bench::Args),
    /// Render SYMSOL solids (TFDS or folder layout) or your own meshes (--mesh, --bop) as a dataset.
    Render(cmd::render::Args),
    /// List or count the examples of a dataset (SYMSOL, Pascal3D+, a folder of your own, BOP).
    Data(cmd::data::Args),
    /// Evaluate a trained run: log likelihood, spread, Acc@15/30, median error per shape or class.
    Eval(Box<cmd::eval::Args>),
    /// Predict the distribution over rotations of images: modes, entropy, density on the grid.
    Predict(cmd::predict::Args),
    /// Draw figures (PNG/SVG): IPDF's distribution plot, the grid, training curves.
    Plot(cmd::plot::Args),
    /// Serve a trained run over HTTP: predictions, densities and a browser page (docs/serving.md).
    Serve(cmd::serve::Args),
}

/// Flushes subnormals on this thread, rayon's pool and candle's workers unless
/// `HYPERPOSE_SUBNORMALS=keep`.
fn set_subnormals() -> anyhow::Result<()> {
    match std::env::var("HYPERPOSE_SUBNORMALS").as_deref() {
        Err(std::env::VarError::NotPresent) | Ok("flush") => {
            hyperpose_kernels::fpenv::flush_subnormals();
            Ok(())
        }
        Ok("keep") => Ok(()),
        Ok(other) => anyhow::bail!("HYPERPOSE_SUBNORMALS={other}: expected keep or flush"),
        Err(e) => anyhow::bail!("HYPERPOSE_SUBNORMALS: {e}"),
    }
}

/// Refuses a value of `HYPERPOSE_KERNELS` other than `auto` or `portable`.
fn check_kernels_env() -> anyhow::Result<()> {
    use hyperpose_kernels::simd;
    match std::env::var(simd::ENV) {
        Err(std::env::VarError::NotPresent) => Ok(()),
        Ok(v) if simd::parse_env(&v).is_some() => Ok(()),
        Ok(other) => anyhow::bail!("{}={other}: expected auto or portable", simd::ENV),
        Err(e) => anyhow::bail!("{}: {e}", simd::ENV),
    }
}

fn main() {
    // Before anything else, while this is the only thread (hyperpose_kernels::threads).
    hyperpose_kernels::threads::prefer_serial_elementwise();
    let cli = Cli::parse();
    let result = check_kernels_env().and_then(|()| set_subnormals()).and_then(|()| match cli.command {
        Command::Demo(args) => cmd::demo::run(args),
        Command::Grid(args) => cmd::grid::run(args),
        Command::Train(args) => cmd::train::run(*args),
        Command::Bench(args) => cmd::bench::run(args),
        Command::Render(args) => cmd::render::run(args),
        Command::Data(args) => cmd::data::run(args),
        Command::Eval(args) => cmd::eval::run(*args),
        Command::Predict(args) => cmd::predict::run(args),
        Command::Plot(args) => cmd::plot::run(args),
        Command::Serve(args) => cmd::serve::run(args),
    });
    if let Err(err) = result {
        eprintln!("error: {}", one_line(&err));
        std::process::exit(1);
    }
}

/// The error and its causes on one line, `outer: inner: …`, leaving out a cause whose text the
/// line already holds: error types that print their source in their own message (an I/O error
/// naming its file) would otherwise show the OS error twice.
fn one_line(err: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in err.chain() {
        let text = cause.to_string();
        if line.contains(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line
}
