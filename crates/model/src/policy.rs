//! The LeLaN policy: observation tokens → transformer → mean pool → velocity head → poses
//! (reference §4–7).

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

use crate::config::LelanConfig;
use crate::head::{VelocityHead, VelocityHeadConfig};
use crate::kinematics::{CameraTrajectory, integrate};
use crate::transformer::{EncoderLayer, EncoderLayerConfig, sinusoidal_positions};
use crate::vision::{
    EfficientNet, FilmGradients, FilmNetwork, FilmTape, PrepareOptions, PreparedEfficientNet,
    PreparedFilm,
};

/// What the policy sees at one instant.
#[derive(Debug, Clone)]
pub struct PolicyInput {
    /// Current image `[batch, 3, S, S]`, RGB, ImageNet-normalised, S = `image_size_px`.
    pub image: Tensor<4>,
    /// Text feature of the prompt `[batch, text_dim]` (CLIP `encode_text`, not normalised).
    pub text: Tensor<2>,
    /// History frames stacked on channels, oldest first, current last:
    /// `[batch, 3·(context + 1), s, s]`, ImageNet-normalised. Required by `lelan_col`.
    pub history: Option<Tensor<4>>,
}

/// What the policy says, with the intermediate features the parity fixtures check.
#[derive(Debug, Clone)]
pub struct PolicyOutput {
    /// Flattened FiLM network output `[batch, feature_dim]`.
    pub film_features: Tensor<2>,
    /// Mean-pooled transformer output `[batch, d_model]`.
    pub embedding: Tensor<2>,
    /// Linear velocity commands `[batch, N]`, m/s, in [0, v_max].
    pub v_mps: Tensor<2>,
    /// Angular velocity commands `[batch, N]`, rad/s, in [−ω_max, ω_max], + = left.
    pub w_radps: Tensor<2>,
    /// Poses reached by integrating the commands.
    pub trajectory: CameraTrajectory,
}

/// The EfficientNet branch of `lelan_col`: frames → `[batch, frames, d_model]` tokens.
#[derive(Module, Debug)]
pub struct HistoryEncoder {
    /// EfficientNet-B0 (official `obs_encoder`).
    pub encoder: EfficientNet,
    /// Linear(features → d_model) (official `compress_obs_enc`).
    pub projection: Linear,
    /// Frames per sample (context + 1).
    pub frames: usize,
}

/// A policy's image encoders prepared for the CPU path, from [`LelanPolicy::prepare`].
#[derive(Debug)]
pub struct PreparedEncoders {
    /// The FiLM network.
    pub film: PreparedFilm,
    /// The EfficientNet history encoder (`lelan_col`).
    pub history: Option<PreparedEfficientNet>,
}

/// The whole policy network (text feature in, commands and poses out).
#[derive(Module, Debug)]
pub struct LelanPolicy {
    /// Prompt-conditioned image encoder (official `film_model`).
    pub film: FilmNetwork,
    /// Linear(feature_dim → d_model) making the FiLM token (official `compress_goal_enc`).
    pub film_projection: Linear,
    /// History branch (`lelan_col` only).
    pub history: Option<HistoryEncoder>,
    /// Encoder layers (official `sa_encoder.layers`).
    pub layers: Vec<EncoderLayer>,
    /// Velocity head (official `dist_pred_net`).
    pub head: VelocityHead,
    /// Image side the FiLM branch expects, pixels.
    pub image_size_px: usize,
    /// Seconds per command, for the integrator.
    pub dt_s: f64,
}

impl LelanConfig {
    /// Builds the policy with random weights. Panics if the config is inconsistent (call
    /// [`LelanConfig::validate`] first on configs read from files).
    pub fn init(&self, device: &Device) -> LelanPolicy {
        if let Err(e) = self.validate() {
            panic!("invalid LelanConfig `{}`: {e}", self.name);
        }
        let feature_dim = self
            .film
            .feature_dim(self.image_size_px)
            .unwrap_or_default();
        let layer = EncoderLayerConfig::new(self.d_model, self.num_heads, self.d_ff);
        LelanPolicy {
            film: self.film.init(device),
            film_projection: LinearConfig::new(feature_dim, self.d_model).init(device),
            history: self.history.as_ref().map(|h| HistoryEncoder {
                encoder: h.encoder.init(device),
                projection: LinearConfig::new(h.encoder.head_channels, self.d_model).init(device),
                frames: h.context_frames + 1,
            }),
            layers: (0..self.num_layers).map(|_| layer.init(device)).collect(),
            head: VelocityHeadConfig::new(
                self.d_model,
                self.head_hidden.clone(),
                self.horizon,
                self.v_max_mps,
                self.w_max_radps,
            )
            .init(device),
            image_size_px: self.image_size_px,
            dt_s: self.dt_s,
        }
    }
}

impl HistoryEncoder {
    /// `[batch, 3·frames, s, s]` (oldest first) → `[batch, frames, d_model]`.
    pub fn forward(&self, frames: Tensor<4>) -> Tensor<3> {
        self.forward_with(frames, |x| self.encoder.forward(x))
    }

    /// [`HistoryEncoder::forward`] with another implementation of the encoder (e.g. a
    /// [`crate::vision::PreparedEfficientNet`]): `encode` maps `[frames, 3, s, s]` to
    /// `[frames, features]`.
    pub fn forward_with(
        &self,
        frames: Tensor<4>,
        encode: impl FnOnce(Tensor<4>) -> Tensor<2>,
    ) -> Tensor<3> {
        let [batch, channels, h, w] = frames.dims();
        assert_eq!(
            channels,
            3 * self.frames,
            "history stack has {channels} channels, expected 3 × {} frames",
            self.frames
        );
        // Chunk-major along the batch, as the official `torch.cat(torch.split(x, 3, 1), 0)`.
        let stacked = frames
            .reshape([batch, self.frames, 3, h, w])
            .swap_dims(0, 1)
            .reshape([self.frames * batch, 3, h, w]);
        let tokens = self.frame_tokens(stacked, encode);
        let [_, d_model] = tokens.dims();
        tokens
            .reshape([self.frames, batch, d_model])
            .swap_dims(0, 1)
    }

    /// The token of each frame on its own: `[n, 3, s, s]` → `[n, d_model]`, with `encode`
    /// as in [`HistoryEncoder::forward_with`]. Every frame is encoded independently (the
    /// encoder's GroupNorms normalise each frame alone), so a frame's token can be kept and
    /// reused when the frame comes back as a history frame.
    pub fn frame_tokens(
        &self,
        frames: Tensor<4>,
        encode: impl FnOnce(Tensor<4>) -> Tensor<2>,
    ) -> Tensor<2> {
        self.projection.forward(encode(frames))
    }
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

impl LelanPolicy {
    /// Runs the policy. Panics on shape mismatches with the offending shapes in the message
    /// (the runtime checks user input before it gets here).
    pub fn forward(&self, input: PolicyInput) -> PolicyOutput {
        self.forward_with(input, None)
    }

    /// Both image encoders with their weights prepared for the CPU path
    /// ([`crate::vision::PreparedFilm`], [`crate::vision::PreparedEfficientNet`]); errors name
    /// a layer that cannot be prepared.
    pub fn prepare(&self) -> Result<PreparedEncoders, String> {
        self.prepare_with(PrepareOptions::default())
    }

    /// [`LelanPolicy::prepare`] with `options` for the FiLM network (opt-in Winograd).
    pub fn prepare_with(&self, options: PrepareOptions) -> Result<PreparedEncoders, String> {
        Ok(PreparedEncoders {
            film: self.film.prepare_with(options)?,
            history: self
                .history
                .as_ref()
                .map(|h| h.encoder.prepare())
                .transpose()?,
        })
    }

    /// [`LelanPolicy::forward`] with the image encoders of [`LelanPolicy::prepare`] (made
    /// from this policy): the same outputs within 1e-5, faster on a CPU device.
    pub fn forward_prepared(
        &self,
        prepared: &PreparedEncoders,
        input: PolicyInput,
    ) -> PolicyOutput {
        self.forward_with(input, Some(prepared))
    }

    /// What is wrong with `input` for this policy: the image size, or missing history frames.
    fn check_input(&self, input: &PolicyInput) -> Result<(), String> {
        let [_, _, h, w] = input.image.dims();
        if h != self.image_size_px || w != self.image_size_px {
            return Err(format!(
                "current image is {h}×{w}, the policy expects {0}×{0}",
                self.image_size_px
            ));
        }
        match (&self.history, &input.history) {
            (Some(encoder), None) => Err(format!(
                "this policy needs {} history frames, none were given",
                encoder.frames
            )),
            _ => Ok(()),
        }
    }

    fn forward_with(
        &self,
        input: PolicyInput,
        prepared: Option<&PreparedEncoders>,
    ) -> PolicyOutput {
        if let Err(e) = self.check_input(&input) {
            panic!("{e}");
        }
        let (film_features, tokens) = match (&self.history, input.history) {
            (Some(encoder), Some(frames)) => {
                let (film, tokens) =
                    self.film_features_beside(prepared, input.image, input.text, || {
                        encoder.forward_with(frames, |x| efficientnet(encoder, prepared, x))
                    });
                (film, Some(tokens))
            }
            _ => (self.film_features(prepared, input.image, input.text), None),
        };
        self.forward_from_tokens(film_features, tokens)
    }

    /// The FiLM network's features `[batch, feature_dim]` of `image` `[batch, 3, S, S]` and
    /// the prompt feature `text` `[batch, text_dim]`, through the prepared path when given.
    pub fn film_features(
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

    /// [`LelanPolicy::film_features`], and `other` beside it (the history encoder's tokens,
    /// which do not depend on the FiLM network): with `prepared`, on the host, the two run
    /// side by side on rayon's threads, so the FiLM network's products fill the gaps the
    /// history branch's many small passes leave at their joins (`official_col()` 1.10–1.26×
    /// faster in the same rounds, docs/speed.md); without, one after the other. The outputs
    /// are the same bits either way.
    pub fn film_features_beside<R: Send>(
        &self,
        prepared: Option<&PreparedEncoders>,
        image: Tensor<4>,
        text: Tensor<2>,
        other: impl FnOnce() -> R + Send,
    ) -> (Tensor<2>, R) {
        let film = || self.film_features(prepared, image, text);
        match prepared {
            Some(_) => rayon::join(film, other),
            None => (film(), other()),
        }
    }

    /// The history encoder's token of each frame, `[n, 3, s, s]` (ImageNet-normalised) →
    /// `[n, d_model]`, through the prepared path when given; `None` for a policy without a
    /// history encoder. Stacked `[batch, frames, d_model]`, oldest first, they are the
    /// history tokens of [`LelanPolicy::forward_from_tokens`], which with
    /// [`LelanPolicy::film_features`] gives [`LelanPolicy::forward`]'s output. A robot sees
    /// each frame first as the current one, so its token can be kept for the tick that uses
    /// it as history (`lelan_infer::Policy` does).
    pub fn frame_tokens(
        &self,
        prepared: Option<&PreparedEncoders>,
        frames: Tensor<4>,
    ) -> Option<Tensor<2>> {
        let encoder = self.history.as_ref()?;
        Some(encoder.frame_tokens(frames, |x| efficientnet(encoder, prepared, x)))
    }

    /// [`LelanPolicy::forward`] for training on a CPU device: the FiLM network runs on the
    /// host ([`FilmNetwork::forward_taped`]) and everything else on the modules, on the
    /// autodiff device. The outputs equal [`LelanPolicy::forward`]'s within 1e-5, and
    /// [`TapedForward::backward`] gives the same gradients (tested within 1e-5); a training
    /// step of `official()` at batch 16 runs 2.1–2.5× faster than through the modules' autodiff,
    /// `tiny()` at batch 32 1.4× (docs/speed.md). Errors name a FiLM layer the host path
    /// cannot run, a wrong image size or missing history frames.
    pub fn forward_taped(&self, input: PolicyInput) -> Result<TapedForward, String> {
        self.check_input(&input)?;
        let film = self.film.film_parameters(input.text);
        let (features, tape) = self.film.forward_taped(input.image, film.clone())?;
        let features = Tensor::from_inner(features).require_grad();
        let tokens = match (&self.history, input.history) {
            (Some(encoder), Some(frames)) => Some(encoder.forward(frames)),
            _ => None,
        };
        Ok(TapedForward {
            output: self.forward_from_tokens(features.clone(), tokens),
            features,
            film,
            tape,
        })
    }

    /// [`LelanPolicy::forward`] after both encoders: `film_features` `[batch, feature_dim]`
    /// and, for `lelan_col`, the history tokens `[batch, frames, d_model]` (from
    /// [`HistoryEncoder::forward`] or [`HistoryEncoder::forward_with`]).
    pub fn forward_from_tokens(
        &self,
        film_features: Tensor<2>,
        history_tokens: Option<Tensor<3>>,
    ) -> PolicyOutput {
        let [batch, _] = film_features.dims();
        let film_token = self
            .film_projection
            .forward(film_features.clone())
            .unsqueeze_dim(1);
        let tokens = match history_tokens {
            Some(history) => Tensor::cat(vec![history, film_token], 1),
            None => film_token,
        };
        let [_, num_tokens, d_model] = tokens.dims();
        let mut x = tokens.clone()
            + sinusoidal_positions(num_tokens, d_model, &tokens.device(), tokens.dtype());
        for layer in &self.layers {
            x = layer.forward(x);
        }
        let embedding = x.mean_dim(1).reshape([batch, d_model]);
        let (v_mps, w_radps) = self.head.forward(embedding.clone());
        let trajectory = integrate(v_mps.clone(), w_radps.clone(), self.dt_s);
        PolicyOutput {
            film_features,
            embedding,
            v_mps,
            w_radps,
            trajectory,
        }
    }
}

/// [`LelanPolicy::forward_taped`]'s outputs and what its backward needs.
#[derive(Debug)]
pub struct TapedForward {
    /// The policy's outputs; `film_features` is a leaf of the autodiff graph.
    pub output: PolicyOutput,
    features: Tensor<2>,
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
    pub fn backward(self, policy: &LelanPolicy, loss: Tensor<1>) -> Result<TapedGradients, String> {
        let mut after_film = loss.backward();
        let d_features = self
            .features
            .grad_remove(&mut after_film)
            .ok_or("the loss does not depend on the FiLM features")?;
        let film = self.tape.backward(&policy.film, d_features)?;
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
    use burn::tensor::Distribution;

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
        let film = policy.film_features(Some(&prepared), input.image.clone(), input.text.clone());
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
