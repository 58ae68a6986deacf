//! Errors of the runtime, each naming what was wrong.

use lelan_model::WeightError;
use lelan_model::text::PromptError;

/// Why the runtime could not load or act.
#[derive(Debug, thiserror::Error)]
pub enum InferError {
    /// The weight file could not be used.
    #[error(transparent)]
    Weights(#[from] WeightError),
    /// The prompt could not be encoded.
    #[error(transparent)]
    Prompt(#[from] PromptError),
    /// The file holds a policy but no text tower, and none was given.
    #[error(
        "{path}: no text encoder in this file (no `text_encoder.*` or `text.*` tensors); pass the text encoder it was trained with (CLIP ViT-B/32 weights for 512-wide prompt features, all-MiniLM-L6-v2's model.safetensors, from weights/fetch_minilm.sh, for 384)"
    )]
    NoTextEncoder {
        /// The policy file.
        path: std::path::PathBuf,
    },
    /// The text tower's output width differs from what the policy conditions on.
    #[error("text encoder gives {found}-wide features, the policy expects {expected}")]
    TextWidth {
        /// The policy's `text_dim`.
        expected: usize,
        /// The tower's `embed_dim`.
        found: usize,
    },
    /// An image buffer does not match its declared size and layout.
    #[error("image buffer has {found} bytes, {width}×{height} {layout:?} needs {expected}")]
    ImageSize {
        /// Declared width, pixels.
        width: usize,
        /// Declared height, pixels.
        height: usize,
        /// Declared layout.
        layout: crate::image::PixelLayout,
        /// Bytes needed.
        expected: usize,
        /// Bytes given.
        found: usize,
    },
    /// An image has no pixels.
    #[error("image is {width}×{height}: it has no pixels")]
    EmptyImage {
        /// Width, pixels.
        width: usize,
        /// Height, pixels.
        height: usize,
    },
    /// An image file could not be decoded.
    #[error("{path}: cannot decode image: {reason}")]
    Decode {
        /// The file.
        path: std::path::PathBuf,
        /// The decoder's message.
        reason: String,
    },
    /// A `lelan_col` policy was given no history frame.
    #[error("this policy ({config}) needs a history frame (the image from about 1 s before)")]
    NoHistory {
        /// The policy's config name.
        config: String,
    },
    /// The image encoders could not be prepared for the CPU path.
    #[error("cannot prepare the policy for the CPU path: {reason}")]
    Prepare {
        /// Which layer, and why.
        reason: String,
    },
    /// A safety-guard setting is not a finite positive number.
    #[error("safety guard: {field} must be finite and positive, got {value}")]
    SafetyConfig {
        /// The setting.
        field: &'static str,
        /// Its value.
        value: f64,
    },
    /// An output of the network could not be read back to the host.
    #[error("cannot read the network's {output} output back: {reason}")]
    ReadBack {
        /// Which output (v, ω, x, z).
        output: &'static str,
        /// Why.
        reason: String,
    },
}
