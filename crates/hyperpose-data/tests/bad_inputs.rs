//! Corrupt inputs of every reader not covered elsewhere (the table in docs/reliability.md):
//! each is an error that names the file, never a panic. Inputs found by fuzzing are in
//! `fuzz_regressions.rs`.

use std::io::Cursor;
use std::path::Path;

use hyperpose_data::npy::{open_zip_member, zip_member_names, RotationRows};
use hyperpose_data::pascal3d::{load_image, parse_mat};
use hyperpose_data::DataError;

fn npy_bytes(header: &str, data: &[u8]) -> Vec<u8> {
    let mut h = header.to_string();
    // Version 1.0 pads the header with spaces to a multiple of 64 bytes, ending in '\n'.
    while (10 + h.len() + 1) % 64 != 0 {
        h.push(' ');
    }
    h.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend((h.len() as u16).to_le_bytes());
    out.extend(h.as_bytes());
    out.extend(data);
    out
}

fn open_npy(bytes: Vec<u8>) -> Result<RotationRows, DataError> {
    RotationRows::open(Box::new(Cursor::new(bytes)), Path::new("bad/rotations.npy"))
}

fn all_rows(mut rows: RotationRows) -> Result<usize, DataError> {
    let mut n = 0;
    while rows.next_row()?.is_some() {
        n += 1;
    }
    Ok(n)
}

#[test]
fn npy_with_a_wrong_header_is_an_error_naming_the_array() {
    let eye: Vec<u8> = [1f32, 0., 0., 0., 1., 0., 0., 0., 1.].iter().flat_map(|v| v.to_le_bytes()).collect();
    // The well-formed array reads, so the failures below are the header's.
    let good = npy_bytes("{'descr': '<f4', 'fortran_order': False, 'shape': (1, 1, 3, 3), }", &eye);
    assert_eq!(all_rows(open_npy(good).unwrap()).unwrap(), 1);
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("bad magic", b"\x93NUMPX\x01\x00\x10\x00{}".to_vec(), "not a .npy"),
        ("header not a dict", npy_bytes("[1, 2, 3]", &eye), "not a .npy"),
        ("empty file", Vec::new(), "not a .npy"),
        (
            "header cut short",
            npy_bytes("{'descr': '<f4', 'fortran_order': False, 'shape': (1, 1, 3, 3), }", &eye)[..30].to_vec(),
            "not a .npy",
        ),
        ("wrong shape", npy_bytes("{'descr': '<f4', 'fortran_order': False, 'shape': (1, 3, 3), }", &eye), "shape"),
        (
            "no rotations per row",
            npy_bytes("{'descr': '<f4', 'fortran_order': False, 'shape': (1, 0, 3, 3), }", &[]),
            "shape",
        ),
        (
            "integer dtype",
            npy_bytes("{'descr': '<i4', 'fortran_order': False, 'shape': (1, 1, 3, 3), }", &eye),
            "dtype",
        ),
        (
            "Fortran order",
            npy_bytes("{'descr': '<f4', 'fortran_order': True, 'shape': (1, 1, 3, 3), }", &eye),
            "Fortran",
        ),
    ];
    for (what, bytes, says) in cases {
        let e = open_npy(bytes).err().unwrap_or_else(|| panic!("{what}: accepted"));
        let msg = e.to_string();
        assert!(msg.contains("bad/rotations.npy") && msg.contains(says), "{what}: {msg}");
    }
    // A header claiming more rows than the data holds: the row that runs out is an error.
    let short = npy_bytes("{'descr': '<f4', 'fortran_order': False, 'shape': (3, 1, 3, 3), }", &eye);
    let e = all_rows(open_npy(short).unwrap()).unwrap_err();
    assert!(matches!(e, DataError::Truncated { .. }) && e.to_string().contains("bad/rotations.npy"), "{e}");
}

#[test]
fn npz_that_is_not_a_zip_or_lacks_the_member_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let not_zip = dir.path().join("rotations.npz");
    std::fs::write(&not_zip, b"PK\x03\x04 this is no archive").unwrap();
    let e = zip_member_names(&not_zip).unwrap_err().to_string();
    assert!(e.contains("rotations.npz") && e.contains("zip"), "{e}");
    let e = open_zip_member(&not_zip, "cube.npy").err().unwrap().to_string();
    assert!(e.contains("rotations.npz"), "{e}");
    // A real archive (NumPy's) without the member asked for.
    let npz = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/numpy_savez_compressed.npz");
    let e = open_zip_member(&npz, "sphereX.npy").err().unwrap().to_string();
    assert!(e.contains("numpy_savez_compressed.npz") && e.contains("sphereX.npy"), "{e}");
    // The archive cut in half: its directory (at the end) is gone.
    let half = dir.path().join("half.npz");
    let bytes = std::fs::read(&npz).unwrap();
    std::fs::write(&half, &bytes[..bytes.len() / 2]).unwrap();
    let e = zip_member_names(&half).unwrap_err().to_string();
    assert!(e.contains("half.npz"), "{e}");
}

#[test]
fn jpeg_and_png_that_do_not_decode_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let img = image::RgbImage::from_fn(24, 16, |x, y| image::Rgb([x as u8 * 10, y as u8 * 10, 128]));
    for ext in ["jpg", "png"] {
        let good = dir.path().join(format!("good.{ext}"));
        img.save(&good).unwrap();
        assert_eq!(load_image(&good).unwrap().dimensions(), (24, 16));
        let bytes = std::fs::read(&good).unwrap();
        let truncated = dir.path().join(format!("truncated.{ext}"));
        std::fs::write(&truncated, &bytes[..bytes.len() / 3]).unwrap();
        let garbage = dir.path().join(format!("garbage.{ext}"));
        std::fs::write(&garbage, b"\xff\xd8\xff\xe0 not really an image").unwrap();
        let empty = dir.path().join(format!("empty.{ext}"));
        std::fs::write(&empty, b"").unwrap();
        for bad in [&truncated, &garbage, &empty] {
            let e = load_image(bad).unwrap_err();
            let name = bad.file_name().unwrap().to_string_lossy().into_owned();
            assert!(matches!(e, DataError::Image { .. }) && e.to_string().contains(&name), "{name}: {e}");
        }
    }
    let e = load_image(&dir.path().join("missing.jpg")).unwrap_err().to_string();
    assert!(e.contains("missing.jpg"), "{e}");
}

#[test]
fn mat_files_that_are_not_level_5_are_errors_naming_the_file() {
    let mut header = b"MATLAB 5.0 MAT-file".to_vec();
    header.resize(116, b' ');
    header.extend([0u8; 8]);
    header.extend(0x0100u16.to_le_bytes());
    header.extend(b"IM");
    let mut cut_element = header.clone();
    // A miMATRIX tag claiming 4 KiB, with 8 bytes present.
    cut_element.extend(14u32.to_le_bytes());
    cut_element.extend(4096u32.to_le_bytes());
    cut_element.extend([0u8; 8]);
    let mut bad_zlib = header.clone();
    bad_zlib.extend(15u32.to_le_bytes());
    bad_zlib.extend(8u32.to_le_bytes());
    bad_zlib.extend(b"notzlib!");
    for (what, bytes) in [
        ("empty", Vec::new()),
        ("text", b"hello, world".to_vec()),
        ("header only", header.clone()),
        ("cut element", cut_element),
        ("bad zlib", bad_zlib),
        ("v7.3 (HDF5)", b"\x89HDF\r\n\x1a\n".iter().copied().chain([0u8; 200]).collect()),
    ] {
        let e = parse_mat(&bytes, Path::new("Annotations/car/bad.mat")).unwrap_err().to_string();
        assert!(e.contains("bad.mat"), "{what}: {e}");
    }
}
