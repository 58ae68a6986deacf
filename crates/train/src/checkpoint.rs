//! Checkpoints: model, optimiser state, step, sample generator and configs in one
//! safetensors file, written atomically, so a killed run resumes exactly where it stopped.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::tensor::{Bytes, Device};
use lelan_data::batch::SampleRng;
use lelan_model::LelanConfig;
use lelan_model::text::ClipTextConfig;
use lelan_model::weights::{
    HostTensor, TEXT_CONFIG_KEY, TensorFile, WeightError, assign_with_ids, native_config,
    native_tensors, parameter_ids, read_bytes, to_bytes_with_blobs, write_atomic,
};

use crate::trainer::{TrainModel, Trainer, TrainerConfig, optimizer};

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// The weight part failed.
    #[error(transparent)]
    Weights(#[from] WeightError),
    /// Metadata is missing or malformed.
    #[error("{path}: {reason}")]
    Bad {
        /// The checkpoint.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

const OPTIMIZER_KEY: &str = "__optimizer_burnpack";

impl Trainer {
    /// Writes the checkpoint atomically (a crash mid-write leaves the previous one intact).
    pub fn save(&self, path: &Path) -> Result<(), CheckpointError> {
        let bad = |reason: String| CheckpointError::Bad {
            path: path.to_owned(),
            reason,
        };
        let optimizer = self
            .optimizer
            .into_bytes()
            .map_err(|e| bad(format!("optimizer state: {e:?}")))?;
        let optimizer: Vec<u8> = optimizer.to_vec();
        let json = |v: &dyn erased::Json| v.json().map_err(|e| bad(e.to_string()));
        let mut meta = BTreeMap::new();
        meta.insert("step".to_owned(), self.step.to_string());
        meta.insert("rng".to_owned(), self.rng.0.to_string());
        meta.insert("trainer_config".to_owned(), json(&self.config)?);
        meta.insert("policy_config".to_owned(), json(&self.policy_config)?);
        meta.insert("text_config".to_owned(), json(&self.text_config)?);
        meta.insert("param_ids".to_owned(), json(&parameter_ids(&self.model))?);
        let bytes = to_bytes_with_blobs(
            &native_tensors(&self.model),
            &[(OPTIMIZER_KEY, &optimizer)],
            &meta,
        );
        write_atomic(path, &bytes)?;
        Ok(())
    }

    /// A new run (fresh optimiser and schedule, step 0, `config`'s seed for the draws) that
    /// starts from the weights at `path`: fine-tuning a pre-trained policy. `path` is a
    /// training checkpoint, or a native policy bundle with its text tower (such as the shipped
    /// `weights/tiny.safetensors`), whose own policy and text configs then replace the preset;
    /// with `frozen_text`, the bundle's tower gives way to that encoder
    /// ([`Trainer::with_frozen_text`]).
    pub fn fine_tune(
        path: &Path,
        config: TrainerConfig,
        device: Device,
    ) -> Result<Self, CheckpointError> {
        let (bytes, file) = read_checkpoint(path)?;
        if let Some(policy_config) = native_config(&file, path)? {
            let policy_config = at_input_side(policy_config, config.image_px, path)?;
            return Self::from_bundle(&file, policy_config, path, config, device);
        }
        let mut t = Self::resume_read(&bytes, &file, path, device)?;
        t.policy_config = at_input_side(t.policy_config.clone(), config.image_px, path)?;
        t.optimizer = crate::trainer::optimizer(&config);
        t.rng = SampleRng(config.seed ^ 0x5eed);
        t.config = config;
        t.step = 0;
        t.with_growth()
            .map_err(|reason| CheckpointError::Bad {
                path: path.to_owned(),
                reason,
            })?
            .with_history()
            .with_grounding_head()
            .with_path_modes()
            .with_frozen_text()
            .map_err(Into::into)
    }

    /// A fresh run whose policy and text tower are those of the native bundle `file`.
    fn from_bundle(
        file: &TensorFile,
        policy_config: LelanConfig,
        path: &Path,
        config: TrainerConfig,
        device: Device,
    ) -> Result<Self, CheckpointError> {
        let bad = |reason: String| CheckpointError::Bad {
            path: path.to_owned(),
            reason,
        };
        let without_head = TrainerConfig {
            grounding_weight: 0.0,
            grounding_fused: false,
            path_modes: 1,
            ..config.clone()
        };
        if config.frozen_text.is_some() && !file.metadata.contains_key(TEXT_CONFIG_KEY) {
            // A policy trained on a frozen encoder: its own tensors, the encoder from the run.
            let mut trainer = Trainer::new_frozen_text(without_head, policy_config, device)?;
            trainer.config = config;
            let values = stored_values(&trainer.model, file, path, |k| {
                k.strip_prefix("policy.").unwrap_or(k)
            })?;
            trainer.model = assign_with_ids(trainer.model, values, None, &trainer.device);
            return Ok(trainer
                .with_growth()
                .map_err(bad)?
                .with_history()
                .with_grounding_head()
                .with_path_modes());
        }
        let text_config: ClipTextConfig = file
            .metadata
            .get(TEXT_CONFIG_KEY)
            .ok_or_else(|| {
                bad(format!(
                    "a policy bundle without `{TEXT_CONFIG_KEY}` metadata (no text tower to train)"
                ))
            })
            .and_then(|j| {
                serde_json::from_str(j).map_err(|e| bad(format!("`{TEXT_CONFIG_KEY}`: {e}")))
            })?;
        // The head the run may add comes after the bundle's own weights are in.
        let mut trainer = Trainer::new(without_head, policy_config, text_config, device);
        trainer.config = config;
        // The trainer names the policy's tensors `policy.…`; a bundle names them bare.
        fn stored_key(k: &str) -> &str {
            k.strip_prefix("policy.").unwrap_or(k)
        }
        let values = stored_values(&trainer.model, file, path, stored_key)?;
        // Tensors the config builds nothing for (a module of another version, a head its
        // config does not name) would be dropped without a word: refuse them.
        let used: std::collections::BTreeSet<&str> = values.keys().map(|k| stored_key(k)).collect();
        let unused: Vec<&str> = file
            .tensors
            .keys()
            .map(String::as_str)
            .filter(|k| !used.contains(k))
            .collect();
        if let Some(first) = unused.first() {
            return Err(bad(format!(
                "{} tensors that its config ({}) builds nothing for, `{first}` the first",
                unused.len(),
                trainer.policy_config.name
            )));
        }
        trainer.model = assign_with_ids(trainer.model, values, None, &trainer.device);
        Ok(trainer
            .with_growth()
            .map_err(bad)?
            .with_history()
            .with_grounding_head()
            .with_path_modes()
            .with_frozen_text()?)
    }

    /// Resumes a run from a checkpoint on `device` (an autodiff device).
    pub fn resume(path: &Path, device: Device) -> Result<Self, CheckpointError> {
        let (bytes, file) = read_checkpoint(path)?;
        Self::resume_read(&bytes, &file, path, device)
    }

    /// [`Trainer::resume`] from the checkpoint at `path`, already read into `bytes` and `file`.
    fn resume_read(
        bytes: &[u8],
        file: &TensorFile,
        path: &Path,
        device: Device,
    ) -> Result<Self, CheckpointError> {
        let bad = |reason: String| CheckpointError::Bad {
            path: path.to_owned(),
            reason,
        };
        let meta = |k: &str| {
            file.metadata
                .get(k)
                .ok_or_else(|| bad(format!("no `{k}` metadata")))
        };
        let parse = |k: &str| -> Result<serde_json::Value, CheckpointError> {
            serde_json::from_str(meta(k)?).map_err(|e| bad(format!("`{k}`: {e}")))
        };
        let config: TrainerConfig =
            serde_json::from_value(parse("trainer_config")?).map_err(|e| bad(e.to_string()))?;
        let policy_config =
            serde_json::from_value(parse("policy_config")?).map_err(|e| bad(e.to_string()))?;
        let text_config =
            serde_json::from_value(parse("text_config")?).map_err(|e| bad(e.to_string()))?;
        let ids: BTreeMap<String, u64> =
            serde_json::from_value(parse("param_ids")?).map_err(|e| bad(e.to_string()))?;
        let step: usize = meta("step")?
            .parse()
            .map_err(|e| bad(format!("`step`: {e}")))?;
        let rng: u64 = meta("rng")?
            .parse()
            .map_err(|e| bad(format!("`rng`: {e}")))?;
        let mut trainer = if config.frozen_text.is_some() {
            Trainer::new_frozen_text(config, policy_config, device)?
        } else {
            Trainer::new(config, policy_config, text_config, device)
        };
        let values = stored_values(&trainer.model, file, path, |k| k)?;
        let model: TrainModel = assign_with_ids(trainer.model, values, Some(&ids), &trainer.device);
        trainer.model = model;
        // The optimiser state: the raw U8 tensor (read_bytes turned it into f32 values 0–255).
        let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| bad(e.to_string()))?;
        let raw = st
            .tensor(OPTIMIZER_KEY)
            .map_err(|e| bad(format!("optimizer state: {e}")))?;
        trainer.optimizer = optimizer(&trainer.config)
            .from_bytes(Bytes::from_bytes_vec(raw.data().to_vec()))
            .map_err(|e| bad(format!("optimizer state: {e:?}")))?;
        trainer.step = step;
        trainer.rng = SampleRng(rng);
        Ok(trainer)
    }
}

/// The bytes of the file at `path` and its tensors and metadata.
fn read_checkpoint(path: &Path) -> Result<(Vec<u8>, TensorFile), CheckpointError> {
    let bytes = std::fs::read(path).map_err(|e| WeightError::Io {
        path: path.to_owned(),
        error: e,
    })?;
    let file = read_bytes(&bytes, path)?;
    Ok((bytes, file))
}

/// The tensor `file` stores for every parameter of `model` (native path → `stored_key(path)`),
/// each checked against the parameter's shape.
fn stored_values(
    model: &TrainModel,
    file: &TensorFile,
    path: &Path,
    stored_key: fn(&str) -> &str,
) -> Result<BTreeMap<String, HostTensor>, CheckpointError> {
    let bad = |reason: String| CheckpointError::Bad {
        path: path.to_owned(),
        reason,
    };
    let mut values = BTreeMap::new();
    for (key, t) in native_tensors(model) {
        let name = stored_key(&key);
        let stored = file
            .tensors
            .get(name)
            .ok_or_else(|| bad(format!("missing tensor `{name}`")))?;
        if stored.shape != t.shape {
            return Err(bad(format!(
                "tensor `{name}` has shape {:?}, the model {:?}",
                stored.shape, t.shape
            )));
        }
        values.insert(key, stored.clone());
    }
    Ok(values)
}

mod erased {
    /// Object-safe serde_json serialisation for the metadata writer.
    pub trait Json {
        fn json(&self) -> Result<String, serde_json::Error>;
    }
    impl<T: serde::Serialize> Json for T {
        fn json(&self) -> Result<String, serde_json::Error> {
            serde_json::to_string(self)
        }
    }
}

/// `config` taking `image_px`-pixel images (unchanged for `None`): a fine-tune at another input
/// side keeps every weight, so the FiLM network must map both sides to maps of one size (96,
/// 112 and 128 pixels all end at 1×1 in `tiny()`); otherwise the error names both.
fn at_input_side(
    config: LelanConfig,
    image_px: Option<usize>,
    path: &Path,
) -> Result<LelanConfig, CheckpointError> {
    let Some(px) = image_px.filter(|&px| px != config.image_size_px) else {
        return Ok(config);
    };
    let side = |s: usize| config.film.output_side(s);
    let bad = |reason: String| CheckpointError::Bad {
        path: path.to_owned(),
        reason,
    };
    let (from, to) = (
        side(config.image_size_px).map_err(bad)?,
        side(px).map_err(bad)?,
    );
    if from != to {
        return Err(bad(format!(
            "its FiLM network maps its {0}×{0} images to a {1}×{1} map and `image_px` = {2} to \
             {3}×{3}: its weights fit only sides that end at {1}×{1}",
            config.image_size_px, from, px, to
        )));
    }
    Ok(LelanConfig {
        image_size_px: px,
        ..config
    })
}
