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

/// Whether a backend computes on the host CPU, where policies take their prepared encoders
/// and training its host FiLM path.
pub fn is_cpu(name: &str) -> bool {
    matches!(name, "flex" | "ndarray")
}

/// Loads a policy file for a backend by name: on a CPU backend with its FiLM network and
/// history encoder prepared for the host with `options` (same outputs within 1e-5, 1.5–1.9×
/// faster; docs/speed.md).
pub fn load_policy(
    weights: &std::path::Path,
    clip: Option<&std::path::Path>,
    backend: &str,
    options: lelan_infer::PrepareOptions,
) -> anyhow::Result<lelan_infer::Policy> {
    use anyhow::Context;
    let device = device(backend)?;
    let options = lelan_infer::LoadOptions {
        clip: clip.map(std::path::Path::to_path_buf),
        prepare: options,
        ..Default::default()
    };
    lelan_infer::Policy::load(weights, &options, &device)
        .with_context(|| format!("loading {}", weights.display()))
}

/// `n` devices of a backend for data-parallel training: `n` flex (or ndarray) CPU workers, or
/// wgpu's discrete GPUs `0..n`. Autodiff devices.
pub fn devices(name: &str, n: usize) -> anyhow::Result<Vec<Device>> {
    anyhow::ensure!(n > 0, "--devices must be at least 1");
    match name {
        #[cfg(feature = "wgpu")]
        "wgpu" => Ok((0..n)
            .map(|i| Device::wgpu(burn::tensor::DeviceKind::DiscreteGpu(i)).autodiff())
            .collect()),
        other => {
            let d = device(other)?;
            Ok((0..n).map(|_| d.clone().autodiff()).collect())
        }
    }
}
