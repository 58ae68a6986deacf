//! Loading the text tower from OpenAI names (also under the `text_encoder.` prefix of LeLaN
//! checkpoints) and from Hugging Face names (`text_model.*`, `text_projection.weight`).

use std::collections::BTreeMap;
use std::path::Path;

use burn::tensor::Device;

use super::encoder::PromptEncoder;
use super::minilm::{MiniLmConfig, apply_minilm, is_bert_file};
use super::tokenizer::ClipTokenizer;
use super::tower::{ClipTextConfig, ClipTextTower};
use super::wordpiece::WordPiece;
use crate::weights::official::Layout;
use crate::weights::{
    HostTensor, KeyMap, LoadReport, WeightError, apply_module, is_pth, native_text, read_file,
    read_tensors,
};

/// The key naming of a CLIP text checkpoint.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ClipNaming {
    /// OpenAI / open_clip `state_dict` names behind a prefix (`""`, or `"text_encoder."` inside
    /// a LeLaN checkpoint).
    OpenAi {
        /// Prefix before every key.
        prefix: String,
    },
    /// Hugging Face `CLIPModel` / `CLIPTextModelWithProjection` names.
    HuggingFace,
}

impl ClipNaming {
    /// Guesses the naming from the keys present.
    pub fn detect<'a>(mut keys: impl Iterator<Item = &'a String> + Clone) -> Self {
        if keys.clone().any(|k| k.starts_with("text_model.")) {
            Self::HuggingFace
        } else if keys.any(|k| k.starts_with("text_encoder.")) {
            Self::OpenAi {
                prefix: "text_encoder.".into(),
            }
        } else {
            Self::OpenAi {
                prefix: String::new(),
            }
        }
    }

    /// File key and layout of a native tower parameter.
    pub fn key(&self, native: &str, linear_weight: bool, width: usize) -> Option<(String, Layout)> {
        let parts: Vec<&str> = native.split('.').collect();
        let (leaf, path) = parts.split_last()?;
        let leaf = match *leaf {
            "gamma" | "weight" => "weight",
            "beta" | "bias" => "bias",
            other => other,
        };
        let linear = if linear_weight {
            Layout::Transposed
        } else {
            Layout::Same
        };
        match self {
            Self::OpenAi { prefix } => {
                let (key, layout) = match path {
                    [] if leaf == "positional_embedding" => {
                        ("positional_embedding".to_owned(), Layout::Same)
                    }
                    [] if leaf == "text_projection" => ("text_projection".to_owned(), Layout::Same),
                    ["token_embedding"] => (format!("token_embedding.{leaf}"), Layout::Same),
                    ["ln_final"] => (format!("ln_final.{leaf}"), Layout::Same),
                    ["blocks", i, "attention", qkv @ ("query" | "key" | "value")] => {
                        let part = ["query", "key", "value"].iter().position(|p| p == qkv)?;
                        let layout = Layout::FusedPart {
                            part,
                            rows: width,
                            weight: leaf == "weight",
                        };
                        (
                            format!("transformer.resblocks.{i}.attn.in_proj_{leaf}"),
                            layout,
                        )
                    }
                    ["blocks", i, "attention", "output"] => (
                        format!("transformer.resblocks.{i}.attn.out_proj.{leaf}"),
                        linear,
                    ),
                    ["blocks", i, m @ ("ln_1" | "ln_2")] => (
                        format!("transformer.resblocks.{i}.{m}.{leaf}"),
                        Layout::Same,
                    ),
                    ["blocks", i, "mlp_fc"] => {
                        (format!("transformer.resblocks.{i}.mlp.c_fc.{leaf}"), linear)
                    }
                    ["blocks", i, "mlp_proj"] => (
                        format!("transformer.resblocks.{i}.mlp.c_proj.{leaf}"),
                        linear,
                    ),
                    _ => return None,
                };
                Some((format!("{prefix}{key}"), layout))
            }
            Self::HuggingFace => {
                const L: &str = "text_model.encoder.layers";
                Some(match path {
                    [] if leaf == "positional_embedding" => (
                        "text_model.embeddings.position_embedding.weight".into(),
                        Layout::Same,
                    ),
                    // HF keeps the projection as a bias-free Linear: [out, in] = Pᵀ.
                    [] if leaf == "text_projection" => {
                        ("text_projection.weight".into(), Layout::Transposed)
                    }
                    ["token_embedding"] => (
                        format!("text_model.embeddings.token_embedding.{leaf}"),
                        Layout::Same,
                    ),
                    ["ln_final"] => (format!("text_model.final_layer_norm.{leaf}"), Layout::Same),
                    ["blocks", i, "attention", m] => {
                        let name = match *m {
                            "query" => "q_proj",
                            "key" => "k_proj",
                            "value" => "v_proj",
                            "output" => "out_proj",
                            _ => return None,
                        };
                        (format!("{L}.{i}.self_attn.{name}.{leaf}"), linear)
                    }
                    ["blocks", i, "ln_1"] => (format!("{L}.{i}.layer_norm1.{leaf}"), Layout::Same),
                    ["blocks", i, "ln_2"] => (format!("{L}.{i}.layer_norm2.{leaf}"), Layout::Same),
                    ["blocks", i, "mlp_fc"] => (format!("{L}.{i}.mlp.fc1.{leaf}"), linear),
                    ["blocks", i, "mlp_proj"] => (format!("{L}.{i}.mlp.fc2.{leaf}"), linear),
                    _ => return None,
                })
            }
        }
    }

    /// Why a key the text tower does not use may be ignored.
    pub fn ignorable(&self, key: &str) -> Option<&'static str> {
        match self {
            Self::OpenAi { prefix } => {
                let Some(rest) = key.strip_prefix(prefix.as_str()) else {
                    return Some("not part of the text encoder (policy weights)");
                };
                if rest.starts_with("visual.") {
                    Some("CLIP image tower, unused")
                } else if matches!(
                    rest,
                    "logit_scale" | "input_resolution" | "context_length" | "vocab_size"
                ) {
                    Some("CLIP scalar, unused")
                } else {
                    None
                }
            }
            Self::HuggingFace => {
                if key.starts_with("vision_model.") || key.starts_with("visual_projection.") {
                    Some("CLIP image tower, unused")
                } else if key == "logit_scale" || key.ends_with("position_ids") {
                    Some("CLIP buffer or scalar, unused")
                } else {
                    None
                }
            }
        }
    }
}

/// Loads a text tower of `config` from in-memory tensors with the given naming.
pub fn apply_clip(
    config: &ClipTextConfig,
    tensors: &BTreeMap<String, HostTensor>,
    naming: &ClipNaming,
    path: &Path,
    device: &Device,
) -> Result<(ClipTextTower, LoadReport), WeightError> {
    let width = config.width;
    let key_of = |native: &str, linear: bool| naming.key(native, linear, width);
    let ignorable = |key: &str| naming.ignorable(key);
    let keys = KeyMap {
        key_of: &key_of,
        ignorable: &ignorable,
        graph: "CLIP text tower",
    };
    apply_module(config.init(device), tensors, &keys, path, device)
}

/// Loads a text tower from a file (safetensors or `.pth`), detecting the naming.
pub fn load_clip(
    config: &ClipTextConfig,
    path: &Path,
    device: &Device,
) -> Result<(ClipTextTower, LoadReport), WeightError> {
    let tensors = read_tensors(path)?;
    let naming = ClipNaming::detect(tensors.keys());
    apply_clip(config, &tensors, &naming, path, device)
}

/// The prompt encoder a weight file holds: a native policy bundle's own text tower, the
/// MiniLM sentence encoder (a `BertModel` file such as all-MiniLM-L6-v2's
/// `model.safetensors`), or CLIP ViT-B/32's text tower (OpenAI, LeLaN or Hugging Face names,
/// safetensors or `.pth`).
pub fn load_prompt_encoder(path: &Path, device: &Device) -> Result<PromptEncoder, WeightError> {
    let tensors = if is_pth(path) {
        read_tensors(path)?
    } else {
        let file = read_file(path)?;
        if let Some((_, tower)) = native_text(&file, path, device)? {
            return Ok(PromptEncoder::new(
                ClipTokenizer::openai(),
                tower,
                device.clone(),
            ));
        }
        file.tensors
    };
    if is_bert_file(&tensors) {
        let (model, _) = apply_minilm(&MiniLmConfig::all_minilm_l6_v2(), &tensors, path, device)?;
        return Ok(PromptEncoder::minilm(
            WordPiece::minilm(),
            model,
            device.clone(),
        ));
    }
    let naming = ClipNaming::detect(tensors.keys());
    let (tower, _) = apply_clip(&ClipTextConfig::vit_b32(), &tensors, &naming, path, device)?;
    Ok(PromptEncoder::new(
        ClipTokenizer::openai(),
        tower,
        device.clone(),
    ))
}
