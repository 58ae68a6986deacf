//! The prepared CPU path when the `cpu` feature (default) brings `lelan-cpu`, and the
//! modules alone without it: one set of calls for `Policy`.

use burn::tensor::Tensor;
use lelan_model::{LelanPolicy, PolicyInput, PolicyOutput};

#[cfg(feature = "cpu")]
pub(crate) use lelan_cpu::PreparedEncoders as Prepared;

/// Without the `cpu` feature nothing is ever prepared.
#[cfg(not(feature = "cpu"))]
#[derive(Debug)]
pub(crate) enum Prepared {}

/// The policy's forward, through the prepared encoders when given.
pub(crate) fn forward(
    network: &LelanPolicy,
    prepared: Option<&Prepared>,
    input: PolicyInput,
) -> PolicyOutput {
    match prepared {
        #[cfg(feature = "cpu")]
        Some(p) => lelan_cpu::CpuPolicy::forward_prepared(network, p, input),
        #[cfg(not(feature = "cpu"))]
        Some(p) => match *p {},
        None => network.forward(input),
    }
}

/// The FiLM features and `other` beside them (side by side on the host when prepared).
pub(crate) fn film_features_beside<R: Send>(
    network: &LelanPolicy,
    prepared: Option<&Prepared>,
    image: Tensor<4>,
    text: Tensor<2>,
    other: impl FnOnce() -> R + Send,
) -> (Tensor<2>, R) {
    #[cfg(feature = "cpu")]
    {
        lelan_cpu::CpuPolicy::film_features_beside(network, prepared, image, text, other)
    }
    #[cfg(not(feature = "cpu"))]
    {
        let _ = prepared;
        (network.film_features(image, text), other())
    }
}

/// The history encoder's token of each frame, through the prepared encoder when given.
pub(crate) fn frame_tokens(
    network: &LelanPolicy,
    prepared: Option<&Prepared>,
    frames: Tensor<4>,
) -> Option<Tensor<2>> {
    #[cfg(feature = "cpu")]
    {
        lelan_cpu::CpuPolicy::frame_tokens_with(network, prepared, frames)
    }
    #[cfg(not(feature = "cpu"))]
    {
        let _ = prepared;
        network.frame_tokens(frames)
    }
}
