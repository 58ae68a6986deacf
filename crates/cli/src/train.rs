//! `lelan train --config FILE`: train on official-layout datasets with progress lines, a
//! metrics CSV, a loss-curve PNG and checkpoints that `--resume` continues exactly.

use std::path::{Path, PathBuf};

use anyhow::Context;
use lelan_data::batch::{Sampler, SamplerConfig};
use lelan_data::format::official::Frame;
use lelan_data::format::official_split::Split;
use lelan_model::LelanConfig;
use lelan_model::text::ClipTextConfig;
use lelan_train::{GroundingConfig, RunFile, SplitFrames, Trainer};

/// Arguments of `lelan train`.
#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// TOML run file (`lelan_train::RunFile`; every field has a default but the datasets).
    #[arg(long)]
    pub config: PathBuf,
    /// Folder the run file's relative paths (datasets, out_dir, init_from, frozen_text)
    /// resolve against (default: the run file's own folder).
    #[arg(long)]
    pub root: Option<PathBuf>,
    /// Continue from `<out_dir>/checkpoint.safetensors`.
    #[arg(long)]
    pub resume: bool,
    /// Train data-parallel on this many devices with burn's own multi-device `Learner`
    /// (one worker per device, gradients summed on the first, AdamW there; a constant
    /// learning rate; no `--resume`, no frozen text encoder). 1 = our single-device trainer.
    #[arg(long, default_value_t = 1)]
    pub devices: usize,
    /// Backend to train on (flex: the CPU; wgpu: a GPU, through the modules' autodiff; with
    /// `--devices`: N CPU workers or discrete GPUs 0..N).
    #[arg(long, default_value = "flex")]
    pub backend: String,
    /// Train nothing: measure these policy files (checkpoints or native bundles,
    /// comma-separated) on the run file's held-out frames with the validation of a run
    /// (the same samples for each), print the table and write `<out_dir>/evaluate.md`.
    #[arg(long, value_delimiter = ',')]
    pub evaluate: Vec<PathBuf>,
    /// Train nothing that is kept: time rounds of this many steps on the run file's data,
    /// alternating batches drawn on the step's own thread with batches drawn ahead on another
    /// (as a run draws them), and print steps/s of each, their ratio and the drawing alone.
    #[arg(long)]
    pub bench_steps: Option<usize>,
}

/// The frames of `split`, printing what was skipped.
fn load_frames(run: &RunFile, split: Split) -> anyhow::Result<(Vec<Frame>, Option<Vec<f64>>)> {
    let SplitFrames {
        frames,
        weights,
        warnings,
    } = run.frames(split)?;
    for w in warnings {
        eprintln!("warning: {w}");
    }
    Ok((frames, weights))
}

/// The autodiff device of `backend` for single-device training. Off a CPU backend the FiLM
/// network runs through the modules' autodiff: the host path would copy every activation to
/// the host and back.
pub fn training_device(backend: &str, run: &mut RunFile) -> anyhow::Result<burn::tensor::Device> {
    let device = crate::backend::device(backend)?.autodiff();
    if !crate::backend::is_cpu(backend) && run.trainer.host_film {
        eprintln!(
            "lelan: training on {backend}: the FiLM network runs on the device (host_film = false)"
        );
        run.trainer.host_film = false;
    }
    Ok(device)
}

/// Appends a validation's bins to `path` (header first when it is new).
/// The header of `metrics.csv`.
/// `lelan train --evaluate`: the validation and grounding of each policy file on `val`.
fn evaluate(
    files: &[PathBuf],
    run: &RunFile,
    val: &Sampler<'_>,
    device: burn::tensor::Device,
) -> anyhow::Result<()> {
    let kind_names = lelan_data::relation::RelationKind::ALL
        .map(|k| k.name())
        .join(" · ");
    let mut md = format!(
        "{} validation batches of {} on the held-out frames of {}\n\n| policy | J_pose | J_col | end error (m) | straight ahead (m) | along track (m) | cross track (m) | bearing slope | first turn to the target's side | teacher followed | swerves: side / gain (samples) | path into an obstacle (samples) | prompts followed (prompt-blind) | the same in the evaluation wordings | relational prompts followed (prompt-blind) | relational by kind: {} (the noun alone) | grounding head points at the object: validation (chance) · 2+ objects, simple · {} | paths: the selected one the best (chosen per path) |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
        run.validation_batches,
        run.trainer.batch_size,
        run.out_dir.display(),
        kind_names,
        kind_names
    );
    // A file's own grounding head and paths, if it has them; none are added for the evaluation.
    let settings = lelan_train::TrainerConfig {
        grounding_weight: 0.0,
        grounding_fused: false,
        path_modes: 1,
        ..run.trainer.clone()
    };
    for file in files {
        let trainer = Trainer::fine_tune(file, settings.clone(), device.clone())?;
        let v = trainer
            .validate(val, run.validation_batches, 0xda7a)
            .map_err(|e| anyhow::anyhow!("validating {}: {e}", file.display()))?;
        let config = GroundingConfig {
            max_frames: run.grounding_frames,
            ..GroundingConfig::default()
        };
        let grounding = trainer
            .grounding(val, &config)
            .map_err(|e| anyhow::anyhow!("grounding {}: {e}", file.display()))?;
        let reworded = trainer
            .grounding(
                val,
                &GroundingConfig {
                    wordings: lelan_data::label::instruct::EVALUATION_WORDINGS.to_vec(),
                    ..config.clone()
                },
            )
            .map_err(|e| anyhow::anyhow!("grounding {}: {e}", file.display()))?;
        let (relational, tallies) = trainer
            .relational_grounding(val, &config)
            .map_err(|e| anyhow::anyhow!("relational grounding {}: {e}", file.display()))?;
        let kinds = tallies
            .iter()
            .map(|t| match t.prompts {
                0 => "– of 0".to_string(),
                n => format!(
                    "{:.2} ({:.2}) of {n}",
                    t.followed as f64 / n as f64,
                    t.blind_followed as f64 / n as f64,
                ),
            })
            .collect::<Vec<_>>()
            .join(" · ");
        let share = |hits: Option<usize>, n: usize| match (hits, n) {
            (Some(h), n) if n > 0 => format!("{:.2} of {n}", h as f64 / n as f64),
            _ => "–".into(),
        };
        let blind = |g: &lelan_train::GroundingStats| {
            g.pointed_blind.map_or(String::new(), |b| {
                format!(
                    " (deaf to the prompt ≤ {:.2})",
                    b as f64 / g.prompts.max(1) as f64
                )
            })
        };
        let pointing = match &v.pointing {
            Some(p) => format!(
                "{} · {}{} · {} (all relational ones: {}{})",
                pointing_cell(p),
                share(grounding.pointed, grounding.prompts),
                blind(&grounding),
                kinds_pointed(&tallies, share),
                share(relational.pointed, relational.prompts),
                blind(&relational)
            ),
            None => "–".into(),
        };
        let paths = v.paths.as_ref().map_or("–".into(), paths_cell);
        let g = &v.geometry;
        md += &format!(
            "| {} | {:.3} | {:.3} | {:.3} | {:.3} | {:+.3} | {:.3} | {:.2} | {:.2} ({}) | {:.2} ({}) | {:.2} / {:.2} ({}) | {:.2} ({}) | {:.2} of {} ({:.2}) | {:.2} of {} ({:.2}) | {:.2} of {} ({:.2}) | {kinds} | {pointing} | {paths} |\n",
            file.display(),
            v.pose,
            v.collision,
            v.final_error_m,
            v.straight_final_error_m,
            g.along_track_m,
            g.cross_track_m,
            g.bearing_slope,
            g.first_turn_correct,
            g.off_axis,
            g.teacher_followed,
            g.with_teacher,
            g.swerve_side_correct,
            g.swerve_gain,
            g.swerves,
            g.path_hits,
            g.with_points,
            grounding.rate(),
            grounding.prompts,
            grounding.chance(),
            reworded.rate(),
            reworded.prompts,
            reworded.chance(),
            relational.rate(),
            relational.prompts,
            relational.chance()
        );
        let name = file
            .file_stem()
            .map_or("policy".into(), |s| s.to_string_lossy());
        let bins = run.out_dir.join(format!("evaluate_{name}_bins.csv"));
        if bins.exists() {
            std::fs::remove_file(&bins).with_context(|| format!("replacing {}", bins.display()))?;
        }
        lelan_train::write_bins(&bins, 0, &v.bins)?;
    }
    std::fs::write(run.out_dir.join("evaluate.md"), &md).context("writing evaluate.md")?;
    println!("{md}");
    Ok(())
}

/// The grounding head's pointing per relational kind, ` · `-joined.
fn kinds_pointed(
    tallies: &[lelan_train::RelationTally],
    share: impl Fn(Option<usize>, usize) -> String,
) -> String {
    tallies
        .iter()
        .map(|t| share(t.pointed, t.prompts))
        .collect::<Vec<_>>()
        .join(" · ")
}

/// `0.77 of 251 (0.16)`: the grounding head's pointing, and what a uniformly drawn cell
/// scores.
fn pointing_cell(p: &lelan_train::PointingStats) -> String {
    format!("{:.2} of {} ({:.2})", p.rate(), p.samples, p.chance)
}

/// `0.71 of 256 (0.55 · 0.45)`: how often a head with several paths selected the one with
/// the lowest objective, and the share of samples that selected each.
fn paths_cell(p: &lelan_train::PathStats) -> String {
    let n = p.samples.max(1) as f64;
    let shares: Vec<String> = p
        .chosen
        .iter()
        .map(|c| format!("{:.2}", *c as f64 / n))
        .collect();
    format!(
        "{:.2} of {} ({})",
        p.picked_best as f64 / n,
        p.samples,
        shares.join(" · ")
    )
}

/// Runs the command.
pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    let mut run = RunFile::read(&args.config, args.root.as_deref())?;
    let device = training_device(&args.backend, &mut run)?;
    let policy_config = LelanConfig::preset(&run.trainer.preset)
        .with_context(|| format!("unknown preset `{}`", run.trainer.preset))?;
    let policy_config = LelanConfig {
        image_size_px: run.trainer.image_px.unwrap_or(policy_config.image_size_px),
        ..policy_config
    };
    let sampler_config = SamplerConfig {
        output_px: Some(policy_config.image_size_px),
        max_distance_m: run.max_target_distance_m,
        relation_probability: run.relational_prompts,
        relation_by_kind: run.relational_by_kind,
        paraphrase_probability: run.paraphrase_prompts,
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
        anyhow::ensure!(
            run.trainer.text_anchor_weight == 0.0,
            "text_anchor_weight is trained on one device only; leave out --devices"
        );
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
        // Validation draws stored prompts only, so that its figures compare across runs with
        // and without relational prompts (the relational ones have their own measure).
        SamplerConfig {
            relation_probability: 0.0,
            paraphrase_probability: 0.0,
            ..sampler_config
        },
    );
    if !args.evaluate.is_empty() {
        return evaluate(&args.evaluate, &run, &val, device);
    }
    let checkpoint = run.out_dir.join("checkpoint.safetensors");
    let input_px = policy_config.image_size_px;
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
        let mut t = Trainer::fine_tune(init, run.trainer.clone(), device)?;
        let draws = run.trainer.frozen_text_fit_draws;
        if run.trainer.frozen_text.is_some() && draws > 0 {
            let prompts = lelan_train::drawn_prompts(&train, draws, run.trainer.seed ^ 0x7e47);
            let fit = t
                .fit_text_map(init, &prompts)
                .map_err(|e| anyhow::anyhow!("fitting the text map: {e}"))?;
            if let Some(fit) = fit {
                println!(
                    "FiLM generator fitted to the bundle's text tower: {} prompts (R² {:.3}), {} held out (R² {:.3})",
                    fit.fit_prompts, fit.r2_fit, fit.held_out_prompts, fit.r2_held_out
                );
            }
        }
        t
    } else if run.trainer.frozen_text.is_some() {
        Trainer::new_frozen_text(run.trainer.clone(), policy_config, device)?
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
    if trainer.config.text_anchor_weight > 0.0 {
        anyhow::ensure!(
            trainer.model.text.is_some(),
            "text_anchor_weight trains the text tower, and with frozen_text there is none"
        );
        let init = run.init_from.as_ref().context(
            "text_anchor_weight needs init_from: its targets are the starting tower's features",
        )?;
        let device = burn::tensor::Device::flex();
        let encoder = lelan_model::text::load_prompt_encoder(init, &device)
            .with_context(|| format!("the text tower of {} (J_text's targets)", init.display()))?;
        let targets =
            lelan_train::text_anchor_targets(&encoder, &train, TEXT_PAIRS, trainer.config.seed)
                .map_err(|e| anyhow::anyhow!("J_text's targets: {e}"))?;
        println!(
            "J_text on {} prompts (half relational, pulled to their noun alone; half stored, kept where {} put them), weight {}",
            targets.len(),
            init.display(),
            trainer.config.text_anchor_weight
        );
        trainer
            .set_text_targets(targets)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    if let Some(steps) = args.bench_steps {
        return bench_steps(&mut trainer, &train, steps);
    }
    lelan_train::session::train(&mut trainer, &run, &train, &val, |r| {
        report(r, &run.out_dir).map_err(|e| format!("{e:#}"))
    })?;
    println!(
        "done: {} steps; checkpoint.safetensors, policy.safetensors, metrics.csv and loss.png in {}",
        trainer.step,
        run.out_dir.display()
    );
    Ok(())
}

/// Relational prompts J_text draws from the training frames (`text_anchor_weight`), and as
/// many stored ones, in turn, a batch per step.
const TEXT_PAIRS: usize = 4096;

/// `--bench-steps N`: three rounds each of `steps` steps with the batch drawn in the step
/// and drawn ahead, interleaved, then the drawing alone; medians over the rounds.
fn bench_steps(trainer: &mut Trainer, train: &Sampler<'_>, steps: usize) -> anyhow::Result<()> {
    use std::time::Instant;
    anyhow::ensure!(steps > 0, "--bench-steps must be at least 1");
    let error = |e: lelan_train::DrawError| anyhow::anyhow!("benchmark step: {e}");
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (mut inline, mut ahead, mut drawing) = (Vec::new(), Vec::new(), Vec::new());
    // One untimed step first (allocations, caches).
    trainer.step(train).map_err(error)?;
    for _ in 0..3 {
        let t = Instant::now();
        for _ in 0..steps {
            trainer.step(train).map_err(error)?;
        }
        inline.push(steps as f64 / t.elapsed().as_secs_f64());
        let (plan, rng) = (trainer.plan(), trainer.rng.clone());
        let t = Instant::now();
        plan.prefetch(train, rng, |next| {
            for _ in 0..steps {
                let (batch, rng_after) = next()?;
                trainer.step_on(batch, rng_after)?;
            }
            Ok::<_, lelan_train::DrawError>(())
        })
        .map_err(error)?;
        ahead.push(steps as f64 / t.elapsed().as_secs_f64());
        let mut rng = trainer.rng.clone();
        let t = Instant::now();
        for _ in 0..steps {
            plan.draw(train, &mut rng).map_err(error)?;
        }
        drawing.push(t.elapsed().as_secs_f64() * 1e3 / steps as f64);
    }
    let (inline, ahead, drawing) = (median(inline), median(ahead), median(drawing));
    println!(
        "batch {}: drawn in the step {inline:.2} steps/s ({:.0} ms), drawn ahead {ahead:.2} steps/s ({:.0} ms): {:.2}×; drawing and decoding a batch alone {drawing:.0} ms (median of 3 rounds of {steps} steps)",
        trainer.config.batch_size,
        1e3 / inline,
        1e3 / ahead,
        ahead / inline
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
        run.trainer.frozen_text.is_none() && run.init_from.is_none(),
        "--devices trains the policy and the small text tower from scratch: drop `frozen_text` and `init_from`"
    );
    anyhow::ensure!(
        run.trainer.grounding_weight == 0.0
            && !run.trainer.grounding_fused
            && run.trainer.clearance_weight == 0.0
            && run.trainer.path_modes == 1,
        "--devices trains J_pose, J_smooth and J_col of one path only: drop `grounding_weight`, `grounding_fused`, `clearance_weight` and `path_modes`, or train on one device"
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

/// Prints a validation step and draws `bearing.png` and `loss.png`.
fn report(r: &lelan_train::Validation<'_>, out_dir: &Path) -> anyhow::Result<()> {
    let (s, v) = (r.stats, r.validation);
    crate::charts::save(
        &crate::charts::bearing_scatter(&v.bearings, r.step)?,
        &out_dir.join("bearing.png"),
    )?;
    let eta = (r.total_steps - r.step) as f64 / r.steps_per_s.max(1e-9);
    println!(
        "step {}/{} lr {:.2e} J_pose {:.4} J_smooth {:.4} J_col {:.4} J_clear {:.4}{} | val J_pose {:.4} J_col {:.4} end error {:.3} m (straight ahead {:.3} m), path into an obstacle {:.2}{}{} | {:.2} steps/s, ETA {:.0} s",
        r.step,
        r.total_steps,
        s.learning_rate,
        s.pose,
        s.smooth,
        s.collision,
        s.clearance,
        if r.validation.pointing.is_some() {
            format!(" J_ground {:.4}", s.grounding)
        } else {
            String::new()
        } + &if s.text_anchor > 0.0 {
            format!(" J_text {:.4}", s.text_anchor)
        } else {
            String::new()
        } + &if s.path_select > 0.0 {
            format!(" J_select {:.3}", s.path_select)
        } else {
            String::new()
        },
        v.pose,
        v.collision,
        v.final_error_m,
        v.straight_final_error_m,
        v.geometry.path_hits,
        r.grounding.map_or(String::new(), |g| format!(
            ", prompts followed {:.2} of {} (prompt-blind at most {:.2})",
            g.rate(),
            g.prompts,
            g.chance()
        )),
        v.pointing.as_ref().map_or(String::new(), |p| format!(
            ", grounding head points at the object {}",
            pointing_cell(p)
        )) + &v.paths.as_ref().map_or(String::new(), |p| format!(
            ", the selected path the best {}",
            paths_cell(p)
        )),
        r.steps_per_s,
        eta
    );
    let chart = crate::charts::loss_curves(&r.log.train_curve, &r.log.val_curve)?;
    crate::charts::save(&chart, &out_dir.join("loss.png"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run_file() -> RunFile {
        RunFile::parse("[[dataset]]\nkind = \"ours\"\npath = \"x\"\n").expect("minimal run file")
    }

    #[test]
    fn train_takes_the_backend_it_is_given_or_refuses_one_it_lacks() {
        // flex keeps the host FiLM path.
        let mut run = run_file();
        assert!(run.trainer.host_film);
        training_device("flex", &mut run).expect("flex is in every build");
        assert!(run.trainer.host_film);
        // A backend this build lacks is refused by name, not replaced by flex.
        if !crate::backend::available().contains(&"wgpu") {
            let err = training_device("wgpu", &mut run_file()).expect_err("no wgpu in this build");
            assert!(
                err.to_string()
                    .contains("backend `wgpu` is not in this build"),
                "{err}"
            );
        }
        let err = training_device("cuda9", &mut run_file()).expect_err("no such backend");
        assert!(err.to_string().contains("`cuda9`"), "{err}");
    }
}
