//! A frozen sentence encoder: all-MiniLM-L6-v2 (sentence-transformers; a 6-layer, 384-wide
//! uncased BERT), as `SentenceTransformer.encode` runs it: word + position + token-type
//! embedding and LayerNorm, post-LN encoder layers (self-attention over the real tokens,
//! erf GELU), the mean of the token states over the real tokens, L2-normalised. Weights load
//! from Hugging Face `BertModel` names (its `model.safetensors`).

use std::collections::BTreeMap;
use std::path::Path;

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Embedding, EmbeddingConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::{Bool, Device, Int, Tensor, TensorData, activation};

use super::tower::scaled_scores;
use super::wordpiece::WordPieceTokens;
use crate::weights::official::{Layout, torch_leaf};
use crate::weights::{HostTensor, KeyMap, LoadReport, WeightError, apply_module};

/// Configuration of a [`MiniLm`].
#[derive(Config, Debug, PartialEq)]
pub struct MiniLmConfig {
    /// Vocabulary size (30 522).
    pub vocab_size: usize,
    /// Learned positions (512).
    pub max_positions: usize,
    /// Hidden width (384): the sentence feature's width.
    pub width: usize,
    /// Attention heads (12: head width 32).
    pub num_heads: usize,
    /// Encoder layers (6).
    pub num_layers: usize,
    /// Feed-forward width (1 536).
    pub intermediate: usize,
}

impl MiniLmConfig {
    /// sentence-transformers/all-MiniLM-L6-v2.
    pub fn all_minilm_l6_v2() -> Self {
        Self::new(30522, 512, 384, 12, 6, 1536)
    }

    /// The encoder with default-initialised weights (to be loaded over).
    pub fn init(&self, device: &Device) -> MiniLm {
        let w = self.width;
        let ln = || LayerNormConfig::new(w).with_epsilon(1e-12).init(device);
        MiniLm {
            word_embeddings: EmbeddingConfig::new(self.vocab_size, w).init(device),
            position_embeddings: EmbeddingConfig::new(self.max_positions, w).init(device),
            token_type_embeddings: EmbeddingConfig::new(2, w).init(device),
            embeddings_norm: ln(),
            layers: (0..self.num_layers)
                .map(|_| BertLayer {
                    query: LinearConfig::new(w, w).init(device),
                    key: LinearConfig::new(w, w).init(device),
                    value: LinearConfig::new(w, w).init(device),
                    attention_output: LinearConfig::new(w, w).init(device),
                    attention_norm: ln(),
                    intermediate: LinearConfig::new(w, self.intermediate).init(device),
                    output: LinearConfig::new(self.intermediate, w).init(device),
                    output_norm: ln(),
                    num_heads: self.num_heads,
                })
                .collect(),
        }
    }
}

/// One post-LN BERT layer: `x = LN(x + attn(x))`, then `x = LN(x + W₂ GELU(W₁ x))`.
#[derive(Module, Debug)]
pub struct BertLayer {
    /// Query projection (`attention.self.query`).
    pub query: Linear,
    /// Key projection.
    pub key: Linear,
    /// Value projection.
    pub value: Linear,
    /// `attention.output.dense`.
    pub attention_output: Linear,
    /// `attention.output.LayerNorm`.
    pub attention_norm: LayerNorm,
    /// `intermediate.dense`.
    pub intermediate: Linear,
    /// `output.dense`.
    pub output: Linear,
    /// `output.LayerNorm`.
    pub output_norm: LayerNorm,
    /// Number of heads.
    pub num_heads: usize,
}

impl BertLayer {
    /// `x` `[batch, tokens, width]`; `padding` `[batch, 1, 1, tokens]`, true at padded keys.
    pub fn forward(&self, x: Tensor<3>, padding: Tensor<4, Bool>) -> Tensor<3> {
        let [batch, tokens, width] = x.dims();
        let heads = self.num_heads;
        let (scores, v) = scaled_scores([&self.query, &self.key, &self.value], x.clone(), heads);
        let scores = scores.mask_fill(
            padding.expand([batch, heads, tokens, tokens]),
            f32::NEG_INFINITY,
        );
        let context = activation::softmax(scores, 3)
            .matmul(v)
            .swap_dims(1, 2)
            .reshape([batch, tokens, width]);
        let x = self
            .attention_norm
            .forward(x + self.attention_output.forward(context));
        let h = self
            .output
            .forward(activation::gelu(self.intermediate.forward(x.clone())));
        self.output_norm.forward(x + h)
    }
}

/// The sentence encoder.
#[derive(Module, Debug)]
pub struct MiniLm {
    /// `embeddings.word_embeddings`.
    pub word_embeddings: Embedding,
    /// `embeddings.position_embeddings`.
    pub position_embeddings: Embedding,
    /// `embeddings.token_type_embeddings` (every token is of type 0).
    pub token_type_embeddings: Embedding,
    /// `embeddings.LayerNorm`.
    pub embeddings_norm: LayerNorm,
    /// `encoder.layer.N`.
    pub layers: Vec<BertLayer>,
}

impl MiniLm {
    /// Width of the sentence feature.
    pub fn width(&self) -> usize {
        self.word_embeddings.weight.val().dims()[1]
    }

    /// Unit-length sentence embeddings `[batch, width]` of tokenized prompts (padded to the
    /// longest; padding changes nothing).
    pub fn forward(&self, prompts: &[WordPieceTokens], device: &Device) -> Tensor<2> {
        assert!(!prompts.is_empty(), "no prompts to encode");
        let longest = prompts.iter().map(|t| t.ids.len()).max().unwrap_or(1);
        let positions = self.position_embeddings.weight.val().dims()[0];
        assert!(
            longest <= positions,
            "a prompt has {longest} tokens, the encoder has {positions} positions"
        );
        let batch = prompts.len();
        let mut ids = vec![0i64; batch * longest];
        let mut real = vec![0f32; batch * longest];
        for (b, t) in prompts.iter().enumerate() {
            for (i, &id) in t.ids.iter().enumerate() {
                ids[b * longest + i] = id as i64;
                real[b * longest + i] = 1.0;
            }
        }
        let ids = Tensor::<2, Int>::from_data(TensorData::new(ids, [batch, longest]), device);
        let real = Tensor::<2>::from_data(TensorData::new(real, [batch, longest]), device);
        let position_ids = Tensor::<1, Int>::arange(0..longest as i64, device).unsqueeze_dim(0);
        let type_ids = Tensor::<2, Int>::zeros([1, longest], device);
        let x = self.word_embeddings.forward(ids)
            + self.position_embeddings.forward(position_ids)
            + self.token_type_embeddings.forward(type_ids);
        let mut x = self.embeddings_norm.forward(x);
        let padding = real.clone().lower_elem(0.5).reshape([batch, 1, 1, longest]);
        for layer in &self.layers {
            x = layer.forward(x, padding.clone());
        }
        let weights = real.clone().unsqueeze_dim(2);
        let summed = (x * weights).sum_dim(1).reshape([batch, self.width()]);
        let mean = summed / real.sum_dim(1).clamp_min(1e-9);
        let norm = mean
            .clone()
            .powi_scalar(2)
            .sum_dim(1)
            .sqrt()
            .clamp_min(1e-12);
        mean / norm
    }
}

/// File key and layout of a native [`MiniLm`] parameter under `BertModel` names.
fn bert_key(native: &str, linear_weight: bool) -> Option<(String, Layout)> {
    let (path, leaf, layout) = torch_leaf(native, linear_weight)?;
    let key = match path.as_slice() {
        [e @ ("word_embeddings" | "position_embeddings" | "token_type_embeddings")] => {
            format!("embeddings.{e}.{leaf}")
        }
        ["embeddings_norm"] => format!("embeddings.LayerNorm.{leaf}"),
        ["layers", i, module] => {
            let name = match *module {
                "query" => "attention.self.query",
                "key" => "attention.self.key",
                "value" => "attention.self.value",
                "attention_output" => "attention.output.dense",
                "attention_norm" => "attention.output.LayerNorm",
                "intermediate" => "intermediate.dense",
                "output" => "output.dense",
                "output_norm" => "output.LayerNorm",
                _ => return None,
            };
            format!("encoder.layer.{i}.{name}.{leaf}")
        }
        _ => return None,
    };
    Some((key, layout))
}

/// Whether `tensors` look like a `BertModel` file (they hold its word embedding).
pub fn is_bert_file(tensors: &BTreeMap<String, HostTensor>) -> bool {
    tensors.contains_key("embeddings.word_embeddings.weight")
}

/// Loads the encoder of `config` from in-memory `BertModel` tensors.
pub fn apply_minilm(
    config: &MiniLmConfig,
    tensors: &BTreeMap<String, HostTensor>,
    path: &Path,
    device: &Device,
) -> Result<(MiniLm, LoadReport), WeightError> {
    let ignorable = |key: &str| -> Option<&'static str> {
        if key == "embeddings.position_ids" {
            Some("position-id buffer, unused")
        } else if key.starts_with("pooler.") {
            Some("BERT pooler, unused by mean pooling")
        } else {
            None
        }
    };
    let keys = KeyMap {
        key_of: &bert_key,
        ignorable: &ignorable,
        graph: "MiniLM sentence encoder",
    };
    apply_module(config.init(device), tensors, &keys, path, device)
}
