//! The one place the binary names a backend.

use burn::tensor::Device;

/// Backends this build was compiled with.
pub fn available() -> Vec<&'static str> {
    [
        #[cfg(feature = "flex")]
        "flex",
        #[cfg(feature = "ndarray")]
        "ndarray",
        #[cfg(feature = "wgpu")]
        "wgpu",
    ]
    .to_vec()
}

/// The device of a backend by name, or an error listing what this build has.
pub fn device(name: &str) -> anyhow::Result<Device> {
    match name {
        #[cfg(feature = "flex")]
        "flex" => Ok(Device::flex()),
        #[cfg(feature = "ndarray")]
        #[allow(deprecated)]
        "ndarray" => Ok(Device::ndarray()),
        #[cfg(feature = "wgpu")]
        "wgpu" => Ok(Device::wgpu(Default::default())),
        other => anyhow::bail!(
            "backend `{other}` is not in this build (available: {}); rebuild with `--features {other}`",
            available().join(", ")
        ),
    }
}
