//! The prompt-conditioned FiLM network (reference §3; official `FiLMNetwork` in lelan_comp.py).
//!
//! A CLEVR-style FiLM network, not a torchvision ResNet: three stride-2 convs, residual blocks
//! whose batch-norm output is scaled and shifted per channel by a text-generated FiLM pair,
//! coordinate maps concatenated before every block, then stride-2 convs down to a small map
//! that is flattened channel-major.

use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Linear, LinearConfig, PaddingConfig2d};

use super::group_norm::{GroupNorm, GroupNormConfig};
use burn::tensor::{DType, Device, Tensor, TensorData, activation};

use super::conv_block::{ConvReluNorm, ConvReluNormConfig, group_norm_groups};

/// Configuration of a [`FilmNetwork`].
#[derive(Config, Debug, PartialEq)]
pub struct FilmNetworkConfig {
    /// Width of the conditioning text feature (512 for CLIP ViT-B/32).
    pub text_dim: usize,
    /// Channels of the stem and of every residual block (official 128).
    pub channels: usize,
    /// Kernel sides of the stride-2 stem convs (official [5, 3, 3], padding k/2).
    pub stem_kernels: Vec<usize>,
    /// Number of FiLM residual blocks (official 8).
    pub num_residual_blocks: usize,
    /// Output channels of the stride-2 3×3 deep convs (official [256, 512, 1024, 1024]).
    pub deep_channels: Vec<usize>,
}

impl FilmNetworkConfig {
    /// Official shapes: `build_film_model(num_res_blocks=8, num_channels=128, question_dim)`.
    pub fn official(text_dim: usize) -> Self {
        Self::new(text_dim, 128, vec![5, 3, 3], 8, vec![256, 512, 1024, 1024])
    }

    /// Our small preset: 32 channels, 2 residual blocks, deep convs up to 128 channels.
    pub fn tiny(text_dim: usize) -> Self {
        Self::new(text_dim, 32, vec![5, 3, 3], 2, vec![64, 128, 128, 128])
    }

    fn stem_configs(&self) -> Vec<ConvReluNormConfig> {
        let mut c_in = 3;
        self.stem_kernels
            .iter()
            .map(|&k| {
                let c = ConvReluNormConfig::new(c_in, self.channels, k, 2, k / 2);
                c_in = self.channels;
                c
            })
            .collect()
    }

    fn deep_configs(&self) -> Vec<ConvReluNormConfig> {
        let mut c_in = self.channels;
        self.deep_channels
            .iter()
            .map(|&c_out| {
                let c = ConvReluNormConfig::new(c_in, c_out, 3, 2, 1);
                c_in = c_out;
                c
            })
            .collect()
    }

    /// Side of the final feature map for a square input of `image_side_px`, or why it is empty.
    pub fn output_side(&self, image_side_px: usize) -> Result<usize, String> {
        let mut side = image_side_px;
        for c in self.stem_configs().iter().chain(self.deep_configs().iter()) {
            if side + 2 * c.padding < c.kernel {
                return Err(format!(
                    "image side {image_side_px} px shrinks to nothing in the FiLM network"
                ));
            }
            side = c.output_side(side);
        }
        Ok(side)
    }

    /// Length of the flattened output for a square input of `image_side_px`.
    pub fn feature_dim(&self, image_side_px: usize) -> Result<usize, String> {
        let side = self.output_side(image_side_px)?;
        let channels = self.deep_channels.last().copied().unwrap_or(self.channels);
        Ok(channels * side * side)
    }

    /// Builds the network with random weights.
    pub fn init(&self, device: &Device) -> FilmNetwork {
        let c = self.channels;
        FilmNetwork {
            generator: LinearConfig::new(self.text_dim, self.num_residual_blocks * 2 * c)
                .init(device),
            stem: self.stem_configs().iter().map(|b| b.init(device)).collect(),
            residual: (0..self.num_residual_blocks)
                .map(|_| FilmResidualBlock {
                    conv1: Conv2dConfig::new([c + 2, c], [1, 1]).init(device),
                    conv2: Conv2dConfig::new([c, c], [3, 3])
                        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                        .init(device),
                    norm2: GroupNormConfig::new(group_norm_groups(c), c)
                        .with_epsilon(1e-5)
                        .init(device),
                    stock_conv: false,
                })
                .collect(),
            deep: self.deep_configs().iter().map(|b| b.init(device)).collect(),
            channels: c,
        }
    }
}

/// One FiLM residual block: `[x, coord_x, coord_y] → conv1 1×1 → ReLU → (identity) → conv2 3×3
/// → GroupNorm → scale·x + shift → ReLU → + identity`.
#[derive(Module, Debug)]
pub struct FilmResidualBlock {
    /// 1×1 conv over the features and the two coordinate maps (C + 2 → C).
    pub conv1: Conv2d,
    /// 3×3 conv, padding 1.
    pub conv2: Conv2d,
    /// Group norm before the FiLM transform.
    pub norm2: GroupNorm,
    /// Run `conv2` by burn's own conv2d whatever the shape (see
    /// [`crate::vision::ConvReluNorm::stock_conv`]).
    pub stock_conv: bool,
}

impl FilmResidualBlock {
    /// `x`: `[batch, C + 2, h, w]` (coordinates already appended); `film_scale`, `film_shift`:
    /// `[batch, C]`. Returns `[batch, C, h, w]`.
    pub fn forward(&self, x: Tensor<4>, film_scale: Tensor<2>, film_shift: Tensor<2>) -> Tensor<4> {
        let identity = activation::relu(self.conv1.forward(x));
        let y = if self.stock_conv {
            self.conv2.forward(identity.clone())
        } else {
            super::lowering::conv2d_lowered(&self.conv2, identity.clone())
        };
        let y = self.norm2.forward(y);
        let [batch, channels] = film_scale.dims();
        let scale = film_scale.reshape([batch, channels, 1, 1]);
        let shift = film_shift.reshape([batch, channels, 1, 1]);
        activation::relu(y * scale + shift) + identity
    }
}

/// The FiLM network: text feature + image → flattened feature map.
#[derive(Module, Debug)]
pub struct FilmNetwork {
    /// Linear(text_dim → blocks·2·C): FiLM parameters (official `film_param_generator`).
    pub generator: Linear,
    /// Stride-2 stem (official `initial_feature_extractor.layers`).
    pub stem: Vec<ConvReluNorm>,
    /// FiLM residual blocks (official `residual_blocks`).
    pub residual: Vec<FilmResidualBlock>,
    /// Stride-2 deep convs (official `intermediate_feature_extractor.layers`).
    pub deep: Vec<ConvReluNorm>,
    /// Channels of the residual stage.
    pub channels: usize,
}

impl FilmNetwork {
    /// This network with every convolution on burn's own conv2d (`true`) or on the route
    /// measured fastest for its shape (`false`, as built): for benchmarks that time both on the
    /// same weights. The outputs agree within 1e-5.
    pub fn with_stock_conv(mut self, on: bool) -> Self {
        for b in self.stem.iter_mut().chain(self.deep.iter_mut()) {
            b.stock_conv = on;
        }
        for b in &mut self.residual {
            b.stock_conv = on;
        }
        self
    }

    /// `image`: `[batch, 3, height, width]` (ImageNet-normalised); `text`: `[batch, text_dim]`.
    /// Returns `[batch, C_deep · h' · w']`, flattened channel-major as PyTorch's `flatten(1)`.
    pub fn forward(&self, image: Tensor<4>, text: Tensor<2>) -> Tensor<2> {
        self.forward_with_map(image, text).0
    }

    /// [`FilmNetwork::forward`], and the last residual block's modulated map
    /// `[batch, C, h, w]` the deep layers start from (what a grounding head reads).
    pub fn forward_with_map(&self, image: Tensor<4>, text: Tensor<2>) -> (Tensor<2>, Tensor<4>) {
        let [batch, channels_in, _, _] = image.dims();
        let [text_batch, _] = text.dims();
        assert_eq!(
            channels_in, 3,
            "FiLM network takes RGB images, got {channels_in} channels"
        );
        assert_eq!(
            batch, text_batch,
            "image batch {batch} != text batch {text_batch}"
        );
        let film = self.film_parameters(text);
        let map = self.residual_forward(self.stem_forward(image), film);
        (self.deep_forward(map.clone()), map)
    }

    /// The generator: `[batch, text_dim]` → `[batch, blocks, 2, C]`, where slice 0 multiplies
    /// and slice 1 is added (reference §3: the official code swaps the argument names, so its
    /// `beta` = index 0 is the scale).
    pub fn film_parameters(&self, text: Tensor<2>) -> Tensor<4> {
        let [batch, _] = text.dims();
        self.generator
            .forward(text)
            .reshape([batch, self.residual.len(), 2, self.channels])
    }

    /// The stride-2 stem: `[batch, 3, H, W]` → `[batch, C, H/8, W/8]`.
    pub fn stem_forward(&self, image: Tensor<4>) -> Tensor<4> {
        self.stem.iter().fold(image, |x, block| block.forward(x))
    }

    /// The FiLM residual blocks with coordinate maps: `[batch, C, h, w]` → same shape.
    pub fn residual_forward(&self, x: Tensor<4>, film: Tensor<4>) -> Tensor<4> {
        let [batch, c, h, w] = x.dims();
        let (coord_x, coord_y) = coordinate_maps(batch, h, w, &x.device(), x.dtype());
        let mut x = x;
        for (i, block) in self.residual.iter().enumerate() {
            let params = film.clone().narrow(1, i, 1);
            let scale = params.clone().narrow(2, 0, 1).reshape([batch, c]);
            let shift = params.narrow(2, 1, 1).reshape([batch, c]);
            let input = Tensor::cat(vec![x, coord_x.clone(), coord_y.clone()], 1);
            x = block.forward(input, scale, shift);
        }
        x
    }

    /// The stride-2 deep convs and the channel-major flatten: `[batch, C, h, w]` →
    /// `[batch, C_deep · h' · w']`.
    pub fn deep_forward(&self, x: Tensor<4>) -> Tensor<2> {
        self.deep
            .iter()
            .fold(x, |x, block| block.forward(x))
            .flatten(1, 3)
    }
}

/// Coordinate maps `[batch, 1, h, w]` in [−1, 1]: `coord_x` varies along the width, `coord_y`
/// along the height, as `torch.arange(-1, 1 + 1e-5, 2 / (d - 1))` in the official code.
pub fn coordinate_maps(
    batch: usize,
    h: usize,
    w: usize,
    device: &Device,
    dtype: DType,
) -> (Tensor<4>, Tensor<4>) {
    let coords = |d: usize| -> Vec<f32> {
        if d == 1 {
            return vec![-1.0];
        }
        (0..d)
            .map(|i| (-1.0 + i as f64 * 2.0 / (d - 1) as f64) as f32)
            .collect()
    };
    let (cx, cy) = (coords(w), coords(h));
    let mut x = Vec::with_capacity(h * w);
    let mut y = Vec::with_capacity(h * w);
    for cy_i in &cy {
        for cx_j in &cx {
            x.push(*cx_j);
            y.push(*cy_i);
        }
    }
    let x = Tensor::<4>::from_data(TensorData::new(x, [1, 1, h, w]), (device, dtype));
    let y = Tensor::<4>::from_data(TensorData::new(y, [1, 1, h, w]), (device, dtype));
    (x.repeat_dim(0, batch), y.repeat_dim(0, batch))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn stock_conv_gives_the_routed_outputs_on_the_same_weights() {
        // official()'s shapes take all three routes (taps for the RGB stem, unfold for the
        // small deep maps, stock for the rest); a stock-only copy must agree within 1e-5.
        let device = Device::flex();
        let net = FilmNetworkConfig::official(512).init(&device);
        let normal = Distribution::Normal(0.0, 1.0);
        let image = Tensor::<4>::random([1, 3, 224, 224], normal, &device);
        let text = Tensor::<2>::random([1, 512], normal, &device);
        let routed = net.forward(image.clone(), text.clone());
        let stock = net.clone().with_stock_conv(true);
        assert!(stock.stem.iter().chain(&stock.deep).all(|b| b.stock_conv));
        assert!(stock.residual.iter().all(|b| b.stock_conv));
        let plain = stock.forward(image, text);
        let e = (routed.clone() - plain)
            .square()
            .sum()
            .into_scalar::<f32>()
            .sqrt()
            / routed.square().sum().into_scalar::<f32>().sqrt();
        assert!(e < 1e-5, "relative difference {e:e}");
        // Off again, it is the network as built.
        let back = net.with_stock_conv(true).with_stock_conv(false);
        assert!(!back.stem.iter().chain(&back.deep).any(|b| b.stock_conv));
    }
}
