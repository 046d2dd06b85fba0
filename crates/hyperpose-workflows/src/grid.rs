//! `hyperpose grid`: write the HopfGrid as a NumPy array.

use anyhow::{bail, Context, Result};
use so3_grid::{HopfGrid, MAX_LEVEL};
use std::io::Write;
use std::path::Path;
use std::time::Instant;

/// Element type of the written array.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Dtype {
    /// 64-bit floats (`<f8`), exact to the grid's construction.
    F64,
    /// 32-bit floats (`<f4`), what IPDF keeps in memory.
    F32,
}

/// What [`write_grid`] wrote.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridWritten {
    /// Rotations.
    pub rotations: usize,
    /// Bytes of array data.
    pub bytes: usize,
    /// Seconds to build the grid.
    pub built_seconds: f64,
    /// Seconds in all, writing included.
    pub seconds: f64,
}

/// Writes Implicit-PDF's equivolumetric grid of `level` to `out` as a NumPy `.npy` array
/// `[N, 3, 3]` (C order, rotation `index = tilt·npix + pixel`), atomically (temporary file,
/// then rename).
pub fn write_grid(level: u32, dtype: Dtype, out: &Path) -> Result<GridWritten> {
    if level > MAX_LEVEL {
        bail!("grid level {level} is out of range: use --level 0 to {MAX_LEVEL}");
    }
    let start = Instant::now();
    let grid = HopfGrid::new(level)?;
    let n = grid.len();
    let (built, bytes) = match dtype {
        Dtype::F64 => {
            let mut buf = vec![0f64; 9 * n];
            grid.write_row_major_f64(&mut buf);
            let built = start.elapsed();
            write_npy(out, n, &buf, "the grid")?;
            (built, 8 * buf.len())
        }
        Dtype::F32 => {
            let mut buf = vec![0f32; 9 * n];
            grid.write_row_major_f32(&mut buf);
            let built = start.elapsed();
            write_npy(out, n, &buf, "the grid")?;
            (built, 4 * buf.len())
        }
    };
    Ok(GridWritten { rotations: n, bytes, built_seconds: built.as_secs_f64(), seconds: start.elapsed().as_secs_f64() })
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
pub(crate) trait NpyFloat: bytemuck::Pod {
    /// NumPy's little-endian type string.
    const DESCR: &'static str;
}

impl NpyFloat for f64 {
    const DESCR: &'static str = "<f8";
}

impl NpyFloat for f32 {
    const DESCR: &'static str = "<f4";
}

/// Writes `[n, 3, 3]` values (`what`, for errors) to `path` through a sibling temporary file (fsynced, then
/// renamed), so that a failure never leaves a truncated array behind. The values go out as one
/// write of the buffer itself (no per-element encoding): the level-5 grid's 170 MB then take
/// about as long as copying the file.
pub(crate) fn write_npy<T: NpyFloat>(path: &Path, n: usize, data: &[T], what: &str) -> Result<()> {
    hyperpose_io::write_atomic_with(path, |tmp| -> std::io::Result<()> {
        let mut out = std::fs::File::create(tmp)?;
        out.write_all(&npy_header(T::DESCR, n))?;
        if cfg!(target_endian = "little") {
            out.write_all(bytemuck::cast_slice(data))?;
        } else {
            // .npy says little-endian; swap a chunk at a time.
            for chunk in data.chunks(1 << 16) {
                let mut bytes: Vec<u8> = bytemuck::cast_slice(chunk).to_vec();
                bytes.chunks_exact_mut(std::mem::size_of::<T>()).for_each(<[u8]>::reverse);
                out.write_all(&bytes)?;
            }
        }
        Ok(())
    })
    .with_context(|| format!("cannot write {what} to {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_a_readable_npy() {
        let dir = std::env::temp_dir().join(format!("hyperpose-grid-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let out = dir.join("g.npy");
        let w = write_grid(1, Dtype::F64, &out).unwrap();
        assert_eq!((w.rotations, w.bytes), (576, 576 * 9 * 8));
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
        let err = write_grid(0, Dtype::F32, "/nonexistent-dir/x/g.npy".as_ref()).unwrap_err();
        let msg = format!("{err:#}");
        assert!(msg.contains("/nonexistent-dir/x/g.npy"), "{msg}");
        let err = write_grid(7, Dtype::F32, "g.npy".as_ref()).unwrap_err();
        assert!(err.to_string().contains("--level 0 to 6"), "{err}");
    }
}
