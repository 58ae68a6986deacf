//! `lelan train --config FILE`: train on official-layout datasets with progress lines, a
//! metrics CSV, a loss-curve PNG and checkpoints that `--resume` continues exactly.

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use lelan_data::batch::{Sampler, SamplerConfig};
use lelan_data::format::official::{Frame, scan};
use lelan_data::format::official_split::{OfficialDataset, Split, split_frames};
use lelan_model::LelanConfig;
use lelan_model::text::ClipTextConfig;
use lelan_train::{GroundingConfig, Trainer, TrainerConfig};

/// Arguments of `lelan train`.
#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// TOML run file (see `RunFile`; every field has a default but the datasets).
    #[arg(long)]
    pub config: PathBuf,
    /// Continue from `<out_dir>/checkpoint.safetensors`.
    #[arg(long)]
    pub resume: bool,
    /// Train data-parallel on this many devices with burn's own multi-device `Learner`
    /// (one worker per device, gradients summed on the first, AdamW there; a constant
    /// learning rate; no `--resume`, no frozen CLIP). 1 = our single-device trainer.
    #[arg(long, default_value_t = 1)]
    pub devices: usize,
    /// Backend of the devices for `--devices` (flex: N CPU workers; wgpu: discrete GPUs 0..N).
    #[arg(long, default_value = "flex")]
    pub backend: String,
}

/// One dataset: ours (`kind = "ours"`) or the official layout (the official kind).
#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetEntry {
    /// `ours`, or which official split rules apply: go_stanford4, sacson, go_stanford2,
    /// humanw, youtube.
    pub kind: String,
    /// Its folder.
    pub path: PathBuf,
    /// Share of the samples drawn from this dataset, relative to the others' (default: all
    /// datasets weighted by their frame counts, i.e. uniform over frames as the official
    /// loader draws).
    pub weight: Option<f64>,
    /// Our format: the fraction of sequences (the last, sorted by name) held out (0.1).
    #[serde(default = "default_held_out")]
    pub held_out: f64,
}

fn default_held_out() -> f64 {
    0.1
}

fn default_out() -> PathBuf {
    PathBuf::from("runs/lelan")
}
fn default_every() -> usize {
    100
}
fn default_val_batches() -> usize {
    4
}
fn default_grounding_frames() -> usize {
    64
}

/// The run file.
#[derive(Debug, serde::Deserialize)]
pub struct RunFile {
    /// Trainer settings (preset, batch_size, learning_rate, weight_decay, warmup_steps,
    /// total_steps, seed); defaults as `TrainerConfig::default()`.
    #[serde(default)]
    pub trainer: TrainerConfig,
    /// Datasets, concatenated and sampled uniformly over frames as the official loader does.
    pub dataset: Vec<DatasetEntry>,
    /// Where checkpoints, metrics.csv and loss.png go (default runs/lelan).
    #[serde(default = "default_out")]
    pub out_dir: PathBuf,
    /// Steps between checkpoints and validations (default 100).
    #[serde(default = "default_every")]
    pub every: usize,
    /// Validation batches per validation (default 4).
    #[serde(default = "default_val_batches")]
    pub validation_batches: usize,
    /// Held-out frames of the grounding metric at each validation (default 64; 0 = off):
    /// frames with two or more objects the prompt tells apart, each object asked for by its
    /// first prompt; the share of prompts whose end point lies nearest the named object,
    /// beside the most a prompt-blind policy reaches (`lelan_train::GroundingStats`).
    #[serde(default = "default_grounding_frames")]
    pub grounding_frames: usize,
    /// Start from the weights of this checkpoint or native policy bundle (fine-tuning, e.g.
    /// with `collision_weight = 10`); the optimiser and schedule start afresh. A bundle brings
    /// its own policy and text configs.
    pub init_from: Option<PathBuf>,
    /// Objects farther than this are not drawn as targets, metres (default 10, the official
    /// loader's limit; the 24 commands reach about 4 m).
    #[serde(default = "default_max_target_distance_m")]
    pub max_target_distance_m: f64,
}

fn default_max_target_distance_m() -> f64 {
    SamplerConfig::default().max_distance_m
}

/// Frames of one dataset in one split.
fn dataset_frames(d: &DatasetEntry, split: Split) -> anyhow::Result<Vec<Frame>> {
    if d.kind == "ours" {
        let report = lelan_data::format::ours::read_dataset(&d.path, false, false)
            .with_context(|| format!("reading {}", d.path.display()))?;
        if !report.bad_lines.is_empty() {
            eprintln!(
                "warning: {}: {} unreadable label lines skipped (first: {})",
                d.path.display(),
                report.bad_lines.len(),
                report.bad_lines[0]
            );
        }
        let mut sequences: Vec<&str> = report.frames.iter().map(|f| f.sequence.as_str()).collect();
        sequences.sort_unstable();
        sequences.dedup();
        let held = ((sequences.len() as f64 * d.held_out).round() as usize)
            .min(sequences.len().saturating_sub(1));
        let test: std::collections::HashSet<&str> = sequences[sequences.len() - held..]
            .iter()
            .copied()
            .collect();
        let keep = |f: &&Frame| test.contains(f.sequence.as_str()) == (split == Split::Test);
        return Ok(report.frames.iter().filter(keep).cloned().collect());
    }
    let kind = OfficialDataset::from_key(&d.kind).with_context(|| {
        format!(
            "unknown dataset kind `{}` (ours, go_stanford4, sacson, go_stanford2, humanw, youtube)",
            d.kind
        )
    })?;
    let report = scan(&d.path, false).with_context(|| format!("scanning {}", d.path.display()))?;
    if !report.corrupt.is_empty() {
        eprintln!(
            "warning: {}: {} corrupt pickles skipped (first: {})",
            d.path.display(),
            report.corrupt.len(),
            report.corrupt[0]
        );
    }
    Ok(split_frames(kind, &d.path, &report.frames, split)
        .into_iter()
        .cloned()
        .collect())
}

/// All datasets' frames in `split` with per-frame sampling weights (`None` when every dataset
/// keeps the default: uniform over frames).
fn load_frames(run: &RunFile, split: Split) -> anyhow::Result<(Vec<Frame>, Option<Vec<f64>>)> {
    let (mut frames, mut weights) = (Vec::new(), Vec::new());
    for d in &run.dataset {
        let part = dataset_frames(d, split)?;
        let w = d.weight.unwrap_or(part.len() as f64);
        anyhow::ensure!(
            w.is_finite() && w >= 0.0,
            "{}: weight {w} must be ≥ 0",
            d.path.display()
        );
        let per_frame = if part.is_empty() {
            0.0
        } else {
            w / part.len() as f64
        };
        weights.extend(std::iter::repeat_n(per_frame, part.len()));
        frames.extend(part);
    }
    let mixed = run.dataset.iter().any(|d| d.weight.is_some());
    Ok((frames, mixed.then_some(weights)))
}

/// Draws the loss curves (train J_pose per step in blue, validation J_pose in red).
fn plot(
    path: &std::path::Path,
    train: &[(usize, f64)],
    val: &[(usize, f64)],
) -> anyhow::Result<()> {
    let (w, h) = (640u32, 360u32);
    let mut img = image::RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    let all: Vec<f64> = train
        .iter()
        .chain(val)
        .map(|p| p.1)
        .filter(|v| v.is_finite())
        .collect();
    let max_step = train
        .iter()
        .chain(val)
        .map(|p| p.0)
        .max()
        .unwrap_or(1)
        .max(1) as f64;
    let top = all.iter().cloned().fold(f64::MIN, f64::max).max(1e-9);
    let (x0, y0, x1, y1) = (44.0, 14.0, w as f64 - 10.0, h as f64 - 30.0);
    for x in x0 as u32..x1 as u32 {
        img.put_pixel(x, y1 as u32, image::Rgb([0, 0, 0]));
    }
    for y in y0 as u32..=y1 as u32 {
        img.put_pixel(x0 as u32, y, image::Rgb([0, 0, 0]));
    }
    let to_px = |s: usize, v: f64| {
        (
            x0 + (x1 - x0) * s as f64 / max_step,
            y1 - (y1 - y0) * (v / top).clamp(0.0, 1.0),
        )
    };
    for (series, colour) in [(train, [40, 90, 220]), (val, [220, 40, 40])] {
        for pair in series.windows(2) {
            let (a, b) = (to_px(pair[0].0, pair[0].1), to_px(pair[1].0, pair[1].1));
            lelan_sim::draw::line(
                &mut img,
                (a.0 as f32, a.1 as f32),
                (b.0 as f32, b.1 as f32),
                colour,
                1.0,
            );
        }
    }
    use lelan_sim::draw::{text, text_width};
    let ink = [40, 40, 40];
    text(
        &mut img,
        44,
        2,
        "J_pose per step: training (blue), validation (red)",
        ink,
        1,
    );
    text(&mut img, 4, y0 as i64, &format!("{top:.3}"), ink, 1);
    text(&mut img, 4, y1 as i64 - 7, "0", ink, 1);
    text(&mut img, x0 as i64, y1 as i64 + 6, "0", ink, 1);
    let last = format!("{max_step:.0}");
    text(
        &mut img,
        x1 as i64 - text_width(&last, 1) as i64,
        y1 as i64 + 6,
        &last,
        ink,
        1,
    );
    text(
        &mut img,
        ((x0 + x1) / 2.0) as i64 - 12,
        y1 as i64 + 16,
        "step",
        ink,
        1,
    );
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// Runs the command.
pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(&args.config)
        .with_context(|| format!("reading {}", args.config.display()))?;
    let run: RunFile =
        toml::from_str(&text).with_context(|| format!("parsing {}", args.config.display()))?;
    anyhow::ensure!(
        !run.dataset.is_empty(),
        "{}: no [[dataset]] given",
        args.config.display()
    );
    let policy_config = LelanConfig::preset(&run.trainer.preset)
        .with_context(|| format!("unknown preset `{}`", run.trainer.preset))?;
    let policy_config = LelanConfig {
        image_size_px: run.trainer.image_px.unwrap_or(policy_config.image_size_px),
        ..policy_config
    };
    anyhow::ensure!(
        run.max_target_distance_m.is_finite() && run.max_target_distance_m > 0.0,
        "{}: max_target_distance_m = {} must be a positive number of metres",
        args.config.display(),
        run.max_target_distance_m
    );
    let sampler_config = SamplerConfig {
        output_px: Some(policy_config.image_size_px),
        max_distance_m: run.max_target_distance_m,
        ..SamplerConfig::default()
    };
    let text_config = if policy_config.text_dim == 512 {
        ClipTextConfig::vit_b32()
    } else {
        ClipTextConfig::tiny()
    };
    let ((train_frames, train_weights), (val_frames, _)) = (
        load_frames(&run, Split::Train)?,
        load_frames(&run, Split::Test)?,
    );
    println!(
        "{} training frames, {} held-out frames",
        train_frames.len(),
        val_frames.len()
    );
    anyhow::ensure!(!train_frames.is_empty(), "the training split is empty");
    if val_frames.is_empty() {
        eprintln!(
            "warning: no held-out frames under these split rules; validating on training frames"
        );
    }
    std::fs::create_dir_all(&run.out_dir)
        .with_context(|| format!("creating {}", run.out_dir.display()))?;
    if args.devices > 1 {
        return multi_device(
            &args,
            &run,
            (policy_config, text_config, sampler_config),
            (train_frames, train_weights),
            val_frames,
        );
    }
    let train = match &train_weights {
        Some(w) => Sampler::weighted(train_frames.iter().collect(), w, sampler_config.clone())?,
        None => Sampler::new(train_frames.iter().collect(), sampler_config.clone()),
    };
    let val = Sampler::new(
        if val_frames.is_empty() {
            train_frames.iter().collect()
        } else {
            val_frames.iter().collect()
        },
        sampler_config,
    );
    let checkpoint = run.out_dir.join("checkpoint.safetensors");
    let input_px = policy_config.image_size_px;
    let device = burn::tensor::Device::flex().autodiff();
    let mut trainer = if args.resume {
        let t = Trainer::resume(&checkpoint, device)?;
        if t.config != run.trainer {
            eprintln!(
                "warning: --resume continues the checkpoint's own [trainer] settings, not those of {}",
                args.config.display()
            );
        }
        t
    } else if let Some(init) = &run.init_from {
        println!("fine-tuning from the weights of {}", init.display());
        Trainer::fine_tune(init, run.trainer.clone(), device)?
    } else if run.trainer.frozen_clip.is_some() {
        Trainer::new_frozen_clip(run.trainer.clone(), policy_config, device)?
    } else {
        Trainer::new(run.trainer.clone(), policy_config, text_config, device)
    };
    anyhow::ensure!(
        trainer.policy_config.image_size_px == input_px,
        "the weights take {0}×{0} images, the run file's preset `{1}` {2}×{2}: set `preset` (or `image_px`) to match",
        trainer.policy_config.image_size_px,
        run.trainer.preset,
        input_px
    );
    let csv_path = run.out_dir.join("metrics.csv");
    let mut csv = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&csv_path)
        .with_context(|| format!("opening {}", csv_path.display()))?;
    if trainer.step == 0 {
        writeln!(
            csv,
            "step,learning_rate,j_pose,j_smooth,j_col,val_j_pose,val_j_smooth,val_j_col,val_final_error_m,val_straight_final_error_m,val_grounding,val_grounding_chance"
        )?;
    }
    let (mut curve, mut val_curve) = (Vec::new(), Vec::new());
    let start = Instant::now();
    let first = trainer.step;
    while trainer.step < trainer.config.total_steps {
        let s = trainer
            .step(&train)
            .map_err(|e| anyhow::anyhow!("step {}: {e}", trainer.step))?;
        curve.push((s.step, s.pose));
        let done = trainer.step;
        let mut row = format!(
            "{},{:e},{},{},{}",
            s.step, s.learning_rate, s.pose, s.smooth, s.collision
        );
        if done % run.every == 0 || done == trainer.config.total_steps {
            let v = trainer
                .validate(&val, run.validation_batches, 0xda7a)
                .map_err(|e| anyhow::anyhow!("validation: {e}"))?;
            val_curve.push((s.step, v.pose));
            let grounding = if run.grounding_frames > 0 {
                let config = GroundingConfig {
                    max_frames: run.grounding_frames,
                    ..GroundingConfig::default()
                };
                let g = trainer
                    .grounding(&val, &config)
                    .map_err(|e| anyhow::anyhow!("grounding: {e}"))?;
                (g.frames > 0).then_some(g)
            } else {
                None
            };
            let (g_rate, g_chance) = grounding.map_or((String::new(), String::new()), |g| {
                (g.rate().to_string(), g.chance().to_string())
            });
            row += &format!(
                ",{},{},{},{},{},{g_rate},{g_chance}",
                v.pose, v.smooth, v.collision, v.final_error_m, v.straight_final_error_m
            );
            trainer.save(&checkpoint)?;
            // The policy alone, as `Policy::load` and `lelan act` / `eval` / `demo` read it
            // (with its text tower; frozen-CLIP runs load with `--clip`).
            let bundle = run.out_dir.join("policy.safetensors");
            match &trainer.model.text {
                Some(text) => lelan_model::weights::save_native_bundle(
                    &trainer.model.policy,
                    &trainer.policy_config,
                    text,
                    &trainer.text_config,
                    &bundle,
                )?,
                None => lelan_model::weights::save_native(
                    &trainer.model.policy,
                    &trainer.policy_config,
                    &bundle,
                )?,
            }
            let rate = (done - first) as f64 / start.elapsed().as_secs_f64();
            let eta = (trainer.config.total_steps - done) as f64 / rate.max(1e-9);
            println!(
                "step {done}/{} lr {:.2e} J_pose {:.4} J_smooth {:.4} J_col {:.4} | val J_pose {:.4} J_col {:.4} end error {:.3} m (straight ahead {:.3} m){} | {rate:.2} steps/s, ETA {:.0} s",
                trainer.config.total_steps,
                s.learning_rate,
                s.pose,
                s.smooth,
                s.collision,
                v.pose,
                v.collision,
                v.final_error_m,
                v.straight_final_error_m,
                grounding.map_or(String::new(), |g| format!(
                    ", prompts followed {:.2} of {} (prompt-blind at most {:.2})",
                    g.rate(),
                    g.prompts,
                    g.chance()
                )),
                eta
            );
            plot(&run.out_dir.join("loss.png"), &curve, &val_curve)?;
        } else {
            row += ",,,,,,,";
        }
        writeln!(csv, "{row}")?;
    }
    println!(
        "done: {} steps; checkpoint.safetensors, policy.safetensors, metrics.csv and loss.png in {}",
        trainer.step,
        run.out_dir.display()
    );
    Ok(())
}

/// `--devices N`: burn's multi-device `Learner` (`lelan_train::train_multi_device`). One
/// epoch is `every` optimiser steps (each takes one batch per device); validation after each
/// epoch on `validation_batches` held-out batches; `policy.safetensors` at the end.
fn multi_device(
    args: &TrainArgs,
    run: &RunFile,
    (policy_config, text_config, sampler_config): (LelanConfig, ClipTextConfig, SamplerConfig),
    (train_frames, train_weights): (Vec<Frame>, Option<Vec<f64>>),
    val_frames: Vec<Frame>,
) -> anyhow::Result<()> {
    use lelan_train::{LearnerNet, SampledLoader, train_multi_device};
    use std::sync::Arc;
    anyhow::ensure!(
        !args.resume,
        "--resume continues our single-device trainer's checkpoints; burn's multi-device Learner does not read them"
    );
    anyhow::ensure!(
        run.trainer.frozen_clip.is_none() && run.init_from.is_none(),
        "--devices trains the policy and the small text tower from scratch: drop `frozen_clip` and `init_from`"
    );
    let devices = crate::backend::devices(&args.backend, args.devices)?;
    let main = devices[0].clone();
    main.seed(run.trainer.seed);
    let net = LearnerNet {
        policy: policy_config.init(&main),
        text: text_config.init(&main),
        collision_weight: run.trainer.collision_weight,
    };
    let history_px = policy_config
        .history
        .as_ref()
        .map(|h| run.trainer.history_px.unwrap_or(h.image_size_px));
    let train_frames = Arc::new(train_frames);
    let val_frames = if val_frames.is_empty() {
        train_frames.clone()
    } else {
        Arc::new(val_frames)
    };
    let every = run.every.max(1);
    let epochs = run.trainer.total_steps.div_ceil(every).max(1);
    let train = SampledLoader::new(
        train_frames,
        train_weights.map(Arc::new),
        sampler_config.clone(),
        run.trainer.batch_size,
        every * devices.len(),
        run.trainer.seed ^ 0x5eed,
        history_px,
        main.clone(),
    );
    let valid = SampledLoader::new(
        val_frames,
        None,
        sampler_config,
        run.trainer.batch_size,
        run.validation_batches.max(1),
        0x7a11d,
        history_px,
        main.clone(),
    );
    println!(
        "burn multi-device training on {} {} devices: {epochs} epochs of {every} steps, {} samples per step",
        devices.len(),
        args.backend,
        run.trainer.batch_size * devices.len()
    );
    let result = train_multi_device(
        net,
        &run.trainer,
        train,
        valid,
        devices,
        epochs,
        &run.out_dir,
    );
    let bundle = run.out_dir.join("policy.safetensors");
    lelan_model::weights::save_native_bundle(
        &result.model.policy,
        &policy_config,
        &result.model.text,
        &text_config,
        &bundle,
    )?;
    println!("done: {}", bundle.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_files_take_defaults_and_reject_typos() {
        let run: RunFile = toml::from_str("[[dataset]]\nkind = \"youtube\"\npath = \"/data/yt\"\n")
            .expect("minimal run file");
        assert_eq!(run.trainer, TrainerConfig::default());
        assert_eq!(
            (
                run.every,
                run.validation_batches,
                run.grounding_frames,
                run.out_dir
            ),
            (100, 4, 64, PathBuf::from("runs/lelan"))
        );
        assert_eq!(run.trainer.batch_size, 256);
        // The official loader's 10 m target limit unless the run file says otherwise.
        assert_eq!(run.max_target_distance_m, 10.0);
        let near: RunFile = toml::from_str(
            "max_target_distance_m = 4.0\n[[dataset]]\nkind = \"ours\"\npath = \"x\"\n",
        )
        .expect("run file with a target limit");
        assert_eq!(near.max_target_distance_m, 4.0);
        assert!(
            (run.trainer.learning_rate - 1e-4).abs() < 1e-20
                && (run.trainer.weight_decay - 0.01).abs() < 1e-20
        );
        let typo = toml::from_str::<RunFile>(
            "[trainer]\nbatchsize = 8\n[[dataset]]\nkind = \"youtube\"\npath = \"x\"\n",
        );
        assert!(
            typo.expect_err("unknown field")
                .to_string()
                .contains("batchsize")
        );
    }
}
