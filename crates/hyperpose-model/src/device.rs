//! The device a configuration names: the CPU, or a CUDA GPU checked before its first use.

use candle_core::Device;

use crate::error::{ModelError, Result};

/// Picks the device named in a configuration (`cpu` or `cuda`).
///
/// `cuda` fails with one line, never a panic: in a build without the `cuda` feature it says how
/// to rebuild, and in a `cuda` build on a machine without a driver or a GPU it names what is
/// missing (see [`cuda_device`]).
pub fn device_for(name: &str) -> Result<Device> {
    match name {
        "cpu" => Ok(Device::Cpu),
        "cuda" => cuda_device(0),
        other => Err(ModelError::Invalid(format!("unknown device `{other}` (cpu or cuda)"))),
    }
}

/// CUDA device `ordinal`, after checking that CUDA's libraries can be loaded.
///
/// cudarc opens libcuda, cuBLAS, cuBLASLt, cuRAND and NVRTC at their first use and panics when
/// one is missing, deep inside the first kernel launch; checking them all here turns that into
/// an error that says which library to put on `LD_LIBRARY_PATH`.
#[cfg(feature = "cuda")]
pub fn cuda_device(ordinal: usize) -> Result<Device> {
    use candle_core::cuda_backend::cudarc;
    let missing =
        |what: &str, hint: &str| ModelError::Invalid(format!("no CUDA device found: {what} cannot be loaded ({hint})"));
    // SAFETY: each check only dlopens the library by its usual names and closes it again.
    unsafe {
        if !cudarc::driver::sys::is_culib_present() {
            return Err(missing("the NVIDIA driver library libcuda.so", "no NVIDIA driver on this machine?"));
        }
        let libraries = [
            ("cuBLAS (libcublas.so.13)", cudarc::cublas::sys::is_culib_present()),
            ("cuBLASLt (libcublasLt.so.13)", cudarc::cublaslt::sys::is_culib_present()),
            ("cuRAND (libcurand.so.10)", cudarc::curand::sys::is_culib_present()),
            ("NVRTC (libnvrtc.so.13)", cudarc::nvrtc::sys::is_culib_present()),
        ];
        if let Some((name, _)) = libraries.iter().find(|(_, present)| !present) {
            return Err(missing(name, "add the folder that holds it to LD_LIBRARY_PATH; docs/gpu.md"));
        }
    }
    // A driver without a usable GPU is an error from cuInit; anything cudarc still panics on
    // (an older driver missing a symbol) is caught and reported the same way.
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let made = std::panic::catch_unwind(|| Device::new_cuda(ordinal));
    std::panic::set_hook(hook);
    match made {
        Ok(Ok(device)) => Ok(device),
        Ok(Err(e)) => Err(ModelError::Invalid(format!("no CUDA device found: CUDA device {ordinal}: {e}"))),
        Err(panic) => {
            let why = panic
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| panic.downcast_ref::<&str>().copied())
                .unwrap_or("cudarc panicked");
            Err(ModelError::Invalid(format!(
                "no CUDA device found: CUDA device {ordinal}: {}",
                why.lines().next().unwrap_or(why)
            )))
        }
    }
}

/// Without the `cuda` feature there is no CUDA device: says how to build one in.
#[cfg(not(feature = "cuda"))]
pub fn cuda_device(_ordinal: usize) -> Result<Device> {
    Err(ModelError::Invalid(
        "this binary was built without CUDA: build it with `scripts/cuda-build` (or `cargo build --release \
         -p hyperpose --features cuda`), see docs/gpu.md"
            .into(),
    ))
}
