//! The pre-norm transformer encoder over the observation tokens (reference §4), as PyTorch's
//! `nn.TransformerEncoderLayer(norm_first=True, activation="gelu", batch_first=True)`.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::{DType, Device, Tensor, TensorData, activation};

/// Configuration of one [`EncoderLayer`].
#[derive(Config, Debug, PartialEq)]
pub struct EncoderLayerConfig {
    /// Token width.
    pub d_model: usize,
    /// Attention heads (head width d_model / heads).
    pub num_heads: usize,
    /// Feed-forward width.
    pub d_ff: usize,
}

impl EncoderLayerConfig {
    /// Builds the layer with random weights.
    pub fn init(&self, device: &Device) -> EncoderLayer {
        let d = self.d_model;
        let ln = || LayerNormConfig::new(d).with_epsilon(1e-5).init(device);
        EncoderLayer {
            attention: SelfAttention {
                query: LinearConfig::new(d, d).init(device),
                key: LinearConfig::new(d, d).init(device),
                value: LinearConfig::new(d, d).init(device),
                output: LinearConfig::new(d, d).init(device),
                num_heads: self.num_heads,
            },
            norm1: ln(),
            norm2: ln(),
            linear1: LinearConfig::new(d, self.d_ff).init(device),
            linear2: LinearConfig::new(self.d_ff, d).init(device),
        }
    }
}

/// Multi-head self-attention with separate Q/K/V projections (the official fused `in_proj` is
/// split into thirds at load time), no mask, scale 1/√head_dim.
#[derive(Module, Debug)]
pub struct SelfAttention {
    /// Query projection (rows 0..d of `in_proj`).
    pub query: Linear,
    /// Key projection (rows d..2d).
    pub key: Linear,
    /// Value projection (rows 2d..3d).
    pub value: Linear,
    /// Output projection (`out_proj`).
    pub output: Linear,
    /// Number of heads.
    pub num_heads: usize,
}

impl SelfAttention {
    /// `[batch, tokens, d_model]` → `[batch, tokens, d_model]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [batch, tokens, d_model] = x.dims();
        let heads = self.num_heads;
        let head_dim = d_model / heads;
        let split = |t: Tensor<3>| t.reshape([batch, tokens, heads, head_dim]).swap_dims(1, 2);
        let q = split(self.query.forward(x.clone()));
        let k = split(self.key.forward(x.clone()));
        let v = split(self.value.forward(x));
        let scores = q.matmul(k.swap_dims(2, 3)) / (head_dim as f64).sqrt();
        let context = activation::softmax(scores, 3).matmul(v);
        let merged = context.swap_dims(1, 2).reshape([batch, tokens, d_model]);
        self.output.forward(merged)
    }
}

/// Pre-norm encoder layer: `x + SA(LN1 x)`, then `x + W2 GELU(W1 LN2 x)` (exact erf GELU).
/// Dropout (0.1 in training) is not applied: we evaluate and train without it.
#[derive(Module, Debug)]
pub struct EncoderLayer {
    /// Self-attention (official `self_attn`).
    pub attention: SelfAttention,
    /// LayerNorm before attention.
    pub norm1: LayerNorm,
    /// LayerNorm before the feed-forward.
    pub norm2: LayerNorm,
    /// Feed-forward expansion.
    pub linear1: Linear,
    /// Feed-forward contraction.
    pub linear2: Linear,
}

impl EncoderLayer {
    /// `[batch, tokens, d_model]` → same shape.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let x = x.clone() + self.attention.forward(self.norm1.forward(x));
        let ff = self.linear2.forward(gelu_erf(
            self.linear1.forward(self.norm2.forward(x.clone())),
        ));
        x + ff
    }
}

/// The exact GELU, `x · ½ (1 + erf(x / √2))`, composed from `erf` so that autodiff takes the
/// derivative of the composition. burn 0.22's fused `gelu` has a backward that differs between
/// backends: on wgpu it is off by up to 8.7e-4 from `Φ(x) + x φ(x)` (at x = −2.02: −0.08394 vs
/// the exact −0.08307, which flex gives), enough to move the transformer's gradients 3e-4 and
/// the FiLM network's 1e-4 relative. The forward is the same function as `activation::gelu`.
pub fn gelu_erf<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let half = x.clone() * 0.5;
    half.clone() + half * (x * std::f64::consts::FRAC_1_SQRT_2).erf()
}

/// The sinusoidal table `[1, tokens, d_model]`: `pe[p, 2i] = sin(p·e^{−2i ln(10000)/d})`,
/// `pe[p, 2i+1] = cos(…)` (visualnav-transformer `PositionalEncoding`; it is a checkpoint
/// buffer there, computed here).
pub fn sinusoidal_positions(
    tokens: usize,
    d_model: usize,
    device: &Device,
    dtype: DType,
) -> Tensor<3> {
    let mut table = vec![0f32; tokens * d_model];
    for p in 0..tokens {
        for i in 0..d_model.div_ceil(2) {
            let freq = (-((2 * i) as f64) * 10000f64.ln() / d_model as f64).exp();
            let angle = p as f64 * freq;
            table[p * d_model + 2 * i] = angle.sin() as f32;
            if 2 * i + 1 < d_model {
                table[p * d_model + 2 * i + 1] = angle.cos() as f32;
            }
        }
    }
    Tensor::from_data(
        TensorData::new(table, [1, tokens, d_model]),
        (device, dtype),
    )
}
