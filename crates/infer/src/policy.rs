//! `Policy`: a weight file in, `act(image, prompt)` out.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard, PoisonError};

use burn::tensor::{Device, Tensor, TensorData};
use image::{ImageBuffer, Rgb};
use lelan_model::text::{
    ClipNaming, ClipTextConfig, ClipTokenizer, PromptEncoder, apply_clip, load_prompt_encoder,
};
use lelan_model::weights::{load_any, native_text};
use lelan_model::{LelanConfig, LelanPolicy, PolicyInput};

use crate::controller::Prediction;
use crate::cpu_path::{self, Prepared};
use crate::error::InferError;
use crate::frame_tokens::{DEFAULT_FRAMES, FrameTokens, HistoryCacheStats};
use crate::image::{ImageRef, normalised_tensor, resize_square};
#[cfg(feature = "cpu")]
use lelan_cpu::PrepareOptions;

/// Calls between a history policy's current frame and its history frame in
/// [`Policy::act_stream`]: at the official node's 10 Hz, the frame about one second back (its
/// 10-entry `context_queue`).
pub const HISTORY_TICKS: usize = 10;

/// Whether [`Policy::load`] runs the image encoders through the prepared CPU path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CpuPath {
    /// Prepared on a host device (flex, ndarray), the modules elsewhere (a GPU).
    #[default]
    Auto,
    /// Always the modules (the reference the prepared path is tested against).
    Off,
}

/// How [`Policy::load`] builds a policy; the default suits a robot: the file's own text tower,
/// the prepared CPU path on a host device.
#[derive(Debug, Clone, Default)]
pub struct LoadOptions {
    /// The text encoder's weights (CLIP ViT-B/32, or all-MiniLM-L6-v2's `model.safetensors`
    /// for a policy trained on MiniLM features): needed by official checkpoints that lack
    /// one and by native files without a text tower; replaces the file's own when given.
    pub clip: Option<PathBuf>,
    /// Where the image encoders run.
    pub cpu_path: CpuPath,
    /// Settings of the prepared path (opt-in Winograd).
    #[cfg(feature = "cpu")]
    pub prepare: PrepareOptions,
}

impl LoadOptions {
    /// The modules alone, whatever the device ([`CpuPath::Off`]).
    pub fn modules() -> Self {
        Self {
            cpu_path: CpuPath::Off,
            ..Self::default()
        }
    }
}

/// Whether `device` computes on the host, where the prepared path runs: flex or ndarray,
/// with or without autodiff. burn 0.22 names the backend of a device only in its `Debug`
/// form, so that is what is read.
pub fn is_host_device(device: &Device) -> bool {
    let name = format!("{:?}", device.as_dispatch());
    let inner = name.strip_prefix("Autodiff { device: ").unwrap_or(&name);
    inner.starts_with("Flex") || inner.starts_with("NdArray")
}

/// What the robot sees now, and (for `lelan_col`) about one second before.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// The current frame, any size, channel order explicit.
    pub current: ImageRef<'a>,
    /// The history frame (the official node uses the frame 10 ticks ≈ 1 s old); needed by
    /// policies with a history encoder, ignored by the others.
    pub history: Option<ImageRef<'a>>,
}

/// The policy's answer for one observation.
#[derive(Debug, Clone, PartialEq)]
pub struct Action {
    /// Linear velocity commands, m/s, one per `dt` step (24 for the released models).
    pub v_mps: Vec<f32>,
    /// Angular velocity commands, rad/s, + = left.
    pub w_radps: Vec<f32>,
    /// Predicted lateral positions after each step, metres (+x = right, camera frame).
    pub x_m: Vec<f32>,
    /// Predicted forward positions after each step, metres (+z = forward).
    pub z_m: Vec<f32>,
    /// Prompt tokens dropped to fit CLIP's context (warn the user when not 0).
    pub dropped_tokens: usize,
}

impl Action {
    /// The predicted end point `(x, z)`, metres.
    pub fn final_position_m(&self) -> (f32, f32) {
        (
            self.x_m.last().copied().unwrap_or(0.0),
            self.z_m.last().copied().unwrap_or(0.0),
        )
    }

    /// What the controller needs, for an image taken at `image_time_s`.
    pub fn prediction(&self, image_time_s: f64) -> Prediction {
        let (x, z) = self.final_position_m();
        Prediction {
            first_command: (
                self.v_mps.first().copied().unwrap_or(f32::NAN) as f64,
                self.w_radps.first().copied().unwrap_or(f32::NAN) as f64,
            ),
            final_position_m: (x as f64, z as f64),
            image_time_s,
        }
    }
}

/// Where a policy file without a text tower, trained on MiniLM features (`text_dim` 384),
/// finds its encoder when none is given: `minilm/model.safetensors` beside the file (where
/// `weights/fetch_minilm.sh` puts it for the shipped policy), if it is there.
pub fn minilm_beside(policy: &Path, config: &LelanConfig) -> Option<PathBuf> {
    let width = lelan_model::text::MiniLmConfig::all_minilm_l6_v2().width;
    let path = policy.parent()?.join("minilm/model.safetensors");
    (config.text_dim == width && path.exists()).then_some(path)
}

/// A loaded policy with its text encoder.
#[derive(Debug)]
pub struct Policy {
    config: LelanConfig,
    network: LelanPolicy,
    /// The image encoders prepared for a CPU device ([`Policy::prepare_for_cpu`]).
    prepared: Option<Prepared>,
    text: PromptEncoder,
    device: Device,
    /// History tokens of the frames seen last (`lelan_col`; see [`Policy::with_history_cache`]).
    frame_tokens: Mutex<FrameTokens>,
    /// The last frames of [`Policy::act_stream`], oldest first (history policies only).
    stream: Mutex<VecDeque<ImageBuffer<Rgb<u8>, Vec<u8>>>>,
    /// How many calls of [`Policy::act_stream`] back its history frame is
    /// ([`HISTORY_TICKS`] unless set).
    history_ticks: usize,
}

impl Policy {
    /// Loads a policy file: a native file (config in its metadata; text tower inside it, given
    /// as `options.clip`, or, for a policy trained on MiniLM features, [`minilm_beside`] it), or an official checkpoint (`.pth` or converted safetensors,
    /// whose `text_encoder.*` CLIP weights are used unless `options.clip` is given). On a host
    /// device the image encoders are prepared for the CPU path unless `options` says
    /// [`CpuPath::Off`] (the same outputs within 1e-5, 1.5–1.9× faster; [`is_host_device`]).
    pub fn load(path: &Path, options: &LoadOptions, device: &Device) -> Result<Self, InferError> {
        let policy = Self::load_modules(path, options.clip.as_deref(), device)?;
        let prepare = options.cpu_path == CpuPath::Auto && is_host_device(device);
        #[cfg(feature = "cpu")]
        if prepare {
            return policy.prepare_for_cpu_with(options.prepare);
        }
        let _ = prepare;
        Ok(policy)
    }

    /// The file's network and text tower on the modules.
    fn load_modules(path: &Path, clip: Option<&Path>, device: &Device) -> Result<Self, InferError> {
        let text_from_clip = || -> Result<PromptEncoder, InferError> {
            let clip = clip.ok_or_else(|| InferError::NoTextEncoder {
                path: path.to_owned(),
            })?;
            Ok(load_prompt_encoder(clip, device)?)
        };
        let loaded = load_any(path, None, device)?;
        let text = if loaded.native {
            match (clip, native_text(&loaded.file, path, device)?) {
                (None, Some((_, tower))) => {
                    PromptEncoder::new(ClipTokenizer::openai(), tower, device.clone())
                }
                (None, None) => match minilm_beside(path, &loaded.config) {
                    Some(minilm) => load_prompt_encoder(&minilm, device)?,
                    None => text_from_clip()?,
                },
                _ => text_from_clip()?,
            }
        } else {
            let tower = match clip {
                Some(clip) => {
                    let text = load_prompt_encoder(clip, device)?;
                    return Self::from_parts(loaded.config, loaded.policy, text, device);
                }
                None if loaded
                    .file
                    .tensors
                    .contains_key("text_encoder.token_embedding.weight") =>
                {
                    let naming = ClipNaming::OpenAi {
                        prefix: "text_encoder.".into(),
                    };
                    let tensors = &loaded.file.tensors;
                    apply_clip(&ClipTextConfig::vit_b32(), tensors, &naming, path, device)?.0
                }
                None => {
                    return Err(InferError::NoTextEncoder {
                        path: path.to_owned(),
                    });
                }
            };
            PromptEncoder::new(ClipTokenizer::openai(), tower, device.clone())
        };
        Self::from_parts(loaded.config, loaded.policy, text, device)
    }

    /// A policy from parts already built (e.g. just trained).
    pub fn from_parts(
        config: LelanConfig,
        network: LelanPolicy,
        text: PromptEncoder,
        device: &Device,
    ) -> Result<Self, InferError> {
        let found = text.dim();
        if found != config.text_dim {
            return Err(InferError::TextWidth {
                expected: config.text_dim,
                found,
            });
        }
        Ok(Self {
            config,
            network,
            prepared: None,
            text,
            device: device.clone(),
            frame_tokens: Mutex::new(FrameTokens::new(DEFAULT_FRAMES)),
            stream: Mutex::new(VecDeque::new()),
            history_ticks: HISTORY_TICKS,
        })
    }

    /// Keeps the history-encoder tokens of the last `frames` frames `act` saw (default 16;
    /// 0 turns it off). With a history encoder (`lelan_col`) every frame of the stack is
    /// encoded alone, and a robot's history frame is a frame `act` already saw as its current
    /// one (the official node: 10 ticks before), so its token is reused instead of recomputed:
    /// one EfficientNet pass per tick instead of two. Frames are matched by their resized
    /// pixels byte for byte, and the first kept is the first dropped, so `frames` must be at
    /// least the history's distance in calls. A hit gives the token of the same input, so
    /// the actions equal the uncached ones up to how the encoder's matrix products round for
    /// one frame against two (bit for bit on `tiny_col`, tested; `lelan bench --act` prints
    /// the difference for `official_col`: 0 and 6e-8 in two runs).
    pub fn with_history_cache(self, frames: usize) -> Self {
        self.cache().reset(frames);
        self
    }

    /// How many frames' history tokens [`Policy::with_history_cache`] keeps.
    pub fn history_cache_frames(&self) -> usize {
        self.cache().capacity()
    }

    /// How the history cache has served the frames of the history stacks so far.
    pub fn history_cache_stats(&self) -> HistoryCacheStats {
        self.cache().stats
    }

    fn cache(&self) -> MutexGuard<'_, FrameTokens> {
        // A panic while the cache was held leaves it consistent (every entry is complete).
        self.frame_tokens
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
    }

    /// Runs the FiLM network and the history encoder through their prepared CPU paths from
    /// now on (`lelan_cpu::CpuPolicy::prepare`: weights laid
    /// out once, one matrix product per dense convolution, GroupNorm/activations/FiLM fused;
    /// same outputs within 1e-5 relative). For CPU devices (flex, ndarray) only: their
    /// activations live on the host between layers.
    #[cfg(feature = "cpu")]
    pub fn prepare_for_cpu(self) -> Result<Self, InferError> {
        self.prepare_for_cpu_with(PrepareOptions::default())
    }

    /// [`Policy::prepare_for_cpu`] with `options`: `PrepareOptions { winograd: true }` runs
    /// the FiLM residual convolutions by Winograd F(2×2, 3×3), faster but outside the parity
    /// fixtures' tolerance on one of them ([`PrepareOptions`]).
    #[cfg(feature = "cpu")]
    pub fn prepare_for_cpu_with(mut self, options: PrepareOptions) -> Result<Self, InferError> {
        use lelan_cpu::CpuPolicy;
        let prepared = self
            .network
            .prepare_with(options)
            .map_err(|e| InferError::Prepare {
                reason: e.to_string(),
            })?;
        self.prepared = Some(prepared);
        // Tokens of the other path differ in rounding: start afresh.
        let frames = self.history_cache_frames();
        Ok(self.with_history_cache(frames))
    }

    /// Whether [`Policy::prepare_for_cpu`] is in effect.
    pub fn is_prepared_for_cpu(&self) -> bool {
        self.prepared.is_some()
    }

    /// The policy's config.
    pub fn config(&self) -> &LelanConfig {
        &self.config
    }

    /// Acts on an observation; the prompt is encoded once and cached.
    pub fn act(&self, observation: &Observation<'_>, prompt: &str) -> Result<Action, InferError> {
        let current = observation.current.to_rgb();
        let history = observation.history.map(|h| h.to_rgb());
        self.act_rgb(&current, history.as_ref(), prompt)
    }

    /// Acts on the next frame of a camera stream at the control rate, keeping the history
    /// frame itself: a history policy (`lelan_col`) gets the frame of [`HISTORY_TICKS`] calls
    /// before (the stream's first frame until there is one), as the official node does; other
    /// policies none. [`Policy::reset_stream`] starts a new stream.
    pub fn act_stream(&self, current: ImageRef<'_>, prompt: &str) -> Result<Action, InferError> {
        self.act_stream_rgb(&current.to_rgb(), prompt)
    }

    /// [`Policy::act_stream`] on a decoded RGB image.
    pub fn act_stream_rgb(
        &self,
        current: &ImageBuffer<Rgb<u8>, Vec<u8>>,
        prompt: &str,
    ) -> Result<Action, InferError> {
        if self.config.history.is_none() {
            return self.act_rgb(current, None, prompt);
        }
        let history = {
            let mut stream = self.stream.lock().unwrap_or_else(PoisonError::into_inner);
            stream.push_back(current.clone());
            if stream.len() > self.history_ticks + 1 {
                stream.pop_front();
            }
            stream.front().cloned()
        };
        self.act_rgb(current, history.as_ref(), prompt)
    }

    /// Makes [`Policy::act_stream`]'s history frame the one of `ticks` calls before, at least
    /// one, instead of [`HISTORY_TICKS`]: to match the spacing of the frames a policy was
    /// trained on. Forgets the stream.
    pub fn set_history_ticks(&mut self, ticks: usize) {
        self.history_ticks = ticks.max(1);
        self.reset_stream();
    }

    /// Forgets the frames of [`Policy::act_stream`]: the next call starts a new stream.
    pub fn reset_stream(&self) {
        self.stream
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clear();
    }

    /// [`Policy::act`] on decoded RGB images.
    pub fn act_rgb(
        &self,
        current: &ImageBuffer<Rgb<u8>, Vec<u8>>,
        history: Option<&ImageBuffer<Rgb<u8>, Vec<u8>>>,
        prompt: &str,
    ) -> Result<Action, InferError> {
        let encoded = self.text.encode(prompt)?;
        let image = normalised_tensor(
            &resize_square(current, self.config.image_size_px),
            &self.device,
        );
        let prepared = self.prepared.as_ref();
        let out = match &self.config.history {
            None => {
                let input = PolicyInput {
                    image,
                    text: encoded.feature,
                    history: None,
                };
                cpu_path::forward(&self.network, prepared, input)
            }
            Some(h) => {
                let past = history.ok_or_else(|| InferError::NoHistory {
                    config: self.config.name.clone(),
                })?;
                // Oldest first; with one history frame the official stack is [t − 1 s, t].
                let frames: Vec<_> = std::iter::repeat_n(past, h.context_frames)
                    .chain(std::iter::once(current))
                    .map(|f| resize_square(f, h.image_size_px))
                    .collect();
                // The history frames' tokens beside the FiLM network (side by side on the
                // host).
                let (film, tokens) = cpu_path::film_features_beside(
                    &self.network,
                    prepared,
                    image,
                    encoded.feature,
                    || self.history_tokens(&frames),
                );
                self.network.forward_from_tokens(film, Some(tokens))
            }
        };
        Ok(Action {
            v_mps: read_back("v", out.v_mps)?,
            w_radps: read_back("ω", out.w_radps)?,
            x_m: read_back("x", out.trajectory.x_m)?,
            z_m: read_back("z", out.trajectory.z_m)?,
            dropped_tokens: encoded.dropped_tokens,
        })
    }

    /// The history tokens `[1, frames, d_model]` of resized frames (oldest first): kept ones
    /// from the cache, the others encoded in one batch (each distinct frame once) and kept.
    fn history_tokens(&self, frames: &[ImageBuffer<Rgb<u8>, Vec<u8>>]) -> Tensor<3> {
        let mut cache = self.cache();
        let mut tokens: Vec<Option<Vec<f32>>> =
            frames.iter().map(|f| cache.get(f.as_raw())).collect();
        cache.stats.hits += tokens.iter().filter(|t| t.is_some()).count() as u64;
        // The distinct frames not kept (at start-up the history frame is the current one).
        let mut missing: Vec<usize> = Vec::new();
        for (i, f) in frames.iter().enumerate() {
            if tokens[i].is_none() && !missing.iter().any(|&j| frames[j] == *f) {
                missing.push(i);
            }
        }
        if !missing.is_empty() {
            let batch = Tensor::cat(
                missing
                    .iter()
                    .map(|&i| normalised_tensor(&frames[i], &self.device))
                    .collect(),
                0,
            );
            let encoded = cpu_path::frame_tokens(&self.network, self.prepared.as_ref(), batch)
                .expect("a config with history builds a history encoder");
            cache.stats.encoded += missing.len() as u64;
            let [_, d_model] = encoded.dims();
            let values = encoded
                .into_data()
                .try_into_vec_as::<f32>()
                .expect("the history encoder gives float tokens");
            for (&i, token) in missing.iter().zip(values.chunks(d_model)) {
                cache.insert(frames[i].as_raw().clone(), token.to_vec());
                for (j, f) in frames.iter().enumerate() {
                    if tokens[j].is_none() && *f == frames[i] {
                        tokens[j] = Some(token.to_vec());
                    }
                }
            }
        }
        // Every frame has its token now: kept, or encoded above.
        let values: Vec<f32> = tokens.into_iter().flatten().flatten().collect();
        Tensor::from_data(
            TensorData::new(values, [1, frames.len(), self.config.d_model]),
            &self.device,
        )
    }
}

/// The values of one output of the network on the host, or an error naming it: never an empty
/// vector that would read as a NaN command further on.
fn read_back(output: &'static str, t: Tensor<2>) -> Result<Vec<f32>, InferError> {
    let values = t
        .into_data()
        .try_into_vec_as::<f32>()
        .map_err(|e| InferError::ReadBack {
            output,
            reason: format!("{e:?}"),
        })?;
    if values.is_empty() {
        return Err(InferError::ReadBack {
            output,
            reason: "the network gave no values".into(),
        });
    }
    Ok(values)
}
