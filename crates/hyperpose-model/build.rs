//! With the `cuda` feature, tells the linker where CUDA's runtime library is.
//!
//! candle-kernels links its statically compiled kernels against `-lcudart` but passes no search
//! path, so a toolkit outside the linker's default folders (the pip wheels that
//! `scripts/cuda-build` unpacks, or any `CUDA_ROOT`) would not be found. A build script's
//! search paths reach every binary and test that links this crate. Without the feature this
//! does nothing.

use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    for var in ["CUDA_ROOT", "CUDA_PATH", "CUDA_HOME", "CUDA_TOOLKIT_ROOT_DIR"] {
        println!("cargo:rerun-if-env-changed={var}");
    }
    if std::env::var_os("CARGO_FEATURE_CUDA").is_none() {
        return;
    }
    let roots = ["CUDA_ROOT", "CUDA_PATH", "CUDA_HOME", "CUDA_TOOLKIT_ROOT_DIR"]
        .iter()
        .filter_map(|v| std::env::var_os(v).map(PathBuf::from))
        .chain([PathBuf::from("/usr/local/cuda")]);
    let mut found = false;
    for root in roots {
        for lib in ["lib", "lib64", "targets/x86_64-linux/lib"] {
            let dir = root.join(lib);
            if dir.join("libcudart.so").exists() || dir.join("libcudart_static.a").exists() {
                println!("cargo:rustc-link-search=native={}", dir.display());
                found = true;
            }
        }
        if found {
            break;
        }
    }
    if !found {
        println!(
            "cargo:warning=no CUDA_ROOT with libcudart found; the link relies on the linker's default folders \
             (scripts/cuda-build sets CUDA_ROOT)"
        );
    }
}
