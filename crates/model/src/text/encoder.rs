//! Prompt → text feature, with the checks a policy API needs and a per-prompt cache, so a
//! robot encodes its prompt once; and a feature cache stored beside a dataset for training
//! with the frozen tower.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Mutex;

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};

use super::minilm::MiniLm;
use super::tokenizer::{ClipTokenizer, Tokens};
use super::tower::{ClipTextTower, Padding};
use super::wordpiece::{WordPiece, WordPieceTokens};
use crate::weights::{
    HostTensor, WeightError, parameter_fingerprint, read_file, to_bytes, write_atomic,
};

/// Why a prompt cannot be encoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PromptError {
    /// Nothing is left after cleaning (empty, whitespace or control characters only).
    #[error(
        "prompt {prompt:?} is empty after cleaning; say what to go to, e.g. \"go to the chair\""
    )]
    Empty {
        /// The prompt as given.
        prompt: String,
    },
}

/// One encoded prompt.
#[derive(Debug, Clone)]
pub struct EncodedPrompt {
    /// Text feature `[1, embed_dim]`.
    pub feature: Tensor<2>,
    /// Tokens cut to fit the encoder's context (77 BPE tokens for CLIP, 256 pieces for
    /// MiniLM; 0 unless the prompt was too long): the caller should warn when this is not 0.
    pub dropped_tokens: usize,
}

/// The text model behind a [`PromptEncoder`] (one per encoder, so the variants' sizes do not
/// matter).
#[derive(Debug)]
#[allow(clippy::large_enum_variant)]
enum TextModel {
    /// A CLIP text tower (ViT-B/32's, or the small trainable one of `tiny()`).
    Clip {
        tokenizer: ClipTokenizer,
        tower: ClipTextTower,
    },
    /// The frozen all-MiniLM-L6-v2 sentence encoder.
    MiniLm { tokenizer: WordPiece, model: MiniLm },
}

/// Tokenizer + text model + cache: what a policy calls with the user's prompt.
#[derive(Debug)]
pub struct PromptEncoder {
    model: TextModel,
    device: Device,
    cache: Mutex<HashMap<String, (Vec<f32>, usize)>>,
}

impl PromptEncoder {
    /// An encoder running the CLIP `tower` on `device`.
    pub fn new(tokenizer: ClipTokenizer, tower: ClipTextTower, device: Device) -> Self {
        Self::with_model(TextModel::Clip { tokenizer, tower }, device)
    }

    /// An encoder running the MiniLM sentence encoder on `device`. Its feature is the unit
    /// sentence embedding times √width ([`MINILM_FEATURE_SCALE`]).
    pub fn minilm(tokenizer: WordPiece, model: MiniLm, device: Device) -> Self {
        Self::with_model(TextModel::MiniLm { tokenizer, model }, device)
    }

    fn with_model(model: TextModel, device: Device) -> Self {
        Self {
            model,
            device,
            cache: Mutex::new(HashMap::new()),
        }
    }

    /// The same encoder with its parameters no longer tracked by autodiff (frozen).
    pub fn no_grad(self) -> Self {
        let model = match self.model {
            TextModel::Clip { tokenizer, tower } => TextModel::Clip {
                tokenizer,
                tower: tower.no_grad(),
            },
            TextModel::MiniLm { tokenizer, model } => TextModel::MiniLm {
                tokenizer,
                model: model.no_grad(),
            },
        };
        Self::with_model(model, self.device)
    }

    /// The CLIP tower (for training it, or fingerprinting it); `None` for MiniLM.
    pub fn tower(&self) -> Option<&ClipTextTower> {
        match &self.model {
            TextModel::Clip { tower, .. } => Some(tower),
            TextModel::MiniLm { .. } => None,
        }
    }

    /// The CLIP tokenizer; `None` for MiniLM.
    pub fn tokenizer(&self) -> Option<&ClipTokenizer> {
        match &self.model {
            TextModel::Clip { tokenizer, .. } => Some(tokenizer),
            TextModel::MiniLm { .. } => None,
        }
    }

    /// Width of the features this encoder gives.
    pub fn dim(&self) -> usize {
        match &self.model {
            TextModel::Clip { tower, .. } => tower.text_projection.val().dims()[1],
            TextModel::MiniLm { model, .. } => model.width(),
        }
    }

    /// What the encoder is, in a few words (for messages).
    pub fn describe(&self) -> String {
        match &self.model {
            TextModel::Clip { tower, .. } => {
                let [_, width] = tower.positional_embedding.val().dims();
                format!(
                    "CLIP text tower: width {width}, {} layers, {}-wide features",
                    tower.blocks.len(),
                    self.dim()
                )
            }
            TextModel::MiniLm { model, .. } => format!(
                "MiniLM sentence encoder (all-MiniLM-L6-v2): {} layers, {}-wide features",
                model.layers.len(),
                self.dim()
            ),
        }
    }

    /// Token ids of `prompt` and how many were cut, or why it cannot be encoded.
    pub fn token_ids(&self, prompt: &str) -> Result<(Vec<u32>, usize), PromptError> {
        let (ids, dropped) = match &self.model {
            TextModel::Clip { tokenizer, .. } => {
                let t = tokenizer.tokenize(prompt);
                (t.ids, t.dropped)
            }
            TextModel::MiniLm { tokenizer, .. } => {
                let t = tokenizer.tokenize(prompt);
                (t.ids, t.dropped)
            }
        };
        not_empty(prompt, &ids)?;
        Ok((ids, dropped))
    }

    /// Features `[prompts, dim]` of checked prompts, one batch, and the tokens each dropped.
    fn run(&self, prompts: &[&str]) -> Result<(Tensor<2>, Vec<usize>), PromptError> {
        Ok(match &self.model {
            TextModel::Clip { tokenizer, tower } => {
                let tokens: Vec<Tokens> = checked(prompts, |p| tokenizer.tokenize(p), |t| &t.ids)?;
                let dropped = tokens.iter().map(|t| t.dropped).collect();
                let feature = tower.forward(&tokens, Padding::RealLength, &self.device);
                (feature, dropped)
            }
            TextModel::MiniLm { tokenizer, model } => {
                let tokens: Vec<WordPieceTokens> =
                    checked(prompts, |p| tokenizer.tokenize(p), |t| &t.ids)?;
                let dropped = tokens.iter().map(|t| t.dropped).collect();
                let feature = model.forward(&tokens, &self.device) * MINILM_FEATURE_SCALE;
                (feature, dropped)
            }
        })
    }

    /// Encodes one prompt; a prompt seen before is answered from the cache.
    pub fn encode(&self, prompt: &str) -> Result<EncodedPrompt, PromptError> {
        let hit = self.cache.lock().ok().and_then(|c| c.get(prompt).cloned());
        let (values, dropped) = match hit {
            Some(entry) => entry,
            None => {
                let (feature, dropped) = self.run(&[prompt])?;
                let values = feature
                    .into_data()
                    .try_into_vec_as::<f32>()
                    .unwrap_or_default();
                let entry = (values, dropped[0]);
                if let Ok(mut c) = self.cache.lock() {
                    c.insert(prompt.to_owned(), entry.clone());
                }
                entry
            }
        };
        let dim = values.len();
        let feature = Tensor::from_data(TensorData::new(values, [1, dim]), &self.device);
        Ok(EncodedPrompt {
            feature,
            dropped_tokens: dropped,
        })
    }

    /// Features `[prompts, dim]` of many prompts in one real-length batch, uncached.
    pub fn encode_batch(&self, prompts: &[&str]) -> Result<Tensor<2>, PromptError> {
        Ok(self.run(prompts)?.0)
    }

    /// The features of many prompts as host rows, one per prompt, encoded in batches of
    /// `batch` (each as [`Self::encode_batch`]).
    pub fn encode_rows(
        &self,
        prompts: &[&str],
        batch: usize,
    ) -> Result<Vec<Vec<f32>>, PromptError> {
        let mut rows = Vec::with_capacity(prompts.len());
        for chunk in prompts.chunks(batch.max(1)) {
            let features = self.encode_batch(chunk)?;
            let dim = features.dims()[1];
            let values = features
                .into_data()
                .try_into_vec_as::<f32>()
                .unwrap_or_default();
            rows.extend(values.chunks(dim.max(1)).map(<[f32]>::to_vec));
        }
        Ok(rows)
    }
}

/// Each prompt tokenized, or `Empty` for the first with nothing between its start and end
/// tokens.
fn checked<T>(
    prompts: &[&str],
    tokenize: impl Fn(&str) -> T,
    ids: impl Fn(&T) -> &Vec<u32>,
) -> Result<Vec<T>, PromptError> {
    prompts
        .iter()
        .map(|p| {
            let t = tokenize(p);
            not_empty(p, ids(&t)).map(|()| t)
        })
        .collect()
}

/// `Empty` when the ids hold nothing between the start and end tokens.
fn not_empty(prompt: &str, ids: &[u32]) -> Result<(), PromptError> {
    if ids.len() <= 2 {
        return Err(PromptError::Empty {
            prompt: prompt.to_owned(),
        });
    }
    Ok(())
}

/// The MiniLM feature's scale: √384, so that each of its 384 components has mean square 1
/// (the unit sentence embedding's are 1/384), the scale a freshly initialised linear layer
/// expects of its input.
pub const MINILM_FEATURE_SCALE: f64 = 19.595917942265423;

/// Text features by prompt, for training with a frozen tower: computed once per distinct
/// prompt, saved beside a dataset, and discarded when the tower's weights change.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FeatureCache {
    /// Fingerprint of the tower weights the features were computed with.
    pub fingerprint: String,
    /// Feature width.
    pub dim: usize,
    entries: BTreeMap<String, Vec<f32>>,
}

/// What [`FeatureCache::open`] found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CacheState {
    /// No file yet: an empty cache.
    New,
    /// A file made with the same weights: its entries are kept.
    Reused,
    /// A file made with other weights: its entries were dropped.
    Invalidated,
}

impl FeatureCache {
    /// The fingerprint of a tower's weights (hash of every parameter's bits and shape).
    pub fn fingerprint_of(tower: &ClipTextTower) -> String {
        format!("{:016x}", parameter_fingerprint(tower))
    }

    /// Opens the cache file at `path` for `tower`: reuses it if it was made with the same
    /// weights, starts empty otherwise.
    pub fn open(path: &Path, tower: &ClipTextTower) -> Result<(Self, CacheState), WeightError> {
        let fingerprint = Self::fingerprint_of(tower);
        let dim = tower.text_projection.val().dims()[1];
        let empty = Self {
            fingerprint: fingerprint.clone(),
            dim,
            entries: BTreeMap::new(),
        };
        if !path.exists() {
            return Ok((empty, CacheState::New));
        }
        let file = read_file(path)?;
        if file.metadata.get("fingerprint") != Some(&fingerprint) {
            return Ok((empty, CacheState::Invalidated));
        }
        let bad = |reason: String| WeightError::BadConfig {
            path: path.to_owned(),
            reason,
        };
        let prompts: Vec<String> = serde_json::from_str(
            file.metadata
                .get("prompts")
                .map(String::as_str)
                .unwrap_or("[]"),
        )
        .map_err(|e| bad(format!("bad `prompts` metadata: {e}")))?;
        let features = file
            .tensors
            .get("features")
            .ok_or_else(|| bad("no `features` tensor".into()))?;
        if features.shape != [prompts.len(), dim] {
            return Err(bad(format!(
                "features have shape {:?}, expected [{}, {dim}]",
                features.shape,
                prompts.len()
            )));
        }
        let entries = prompts
            .into_iter()
            .zip(features.data.chunks(dim.max(1)))
            .map(|(p, f)| (p, f.to_vec()))
            .collect();
        Ok((Self { entries, ..empty }, CacheState::Reused))
    }

    /// The cached feature of a prompt.
    pub fn get(&self, prompt: &str) -> Option<&[f32]> {
        self.entries.get(prompt).map(Vec::as_slice)
    }

    /// Number of cached prompts.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether nothing is cached.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Encodes the prompts not cached yet, in batches of `batch`; returns how many were new.
    pub fn fill<'a>(
        &mut self,
        prompts: impl IntoIterator<Item = &'a str>,
        encoder: &PromptEncoder,
        batch: usize,
    ) -> Result<usize, PromptError> {
        let mut missing: Vec<&str> = prompts
            .into_iter()
            .filter(|p| !self.entries.contains_key(*p))
            .collect();
        missing.sort_unstable();
        missing.dedup();
        let rows = encoder.encode_rows(&missing, batch)?;
        for (p, f) in missing.iter().zip(rows) {
            self.entries.insert((*p).to_owned(), f);
        }
        Ok(missing.len())
    }

    /// Writes the cache atomically.
    pub fn save(&self, path: &Path) -> Result<(), WeightError> {
        let prompts: Vec<&String> = self.entries.keys().collect();
        let data: Vec<f32> = self.entries.values().flatten().copied().collect();
        let mut tensors = BTreeMap::new();
        tensors.insert(
            "features".to_owned(),
            HostTensor::new(vec![prompts.len(), self.dim], data),
        );
        let mut meta = BTreeMap::new();
        meta.insert("fingerprint".to_owned(), self.fingerprint.clone());
        meta.insert(
            "prompts".to_owned(),
            serde_json::to_string(&prompts).unwrap_or_default(),
        );
        write_atomic(path, &to_bytes(&tensors, &meta))
    }
}
