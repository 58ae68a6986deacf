//! EfficientNet-B0 with GroupNorm: the history-frame encoder of `lelan_col` (reference §5).
//!
//! As `efficientnet_pytorch` 0.7.1 builds it with `from_name("efficientnet-b0")` and every
//! BatchNorm replaced by GroupNorm(C/16): static asymmetric "same" padding computed for the
//! nominal 224-pixel chain, swish activations, squeeze-excitation with biased 1×1 convs.
//! Drop-connect (a training-only regulariser) is not ported: the released checkpoints are used
//! in eval mode, and our own training does without it.

use burn::config::Config;
use burn::module::Module;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};

use super::group_norm::{GroupNorm, GroupNormConfig};
use burn::tensor::{Device, Tensor, activation};

use super::conv_block::group_norm_groups;

/// Static "same" padding of `Conv2dStaticSamePadding`: `(before, after)` pixels on both axes,
/// computed once for a nominal input side, whatever the real input is.
#[derive(Config, Debug, PartialEq, Copy)]
pub struct SamePadding {
    /// Zero rows/columns before (top, left).
    pub before: usize,
    /// Zero rows/columns after (bottom, right).
    pub after: usize,
}

impl SamePadding {
    /// TensorFlow-style same padding of a `kernel`/`stride` conv on a side of `nominal_px`.
    pub fn for_nominal(nominal_px: usize, kernel: usize, stride: usize) -> Self {
        let out = nominal_px.div_ceil(stride);
        let total = ((out - 1) * stride + kernel).saturating_sub(nominal_px);
        Self {
            before: total / 2,
            after: total - total / 2,
        }
    }

    fn config(&self) -> PaddingConfig2d {
        let (b, a) = (self.before, self.after);
        PaddingConfig2d::Explicit(b, b, a, a)
    }
}

/// One inverted-residual (MBConv) block.
#[derive(Config, Debug, PartialEq)]
pub struct MbConvConfig {
    /// Block input channels.
    pub channels_in: usize,
    /// Expansion ratio (1: no expand conv).
    pub expand_ratio: usize,
    /// Block output channels.
    pub channels_out: usize,
    /// Depthwise kernel side.
    pub kernel: usize,
    /// Depthwise stride.
    pub stride: usize,
}

impl MbConvConfig {
    /// Expanded width E.
    pub fn expanded(&self) -> usize {
        self.channels_in * self.expand_ratio
    }

    /// Squeeze width: `max(1, int(channels_in · 0.25))`, from the block input, not from E.
    pub fn squeeze(&self) -> usize {
        (self.channels_in / 4).max(1)
    }

    /// Whether the block adds its input (stride 1 and equal widths).
    pub fn has_skip(&self) -> bool {
        self.stride == 1 && self.channels_in == self.channels_out
    }

    fn init(&self, padding: SamePadding, device: &Device) -> MbConv {
        let e = self.expanded();
        let gn = |c: usize| {
            GroupNormConfig::new(group_norm_groups(c), c)
                .with_epsilon(1e-5)
                .init(device)
        };
        let conv1x1 = |i: usize, o: usize, bias: bool| {
            Conv2dConfig::new([i, o], [1, 1])
                .with_bias(bias)
                .init(device)
        };
        let expand = (self.expand_ratio != 1).then(|| ConvNorm {
            conv: conv1x1(self.channels_in, e, false),
            norm: gn(e),
        });
        MbConv {
            expand,
            depthwise: ConvNorm {
                conv: Conv2dConfig::new([e, e], [self.kernel; 2])
                    .with_stride([self.stride; 2])
                    .with_groups(e)
                    .with_padding(padding.config())
                    .with_bias(false)
                    .init(device),
                norm: gn(e),
            },
            se_reduce: conv1x1(e, self.squeeze(), true),
            se_expand: conv1x1(self.squeeze(), e, true),
            project: ConvNorm {
                conv: conv1x1(e, self.channels_out, false),
                norm: gn(self.channels_out),
            },
            skip: self.has_skip(),
        }
    }
}

/// Configuration of an [`EfficientNet`].
#[derive(Config, Debug, PartialEq)]
pub struct EfficientNetConfig {
    /// Stem conv (3×3, stride 2, no bias) output channels (B0: 32).
    pub stem_channels: usize,
    /// The MBConv blocks in order.
    pub blocks: Vec<MbConvConfig>,
    /// Head conv (1×1) output channels, the feature width (B0: 1280).
    pub head_channels: usize,
    /// Input side the static padding is computed for (`efficientnet_pytorch`: 224).
    pub nominal_image_px: usize,
}

impl EfficientNetConfig {
    /// EfficientNet-B0 as `efficientnet_pytorch.EfficientNet.from_name("efficientnet-b0")`.
    pub fn b0() -> Self {
        // (repeats, kernel, stride, expand, in, out) per stage, from the B0 block strings.
        let stages = [
            (1, 3, 1, 1, 32, 16),
            (2, 3, 2, 6, 16, 24),
            (2, 5, 2, 6, 24, 40),
            (3, 3, 2, 6, 40, 80),
            (3, 5, 1, 6, 80, 112),
            (4, 5, 2, 6, 112, 192),
            (1, 3, 1, 6, 192, 320),
        ];
        Self::new(32, Self::expand_stages(&stages), 1280, 224)
    }

    /// Our small preset for `tiny_col()`: four blocks up to 48 channels, 128 features.
    pub fn tiny() -> Self {
        let stages = [
            (1, 3, 1, 1, 16, 16),
            (1, 3, 2, 4, 16, 24),
            (1, 5, 2, 4, 24, 32),
            (1, 3, 2, 4, 32, 48),
        ];
        Self::new(16, Self::expand_stages(&stages), 128, 64)
    }

    fn expand_stages(stages: &[(usize, usize, usize, usize, usize, usize)]) -> Vec<MbConvConfig> {
        let mut blocks = Vec::new();
        for &(repeats, k, s, e, c_in, c_out) in stages {
            blocks.push(MbConvConfig::new(c_in, e, c_out, k, s));
            for _ in 1..repeats {
                blocks.push(MbConvConfig::new(c_out, e, c_out, k, 1));
            }
        }
        blocks
    }

    /// Builds the encoder with random weights.
    pub fn init(&self, device: &Device) -> EfficientNet {
        let gn = |c: usize| {
            GroupNormConfig::new(group_norm_groups(c), c)
                .with_epsilon(1e-5)
                .init(device)
        };
        let mut nominal = self.nominal_image_px;
        let stem_pad = SamePadding::for_nominal(nominal, 3, 2);
        nominal = nominal.div_ceil(2);
        let stem = ConvNorm {
            conv: Conv2dConfig::new([3, self.stem_channels], [3, 3])
                .with_stride([2, 2])
                .with_padding(stem_pad.config())
                .with_bias(false)
                .init(device),
            norm: gn(self.stem_channels),
        };
        let blocks = self
            .blocks
            .iter()
            .map(|b| {
                let pad = SamePadding::for_nominal(nominal, b.kernel, b.stride);
                nominal = nominal.div_ceil(b.stride);
                b.init(pad, device)
            })
            .collect();
        let last = self
            .blocks
            .last()
            .map_or(self.stem_channels, |b| b.channels_out);
        EfficientNet {
            stem,
            blocks,
            head: ConvNorm {
                conv: Conv2dConfig::new([last, self.head_channels], [1, 1])
                    .with_bias(false)
                    .init(device),
                norm: gn(self.head_channels),
            },
        }
    }
}

/// A bias-free conv followed by GroupNorm (the activation is applied by the caller).
#[derive(Module, Debug)]
pub struct ConvNorm {
    /// The convolution.
    pub conv: Conv2d,
    /// The group norm that replaced the BatchNorm.
    pub norm: GroupNorm,
}

impl ConvNorm {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.norm.forward(self.conv.forward(x))
    }
}

/// One MBConv block: expand → depthwise → squeeze-excitation → project (+ input).
#[derive(Module, Debug)]
pub struct MbConv {
    /// 1×1 expansion with its norm; absent when the expansion ratio is 1.
    pub expand: Option<ConvNorm>,
    /// Depthwise k×k conv with its norm.
    pub depthwise: ConvNorm,
    /// Squeeze-excitation reduce (1×1 conv with bias).
    pub se_reduce: Conv2d,
    /// Squeeze-excitation expand (1×1 conv with bias).
    pub se_expand: Conv2d,
    /// 1×1 projection with its norm (no activation).
    pub project: ConvNorm,
    /// Whether the input is added to the output.
    pub skip: bool,
}

impl MbConv {
    /// `[batch, C_in, h, w]` → `[batch, C_out, h', w']`.
    pub fn forward(&self, input: Tensor<4>) -> Tensor<4> {
        let mut x = input.clone();
        if let Some(expand) = &self.expand {
            x = activation::silu(expand.forward(x));
        }
        x = activation::silu(self.depthwise.forward(x));
        let squeezed = x.clone().mean_dim(3).mean_dim(2);
        let gate = self
            .se_expand
            .forward(activation::silu(self.se_reduce.forward(squeezed)));
        x = x * activation::sigmoid(gate);
        x = self.project.forward(x);
        if self.skip { x + input } else { x }
    }
}

/// EfficientNet feature extractor: stem → MBConv blocks → head → global average pool.
#[derive(Module, Debug)]
pub struct EfficientNet {
    /// 3×3 stride-2 stem with its norm (official `_conv_stem`, `_bn0`).
    pub stem: ConvNorm,
    /// The MBConv blocks (official `_blocks`).
    pub blocks: Vec<MbConv>,
    /// 1×1 head conv with its norm (official `_conv_head`, `_bn1`).
    pub head: ConvNorm,
}

impl EfficientNet {
    /// `[batch, 3, h, w]` → `[batch, head_channels]` (after `_avg_pooling` and flatten).
    pub fn forward(&self, image: Tensor<4>) -> Tensor<2> {
        let mut x = activation::silu(self.stem.forward(image));
        for block in &self.blocks {
            x = block.forward(x);
        }
        let x = activation::silu(self.head.forward(x));
        let [batch, channels, _, _] = x.dims();
        x.mean_dim(3).mean_dim(2).reshape([batch, channels])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn static_padding_matches_reference_table() {
        // Reference §5: k3 s1 (1,1), k5 s1 (2,2), k3 s2 (0,1), k5 s2 (1,2) on the 224 chain.
        assert_eq!(
            SamePadding::for_nominal(112, 3, 1),
            SamePadding {
                before: 1,
                after: 1
            }
        );
        assert_eq!(
            SamePadding::for_nominal(28, 5, 1),
            SamePadding {
                before: 2,
                after: 2
            }
        );
        assert_eq!(
            SamePadding::for_nominal(224, 3, 2),
            SamePadding {
                before: 0,
                after: 1
            }
        );
        assert_eq!(
            SamePadding::for_nominal(56, 5, 2),
            SamePadding {
                before: 1,
                after: 2
            }
        );
        assert_eq!(
            SamePadding::for_nominal(14, 1, 1),
            SamePadding {
                before: 0,
                after: 0
            }
        );
    }

    #[test]
    fn b0_blocks_match_reference_table() {
        let b0 = EfficientNetConfig::b0();
        assert_eq!(b0.blocks.len(), 16);
        let squeeze: Vec<usize> = b0.blocks.iter().map(|b| b.squeeze()).collect();
        assert_eq!(
            squeeze,
            [8, 4, 6, 6, 10, 10, 20, 20, 20, 28, 28, 28, 48, 48, 48, 48]
        );
        let skips = b0.blocks.iter().filter(|b| b.has_skip()).count();
        assert_eq!(skips, 9);
        assert_eq!(b0.blocks[15].expanded(), 1152);
    }
}
