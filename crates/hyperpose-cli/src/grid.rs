//! `hyperpose grid`: write the HopfGrid as a NumPy array.

use anyhow::{bail, Context, Result};
use hyperpose_model::checkpoint::atomic_write_with;
use hyperpose_model::ModelError;
use so3_grid::{HopfGrid, MAX_LEVEL};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Element type of the written array.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Dtype {
    /// 64-bit floats (`<f8`), exact to the grid's construction.
    F64,
    /// 32-bit floats (`<f4`), what IPDF keeps in memory.
    F32,
}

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

/// Builds the grid, writes it atomically (temporary file, then rename) and reports
/// its size and the time taken.
pub fn run(args: Args) -> Result<()> {
    if args.level > MAX_LEVEL {
        bail!("grid level {} is out of range: use --level 0 to {MAX_LEVEL}", args.level);
    }
    let start = Instant::now();
    let grid = HopfGrid::new(args.level)?;
    let n = grid.len();
    let bytes = match args.dtype {
        Dtype::F64 => {
            let mut buf = vec![0f64; 9 * n];
            grid.write_row_major_f64(&mut buf);
            let built = start.elapsed();
            write_npy(&args.out, n, &buf)?;
            (built, 8 * buf.len())
        }
        Dtype::F32 => {
            let mut buf = vec![0f32; 9 * n];
            grid.write_row_major_f32(&mut buf);
            let built = start.elapsed();
            write_npy(&args.out, n, &buf)?;
            (built, 4 * buf.len())
        }
    };
    if !args.quiet {
        println!(
            "wrote {} rotations (level {}, {} MB) to {} in {:.3} s (grid built in {:.3} s)",
            n,
            args.level,
            bytes.1 / 1_000_000,
            args.out.display(),
            start.elapsed().as_secs_f64(),
            bytes.0.as_secs_f64()
        );
    }
    Ok(())
}

/// The `.npy` header `numpy.save` writes for a C-order `[n, 3, 3]` array of `descr`: format
/// 1.0, the dictionary padded with spaces and a newline so that the data starts at a multiple
/// of 64 bytes.
fn npy_header(descr: &str, n: usize) -> Vec<u8> {
    let dict = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': ({n}, 3, 3), }}");
    let pad = (64 - (10 + dict.len() + 1) % 64) % 64;
    let mut h = b"\x93NUMPY\x01\x00".to_vec();
    h.extend_from_slice(&u16::try_from(dict.len() + pad + 1).expect("a short header").to_le_bytes());
    h.extend_from_slice(dict.as_bytes());
    h.extend(std::iter::repeat_n(b' ', pad));
    h.push(b'\n');
    h
}

/// A float type as `.npy` stores it.
trait NpyFloat: bytemuck::Pod {
    /// NumPy's little-endian type string.
    const DESCR: &'static str;
}

impl NpyFloat for f64 {
    const DESCR: &'static str = "<f8";
}

impl NpyFloat for f32 {
    const DESCR: &'static str = "<f4";
}

/// Writes `[n, 3, 3]` values to `path` through a sibling temporary file (fsynced, then
/// renamed), so that a failure never leaves a truncated array behind. The values go out as one
/// write of the buffer itself (no per-element encoding): the level-5 grid's 170 MB then take
/// about as long as copying the file.
fn write_npy<T: NpyFloat>(path: &Path, n: usize, data: &[T]) -> Result<()> {
    atomic_write_with(path, |tmp| {
        let io = |e| ModelError::io(tmp, e);
        let mut out = std::fs::File::create(tmp).map_err(io)?;
        out.write_all(&npy_header(T::DESCR, n)).map_err(io)?;
        if cfg!(target_endian = "little") {
            out.write_all(bytemuck::cast_slice(data)).map_err(io)?;
        } else {
            // .npy says little-endian; swap a chunk at a time.
            for chunk in data.chunks(1 << 16) {
                let mut bytes: Vec<u8> = bytemuck::cast_slice(chunk).to_vec();
                bytes.chunks_exact_mut(std::mem::size_of::<T>()).for_each(<[u8]>::reverse);
                out.write_all(&bytes).map_err(io)?;
            }
        }
        Ok(())
    })
    .with_context(|| format!("cannot write the grid to {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_a_readable_npy() {
        let dir = std::env::temp_dir().join(format!("hyperpose-grid-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let out = dir.join("g.npy");
        run(Args { level: 1, out: out.clone(), dtype: Dtype::F64, quiet: true }).unwrap();
        let bytes = std::fs::read(&out).unwrap();
        let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
        assert_eq!(npy.shape(), &[576, 3, 3]);
        assert_eq!(npy.order(), npyz::Order::C);
        let values: Vec<f64> = npy.into_vec().unwrap();
        let grid = HopfGrid::new(1).unwrap();
        assert_eq!(&values[9 * 48..9 * 49], &grid.row_major(48));
        // Header as NumPy writes it: magic, version, little-endian f8 descr.
        assert_eq!(&bytes[..6], b"\x93NUMPY");
        let header = String::from_utf8_lossy(&bytes[10..80]);
        assert!(header.contains("'descr': '<f8'") && header.contains("(576, 3, 3"), "{header}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn unwritable_path_is_a_clear_error() {
        let err =
            run(Args { level: 0, out: "/nonexistent-dir/x/g.npy".into(), dtype: Dtype::F32, quiet: true }).unwrap_err();
        let msg = format!("{err:#}");
        assert!(msg.contains("/nonexistent-dir/x/g.npy"), "{msg}");
        let err = run(Args { level: 7, out: "g.npy".into(), dtype: Dtype::F32, quiet: true }).unwrap_err();
        assert!(err.to_string().contains("--level 0 to 6"), "{err}");
    }
}
