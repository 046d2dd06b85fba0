//! `.npy` rotation arrays and `.npz` archives: any bytes give rows or an error, never a panic
//! or an allocation sized by a header's claim. The first byte picks the container: even, the
//! rest is a bare `.npy` stream; odd, it is written to a file and opened as a zip archive.
#![no_main]

use std::io::Cursor;
use std::path::{Path, PathBuf};

use hyperpose_data::npy::{open_zip_member, zip_member_names, RotationRows};
use libfuzzer_sys::fuzz_target;

fn read_rows(reader: hyperpose_data::npy::SendRead, at: &Path) {
    if let Ok(mut rows) = RotationRows::open(reader, at) {
        for _ in 0..64 {
            match rows.next_row() {
                Ok(Some(_)) => {}
                Ok(None) => break,
                Err(e) => {
                    assert!(e.to_string().contains(&*at.to_string_lossy()), "{e}");
                    break;
                }
            }
        }
    }
}

fn scratch() -> PathBuf {
    std::env::temp_dir().join(format!("hyperpose-fuzz-npz-{}.npz", std::process::id()))
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else { return };
    if mode % 2 == 0 {
        read_rows(Box::new(Cursor::new(rest.to_vec())), Path::new("fuzz.npy"));
        return;
    }
    let path = scratch();
    std::fs::write(&path, rest).expect("scratch file");
    if let Ok(names) = zip_member_names(&path) {
        for name in names.iter().take(4) {
            if let Ok(member) = open_zip_member(&path, name) {
                read_rows(member, &path);
            }
        }
    }
    let _ = open_zip_member(&path, "rotations.npy");
});
