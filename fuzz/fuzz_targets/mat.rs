//! Pascal3D+ `.mat` annotations: any bytes give a record or an error. matrw panics on some
//! malformed files; `parse_mat` contains those (a panic inside matrw becomes a "parser failed"
//! error, which this target accepts), while any other panic aborts through libFuzzer's hook
//! and is reported as a crash.
#![no_main]

use std::path::Path;

use hyperpose_data::pascal3d::parse_mat;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Err(e) = parse_mat(data, Path::new("fuzz.mat")) {
        assert!(e.to_string().contains("fuzz.mat"), "{e}");
    }
});
