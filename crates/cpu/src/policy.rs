//! The whole policy through the CPU path: prepared encoders for inference, the taped FiLM
//! network for training.

use std::sync::Arc;

use burn::tensor::Tensor;
use lelan_model::{HistoryEncoder, LelanPolicy, PolicyInput, PolicyOutput};

use crate::CpuError;
use crate::prepared::efficientnet::{PrepareEfficientNet, PreparedEfficientNet};
use crate::prepared::film::{PrepareFilm, PrepareOptions, PreparedFilm, Scratch};
use crate::taped::film::{FilmGradients, FilmTape, TapedFilm};

/// A policy's image encoders prepared for the CPU path, from [`CpuPolicy::prepare`].
#[derive(Debug)]
pub struct PreparedEncoders {
    /// The FiLM network.
    pub film: PreparedFilm,
    /// The EfficientNet history encoder (`lelan_col`).
    pub history: Option<PreparedEfficientNet>,
}

/// `encoder`'s EfficientNet on `frames` `[n, 3, s, s]` → `[n, features]`: the prepared one
/// when `prepared` has it, else the module.
fn efficientnet(
    encoder: &HistoryEncoder,
    prepared: Option<&PreparedEncoders>,
    frames: Tensor<4>,
) -> Tensor<2> {
    match prepared.and_then(|p| p.history.as_ref()) {
        Some(efficientnet) => efficientnet.forward(frames),
        None => encoder.encoder.forward(frames),
    }
}

/// The policy through the CPU path. Every method with a `prepared` argument runs the modules
/// when it is `None`, so one call site serves both.
pub trait CpuPolicy {
    /// Both image encoders with their weights prepared for the CPU path ([`PreparedFilm`],
    /// [`PreparedEfficientNet`]); errors name a layer that cannot be prepared.
    fn prepare(&self) -> Result<PreparedEncoders, CpuError> {
        self.prepare_with(PrepareOptions::default())
    }

    /// [`CpuPolicy::prepare`] with `options` for the FiLM network (opt-in Winograd).
    fn prepare_with(&self, options: PrepareOptions) -> Result<PreparedEncoders, CpuError>;

    /// [`LelanPolicy::forward`] with the image encoders of [`CpuPolicy::prepare`] (made from
    /// this policy): the same outputs within 1e-5, faster on a CPU device.
    fn forward_prepared(&self, prepared: &PreparedEncoders, input: PolicyInput) -> PolicyOutput;

    /// The FiLM network's features `[batch, feature_dim]` of `image` `[batch, 3, S, S]` and
    /// the prompt feature `text` `[batch, text_dim]`, through the prepared path when given.
    fn film_features_with(
        &self,
        prepared: Option<&PreparedEncoders>,
        image: Tensor<4>,
        text: Tensor<2>,
    ) -> Tensor<2>;

    /// [`CpuPolicy::film_features_with`], and `other` beside it (the history encoder's
    /// tokens, which do not depend on the FiLM network): with `prepared`, on the host, the two
    /// run side by side on rayon's threads, so the FiLM network's products fill the gaps the
    /// history branch's many small passes leave at their joins (`official_col()` 1.10–1.26×
    /// faster in the same rounds, docs/speed.md); without, one after the other. The outputs
    /// are the same bits either way.
    fn film_features_beside<R: Send>(
        &self,
        prepared: Option<&PreparedEncoders>,
        image: Tensor<4>,
        text: Tensor<2>,
        other: impl FnOnce() -> R + Send,
    ) -> (Tensor<2>, R);

    /// [`LelanPolicy::frame_tokens`] through the prepared history encoder when given.
    fn frame_tokens_with(
        &self,
        prepared: Option<&PreparedEncoders>,
        frames: Tensor<4>,
    ) -> Option<Tensor<2>>;

    /// [`LelanPolicy::forward`] for training on a CPU device: the FiLM network runs on the
    /// host ([`TapedFilm::forward_taped`]) and everything else on the modules, on the
    /// autodiff device. The outputs equal [`LelanPolicy::forward`]'s within 1e-5, and
    /// [`TapedForward::backward`] gives the same gradients (tested within 1e-5); a training
    /// step of `official()` at batch 16 runs 2.1–2.5× faster than through the modules'
    /// autodiff, `tiny()` at batch 32 1.4× (docs/speed.md). Errors name a FiLM layer the host
    /// path cannot run, a wrong image size or missing history frames. The FiLM network's row
    /// matrices come from `cache` and go back there ([`TapedFilm::forward_taped`]): keep one
    /// for a whole run.
    fn forward_taped(
        &self,
        input: PolicyInput,
        cache: &Arc<Scratch>,
    ) -> Result<TapedForward, CpuError>;
}

impl CpuPolicy for LelanPolicy {
    fn prepare_with(&self, options: PrepareOptions) -> Result<PreparedEncoders, CpuError> {
        Ok(PreparedEncoders {
            film: self.film.prepare_with(options)?,
            history: self
                .history
                .as_ref()
                .map(|h| h.encoder.prepare())
                .transpose()?,
        })
    }

    fn forward_prepared(&self, prepared: &PreparedEncoders, input: PolicyInput) -> PolicyOutput {
        if let Err(e) = self.check_input(&input) {
            panic!("{e}");
        }
        if self.is_fused() {
            // The prepared FiLM network gives its features, not the modulated map the fused
            // head reads: the modules' forward, the same outputs.
            return self.forward(input);
        }
        let prepared = Some(prepared);
        let (film_features, tokens) = match (&self.history, input.history) {
            (Some(encoder), Some(frames)) => {
                let (film, tokens) =
                    self.film_features_beside(prepared, input.image, input.text, || {
                        encoder.forward_with(frames, |x| efficientnet(encoder, prepared, x))
                    });
                (film, Some(tokens))
            }
            _ => (
                self.film_features_with(prepared, input.image, input.text),
                None,
            ),
        };
        self.forward_from_tokens(film_features, tokens)
    }

    fn film_features_with(
        &self,
        prepared: Option<&PreparedEncoders>,
        image: Tensor<4>,
        text: Tensor<2>,
    ) -> Tensor<2> {
        match prepared {
            Some(p) => p.film.forward(image, text),
            None => self.film.forward(image, text),
        }
    }

    fn film_features_beside<R: Send>(
        &self,
        prepared: Option<&PreparedEncoders>,
        image: Tensor<4>,
        text: Tensor<2>,
        other: impl FnOnce() -> R + Send,
    ) -> (Tensor<2>, R) {
        let film = || self.film_features_with(prepared, image, text);
        match prepared {
            Some(_) => rayon::join(film, other),
            None => (film(), other()),
        }
    }

    fn frame_tokens_with(
        &self,
        prepared: Option<&PreparedEncoders>,
        frames: Tensor<4>,
    ) -> Option<Tensor<2>> {
        let encoder = self.history.as_ref()?;
        Some(encoder.frame_tokens(frames, |x| efficientnet(encoder, prepared, x)))
    }

    fn forward_taped(
        &self,
        input: PolicyInput,
        cache: &Arc<Scratch>,
    ) -> Result<TapedForward, CpuError> {
        self.check_input(&input)?;
        let film = self.film.film_parameters(input.text);
        let (features, mut tape) = self.film.forward_taped(input.image, film.clone(), cache)?;
        let features = Tensor::from_inner(features).require_grad();
        let map = match &self.grounding {
            Some(_) => tape
                .take_map()
                .map(|m| Tensor::from_inner(m).require_grad()),
            None => None,
        };
        let tokens = match (&self.history, input.history) {
            (Some(encoder), Some(frames)) => Some(encoder.forward(frames)),
            _ => None,
        };
        let output = self.forward_from_parts(features.clone(), map.clone(), tokens);
        Ok(TapedForward {
            output,
            features,
            map,
            film,
            tape,
        })
    }
}

/// [`CpuPolicy::forward_taped`]'s outputs and what its backward needs.
#[derive(Debug)]
pub struct TapedForward {
    /// The policy's outputs; `film_features` is a leaf of the autodiff graph.
    pub output: PolicyOutput,
    features: Tensor<2>,
    /// The last modulated map, a leaf, for a policy with a grounding head.
    map: Option<Tensor<3>>,
    film: Tensor<4>,
    tape: FilmTape,
}

/// The gradients of a loss through [`TapedForward::backward`], in three parts that together
/// cover every parameter the loss depends on.
pub struct TapedGradients {
    /// Autodiff of the loss through everything after the FiLM network (transformer, head,
    /// history encoder, projections).
    pub after_film: burn::tensor::Gradients,
    /// The FiLM network's convolutions and GroupNorms, from its host backward.
    pub film: FilmGradients,
    /// Autodiff of the FiLM parameters' gradient through the generator and whatever made the
    /// text feature (a trained text tower); `None` when nothing there is tracked.
    pub before_film: Option<burn::tensor::Gradients>,
}

impl TapedForward {
    /// Back-propagates `loss` (a scalar computed from [`TapedForward::output`]) through
    /// `policy`, the policy that ran the forward.
    pub fn backward(
        self,
        policy: &LelanPolicy,
        loss: Tensor<1>,
    ) -> Result<TapedGradients, CpuError> {
        let mut after_film = loss.backward();
        let d_features = self
            .features
            .grad_remove(&mut after_film)
            .ok_or(CpuError::Detached)?;
        let d_map = self.map.and_then(|m| m.grad_remove(&mut after_film));
        let film = self
            .tape
            .backward_with_map(&policy.film, d_features, d_map)?;
        let before_film = self.film.is_tracked().then(|| {
            (self.film * Tensor::from_inner(film.film.clone()))
                .sum()
                .backward()
        });
        Ok(TapedGradients {
            after_film,
            film,
            before_film,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Distribution};
    use lelan_model::LelanConfig;

    #[test]
    fn encoders_side_by_side_give_the_bits_of_one_after_the_other() {
        let device = Device::flex();
        let config = LelanConfig::tiny_col();
        let policy = config.init(&device);
        let prepared = policy.prepare().expect("prepares");
        let history = config.history.as_ref().expect("tiny_col has history");
        let (s, hs, frames) = (
            config.image_size_px,
            history.image_size_px,
            history.context_frames + 1,
        );
        let normal = Distribution::Normal(0.0, 1.0);
        // Batch 3: each encoder sees several samples.
        let input = PolicyInput {
            image: Tensor::random([3, 3, s, s], normal, &device),
            text: Tensor::random([3, config.text_dim], normal, &device),
            history: Some(Tensor::random([3, 3 * frames, hs, hs], normal, &device)),
        };
        let encoder = policy.history.as_ref().expect("built with history");
        let efficientnet = prepared.history.as_ref().expect("prepared with history");
        // One after the other, by hand.
        let film =
            policy.film_features_with(Some(&prepared), input.image.clone(), input.text.clone());
        let tokens = encoder.forward_with(input.history.clone().expect("given"), |x| {
            efficientnet.forward(x)
        });
        let sequential = policy.forward_from_tokens(film, Some(tokens));
        let joined = policy.forward_prepared(&prepared, input);
        for (a, b) in [
            (sequential.v_mps, joined.v_mps),
            (sequential.w_radps, joined.w_radps),
            (sequential.embedding, joined.embedding),
        ] {
            let (a, b) = (a.into_data(), b.into_data());
            let (a, b) = (
                a.as_slice::<f32>().expect("f32"),
                b.as_slice::<f32>().expect("f32"),
            );
            assert!(!a.is_empty());
            for (i, (x, y)) in a.iter().zip(b).enumerate() {
                assert_eq!(x.to_bits(), y.to_bits(), "value {i}: {x} against {y}");
            }
        }
    }
}
