//! Conv → ReLU → GroupNorm, the block of the FiLM network's stem and deep stages.

use burn::config::Config;
use burn::module::Module;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};

use super::group_norm::{GroupNorm, GroupNormConfig};
use burn::tensor::{Device, Tensor, activation};

/// Group count of the official `replace_bn_with_gn`: `C // 16`, at least 1 (our small presets
/// have layers narrower than 16 channels; the official shapes never do).
pub fn group_norm_groups(channels: usize) -> usize {
    (channels / 16).max(1)
}

/// Configuration of a [`ConvReluNorm`].
#[derive(Config, Debug, PartialEq)]
pub struct ConvReluNormConfig {
    /// Input channels.
    pub channels_in: usize,
    /// Output channels.
    pub channels_out: usize,
    /// Square kernel side.
    pub kernel: usize,
    /// Stride (both axes).
    pub stride: usize,
    /// Symmetric zero padding (both axes).
    pub padding: usize,
}

/// `Conv2d (with bias) → ReLU → GroupNorm(C/16)`: the norm comes after the activation, as in
/// the official FiLM network (reference §3).
#[derive(Module, Debug)]
pub struct ConvReluNorm {
    /// The convolution (official `layers.i.0`).
    pub conv: Conv2d,
    /// The group norm (official `layers.i.2`).
    pub norm: GroupNorm,
}

impl ConvReluNormConfig {
    /// Builds the block with random weights.
    pub fn init(&self, device: &Device) -> ConvReluNorm {
        let p = self.padding;
        ConvReluNorm {
            conv: Conv2dConfig::new([self.channels_in, self.channels_out], [self.kernel; 2])
                .with_stride([self.stride; 2])
                .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
                .with_bias(true)
                .init(device),
            norm: GroupNormConfig::new(group_norm_groups(self.channels_out), self.channels_out)
                .with_epsilon(1e-5)
                .init(device),
        }
    }

    /// Output side of a square input of side `side_in`.
    pub fn output_side(&self, side_in: usize) -> usize {
        (side_in + 2 * self.padding - self.kernel) / self.stride + 1
    }
}

impl ConvReluNorm {
    /// `[batch, channels_in, height, width]` → `[batch, channels_out, height', width']`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.norm.forward(activation::relu(self.conv.forward(x)))
    }
}
