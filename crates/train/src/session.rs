//! A training run as `lelan train` drives it: the loop of optimiser steps, validation every
//! `every` steps, the metrics log (`metrics.csv`, `validation_bins.csv`) and the checkpoint
//! with the policy bundle beside it, written so that a run killed at any point and resumed
//! logs each step once and ends with the weights of an uninterrupted run.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use lelan_data::batch::{HostBatch, SampleRng, Sampler};

use crate::geometry::GeometryBin;
use crate::{
    CheckpointError, DrawError, GroundingConfig, GroundingStats, RunFile, StepStats, Trainer,
    ValidationStats,
};

/// Why a run stopped.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    /// Reading or writing a log file.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What failed.
        source: std::io::Error,
    },
    /// A step, a validation or the grounding failed.
    #[error("{what}: {source}")]
    Step {
        /// Which (`step 120`, `validation`, `grounding`).
        what: String,
        /// The trainer's error.
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// Saving the checkpoint or the policy.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// Saving the policy bundle.
    #[error(transparent)]
    Weights(#[from] lelan_model::WeightError),
    /// The caller's report of a validation failed (a chart it could not draw).
    #[error("{0}")]
    Report(String),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SessionError + '_ {
    move |source| SessionError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Columns of `metrics.csv`: the step's losses, then (on validation steps) the held-out
/// figures.
pub const METRICS_HEADER: &str = "step,learning_rate,j_pose,j_smooth,j_col,val_j_pose,val_j_smooth,val_j_col,val_final_error_m,val_straight_final_error_m,val_grounding,val_grounding_chance,val_along_track_m,val_cross_track_m,val_bearing_slope,val_first_turn_correct,val_teacher_followed,val_swerve_side_correct,val_swerve_gain,val_path_hits,j_clear,j_ground,val_j_ground,val_pointing,val_pointing_chance";

/// Columns of `validation_bins.csv` (and `lelan train --evaluate`'s bins).
pub const BINS_HEADER: &str = "step,distance_from_m,distance_to_m,bearing_from_rad,bearing_to_rad,samples,end_error_m,along_track_m,cross_track_m,bearing_slope,first_turn_correct,teacher_followed";

/// Loss curve points `(step, value)`.
pub type Curve = Vec<(usize, f64)>;

/// `metrics.csv` of a run, open for appending, with the loss curves read back.
pub struct MetricsLog {
    csv: std::fs::File,
    csv_path: PathBuf,
    /// J_pose of every logged step.
    pub train_curve: Curve,
    /// Held-out J_pose of every validation step.
    pub val_curve: Curve,
}

impl MetricsLog {
    /// Opens the log of a run at `step`: a run from step 0 starts `metrics.csv` and
    /// `validation_bins.csv` afresh; a resumed one keeps the rows of the steps before its
    /// checkpoint and the bins up to it, and drops what a killed run wrote after it, so each
    /// step is logged once, as in an uninterrupted run.
    pub fn open(out_dir: &Path, step: usize) -> Result<Self, SessionError> {
        let csv_path = out_dir.join("metrics.csv");
        let bins_path = out_dir.join("validation_bins.csv");
        let (mut train_curve, mut val_curve) = (Vec::new(), Vec::new());
        let mut kept = format!("{METRICS_HEADER}\n");
        if step > 0 {
            let text = std::fs::read_to_string(&csv_path).map_err(io(&csv_path))?;
            for line in text.lines().skip(1) {
                let fields: Vec<&str> = line.split(',').collect();
                let Some(row_step) = fields.first().and_then(|f| f.parse::<usize>().ok()) else {
                    continue;
                };
                if row_step >= step || fields.len() < 6 {
                    continue;
                }
                kept += line;
                kept.push('\n');
                if let Ok(pose) = fields[2].parse() {
                    train_curve.push((row_step, pose));
                }
                if let Ok(pose) = fields[5].parse() {
                    val_curve.push((row_step, pose));
                }
            }
            if let Ok(bins) = std::fs::read_to_string(&bins_path) {
                let mut lines = bins.lines();
                let mut out: String = lines.next().map(|h| format!("{h}\n")).unwrap_or_default();
                for line in lines.filter(|l| {
                    l.split(',')
                        .next()
                        .and_then(|f| f.parse::<usize>().ok())
                        .is_some_and(|s| s <= step)
                }) {
                    out += line;
                    out.push('\n');
                }
                lelan_model::weights::write_atomic(&bins_path, out.as_bytes())?;
            }
        } else if bins_path.exists() {
            std::fs::remove_file(&bins_path).map_err(io(&bins_path))?;
        }
        lelan_model::weights::write_atomic(&csv_path, kept.as_bytes())?;
        let csv = std::fs::OpenOptions::new()
            .append(true)
            .open(&csv_path)
            .map_err(io(&csv_path))?;
        Ok(Self {
            csv,
            csv_path,
            train_curve,
            val_curve,
        })
    }

    fn row(&mut self, row: &str) -> Result<(), SessionError> {
        writeln!(self.csv, "{row}").map_err(io(&self.csv_path))
    }

    fn flush(&mut self) -> Result<(), SessionError> {
        self.csv.flush().map_err(io(&self.csv_path))
    }
}

/// Appends `bins` of `step` to a bins file, writing the header when the file is new.
pub fn write_bins(path: &Path, step: usize, bins: &[GeometryBin]) -> Result<(), SessionError> {
    let new = !path.exists();
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(io(path))?;
    let mut text = String::new();
    if new {
        text += BINS_HEADER;
        text.push('\n');
    }
    for b in bins {
        let g = &b.geometry;
        text += &format!(
            "{step},{},{},{},{},{},{},{},{},{},{},{}\n",
            b.distance_m[0],
            b.distance_m[1],
            b.bearing_rad[0],
            b.bearing_rad[1],
            g.samples,
            g.end_error_m,
            g.along_track_m,
            g.cross_track_m,
            g.bearing_slope,
            g.first_turn_correct,
            g.teacher_followed
        );
    }
    f.write_all(text.as_bytes()).map_err(io(path))
}

/// What a validation step reports to the caller (for printing and charts).
pub struct Validation<'a> {
    /// Steps done.
    pub step: usize,
    /// Steps in the run.
    pub total_steps: usize,
    /// The step just taken.
    pub stats: &'a StepStats,
    /// Held-out figures.
    pub validation: &'a ValidationStats,
    /// Prompt grounding on held-out frames, when the run asks for it.
    pub grounding: Option<&'a GroundingStats>,
    /// Steps per second since this session started.
    pub steps_per_s: f64,
    /// The loss curves so far.
    pub log: &'a MetricsLog,
}

/// Trains `trainer` to its `total_steps` on `train`, validating on `val` every `run.every`
/// steps and at the end. At each validation it appends the bins, calls `report` (which may
/// draw charts), writes the metrics row, then the checkpoint and `policy.safetensors`, in
/// that order, into `run.out_dir`. The batches are drawn and decoded one ahead on a thread of
/// their own ([`crate::BatchPlan::prefetch`]), in the order [`Trainer::step`] draws them: the
/// weights are those of steps taken one by one.
pub fn train(
    trainer: &mut Trainer,
    run: &RunFile,
    train: &Sampler<'_>,
    val: &Sampler<'_>,
    mut report: impl FnMut(&Validation<'_>) -> Result<(), String>,
) -> Result<(), SessionError> {
    let mut log = MetricsLog::open(&run.out_dir, trainer.step)?;
    if trainer.step >= trainer.config.total_steps {
        return Ok(());
    }
    let (plan, rng) = (trainer.plan(), trainer.rng.clone());
    plan.prefetch(train, rng, |next| {
        steps(trainer, run, next, val, &mut log, &mut report)
    })
}

/// [`train`]'s loop, on the batches `next` draws.
fn steps(
    trainer: &mut Trainer,
    run: &RunFile,
    next: &mut dyn FnMut() -> Result<(HostBatch, SampleRng), DrawError>,
    val: &Sampler<'_>,
    log: &mut MetricsLog,
    report: &mut impl FnMut(&Validation<'_>) -> Result<(), String>,
) -> Result<(), SessionError> {
    let checkpoint = run.out_dir.join("checkpoint.safetensors");
    let start = Instant::now();
    let first = trainer.step;
    while trainer.step < trainer.config.total_steps {
        let what = format!("step {}", trainer.step);
        let s = next()
            .and_then(|(host, rng_after)| trainer.step_on(host, rng_after))
            .map_err(|source| SessionError::Step { what, source })?;
        log.train_curve.push((s.step, s.pose));
        let done = trainer.step;
        let mut row = format!(
            "{},{:e},{},{},{}",
            s.step, s.learning_rate, s.pose, s.smooth, s.collision
        );
        let validating = done.is_multiple_of(run.every) || done == trainer.config.total_steps;
        if !validating {
            // Empty held-out columns between J_col and J_clear, and after J_ground.
            let column = |name: &str| METRICS_HEADER.split(',').position(|c| c == name);
            let (col, clear, ground) = (column("j_col"), column("j_clear"), column("j_ground"));
            let total = METRICS_HEADER.split(',').count();
            let (before, after) = match (col, clear, ground) {
                (Some(a), Some(b), Some(c)) => (b - a - 1, total - c - 1),
                _ => unreachable!("METRICS_HEADER names j_col, j_clear and j_ground"),
            };
            row += &",".repeat(before);
            row += &format!(",{},{}", s.clearance, s.grounding);
            row += &",".repeat(after);
            log.row(&row)?;
            continue;
        }
        let v = trainer
            .validate(val, run.validation_batches, 0xda7a)
            .map_err(|source| SessionError::Step {
                what: "validation".into(),
                source,
            })?;
        log.val_curve.push((s.step, v.pose));
        let grounding = if run.grounding_frames > 0 {
            let config = GroundingConfig {
                max_frames: run.grounding_frames,
                ..GroundingConfig::default()
            };
            let g = trainer
                .grounding(val, &config)
                .map_err(|source| SessionError::Step {
                    what: "grounding".into(),
                    source,
                })?;
            (g.frames > 0).then_some(g)
        } else {
            None
        };
        let (g_rate, g_chance) = grounding
            .as_ref()
            .map_or((String::new(), String::new()), |g| {
                (g.rate().to_string(), g.chance().to_string())
            });
        let g = &v.geometry;
        row += &format!(
            ",{},{},{},{},{},{g_rate},{g_chance},{},{},{},{},{},{},{},{},{}",
            v.pose,
            v.smooth,
            v.collision,
            v.final_error_m,
            v.straight_final_error_m,
            g.along_track_m,
            g.cross_track_m,
            g.bearing_slope,
            g.first_turn_correct,
            g.teacher_followed,
            g.swerve_side_correct,
            g.swerve_gain,
            g.path_hits,
            s.clearance
        );
        row += &format!(",{}", s.grounding);
        row += &v.pointing.as_ref().map_or(",,,".into(), |p| {
            format!(",{},{},{}", p.objective, p.rate(), p.chance)
        });
        write_bins(&run.out_dir.join("validation_bins.csv"), done, &v.bins)?;
        report(&Validation {
            step: done,
            total_steps: trainer.config.total_steps,
            stats: &s,
            validation: &v,
            grounding: grounding.as_ref(),
            steps_per_s: (done - first) as f64 / start.elapsed().as_secs_f64().max(1e-9),
            log: &*log,
        })
        .map_err(SessionError::Report)?;
        log.row(&row)?;
        // The metrics row first: a run killed after the checkpoint has every row before it,
        // and a resumed run drops the rows after it (`MetricsLog::open`).
        log.flush()?;
        trainer.save(&checkpoint)?;
        // The policy alone, as `Policy::load` and `lelan act` / `eval` / `demo` read it (with
        // its text tower; frozen-CLIP runs load with `--clip`).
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
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_resumed_log_keeps_the_rows_before_its_step_only() {
        let dir = std::env::temp_dir().join(format!("lelan_metrics_{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let rows = format!(
            "{METRICS_HEADER}\n1,1e-4,0.9,0,0,,,,\n2,1e-4,0.8,0,0,0.7,0,0\n3,1e-4,0.6,0,0,,,,\n"
        );
        std::fs::write(dir.join("metrics.csv"), rows).expect("csv");
        let log = MetricsLog::open(&dir, 3).expect("resumes");
        assert_eq!(log.train_curve, vec![(1, 0.9), (2, 0.8)]);
        assert_eq!(log.val_curve, vec![(2, 0.7)]);
        let kept = std::fs::read_to_string(dir.join("metrics.csv")).expect("csv");
        assert_eq!(kept.lines().count(), 3, "header and steps 1, 2: {kept}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
