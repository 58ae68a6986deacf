//! The run file of `lelan train` (TOML): trainer settings, datasets and where the run goes,
//! with the hold-out split of each dataset.
//!
//! Relative paths in a run file (datasets, `out_dir`, `init_from`, `frozen_text`) resolve
//! against a root: the run file's own folder unless the caller names another
//! ([`RunFile::read`]), so a committed recipe runs from wherever it is called.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use lelan_data::batch::SamplerConfig;
use lelan_data::format::official::{Frame, scan};
use lelan_data::format::official_split::{OfficialDataset, Split, split_frames};

use crate::TrainerConfig;

/// Why a run file or its datasets could not be used; each names the file or folder.
#[derive(Debug, thiserror::Error)]
pub enum RunFileError {
    /// The file could not be read.
    #[error("reading {}: {source}", path.display())]
    Read {
        /// The run file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not a valid run file (TOML syntax, an unknown field, a wrong type).
    #[error("parsing {}: {source}", path.display())]
    Parse {
        /// The run file.
        path: PathBuf,
        /// Why.
        source: Box<toml::de::Error>,
    },
    /// A value is out of its range, or a required part is missing.
    #[error("{}: {reason}", path.display())]
    Invalid {
        /// The run file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A dataset folder could not be read.
    #[error("reading {}: {reason}", path.display())]
    Dataset {
        /// The dataset folder.
        path: PathBuf,
        /// Why.
        reason: String,
    },
}

/// One dataset: ours (`kind = "ours"`) or the official layout (the official kind).
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetEntry {
    /// `ours`, or which official split rules apply: go_stanford4, sacson, go_stanford2,
    /// humanw, youtube.
    pub kind: String,
    /// Its folder, or a list of folders that share one weight (`path = ["a", "b"]`; each
    /// folder keeps its own hold-out split).
    #[serde(rename = "path", deserialize_with = "one_or_many")]
    pub paths: Vec<PathBuf>,
    /// Share of the samples drawn from this dataset, relative to the others' (default: all
    /// datasets weighted by their frame counts, i.e. uniform over frames as the official
    /// loader draws).
    pub weight: Option<f64>,
    /// Our format: the fraction of sequences (the last, sorted by name) held out (0.1).
    #[serde(default = "default_held_out")]
    pub held_out: f64,
    /// Keep only the objects whose teacher swerves: its last waypoint at least this far from
    /// the straight line to the object, metres (`OfficialObject::teacher_offset_m`), and that
    /// can be drawn as targets (within `max_target_distance_m`); frames left without an object
    /// are dropped. Such an entry re-weights frames of folders listed
    /// unfiltered too, so it adds to the training split only: validation stays the plain
    /// held-out frames. Default: every object.
    pub min_teacher_offset_m: Option<f64>,
}

impl DatasetEntry {
    /// The entry's folders, joined by `, ` (for messages).
    pub fn describe(&self) -> String {
        let names: Vec<String> = self.paths.iter().map(|p| p.display().to_string()).collect();
        names.join(", ")
    }
}

fn one_or_many<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<PathBuf>, D::Error> {
    #[derive(serde::Deserialize)]
    #[serde(untagged)]
    enum OneOrMany {
        One(PathBuf),
        Many(Vec<PathBuf>),
    }
    match <OneOrMany as serde::Deserialize>::deserialize(d)? {
        OneOrMany::One(p) => Ok(vec![p]),
        OneOrMany::Many(v) if v.is_empty() => {
            Err(serde::de::Error::custom("path = [] names no folder"))
        }
        OneOrMany::Many(v) => Ok(v),
    }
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
fn default_max_target_distance_m() -> f64 {
    SamplerConfig::default().max_distance_m
}

/// The run file.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunFile {
    /// Trainer settings (preset, batch_size, learning_rate, weight_decay, warmup_steps,
    /// total_steps, seed); defaults as `TrainerConfig::default()`.
    #[serde(default)]
    pub trainer: TrainerConfig,
    /// Datasets, concatenated and sampled uniformly over frames as the official loader does.
    #[serde(default)]
    pub dataset: Vec<DatasetEntry>,
    /// Where checkpoints, metrics.csv and loss.png go (default runs/lelan, under the root).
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
    /// beside the most a prompt-blind policy reaches (`crate::GroundingStats`).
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
    /// Share of the draws whose object, when a relation singles it out among objects of its
    /// kind in the frame, gets a relational prompt ("go to the chair on the left") instead of
    /// a stored one (`lelan_data::relation`; default 0: stored prompts only).
    #[serde(default)]
    pub relational_prompts: f64,
    /// Draw a relational prompt's kind first ("next to", "nearest", "on the left/right",
    /// uniformly over those that hold), then its phrasing; default false: uniformly over the
    /// phrasings, which asks "next to" (three phrasings) three times as often as a side.
    #[serde(default)]
    pub relational_by_kind: bool,
    /// Share of the draws whose prompt is reworded around the same description
    /// (`lelan_data::batch::PARAPHRASES`: "make your way to the red chair"; default 0).
    #[serde(default)]
    pub paraphrase_prompts: f64,
}

/// Frames of one split of every dataset of a run, with their sampling weights.
#[derive(Debug, Clone, Default)]
pub struct SplitFrames {
    /// The frames, dataset after dataset.
    pub frames: Vec<Frame>,
    /// Per-frame sampling weights (`None` when every dataset keeps the default: uniform over
    /// frames).
    pub weights: Option<Vec<f64>>,
    /// What was skipped and why (unreadable label lines, corrupt pickles), one line each.
    pub warnings: Vec<String>,
}

impl RunFile {
    /// Parses a run file's text; relative paths stay as written ([`RunFile::resolve`]).
    pub fn parse(text: &str) -> Result<Self, toml::de::Error> {
        toml::from_str(text)
    }

    /// Reads and checks `path`; its relative paths resolve against `root`, or the run file's
    /// own folder when `root` is `None`.
    pub fn read(path: &Path, root: Option<&Path>) -> Result<Self, RunFileError> {
        let text = std::fs::read_to_string(path).map_err(|source| RunFileError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let mut run = Self::parse(&text).map_err(|source| RunFileError::Parse {
            path: path.to_path_buf(),
            source: Box::new(source),
        })?;
        let invalid = |reason: String| RunFileError::Invalid {
            path: path.to_path_buf(),
            reason,
        };
        if run.dataset.is_empty() {
            return Err(invalid("no [[dataset]] given".into()));
        }
        if !(run.max_target_distance_m.is_finite() && run.max_target_distance_m > 0.0) {
            return Err(invalid(format!(
                "max_target_distance_m = {} must be a positive number of metres",
                run.max_target_distance_m
            )));
        }
        if !(0.0..=1.0).contains(&run.paraphrase_prompts) {
            return Err(invalid(format!(
                "paraphrase_prompts = {} must be a share between 0 and 1",
                run.paraphrase_prompts
            )));
        }
        if !(0.0..=1.0).contains(&run.relational_prompts) {
            return Err(invalid(format!(
                "relational_prompts = {} must be a share between 0 and 1",
                run.relational_prompts
            )));
        }
        for d in &run.dataset {
            if let Some(w) = d.weight
                && !(w.is_finite() && w >= 0.0)
            {
                return Err(invalid(format!(
                    "dataset {}: weight {w} must be ≥ 0",
                    d.describe()
                )));
            }
            if !(0.0..1.0).contains(&d.held_out) {
                return Err(invalid(format!(
                    "dataset {}: held_out = {} must be in [0, 1)",
                    d.describe(),
                    d.held_out
                )));
            }
            if let Some(m) = d.min_teacher_offset_m
                && !(m.is_finite() && m >= 0.0)
            {
                return Err(invalid(format!(
                    "dataset {}: min_teacher_offset_m = {m} must be a distance ≥ 0 m",
                    d.describe()
                )));
            }
        }
        let root = match root {
            Some(root) => root.to_path_buf(),
            None => path.parent().unwrap_or(Path::new("")).to_path_buf(),
        };
        run.resolve(&root);
        Ok(run)
    }

    /// Joins every relative path of the run (datasets, `out_dir`, `init_from`,
    /// `trainer.frozen_text`) to `root`; absolute paths stay.
    pub fn resolve(&mut self, root: &Path) {
        let join = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = root.join(&*p);
            }
        };
        for d in &mut self.dataset {
            d.paths.iter_mut().for_each(join);
        }
        join(&mut self.out_dir);
        if let Some(p) = &mut self.init_from {
            join(p);
        }
        if let Some(p) = &mut self.trainer.frozen_text {
            join(p);
        }
    }

    /// The frames of `split` over every dataset.
    pub fn frames(&self, split: Split) -> Result<SplitFrames, RunFileError> {
        let mut out = SplitFrames::default();
        let mut weights = Vec::new();
        for d in &self.dataset {
            if d.min_teacher_offset_m.is_some() && split == Split::Test {
                continue;
            }
            let part = dataset_frames(d, split, self.max_target_distance_m, &mut out.warnings)?;
            let w = d.weight.unwrap_or(part.len() as f64);
            let per_frame = if part.is_empty() {
                0.0
            } else {
                w / part.len() as f64
            };
            weights.extend(std::iter::repeat_n(per_frame, part.len()));
            out.frames.extend(part);
        }
        let mixed = self.dataset.iter().any(|d| d.weight.is_some());
        out.weights = mixed.then_some(weights);
        Ok(out)
    }
}

/// The frames of one dataset entry in one split, folder after folder, filtered by its
/// `min_teacher_offset_m` (targets within `max_distance_m`). Ours holds out the last `held_out` of each folder's sequences
/// sorted by name (at least one stays for training); the official layout follows the official
/// split rules of its kind.
pub fn dataset_frames(
    d: &DatasetEntry,
    split: Split,
    max_distance_m: f64,
    warnings: &mut Vec<String>,
) -> Result<Vec<Frame>, RunFileError> {
    let mut frames = Vec::new();
    for path in &d.paths {
        frames.extend(folder_frames(d, path, split, warnings)?);
    }
    if let Some(min_m) = d.min_teacher_offset_m {
        frames.retain_mut(|f| {
            f.objects.retain(|o| {
                let [x, _, z] = o.pose_median;
                x.hypot(z) <= max_distance_m && o.teacher_offset_m().is_some_and(|m| m >= min_m)
            });
            !f.objects.is_empty()
        });
    }
    Ok(frames)
}

fn folder_frames(
    d: &DatasetEntry,
    path: &Path,
    split: Split,
    warnings: &mut Vec<String>,
) -> Result<Vec<Frame>, RunFileError> {
    let failed = |reason: String| RunFileError::Dataset {
        path: path.to_path_buf(),
        reason,
    };
    if d.kind == "ours" {
        let report = lelan_data::format::ours::read_dataset(path, false, false)
            .map_err(|e| failed(e.to_string()))?;
        if let Some(first) = report.bad_lines.first() {
            warnings.push(format!(
                "{}: {} unreadable label lines skipped (first: {first})",
                path.display(),
                report.bad_lines.len(),
            ));
        }
        let mut sequences: Vec<&str> = report.frames.iter().map(|f| f.sequence.as_str()).collect();
        sequences.sort_unstable();
        sequences.dedup();
        let held = ((sequences.len() as f64 * d.held_out).round() as usize)
            .min(sequences.len().saturating_sub(1));
        let test: HashSet<&str> = sequences[sequences.len() - held..]
            .iter()
            .copied()
            .collect();
        let keep = |f: &&Frame| test.contains(f.sequence.as_str()) == (split == Split::Test);
        return Ok(report.frames.iter().filter(keep).cloned().collect());
    }
    let kind = OfficialDataset::from_key(&d.kind).ok_or_else(|| {
        failed(format!(
            "unknown dataset kind `{}` (ours, go_stanford4, sacson, go_stanford2, humanw, youtube)",
            d.kind
        ))
    })?;
    let report = scan(path, false).map_err(|e| failed(e.to_string()))?;
    if let Some(first) = report.corrupt.first() {
        warnings.push(format!(
            "{}: {} corrupt pickles skipped (first: {first})",
            path.display(),
            report.corrupt.len(),
        ));
    }
    Ok(split_frames(kind, path, &report.frames, split)
        .into_iter()
        .cloned()
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_files_take_defaults_and_reject_typos() {
        let run = RunFile::parse("[[dataset]]\nkind = \"youtube\"\npath = \"/data/yt\"\n")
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
        let near = RunFile::parse(
            "max_target_distance_m = 4.0\n[[dataset]]\nkind = \"ours\"\npath = \"x\"\n",
        )
        .expect("run file with a target limit");
        assert_eq!(near.max_target_distance_m, 4.0);
        // The near-target radius of J_clear also under its first name (points left out).
        let first_name = RunFile::parse(
            "[trainer]\nclearance_target_free_m = 0.5\n[[dataset]]\nkind = \"ours\"\npath = \"x\"\n",
        )
        .expect("run file with the radius's first name");
        assert_eq!(
            (
                first_name.trainer.clearance_near_target_radius_m,
                first_name.trainer.clearance_near_target_m
            ),
            (0.5, 0.0)
        );
        assert!(
            (run.trainer.learning_rate - 1e-4).abs() < 1e-20
                && (run.trainer.weight_decay - 0.01).abs() < 1e-20
        );
        let typo = RunFile::parse(
            "[trainer]\nbatchsize = 8\n[[dataset]]\nkind = \"youtube\"\npath = \"x\"\n",
        );
        assert!(
            typo.expect_err("unknown field")
                .to_string()
                .contains("batchsize")
        );
        let top_typo = RunFile::parse("evry = 5\n[[dataset]]\nkind = \"ours\"\npath = \"x\"\n");
        assert!(
            top_typo
                .expect_err("unknown field")
                .to_string()
                .contains("evry")
        );
    }

    #[test]
    fn relative_paths_resolve_against_the_run_files_folder_or_the_given_root() {
        let dir = std::env::temp_dir().join(format!("lelan-run-file-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("recipes")).expect("scratch folder");
        let file = dir.join("recipes/ft.toml");
        std::fs::write(
            &file,
            "out_dir = \"ft\"\ninit_from = \"pt/checkpoint.safetensors\"\n\
             [trainer]\nfrozen_text = \"/models/clip.safetensors\"\n\
             [[dataset]]\nkind = \"ours\"\npath = \"labeled\"\n\
             [[dataset]]\nkind = \"ours\"\npath = \"/abs/labeled\"\n",
        )
        .expect("run file written");
        let beside = RunFile::read(&file, None).expect("valid run file");
        let recipes = dir.join("recipes");
        assert_eq!(beside.out_dir, recipes.join("ft"));
        assert_eq!(
            beside.init_from,
            Some(recipes.join("pt/checkpoint.safetensors"))
        );
        assert_eq!(beside.dataset[0].paths, [recipes.join("labeled")]);
        assert_eq!(beside.dataset[1].paths, [PathBuf::from("/abs/labeled")]);
        assert_eq!(
            beside.trainer.frozen_text,
            Some(PathBuf::from("/models/clip.safetensors"))
        );
        // The older name of the key reads the same.
        let old = dir.join("recipes/old.toml");
        std::fs::write(
            &old,
            "out_dir = \"ft\"\n[trainer]\nfrozen_clip = \"/models/clip.safetensors\"\n\
             [[dataset]]\nkind = \"ours\"\npath = \"labeled\"\n",
        )
        .expect("run file written");
        let read = RunFile::read(&old, None).expect("valid run file");
        assert_eq!(read.trainer.frozen_text, beside.trainer.frozen_text);
        let work = Path::new("/work/run");
        let rooted = RunFile::read(&file, Some(work)).expect("valid run file");
        assert_eq!(rooted.out_dir, work.join("ft"));
        assert_eq!(rooted.dataset[0].paths, [work.join("labeled")]);
        assert_eq!(rooted.dataset[1].paths, [PathBuf::from("/abs/labeled")]);
        // Bad values are refused naming the file.
        std::fs::write(
            &file,
            "max_target_distance_m = -1.0\n[[dataset]]\nkind = \"ours\"\npath = \"x\"\n",
        )
        .expect("run file written");
        let err = RunFile::read(&file, None)
            .expect_err("negative distance")
            .to_string();
        assert!(
            err.contains("ft.toml") && err.contains("max_target_distance_m = -1"),
            "{err}"
        );
        std::fs::write(&file, "out_dir = \"x\"\n").expect("run file written");
        let err = RunFile::read(&file, None)
            .expect_err("no dataset")
            .to_string();
        assert!(
            err.contains("ft.toml") && err.contains("[[dataset]]"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn the_committed_recipe_runs_as_committed_under_any_work_folder() {
        // weights/reproduce.sh trains with `--root WORK`: every path of both run files lands
        // in WORK, and fine-tuning starts from the checkpoint pre-training writes.
        let weights = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../weights");
        let work = Path::new("/any/work");
        let pre = RunFile::read(&weights.join("pretrain.toml"), Some(work)).expect("pretrain.toml");
        let fine =
            RunFile::read(&weights.join("finetune.toml"), Some(work)).expect("finetune.toml");
        for run in [&pre, &fine] {
            assert!(run.out_dir.starts_with(work), "{}", run.out_dir.display());
            for d in run.dataset.iter().flat_map(|d| &d.paths) {
                assert!(d.starts_with(work), "{}", d.display());
            }
        }
        assert_eq!(
            fine.init_from,
            Some(pre.out_dir.join("checkpoint.safetensors"))
        );
        assert_ne!(pre.out_dir, fine.out_dir);
        assert_eq!(pre.dataset, fine.dataset);
        assert_eq!(
            (pre.trainer.collision_weight, fine.trainer.collision_weight),
            (0.0, 10.0)
        );
        // Every committed run file of the recipe reads, and stays inside the work folder.
        let mut files = 0;
        for entry in std::fs::read_dir(&weights).expect("weights/") {
            let path = entry.expect("entry").path();
            if path.extension().is_some_and(|e| e == "toml") {
                let run = RunFile::read(&path, Some(work)).expect("committed run file");
                let inside = run
                    .dataset
                    .iter()
                    .flat_map(|d| &d.paths)
                    .chain([&run.out_dir]);
                for p in inside.chain(run.init_from.as_ref()) {
                    assert!(p.starts_with(work), "{}: {}", path.display(), p.display());
                }
                files += 1;
            }
        }
        assert!(files >= 6, "{files} run files");
    }

    #[test]
    fn a_teacher_offset_filter_keeps_the_swerving_objects_for_training_only() {
        use lelan_data::camera::{CameraSpec, Pinhole};
        use lelan_data::format::ours::{ImageFormat, Shard, ShardWriter};
        use lelan_data::label::{ObjectLabel, Sources};
        let dir = std::env::temp_dir().join(format!("lelan-run-filter-{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        let camera = CameraSpec::pinhole(&Pinhole::from_hfov(8, 8, 90.0), 0.5, 0.0);
        let sources = Sources {
            segment: "s".into(),
            describe: "d".into(),
            instruct: "i".into(),
            depth: "z".into(),
            teacher: "t".into(),
        };
        // Objects straight ahead 2 m away whose teachers end 0.1, 0.5 or 0.35 m to the left,
        // or that have none; one 12 m away (beyond the default 10 m target limit).
        let object = |left_m: Option<f64>| ObjectLabel {
            bbox: [1, 2, 1, 2],
            pose_median: [0.0, 0.3, if left_m == Some(0.6) { 12.0 } else { 2.0 }],
            description: "red chair".into(),
            prompts: vec!["go to the red chair".into()],
            teacher: left_m.map(|l| vec![[1.0 / 0.12, l / 0.12]]),
            obstacles_m: Vec::new(),
            area_px: 1,
            score: 1.0,
            instance: None,
        };
        let image = image::RgbImage::new(8, 8);
        for (folder, lefts) in [
            (
                "a",
                vec![vec![Some(0.1), Some(0.5)], vec![None], vec![Some(0.35)]],
            ),
            ("b", vec![vec![Some(0.2), Some(0.6)], vec![Some(0.4), None]]),
        ] {
            let mut w = ShardWriter::open(&dir.join(folder), Shard::ALL, ImageFormat::Png)
                .expect("dataset");
            for (k, objects) in lefts.into_iter().enumerate() {
                let objects = objects.into_iter().map(object).collect();
                w.append(
                    &image,
                    &format!("s{k}"),
                    0,
                    &camera,
                    objects,
                    sources.clone(),
                )
                .expect("frame written");
            }
        }
        let file = dir.join("run.toml");
        std::fs::write(
            &file,
            "[[dataset]]\nkind = \"ours\"\npath = \"a\"\nheld_out = 0.0\n\
             [[dataset]]\nkind = \"ours\"\npath = [\"a\", \"b\"]\nheld_out = 0.0\n\
             min_teacher_offset_m = 0.3\nweight = 2.0\n",
        )
        .expect("run file written");
        let run = RunFile::read(&file, None).expect("valid run file");
        assert_eq!(run.dataset[1].paths, [dir.join("a"), dir.join("b")]);
        let train = run.frames(Split::Train).expect("frames");
        // Three frames of `a` unfiltered, then the swerving objects of both folders: 0.5 m
        // and 0.35 m in `a`, 0.4 m in `b` (the one 12 m away and the one without a teacher
        // dropped).
        let kept: Vec<Vec<Option<f64>>> = train
            .frames
            .iter()
            .map(|f| f.objects.iter().map(|o| o.teacher_offset_m()).collect())
            .collect();
        let near = |a: Option<f64>, b: f64| a.is_some_and(|a| (a - b).abs() < 1e-9);
        assert_eq!(kept.len(), 6, "{kept:?}");
        assert!(kept[0].len() == 2 && kept[1] == [None] && near(kept[2][0], 0.35));
        assert!(near(kept[3][0], 0.5) && kept[3].len() == 1);
        assert!(near(kept[4][0], 0.35) && near(kept[5][0], 0.4) && kept[5].len() == 1);
        // The filtered entry's weight 2 spreads over its three frames; the plain one keeps
        // its default weight, its frame count (3).
        let w = train.weights.expect("mixed weights");
        assert_eq!(w, [1.0, 1.0, 1.0, 2.0 / 3.0, 2.0 / 3.0, 2.0 / 3.0]);
        // Validation is the plain entries' held-out frames only.
        let test = run.frames(Split::Test).expect("frames");
        assert!(test.frames.is_empty());
        std::fs::write(
            &file,
            "[[dataset]]\nkind = \"ours\"\npath = \"a\"\nmin_teacher_offset_m = -1.0\n",
        )
        .expect("run file written");
        let err = RunFile::read(&file, None)
            .expect_err("negative")
            .to_string();
        assert!(err.contains("min_teacher_offset_m = -1"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
