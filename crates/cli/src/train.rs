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
use lelan_train::{Trainer, TrainerConfig};

/// Arguments of `lelan train`.
#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// TOML run file (see `RunFile`; every field has a default but the datasets).
    #[arg(long)]
    pub config: PathBuf,
    /// Continue from `<out_dir>/checkpoint.safetensors`.
    #[arg(long)]
    pub resume: bool,
}

/// One dataset in the official layout.
#[derive(Debug, serde::Deserialize)]
pub struct DatasetEntry {
    /// Which official split rules apply: go_stanford4, sacson, go_stanford2, humanw, youtube.
    pub kind: String,
    /// Its folder.
    pub path: PathBuf,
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
}

fn load_frames(run: &RunFile, split: Split) -> anyhow::Result<Vec<Frame>> {
    let mut frames = Vec::new();
    for d in &run.dataset {
        let kind = OfficialDataset::from_key(&d.kind)
            .with_context(|| format!("unknown dataset kind `{}`", d.kind))?;
        let report =
            scan(&d.path, false).with_context(|| format!("scanning {}", d.path.display()))?;
        if !report.corrupt.is_empty() {
            eprintln!(
                "warning: {}: {} corrupt pickles skipped (first: {})",
                d.path.display(),
                report.corrupt.len(),
                report.corrupt[0]
            );
        }
        frames.extend(
            split_frames(kind, &d.path, &report.frames, split)
                .into_iter()
                .cloned(),
        );
    }
    Ok(frames)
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
    let (x0, y0, x1, y1) = (40.0, 10.0, w as f64 - 10.0, h as f64 - 30.0);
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
            let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()) as usize).max(1);
            for i in 0..=n {
                let t = i as f64 / n as f64;
                let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
                if x >= 0.0 && y >= 0.0 && (x as u32) < w && (y as u32) < h {
                    img.put_pixel(x as u32, y as u32, image::Rgb(colour));
                }
            }
        }
    }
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
        image_size_px: 224,
        ..policy_config
    };
    let text_config = if policy_config.text_dim == 512 {
        ClipTextConfig::vit_b32()
    } else {
        ClipTextConfig::tiny()
    };
    let (train_frames, val_frames) = (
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
    let train = Sampler::new(train_frames.iter().collect(), SamplerConfig::default());
    let val = Sampler::new(
        if val_frames.is_empty() {
            train_frames.iter().collect()
        } else {
            val_frames.iter().collect()
        },
        SamplerConfig::default(),
    );
    std::fs::create_dir_all(&run.out_dir)
        .with_context(|| format!("creating {}", run.out_dir.display()))?;
    let checkpoint = run.out_dir.join("checkpoint.safetensors");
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
    } else {
        Trainer::new(run.trainer.clone(), policy_config, text_config, device)
    };
    let csv_path = run.out_dir.join("metrics.csv");
    let mut csv = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&csv_path)
        .with_context(|| format!("opening {}", csv_path.display()))?;
    if trainer.step == 0 {
        writeln!(
            csv,
            "step,learning_rate,j_pose,j_smooth,val_j_pose,val_j_smooth,val_final_error_m"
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
        let mut row = format!("{},{:e},{},{}", s.step, s.learning_rate, s.pose, s.smooth);
        if done % run.every == 0 || done == trainer.config.total_steps {
            let v = trainer
                .validate(&val, run.validation_batches, 0xda7a)
                .map_err(|e| anyhow::anyhow!("validation: {e}"))?;
            val_curve.push((s.step, v.pose));
            row += &format!(",{},{},{}", v.pose, v.smooth, v.final_error_m);
            trainer.save(&checkpoint)?;
            let rate = (done - first) as f64 / start.elapsed().as_secs_f64();
            let eta = (trainer.config.total_steps - done) as f64 / rate.max(1e-9);
            println!(
                "step {done}/{} lr {:.2e} J_pose {:.4} J_smooth {:.4} | val J_pose {:.4} end error {:.3} m | {rate:.2} steps/s, ETA {:.0} s",
                trainer.config.total_steps,
                s.learning_rate,
                s.pose,
                s.smooth,
                v.pose,
                v.final_error_m,
                eta
            );
            plot(&run.out_dir.join("loss.png"), &curve, &val_curve)?;
        } else {
            row += ",,,";
        }
        writeln!(csv, "{row}")?;
    }
    println!(
        "done: {} steps; checkpoint.safetensors, metrics.csv and loss.png in {}",
        trainer.step,
        run.out_dir.display()
    );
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
            (run.every, run.validation_batches, run.out_dir),
            (100, 4, PathBuf::from("runs/lelan"))
        );
        assert_eq!(run.trainer.batch_size, 256);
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
