//! `hyperpose grid`.

use hyperpose_workflows::grid::{write_grid, Dtype};
use std::path::PathBuf;

/// Write Implicit-PDF's equivolumetric SO(3) grid as a NumPy `.npy` array of shape
/// [N, 3, 3] (C order, rotation `index = tilt·npix + pixel`), N = 72·8^level.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Grid level, 0 to 6: 72, 576, 4 608, 36 864, 294 912, 2 359 296 or 18 874 368 rotations.
    #[arg(long, default_value_t = 5)]
    pub level: u32,
    /// Output file; load it with `numpy.load`.
    #[arg(long, default_value = "grid.npy")]
    pub out: PathBuf,
    /// Element type.
    #[arg(long, value_enum, default_value_t = Dtype::F64)]
    pub dtype: Dtype,
    /// Print nothing but errors.
    #[arg(long, short)]
    pub quiet: bool,
}

/// Writes the grid and says how big and how fast.
pub fn run(args: Args) -> anyhow::Result<()> {
    let w = write_grid(args.level, args.dtype, &args.out)?;
    if !args.quiet {
        println!(
            "wrote {} rotations (level {}, {} MB) to {} in {:.3} s (grid built in {:.3} s)",
            w.rotations,
            args.level,
            w.bytes / 1_000_000,
            args.out.display(),
            w.seconds,
            w.built_seconds
        );
    }
    Ok(())
}
