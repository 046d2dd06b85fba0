//! `.npz` archives of rotation arrays (`rotations.npz` of the raw SYMSOL layout), read as
//! streams of rows so that a split's hundreds of megabytes of equivalent rotations never sit in
//! memory at once.
//!
//! The archive's directory is read with `zip`; each member is then opened on its own file handle
//! (stored members as a byte range, deflated ones — `np.savez_compressed` — through a decoder) so
//! the row stream owns its reader and can live in an iterator.

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use nalgebra::Matrix3;
use npyz::WriterBuilder;

use crate::error::{DataError, Location};

/// A byte stream that can be moved into another thread.
pub type SendRead = Box<dyn Read + Send>;

fn zip_err(path: &Path, e: impl std::fmt::Display) -> DataError {
    DataError::format(Location::file(path), format!("not a readable zip/npz archive: {e}"))
}

/// Open one member of a zip archive as an owned, streaming reader.
pub fn open_zip_member(path: &Path, member: &str) -> Result<SendRead, DataError> {
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let mut zip = zip::ZipArchive::new(BufReader::new(file)).map_err(|e| zip_err(path, e))?;
    let (method, start, size) = {
        let entry = zip
            .by_name(member)
            .map_err(|e| DataError::format(Location::file(path), format!("archive has no member '{member}': {e}")))?;
        let start = entry
            .data_start()
            .ok_or_else(|| DataError::format(Location::file(path), format!("member '{member}' has no data offset")))?;
        (entry.compression(), start, entry.compressed_size())
    };
    let mut file = File::open(path).map_err(|e| DataError::io(path, e))?;
    file.seek(SeekFrom::Start(start)).map_err(|e| DataError::io(path, e))?;
    let range = BufReader::with_capacity(1 << 20, file).take(size);
    match method {
        zip::CompressionMethod::Stored => Ok(Box::new(range)),
        zip::CompressionMethod::Deflated => Ok(Box::new(BufReader::new(flate2::read::DeflateDecoder::new(range)))),
        other => Err(DataError::format(
            Location::file(path),
            format!("member '{member}' uses compression {other:?}; only stored and deflated are supported"),
        )),
    }
}

/// The member names of a zip archive.
pub fn zip_member_names(path: &Path) -> Result<Vec<String>, DataError> {
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let zip = zip::ZipArchive::new(BufReader::new(file)).map_err(|e| zip_err(path, e))?;
    zip.file_names().map(|n| n.map(|s| s.into_owned()).map_err(|e| zip_err(path, e))).collect()
}

enum Elements {
    F32(npyz::NpyReader<f32, SendRead>),
    F64(npyz::NpyReader<f64, SendRead>),
}

/// Rows of an `[N, M, 3, 3]` rotation array, read one `[M, 3, 3]` row at a time.
pub struct RotationRows {
    elements: Elements,
    at: PathBuf,
    rows: u64,
    per_row: usize,
    next: u64,
}

impl RotationRows {
    /// Parse the `.npy` header from `reader`; `at` names the array in error messages.
    pub fn open(reader: SendRead, at: &Path) -> Result<RotationRows, DataError> {
        let bad = |d: String| DataError::format(Location::file(at), d);
        let reader = checked_header(reader).map_err(|e| bad(format!("not a .npy array: {e}")))?;
        let npy = npyz::NpyFile::new(reader).map_err(|e| bad(format!("not a .npy array: {e}")))?;
        let shape = npy.shape().to_vec();
        if shape.len() != 4 || shape[2] != 3 || shape[3] != 3 || shape[1] == 0 {
            return Err(bad(format!("rotation array has shape {shape:?}, expected [N, M, 3, 3] with M ≥ 1")));
        }
        if npy.order() != npyz::Order::C {
            return Err(bad("rotation array is in Fortran order; expected C order".into()));
        }
        let dtype = npy.dtype().descr();
        let elements = match npy.try_data::<f32>() {
            Ok(r) => Elements::F32(r),
            Err(npy) => match npy.try_data::<f64>() {
                Ok(r) => Elements::F64(r),
                Err(_) => return Err(bad(format!("rotation array has dtype {dtype}, expected float32 or float64"))),
            },
        };
        Ok(RotationRows { elements, at: at.to_path_buf(), rows: shape[0], per_row: shape[1] as usize, next: 0 })
    }

    /// N, the number of rows (images).
    pub fn num_rows(&self) -> u64 {
        self.rows
    }

    /// M, the number of rotations per row.
    pub fn per_row(&self) -> usize {
        self.per_row
    }

    /// The next row as `M` matrices (not yet checked to be rotations), or `None` at the end.
    pub fn next_row(&mut self) -> Result<Option<Vec<Matrix3<f64>>>, DataError> {
        if self.next >= self.rows {
            return Ok(None);
        }
        let mut out = Vec::with_capacity(self.per_row);
        let mut m = [0f64; 9];
        for _ in 0..self.per_row {
            for v in m.iter_mut() {
                let x = match &mut self.elements {
                    Elements::F32(r) => r.next().map(|x| x.map(f64::from)),
                    Elements::F64(r) => r.next(),
                };
                *v = match x {
                    Some(Ok(x)) => x,
                    // npyz reads each element with read_exact: short data is an EOF error.
                    Some(Err(e)) if e.kind() == std::io::ErrorKind::UnexpectedEof => {
                        return Err(DataError::Truncated {
                            at: Location::record(&self.at, self.next),
                            detail: "array data ends early".into(),
                        })
                    }
                    Some(Err(e)) => return Err(DataError::io(&self.at, e)),
                    None => {
                        return Err(DataError::Truncated {
                            at: Location::record(&self.at, self.next),
                            detail: "array data ends early".into(),
                        })
                    }
                };
            }
            out.push(Matrix3::from_row_slice(&m));
        }
        self.next += 1;
        Ok(Some(out))
    }
}

/// Longest `.npy` header accepted (NumPy writes well under 1 KiB for any array we read).
const MAX_HEADER_LEN: usize = 1 << 16;
/// Deepest bracket nesting accepted in a header (NumPy's is 2: a dict holding a tuple).
const MAX_HEADER_DEPTH: usize = 8;

/// Reads the `.npy` preamble and header and checks them before npyz parses the header:
/// npyz's Python-literal parser takes time exponential in the bracket nesting (a 400-byte
/// header of `{{{{…` ran for minutes; found by `fuzz/`). Returns a stream that starts over
/// at the first byte.
fn checked_header(mut reader: SendRead) -> std::io::Result<SendRead> {
    use std::io::{Error, ErrorKind};
    let invalid = |m: String| Error::new(ErrorKind::InvalidData, m);
    let mut pre = vec![0u8; 10];
    reader.read_exact(&mut pre)?;
    if &pre[..6] != b"\x93NUMPY" {
        return Err(invalid("no .npy magic (\\x93NUMPY)".into()));
    }
    let len = match pre[6] {
        1 => u16::from_le_bytes([pre[8], pre[9]]) as usize,
        2 | 3 => {
            let mut more = [0u8; 2];
            reader.read_exact(&mut more)?;
            pre.extend(more);
            u32::from_le_bytes([pre[8], pre[9], pre[10], pre[11]]) as usize
        }
        v => return Err(invalid(format!("unknown .npy format version {v}"))),
    };
    if len > MAX_HEADER_LEN {
        return Err(invalid(format!("header of {len} bytes (at most {MAX_HEADER_LEN})")));
    }
    let mut header = vec![0u8; len];
    reader.read_exact(&mut header)?;
    let mut depth = 0usize;
    for &b in &header {
        match b {
            b'(' | b'[' | b'{' => {
                depth += 1;
                if depth > MAX_HEADER_DEPTH {
                    return Err(invalid(format!("header nests brackets deeper than {MAX_HEADER_DEPTH}")));
                }
            }
            b')' | b']' | b'}' => depth = depth.saturating_sub(1),
            _ => {}
        }
    }
    pre.extend(header);
    Ok(Box::new(std::io::Cursor::new(pre).chain(reader)))
}

/// Write an `.npz` (uncompressed, as `np.savez` does) of float32 arrays `(name, shape, data)`,
/// atomically (built in memory, then written beside and renamed).
pub fn write_npz(path: &Path, arrays: &[(&str, &[u64], &[f32])]) -> Result<(), DataError> {
    let mut buf = std::io::Cursor::new(Vec::new());
    {
        let mut zip = zip::ZipWriter::new(&mut buf);
        let options = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored)
            .large_file(true);
        for (name, shape, data) in arrays {
            let expected: u64 = shape.iter().product();
            if expected != data.len() as u64 {
                return Err(DataError::Config(format!("array '{name}' has {} values but shape {shape:?}", data.len())));
            }
            zip.start_file(format!("{name}.npy"), options).map_err(|e| zip_err(path, e))?;
            let mut w = npyz::WriteOptions::new()
                .default_dtype()
                .shape(shape)
                .writer(&mut zip)
                .begin_nd()
                .map_err(|e| DataError::io(path, e))?;
            w.extend(data.iter().copied()).map_err(|e| DataError::io(path, e))?;
            w.finish().map_err(|e| DataError::io(path, e))?;
        }
        zip.finish().map_err(|e| zip_err(path, e))?;
    }
    Ok(hyperpose_io::write_atomic(path, buf.get_ref())?)
}
