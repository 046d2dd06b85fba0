//! Inputs that `fuzz/` (scripts/fuzz) found to crash or hang a reader, replayed as ordinary
//! tests. A panic hook installed first stands in for libFuzzer's, which aborts on any panic
//! that reaches it: a reader may contain a panic of a dependency (matrw) only by turning it
//! into an error without letting it through.

use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

use hyperpose_data::npy::RotationRows;
use hyperpose_data::pascal3d::parse_mat;

static PANICS_SEEN: AtomicUsize = AtomicUsize::new(0);

/// One test function, so the hook is in place before any reader runs in this binary.
#[test]
fn fuzz_found_inputs_are_errors() {
    std::panic::set_hook(Box::new(|_| {
        PANICS_SEEN.fetch_add(1, Ordering::SeqCst);
    }));

    // Target `mat`: a struct whose dimensions multiply past u32 made matrw panic with an
    // arithmetic overflow raised in `core` (not in matrw's files), which `parse_mat`'s panic
    // filter let through to libFuzzer's abort. Now every panic inside matrw is an error.
    let bytes = include_bytes!("data/fuzz/mat-struct-dims-overflow.mat");
    let e = parse_mat(bytes, Path::new("fuzz/mat-struct-dims-overflow.mat")).unwrap_err().to_string();
    assert!(e.contains("mat-struct-dims-overflow.mat") && e.contains("MATLAB"), "{e}");
    assert_eq!(PANICS_SEEN.load(Ordering::SeqCst), 0, "a matrw panic reached the process's panic hook");

    // Target `npy`: a 400-byte header of nested `{{{{…` kept npyz's header parser busy for
    // minutes (exponential in the nesting). The header is now checked first and refused.
    let bytes = include_bytes!("data/fuzz/npy-nested-header.npy");
    let start = std::time::Instant::now();
    let e = RotationRows::open(Box::new(std::io::Cursor::new(bytes.to_vec())), Path::new("fuzz/nested.npy"))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("fuzz/nested.npy") && e.contains("nests"), "{e}");
    // Generous: the unfixed parser took minutes on this input.
    assert!(start.elapsed().as_secs_f64() < 5.0, "took {:?}", start.elapsed());
    assert_eq!(PANICS_SEEN.load(Ordering::SeqCst), 0);
}
