//! `hyperpose grid` end to end: the file it writes, read back by a real .npy reader
//! and, where NumPy is installed, by `numpy.load` itself.

use std::process::Command;

fn hyperpose() -> Command {
    Command::new(env!("CARGO_BIN_EXE_hyperpose"))
}

#[test]
fn grid_file_matches_reference_sums() {
    let dir = tempdir("grid-cli");
    let out = dir.join("level2.npy");
    let status = hyperpose().args(["grid", "--level", "2", "--quiet", "--out"]).arg(&out).status().unwrap();
    assert!(status.success());
    let bytes = std::fs::read(&out).unwrap();
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
    assert_eq!(npy.shape(), &[4608, 3, 3]);
    let v: Vec<f64> = npy.into_vec().unwrap();
    let sum: f64 = v.iter().map(|x| x.abs()).sum();
    assert!((sum - 20720.856953).abs() < 1e-5, "{sum}");

    // NumPy, when present (CI installs it and sets HYPERPOSE_REQUIRE_NUMPY=1).
    let script = format!(
        "import numpy as np; a = np.load(r'{0}'); assert a.shape == (4608, 3, 3) and a.dtype == np.float64; \
         assert abs(np.abs(a).sum() - 20720.856953) < 1e-5; \
         assert np.allclose(np.einsum('nij,nkj->nik', a, a), np.eye(3)); \
         import io; b = io.BytesIO(); np.save(b, a); assert b.getvalue() == open(r'{0}', 'rb').read(), 'not numpy.save bytes'; \
         print('numpy ok')",
        out.display()
    );
    match Command::new("python3").args(["-c", &script]).output() {
        Ok(o) if o.status.success() => assert!(String::from_utf8_lossy(&o.stdout).contains("numpy ok")),
        Ok(o) => {
            let err = String::from_utf8_lossy(&o.stderr);
            let missing = err.contains("No module named 'numpy'");
            assert!(missing && std::env::var_os("HYPERPOSE_REQUIRE_NUMPY").is_none(), "numpy.load failed: {err}");
            eprintln!("numpy not installed: skipped the numpy.load check");
        }
        Err(e) => assert!(std::env::var_os("HYPERPOSE_REQUIRE_NUMPY").is_none(), "python3 not runnable: {e}"),
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_level_and_path_fail_cleanly() {
    let out = hyperpose().args(["grid", "--level", "9", "--out", "/tmp/never.npy"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--level 0 to 6"), "{err}");
    assert!(!err.contains("panicked"));
    assert!(!std::path::Path::new("/tmp/never.npy").exists());

    let out = hyperpose().args(["grid", "--level", "0", "--out", "/proc/nope/g.npy"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/proc/nope/g.npy") && !err.contains("panicked"), "{err}");
}

#[test]
fn f32_output_and_existing_file_replaced_whole() {
    let dir = tempdir("grid-f32");
    let out = dir.join("g.npy");
    std::fs::write(&out, b"old contents").unwrap();
    let o = hyperpose().args(["grid", "--level", "0", "--dtype", "f32", "--out"]).arg(&out).output().unwrap();
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stdout).contains("72 rotations"));
    let bytes = std::fs::read(&out).unwrap();
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
    assert_eq!(npy.shape(), &[72, 3, 3]);
    let v: Vec<f32> = npy.into_vec().unwrap();
    let sum: f64 = v.iter().map(|x| x.abs() as f64).sum();
    assert!((sum - 313.848647).abs() < 1e-3, "{sum}");
    // No temporary files are left next to the output.
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
    std::fs::remove_dir_all(&dir).unwrap();
}

fn tempdir(tag: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("hyperpose-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}
