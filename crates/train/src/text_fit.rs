//! Starting a frozen text encoder where a bundle's trainable tower left off: the FiLM
//! generator is set so that the new features, through a least-squares linear map onto the old
//! tower's features, give what the old tower gave. The fine-tune then starts from the bundle's
//! behaviour (up to what the map cannot carry) instead of from one FiLM setting for every
//! prompt.

use std::path::Path;

use burn::module::Param;
use burn::tensor::{Tensor, TensorData};
use lelan_data::batch::{SampleRng, Sampler, SamplerConfig};
use lelan_model::text::{ClipTokenizer, Padding, PromptEncoder};
use lelan_model::weights::{is_pth, native_text, read_file};

use crate::Trainer;

/// How well the map carried the old features.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TextFit {
    /// Distinct prompts the map was fitted on.
    pub fit_prompts: usize,
    /// Distinct prompts held out of the fit (every fifth).
    pub held_out_prompts: usize,
    /// Share of the old features' variance the map explains on the fit prompts.
    pub r2_fit: f64,
    /// The same on the held-out prompts.
    pub r2_held_out: f64,
}

/// The distinct prompts of `draws` samples drawn from `sampler` with a generator seeded by
/// `seed`: the prompts a run's batches ask, in their proportions (relational ones included).
pub fn drawn_prompts(sampler: &Sampler<'_>, draws: usize, seed: u64) -> Vec<String> {
    let mut rng = SampleRng(seed);
    let mut prompts: Vec<String> = (0..draws)
        .filter_map(|_| sampler.draw(&mut rng).ok().map(|d| d.prompt))
        .collect();
    prompts.sort_unstable();
    prompts.dedup();
    prompts
}

/// A prompt and the feature J_text pulls the trained tower's feature of it to.
pub type TextTarget = (String, Vec<f32>);

/// J_text's (prompt, target) pairs (`text_anchor_weight`), relational and stored in turn: up
/// to `pairs` relational prompts `train` draws ([`Sampler::relational_pairs`]), each with
/// `encoder`'s feature of the same template around the target's noun alone, and as many stored
/// prompts (drawn without relations or paraphrases, spread over the distinct ones) with their
/// own features there. Drawn with generators seeded from `seed`, so a resumed run gets the
/// same pairs. Errs when no object is singled out by a relation, or no prompt is stored.
pub fn text_anchor_targets(
    encoder: &PromptEncoder,
    train: &Sampler<'_>,
    pairs: usize,
    seed: u64,
) -> Result<Vec<TextTarget>, Box<dyn std::error::Error + Send + Sync>> {
    let relational = train.relational_pairs(pairs, &mut SampleRng(seed ^ 0x7e37));
    if relational.is_empty() {
        return Err(
            "no training object is singled out by a relation (no two objects of a kind in a frame)"
                .into(),
        );
    }
    let stored = Sampler::new(
        train.frames().to_vec(),
        SamplerConfig {
            relation_probability: 0.0,
            paraphrase_probability: 0.0,
            ..train.config.clone()
        },
    );
    let distinct = drawn_prompts(&stored, 4 * relational.len(), seed ^ 0x7e38);
    if distinct.is_empty() {
        return Err("no stored prompts to keep".into());
    }
    // `drawn_prompts` sorts them: spread the choice over the whole list, so that every
    // template and noun keeps its share.
    let n = relational.len();
    let kept: Vec<&str> = (0..n)
        .map(|k| distinct[(k * distinct.len() / n) % distinct.len()].as_str())
        .collect();
    let nouns: Vec<&str> = relational.iter().map(|(_, noun)| noun.as_str()).collect();
    let (noun_features, kept_features) = (
        encoder.encode_rows(&nouns, 256)?,
        encoder.encode_rows(&kept, 256)?,
    );
    Ok(relational
        .into_iter()
        .zip(noun_features)
        .zip(kept.into_iter().zip(kept_features))
        .flat_map(|(((relational, _), target), (k, own))| {
            [(relational, target), (k.to_string(), own)]
        })
        .collect())
}

/// Least squares with an intercept and a small ridge: `A`, `c` minimising
/// ‖X·A + 1·c − Y‖² + λ‖A‖², λ = 1e-4 · trace(XᵀX)/columns on the centred data.
/// `x` is `[n, p]`, `y` `[n, q]`, row-major; returns `A` `[p, q]` and `c` `[q]`.
pub fn ridge_fit(x: &[f64], y: &[f64], n: usize, p: usize, q: usize) -> (Vec<f64>, Vec<f64>) {
    let mean = |v: &[f64], w: usize| -> Vec<f64> {
        let mut m = vec![0.0; w];
        for row in v.chunks(w) {
            for (a, b) in m.iter_mut().zip(row) {
                *a += b / n as f64;
            }
        }
        m
    };
    let (mx, my) = (mean(x, p), mean(y, q));
    let mut xtx = vec![0.0; p * p];
    let mut xty = vec![0.0; p * q];
    for r in 0..n {
        let xr: Vec<f64> = (0..p).map(|i| x[r * p + i] - mx[i]).collect();
        let yr: Vec<f64> = (0..q).map(|j| y[r * q + j] - my[j]).collect();
        for i in 0..p {
            for k in 0..p {
                xtx[i * p + k] += xr[i] * xr[k];
            }
            for j in 0..q {
                xty[i * q + j] += xr[i] * yr[j];
            }
        }
    }
    let trace: f64 = (0..p).map(|i| xtx[i * p + i]).sum();
    let lambda = 1e-4 * trace / p as f64 + 1e-12;
    for i in 0..p {
        xtx[i * p + i] += lambda;
    }
    // Cholesky XᵀX + λI = L·Lᵀ, then two triangular solves per column of Y.
    let mut l = vec![0.0; p * p];
    for i in 0..p {
        for k in 0..=i {
            let s: f64 = xtx[i * p + k] - (0..k).map(|m| l[i * p + m] * l[k * p + m]).sum::<f64>();
            l[i * p + k] = if i == k {
                s.max(1e-300).sqrt()
            } else {
                s / l[k * p + k]
            };
        }
    }
    let mut a = vec![0.0; p * q];
    for j in 0..q {
        let mut z = vec![0.0; p];
        for i in 0..p {
            let s: f64 = xty[i * q + j] - (0..i).map(|m| l[i * p + m] * z[m]).sum::<f64>();
            z[i] = s / l[i * p + i];
        }
        for i in (0..p).rev() {
            let s: f64 = z[i] - (i + 1..p).map(|m| l[m * p + i] * a[m * q + j]).sum::<f64>();
            a[i * q + j] = s / l[i * p + i];
        }
    }
    let c = (0..q)
        .map(|j| my[j] - (0..p).map(|i| mx[i] * a[i * q + j]).sum::<f64>())
        .collect();
    (a, c)
}

/// 1 − residual / total sum of squares of `y` `[n, q]` predicted by `x·A + c`.
fn r_squared(x: &[f64], y: &[f64], a: &[f64], c: &[f64], p: usize, q: usize) -> f64 {
    let n = y.len() / q;
    let mut my = vec![0.0; q];
    for row in y.chunks(q) {
        for (m, v) in my.iter_mut().zip(row) {
            *m += v / n as f64;
        }
    }
    let (mut residual, mut total) = (0.0, 0.0);
    for r in 0..n {
        for j in 0..q {
            let predicted = c[j] + (0..p).map(|i| x[r * p + i] * a[i * q + j]).sum::<f64>();
            residual += (y[r * q + j] - predicted).powi(2);
            total += (y[r * q + j] - my[j]).powi(2);
        }
    }
    1.0 - residual / total.max(f64::MIN_POSITIVE)
}

fn host(t: Tensor<2>) -> Result<Vec<f64>, String> {
    t.into_data()
        .try_into_vec_as::<f64>()
        .map_err(|e| format!("{e:?}"))
}

impl Trainer {
    /// Sets the FiLM generator of a run with a frozen text encoder so that the encoder's
    /// features give, through the least-squares map [`ridge_fit`] fitted on `prompts` (all but
    /// every fifth), the FiLM parameters the trainable text tower of `source` (the policy
    /// bundle or training checkpoint the run was fine-tuned from) gave: weight `A·W`, bias
    /// `b + c·W` for its generator `W`, `b`. Returns how much of the old features' variance
    /// the map explains, or `None` when `source` has no trainable tower (a `.pth`, or a run on
    /// a frozen encoder itself): nothing to fit to.
    pub fn fit_text_map(
        &mut self,
        source: &Path,
        prompts: &[String],
    ) -> Result<Option<TextFit>, String> {
        if is_pth(source) {
            return Ok(None);
        }
        let file = read_file(source).map_err(|e| e.to_string())?;
        // A checkpoint names the policy's tensors `policy.…`, a bundle bare; both name the
        // tower's `text.…`, which a run on a frozen encoder does not have.
        let stored = |name: &str| {
            file.tensors
                .get(name)
                .or_else(|| file.tensors.get(&format!("policy.{name}")))
        };
        if !file.tensors.contains_key("text.token_embedding.weight") {
            return Ok(None);
        }
        let host_device = self.device.clone();
        let (_, tower) = native_text(&file, source, &host_device)
            .map_err(|e| e.to_string())?
            .ok_or_else(|| format!("{}: text tensors without a text config", source.display()))?;
        let missing = |name: &str| format!("{}: no `{name}`", source.display());
        let weight =
            stored("film.generator.weight").ok_or_else(|| missing("film.generator.weight"))?;
        let bias = stored("film.generator.bias").ok_or_else(|| missing("film.generator.bias"))?;
        let (q, g) = (weight.shape[0], weight.shape[1]);
        let p = self.policy_config.text_dim;
        if self.frozen.is_none() || self.model.policy.film.generator.weight.val().dims() != [p, g] {
            return Err("the run has no frozen text encoder of the policy's width".into());
        }
        let tokenizer = ClipTokenizer::openai();
        let (mut x_fit, mut y_fit, mut x_out, mut y_out) = (vec![], vec![], vec![], vec![]);
        for (i, chunk) in prompts.chunks(256).enumerate() {
            let tokens: Vec<_> = chunk.iter().map(|s| tokenizer.tokenize(s)).collect();
            let old = host(
                tower
                    .forward(&tokens, Padding::RealLength, &host_device)
                    .detach(),
            )?;
            let new = host(self.text_features(chunk).map_err(|e| e.to_string())?)?;
            for (r, _) in chunk.iter().enumerate() {
                let held_out = (i * 256 + r) % 5 == 4;
                let (x, y) = if held_out {
                    (&mut x_out, &mut y_out)
                } else {
                    (&mut x_fit, &mut y_fit)
                };
                x.extend_from_slice(&new[r * p..(r + 1) * p]);
                y.extend_from_slice(&old[r * q..(r + 1) * q]);
            }
        }
        let n = y_fit.len() / q;
        if n < 2 {
            return Err(format!("{n} prompts to fit a text map on"));
        }
        let (a, c) = ridge_fit(&x_fit, &y_fit, n, p, q);
        let fit = TextFit {
            fit_prompts: n,
            held_out_prompts: y_out.len() / q,
            r2_fit: r_squared(&x_fit, &y_fit, &a, &c, p, q),
            r2_held_out: if y_out.is_empty() {
                f64::NAN
            } else {
                r_squared(&x_out, &y_out, &a, &c, p, q)
            },
        };
        // W' = A·W [p, g]; b' = b + c·W.
        let w: Vec<f64> = weight.data.iter().map(|&v| v as f64).collect();
        let mut new_w = vec![0f32; p * g];
        for i in 0..p {
            for k in 0..g {
                new_w[i * g + k] = (0..q).map(|j| a[i * q + j] * w[j * g + k]).sum::<f64>() as f32;
            }
        }
        let new_b: Vec<f32> = (0..g)
            .map(|k| bias.data[k] + (0..q).map(|j| c[j] * w[j * g + k]).sum::<f64>() as f32)
            .collect();
        let generator = &mut self.model.policy.film.generator;
        generator.weight = Param::from_tensor(Tensor::from_data(
            TensorData::new(new_w, [p, g]),
            &self.device,
        ));
        generator.bias = Some(Param::from_tensor(Tensor::from_data(
            TensorData::new(new_b, [g]),
            &self.device,
        )));
        Ok(Some(fit))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_anchor_targets_are_the_encoders_features_of_the_noun_and_of_the_stored_prompt() {
        use lelan_data::format::official::{Frame, OfficialObject};
        use lelan_model::text::ClipTextConfig;
        let object = |x: f64, z: f64, d: &str| OfficialObject {
            bbox: [10.0, 60.0, 50.0, 100.0],
            obj_detect: true,
            pose_median: [x, 0.3, z],
            prompt: vec![
                Some(format!("go to the {d}")),
                Some(format!("approach the {d}")),
            ],
            teacher: None,
            obstacles_m: Vec::new(),
            description: Some(d.into()),
        };
        let frames = [Frame {
            sequence: "a".into(),
            index: 0,
            image: std::path::PathBuf::new(),
            objects: vec![
                object(-0.5, 2.0, "red chair"),
                object(0.6, 3.5, "blue chair"),
                object(-0.9, 2.2, "white lamp"),
            ],
        }];
        let sampler = Sampler::new(frames.iter().collect(), SamplerConfig::default());
        let device = burn::tensor::Device::flex();
        device.seed(4);
        let encoder = PromptEncoder::new(
            ClipTokenizer::openai(),
            ClipTextConfig::tiny().init(&device),
            device,
        );
        let feature = |p: &str| -> Vec<f32> {
            encoder
                .encode(p)
                .expect("encodes")
                .feature
                .into_data()
                .try_to_vec::<f32>()
                .expect("f32")
        };
        let targets = text_anchor_targets(&encoder, &sampler, 6, 9).expect("targets");
        assert_eq!(targets.len(), 12, "6 relational, 6 stored, in turn");
        let stored: Vec<String> = frames[0]
            .objects
            .iter()
            .flat_map(|o| o.prompt.iter().flatten().cloned())
            .collect();
        for (k, (prompt, target)) in targets.iter().enumerate() {
            if k % 2 == 0 {
                // "go to the chair on the left" → the feature of "go to the chair".
                let noun = crate::text_fit::tests::noun_prompt(prompt);
                assert!(
                    prompt.contains("chair") && noun != *prompt && noun.contains("the chair"),
                    "{prompt:?} → {noun:?}"
                );
                let want = feature(&noun);
                assert!(
                    target
                        .iter()
                        .zip(&want)
                        .all(|(a, b)| (a - b).abs() <= 1e-5 * b.abs().max(1.0)),
                    "{prompt:?}"
                );
            } else {
                assert!(stored.contains(prompt), "{prompt:?} is not a stored prompt");
                let want = feature(prompt);
                assert!(
                    target
                        .iter()
                        .zip(&want)
                        .all(|(a, b)| (a - b).abs() <= 1e-5 * b.abs().max(1.0))
                );
            }
        }
        // Nothing has a peer: an error, not an empty objective.
        let alone = [Frame {
            objects: vec![object(0.0, 2.0, "red chair")],
            ..frames[0].clone()
        }];
        let sampler = Sampler::new(alone.iter().collect(), SamplerConfig::default());
        assert!(text_anchor_targets(&encoder, &sampler, 6, 9).is_err());
    }

    /// The relational prompt's template around "chair" alone.
    fn noun_prompt(relational: &str) -> String {
        let t = lelan_data::label::instruct::TEMPLATES
            .iter()
            .find(|t| {
                let (before, after) = t.split_once("{}").expect("slot");
                relational.starts_with(before) && relational.ends_with(after)
            })
            .expect("a template");
        t.replacen("{}", "chair", 1)
    }

    #[test]
    fn the_ridge_fit_recovers_an_exact_linear_map_and_its_intercept() {
        // y = x·A + c exactly, x of full column rank: the fit gives A and c back (the ridge
        // is 1e-4 of the mean variance, so to about 1e-3).
        let (n, p, q) = (40, 3, 2);
        let x: Vec<f64> = (0..n * p)
            .map(|i| ((i * 7919 % 97) as f64 / 97.0) - 0.5)
            .collect();
        let a = [1.5, -2.0, 0.25, 0.5, -1.0, 3.0];
        let c = [0.7, -0.3];
        let xs = &x;
        let y: Vec<f64> = (0..n)
            .flat_map(|r| {
                (0..q)
                    .map(move |j| c[j] + (0..p).map(|i| xs[r * p + i] * a[i * q + j]).sum::<f64>())
            })
            .collect();
        let (fa, fc) = ridge_fit(&x, &y, n, p, q);
        for (f, e) in fa.iter().zip(a) {
            assert!((f - e).abs() < 2e-3, "A: {f} against {e}");
        }
        for (f, e) in fc.iter().zip(c) {
            assert!((f - e).abs() < 2e-3, "c: {f} against {e}");
        }
        assert!(r_squared(&x, &y, &fa, &fc, p, q) > 1.0 - 1e-6);
    }
}
