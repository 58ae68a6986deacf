//! The element-wise mean of native weight files of one network (a "uniform model soup",
//! Wortsman et al. 2022): fine-tunes of one starting point, averaged in weight space, make one
//! file of the same size that loads like any of them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::safetensors_io::is_float_dtype;
use super::{
    CONFIG_KEY, HostTensor, TEXT_CONFIG_KEY, TensorFile, WeightError, check_finite,
    native_text_config, read_file, required_native_config,
};
use crate::LelanConfig;
use crate::text::ClipTextConfig;

/// `__metadata__` key of an averaged file: the files it is the mean of, one name per line.
pub const AVERAGED_FROM_KEY: &str = "averaged_from";

/// The element-wise mean of every tensor of `paths`, native files of one config (and one text
/// tower config, if they carry one), with the first file's metadata and
/// [`AVERAGED_FROM_KEY`] naming the inputs. Refuses an empty list, a file that is not native,
/// another config, a missing or extra tensor, another shape, a non-float tensor and a
/// non-finite value, each naming the file and the tensor. The mean is taken in f64.
pub fn average_native(paths: &[PathBuf]) -> Result<TensorFile, WeightError> {
    let Some(first_path) = paths.first() else {
        return Err(WeightError::BadConfig {
            path: PathBuf::new(),
            reason: "no weight files to average".into(),
        });
    };
    let (first, first_network) = read_native(first_path)?;
    let mut sums: BTreeMap<&String, Vec<f64>> = BTreeMap::new();
    for (key, t) in &first.tensors {
        check_values(first_path, key, t)?;
        sums.insert(key, t.data.iter().map(|&v| v as f64).collect());
    }
    for path in &paths[1..] {
        let (file, network) = read_native(path)?;
        if network != first_network {
            let key = if network.0 == first_network.0 {
                TEXT_CONFIG_KEY
            } else {
                CONFIG_KEY
            };
            return Err(WeightError::BadConfig {
                path: path.clone(),
                reason: format!(
                    "its `{key}` metadata differs from {}'s: only files of one network can be averaged",
                    first_path.display()
                ),
            });
        }
        let extra: Vec<String> = file
            .tensors
            .keys()
            .filter(|k| !first.tensors.contains_key(*k))
            .cloned()
            .collect();
        if !extra.is_empty() {
            return Err(WeightError::UnexpectedKeys {
                path: path.clone(),
                config: format!("{}", first_path.display()),
                keys: extra,
                hint: " (the files to average must hold the same tensors)".into(),
            });
        }
        for (key, sum) in sums.iter_mut() {
            let expected = &first.tensors[*key].shape;
            let t = file
                .tensors
                .get(*key)
                .ok_or_else(|| WeightError::MissingKey {
                    path: path.clone(),
                    key: (*key).clone(),
                    expected: expected.clone(),
                    hint: format!(" ({} has it)", first_path.display()),
                })?;
            if &t.shape != expected {
                return Err(WeightError::ShapeMismatch {
                    path: path.clone(),
                    key: (*key).clone(),
                    expected: expected.clone(),
                    found: t.shape.clone(),
                });
            }
            check_values(path, key, t)?;
            for (s, &v) in sum.iter_mut().zip(&t.data) {
                *s += v as f64;
            }
        }
    }
    let n = paths.len() as f64;
    let tensors = sums
        .into_iter()
        .map(|(key, sum)| {
            let shape = first.tensors[key].shape.clone();
            let mean = sum.into_iter().map(|s| (s / n) as f32).collect();
            (key.clone(), HostTensor::new(shape, mean))
        })
        .collect();
    let mut metadata = first.metadata.clone();
    let names: Vec<String> = paths.iter().map(|p| p.display().to_string()).collect();
    metadata.insert(AVERAGED_FROM_KEY.to_owned(), names.join("\n"));
    Ok(TensorFile { tensors, metadata })
}

/// A native file with its policy and text tower configs, parsed (not compared as text: a file
/// written before a config field existed lacks it, and its default is the same network).
fn read_native(
    path: &Path,
) -> Result<(TensorFile, (LelanConfig, Option<ClipTextConfig>)), WeightError> {
    let file = read_file(path)?;
    let policy = required_native_config(&file, path)?;
    let text = native_text_config(&file, path)?;
    Ok((file, (policy, text)))
}

/// Refuses a tensor that is not floating point (as [`super::apply`] would) or holds a
/// non-finite value.
fn check_values(path: &Path, key: &str, t: &HostTensor) -> Result<(), WeightError> {
    if !is_float_dtype(&t.stored_dtype) {
        return Err(WeightError::UnsupportedDtype {
            path: path.to_owned(),
            key: key.to_owned(),
            dtype: t.stored_dtype.clone(),
        });
    }
    check_finite(path, key, &t.data)
}
