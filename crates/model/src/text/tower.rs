//! The CLIP text tower (`openai/CLIP: clip/model.py`, `CLIP.encode_text`): token + learned
//! position embedding, pre-LN causal blocks with QuickGELU, `ln_final`, pooling at the first
//! EOT, projection. One code path for ViT-B/32 and for small trainable configs.

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{Embedding, EmbeddingConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::{Bool, Device, Int, Tensor, TensorData, activation};

use super::tokenizer::Tokens;

/// Configuration of a [`ClipTextTower`].
#[derive(Config, Debug, PartialEq)]
pub struct ClipTextConfig {
    /// Vocabulary size (49 408 for OpenAI's BPE).
    pub vocab_size: usize,
    /// Longest sequence, tokens (77).
    pub context_length: usize,
    /// Residual width (512 for ViT-B/32).
    pub width: usize,
    /// Attention heads (8: head width 64).
    pub num_heads: usize,
    /// Residual blocks (12).
    pub num_layers: usize,
    /// Output width of `text_projection` (512): the text feature LeLaN conditions on.
    pub embed_dim: usize,
}

impl ClipTextConfig {
    /// CLIP ViT-B/32's text tower (the one every released LeLaN checkpoint uses).
    pub fn vit_b32() -> Self {
        Self::new(49408, 77, 512, 8, 12, 512)
    }

    /// Our small trainable tower for `LelanConfig::tiny()`: width 64, 2 blocks, 128 features.
    pub fn tiny() -> Self {
        Self::new(49408, 77, 64, 4, 2, 128)
    }

    /// Builds the tower with random weights (N(0, 0.02) embeddings, as CLIP initialises).
    pub fn init(&self, device: &Device) -> ClipTextTower {
        let w = self.width;
        let ln = || LayerNormConfig::new(w).with_epsilon(1e-5).init(device);
        let normal = |shape: [usize; 2], std: f64| {
            Param::from_tensor(Tensor::random(
                shape,
                burn::tensor::Distribution::Normal(0.0, std),
                device,
            ))
        };
        ClipTextTower {
            token_embedding: EmbeddingConfig::new(self.vocab_size, w)
                .with_initializer(burn::nn::Initializer::Normal {
                    mean: 0.0,
                    std: 0.02,
                })
                .init(device),
            positional_embedding: normal([self.context_length, w], 0.01),
            blocks: (0..self.num_layers)
                .map(|_| ClipBlock {
                    ln_1: ln(),
                    attention: CausalSelfAttention {
                        query: LinearConfig::new(w, w).init(device),
                        key: LinearConfig::new(w, w).init(device),
                        value: LinearConfig::new(w, w).init(device),
                        output: LinearConfig::new(w, w).init(device),
                        num_heads: self.num_heads,
                    },
                    ln_2: ln(),
                    mlp_fc: LinearConfig::new(w, 4 * w).init(device),
                    mlp_proj: LinearConfig::new(4 * w, w).init(device),
                })
                .collect(),
            ln_final: ln(),
            text_projection: normal([w, self.embed_dim], (w as f64).powf(-0.5)),
        }
    }
}

/// The attention scores `q·kᵀ/√d` `[batch, heads, tokens, tokens]` of `x` `[batch, tokens,
/// width]` under the query, key and value projections, and the values split into heads
/// `[batch, heads, tokens, head width]`.
pub(crate) fn scaled_scores(
    [query, key, value]: [&Linear; 3],
    x: Tensor<3>,
    heads: usize,
) -> (Tensor<4>, Tensor<4>) {
    let [batch, tokens, width] = x.dims();
    let head_dim = width / heads;
    let split = |t: Tensor<3>| t.reshape([batch, tokens, heads, head_dim]).swap_dims(1, 2);
    let q = split(query.forward(x.clone()));
    let k = split(key.forward(x.clone()));
    let v = split(value.forward(x));
    (q.matmul(k.swap_dims(2, 3)) / (head_dim as f64).sqrt(), v)
}

/// Multi-head self-attention with a causal mask (a token sees itself and what precedes it).
#[derive(Module, Debug)]
pub struct CausalSelfAttention {
    /// Query projection (rows 0..w of OpenAI's `in_proj`; HF `q_proj`).
    pub query: Linear,
    /// Key projection.
    pub key: Linear,
    /// Value projection.
    pub value: Linear,
    /// Output projection (`out_proj`).
    pub output: Linear,
    /// Number of heads.
    pub num_heads: usize,
}

impl CausalSelfAttention {
    /// `[batch, tokens, width]` → same shape.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [batch, tokens, width] = x.dims();
        let heads = self.num_heads;
        let (scores, v) = scaled_scores([&self.query, &self.key, &self.value], x.clone(), heads);
        // True strictly above the diagonal: the future, which the additive −inf mask hides.
        let future = Tensor::<2, Bool>::tril_mask([tokens, tokens], 0, &x.device())
            .reshape([1, 1, tokens, tokens]);
        let scores = scores.mask_fill(
            future.expand([batch, heads, tokens, tokens]),
            f32::NEG_INFINITY,
        );
        let context = activation::softmax(scores, 3).matmul(v);
        self.output
            .forward(context.swap_dims(1, 2).reshape([batch, tokens, width]))
    }
}

/// One pre-LN residual block: `x + attn(ln_1 x)`, then `x + c_proj(QuickGELU(c_fc(ln_2 x)))`.
#[derive(Module, Debug)]
pub struct ClipBlock {
    /// LayerNorm before attention.
    pub ln_1: LayerNorm,
    /// Causal self-attention.
    pub attention: CausalSelfAttention,
    /// LayerNorm before the MLP.
    pub ln_2: LayerNorm,
    /// MLP expansion (`mlp.c_fc`, HF `fc1`).
    pub mlp_fc: Linear,
    /// MLP contraction (`mlp.c_proj`, HF `fc2`).
    pub mlp_proj: Linear,
}

/// QuickGELU, `x·σ(1.702x)`, CLIP's activation (not the erf GELU).
pub fn quick_gelu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    x.clone() * activation::sigmoid(x * 1.702)
}

impl ClipBlock {
    /// `[batch, tokens, width]` → same shape.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let x = x.clone() + self.attention.forward(self.ln_1.forward(x));
        let h = self.mlp_proj.forward(quick_gelu(
            self.mlp_fc.forward(self.ln_2.forward(x.clone())),
        ));
        x + h
    }
}

/// The text tower.
#[derive(Module, Debug)]
pub struct ClipTextTower {
    /// Token embedding `[vocab, width]`.
    pub token_embedding: Embedding,
    /// Learned position embedding `[context, width]`.
    pub positional_embedding: Param<Tensor<2>>,
    /// The residual blocks (`transformer.resblocks`).
    pub blocks: Vec<ClipBlock>,
    /// Final LayerNorm.
    pub ln_final: LayerNorm,
    /// Projection `[width, embed_dim]`, used as `x @ P` (OpenAI's layout).
    pub text_projection: Param<Tensor<2>>,
}

/// Which sequence length the tower runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Padding {
    /// Only the real tokens (up to the longest prompt's EOT): the causal mask makes every later
    /// position dead work for the pooled feature.
    RealLength,
    /// Zero-padded to the context length, as `clip.tokenize` feeds OpenAI's model.
    FullContext,
}

impl ClipTextTower {
    /// Text features `[batch, embed_dim]` of tokenized prompts (not normalised, as LeLaN uses
    /// them). Pooling positions are found on the host.
    pub fn forward(&self, prompts: &[Tokens], padding: Padding, device: &Device) -> Tensor<2> {
        assert!(!prompts.is_empty(), "no prompts to encode");
        let [context, width] = self.positional_embedding.val().dims();
        let longest = prompts.iter().map(|t| t.ids.len()).max().unwrap_or(1);
        assert!(
            longest <= context,
            "a prompt has {longest} tokens, the tower's context is {context}"
        );
        let tokens = match padding {
            Padding::RealLength => longest,
            Padding::FullContext => context,
        };
        let batch = prompts.len();
        let mut ids = vec![0i64; batch * tokens];
        let mut pool_rows = Vec::with_capacity(batch);
        for (b, t) in prompts.iter().enumerate() {
            for (i, &id) in t.ids.iter().enumerate() {
                ids[b * tokens + i] = id as i64;
            }
            pool_rows.push((b * tokens + t.eot_position()) as i64);
        }
        let ids = Tensor::<2, Int>::from_data(TensorData::new(ids, [batch, tokens]), device);
        let positions = self
            .positional_embedding
            .val()
            .narrow(0, 0, tokens)
            .unsqueeze_dim(0);
        let mut x = self.token_embedding.forward(ids) + positions;
        for block in &self.blocks {
            x = block.forward(x);
        }
        let x = self.ln_final.forward(x).reshape([batch * tokens, width]);
        let rows = Tensor::<1, Int>::from_data(TensorData::new(pool_rows, [batch]), device);
        x.select(0, rows).matmul(self.text_projection.val())
    }
}
