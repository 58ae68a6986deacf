//! Conv → ReLU → GroupNorm, the block of the FiLM network's stem and deep stages.

use burn::config::Config;
use burn::module::Module;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};

use super::group_norm::{GroupNorm, GroupNormConfig};
use super::lowering::conv2d_lowered;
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
    /// Run burn's own conv2d whatever the shape, instead of the route measured fastest
    /// ([`crate::vision::route`]): for benchmarks that time both on the same weights. Not
    /// saved with the weights; false when built.
    pub stock_conv: bool,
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
            stock_conv: false,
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
        let y = if self.stock_conv {
            self.conv.forward(x)
        } else {
            conv2d_lowered(&self.conv, x)
        };
        self.norm.forward(activation::relu(y))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::lowering::conv_as_matmul;
    use burn::tensor::Distribution;

    #[test]
    fn matmul_lowering_equals_burn_conv_with_gradients() {
        let device = Device::flex().autodiff();
        for (c_in, c_out, k, stride, pad, side, batch) in [
            (8, 16, 3, 2, 1, 14, 3),
            (5, 7, 3, 1, 1, 9, 2),
            (4, 6, 5, 2, 2, 7, 1),
        ] {
            let conv = Conv2dConfig::new([c_in, c_out], [k, k])
                .with_stride([stride, stride])
                .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
                .init(&device);
            let x = Tensor::<4>::random(
                [batch, c_in, side, side],
                Distribution::Normal(0.0, 1.0),
                &device,
            )
            .require_grad();
            let stock = conv.forward(x.clone());
            let ours = conv_as_matmul(&conv, x.clone());
            assert_eq!(stock.dims(), ours.dims());
            let rel = |a: Tensor<4>, b: Tensor<4>| -> f32 {
                let d = (a - b.clone()).square().sum().into_scalar::<f32>().sqrt();
                d / b.square().sum().into_scalar::<f32>().sqrt()
            };
            let forward = rel(ours.clone(), stock.clone());
            assert!(forward < 1e-5, "forward relative error {forward:e}");
            let g_stock = stock.square().sum().backward();
            let g_ours = ours.square().sum().backward();
            let (a, b) = (
                x.grad(&g_ours).expect("grad"),
                x.grad(&g_stock).expect("grad"),
            );
            let backward = rel(a, b);
            assert!(
                backward < 1e-5,
                "input gradient relative error {backward:e}"
            );
            let (a, b) = (
                conv.weight.grad(&g_ours).expect("grad"),
                conv.weight.grad(&g_stock).expect("grad"),
            );
            let weight = rel(a, b);
            assert!(weight < 1e-5, "weight gradient relative error {weight:e}");
        }
    }
}
