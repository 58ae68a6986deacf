//! A labeling run: which stage implementation each input (a simulator walk, a folder of
//! frames) uses, the frames to label, and the loop that labels them into a shard of our
//! dataset format, resuming where an interrupted run stopped (`lelan label`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::camera::{CameraError, CameraSpec};
use crate::format::FileError;
use crate::format::ours::{Shard, ShardWriter};
use crate::format::walk::{Walk, WalkTruth};

use super::chat::ChatEndpoint;
use super::degrade::{Degradation, DegradedSegments, NoisyDepth, WrongAttributes};
use super::depth::{DepthFiles, DepthFormat, DepthSource, read_png_millimetres};
use super::describe::{AttributeDescriber, ChatDescriber, Describer};
use super::instruct::{ChatInstructor, Instructor, TemplateInstructor};
use super::quality::Quality;
use super::segment::{CocoRleFiles, InstanceMasks, Segmenter, read_png16};
use super::teacher::{ImportedTeacher, import};
use super::{FrameInput, FrameLabels, LabelConfig, LabelError, Stages, label_frame};

/// Why a labeling run stopped; each variant names the file or setting.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    /// A stage failed (a broken endpoint, an unreadable side file under `strict`).
    #[error(transparent)]
    Label(#[from] LabelError),
    /// A walk, dataset or side file could not be read or written.
    #[error(transparent)]
    File(#[from] FileError),
    /// A camera spec is unusable.
    #[error(transparent)]
    Camera(#[from] CameraError),
    /// A frame could not be labeled.
    #[error("labeling {}: {source}", path.display())]
    Frame {
        /// The frame's image.
        path: PathBuf,
        /// Why.
        source: LabelError,
    },
    /// A frame image could not be decoded (under `strict`).
    #[error("reading {}: {source}", path.display())]
    Image {
        /// The image.
        path: PathBuf,
        /// Why.
        source: image::ImageError,
    },
    /// The inputs and stages do not fit together.
    #[error("{0}")]
    Input(String),
}

/// The describe stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DescribeChoice {
    /// A walk's own object attributes.
    Attributes,
    /// A VLM over an OpenAI-compatible endpoint (`LELAN_VLM_ENDPOINT`, `_MODEL`, `_API_KEY`).
    Vlm,
}

/// The instruct stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InstructChoice {
    /// The offline templates.
    Templates,
    /// An LLM over an OpenAI-compatible endpoint (`LELAN_LLM_ENDPOINT`, `_MODEL`, `_API_KEY`).
    Llm,
}

/// Which implementation each stage uses, and how its inputs are degraded. The defaults suit
/// walks: the walk's own masks, depth and attributes, the offline templates, nothing degraded.
#[derive(Debug, Clone, PartialEq)]
pub struct StageChoice {
    /// Segments a segmenter wrote: `<stem>.json` in COCO RLE result format (default for a
    /// walk: its instance masks).
    pub segments: Option<PathBuf>,
    /// Depth a depth estimator wrote, and its format (default for a walk: its true depth).
    pub depth: Option<(PathBuf, DepthFormat)>,
    /// The describe stage (default: attributes for a walk, the VLM for frames).
    pub describe: Option<DescribeChoice>,
    /// The instruct stage.
    pub instruct: InstructChoice,
    /// How the stages' inputs are degraded.
    pub degradation: Degradation,
}

impl Default for StageChoice {
    fn default() -> Self {
        Self {
            segments: None,
            depth: None,
            describe: None,
            instruct: InstructChoice::Templates,
            degradation: Degradation::default(),
        }
    }
}

/// One input with its camera: a simulator walk, or a folder of frames.
#[derive(Debug, Clone)]
pub struct LabelInput {
    /// The camera that took its frames.
    pub camera: CameraSpec,
    /// The walk, when it is one (its truth is the default segment, depth and describe
    /// stages).
    pub walk: Option<Walk>,
}

/// One frame to label and where its side files are.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelItem {
    /// Its sequence (the walk's folder name, or the sub-folder of a frame folder).
    pub sequence: String,
    /// Its index in the sequence.
    pub index: usize,
    /// The file stem side files are named by.
    pub stem: String,
    /// The image.
    pub image: PathBuf,
    /// Which input it belongs to.
    pub source: usize,
}

/// The frames of a walk, as input `source`: sequence = the walk's folder name, stems
/// `000000`, `000001`, …
pub fn walk_items(walk: &Walk, source: usize) -> Vec<LabelItem> {
    let sequence = walk
        .root
        .file_name()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    walk.frames
        .iter()
        .enumerate()
        .map(|(i, path)| LabelItem {
            sequence: sequence.clone(),
            index: i,
            stem: format!("{i:06}"),
            image: path.clone(),
            source,
        })
        .collect()
}

fn is_image(p: &Path) -> bool {
    matches!(
        p.extension()
            .and_then(|e| e.to_str())
            .map(str::to_lowercase)
            .as_deref(),
        Some("png" | "jpg" | "jpeg")
    )
}

/// The frames (PNG, JPEG) of a folder, as input `source`: each sub-folder a sequence, frames
/// indexed by their numeric stem (else their order), sorted by sequence and index.
pub fn folder_items(root: &Path, source: usize) -> Result<Vec<LabelItem>, JobError> {
    let mut items = Vec::new();
    let mut dirs = vec![root.to_path_buf()];
    while let Some(dir) = dirs.pop() {
        let mut entries: Vec<PathBuf> = std::fs::read_dir(&dir)
            .map_err(|e| LabelError::io(&dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .collect();
        entries.sort();
        let sequence = dir
            .strip_prefix(root)
            .unwrap_or(&dir)
            .to_string_lossy()
            .to_string();
        let mut k = 0;
        for p in &entries {
            if p.is_dir() {
                dirs.push(p.clone());
            } else if is_image(p) {
                let stem = p
                    .file_stem()
                    .map(|s| s.to_string_lossy().to_string())
                    .unwrap_or_default();
                items.push(LabelItem {
                    sequence: sequence.clone(),
                    index: stem.parse().unwrap_or(k),
                    stem,
                    image: p.clone(),
                    source,
                });
                k += 1;
            }
        }
    }
    items.sort_by(|a, b| (&a.sequence, a.index).cmp(&(&b.sequence, b.index)));
    Ok(items)
}

/// The stages of one input as `choice` says; a folder of frames has no truth to fall back
/// on, so it needs segments and depth.
pub fn build_stages(choice: &StageChoice, input: &LabelInput) -> Result<Stages, JobError> {
    let d = &choice.degradation;
    let kind = input.camera.depth_kind()?;
    let segment: Box<dyn Segmenter> = match (&choice.segments, &input.walk) {
        (Some(dir), _) => Box::new(DegradedSegments::new(
            CocoRleFiles { dir: dir.clone() },
            d.clone(),
        )),
        (None, Some(w)) => Box::new(DegradedSegments::new(
            InstanceMasks {
                dir: w.root.join("truth/instance"),
                min_pixels: 1,
            },
            d.clone(),
        )),
        (None, None) => {
            return Err(JobError::Input(
                "frames need segments (a folder of COCO RLE JSON per frame, --segments)".into(),
            ));
        }
    };
    let depth: Box<dyn DepthSource> = match (&choice.depth, &input.walk) {
        (Some((dir, format)), _) => Box::new(NoisyDepth::new(
            DepthFiles {
                dir: dir.clone(),
                format: *format,
                kind,
            },
            d.clone(),
        )),
        (None, Some(w)) => Box::new(NoisyDepth::new(
            DepthFiles {
                dir: w.root.join("truth/depth"),
                format: DepthFormat::PngMillimetres,
                kind,
            },
            d.clone(),
        )),
        (None, None) => {
            return Err(JobError::Input(
                "frames need depth (a folder of depth images per frame, --depth)".into(),
            ));
        }
    };
    let describe_choice = choice.describe.unwrap_or(if input.walk.is_some() {
        DescribeChoice::Attributes
    } else {
        DescribeChoice::Vlm
    });
    let describe: Box<dyn Describer> = match describe_choice {
        DescribeChoice::Attributes => {
            let truth = input
                .walk
                .as_ref()
                .map(|w| w.truth())
                .transpose()?
                .flatten()
                .ok_or_else(|| {
                    JobError::Input(
                        "describing by attributes needs a walk with truth/objects.json".into(),
                    )
                })?;
            Box::new(WrongAttributes::new(
                AttributeDescriber::new(&truth.objects),
                d.clone(),
            ))
        }
        DescribeChoice::Vlm => Box::new(WrongAttributes::new(
            ChatDescriber {
                endpoint: ChatEndpoint::from_env("VLM")?,
            },
            d.clone(),
        )),
    };
    let instruct: Box<dyn Instructor> = match choice.instruct {
        InstructChoice::Templates => Box::new(TemplateInstructor),
        InstructChoice::Llm => Box::new(ChatInstructor {
            endpoint: ChatEndpoint::from_env("LLM")?,
            count: 6,
        }),
    };
    Ok(Stages {
        segment,
        describe,
        instruct,
        depth,
    })
}

/// Adds frame `index`'s labels to `quality`, scored against the walk's true depth and masks.
pub fn score_against_truth(
    quality: &mut Quality,
    walk: &Walk,
    truth: &WalkTruth,
    index: usize,
    labels: &FrameLabels,
    config: &LabelConfig,
) -> Result<(), JobError> {
    if let Some(ft) = truth.poses.iter().find(|p| p.index == index) {
        let (_, _, depth) = read_png_millimetres(&walk.truth_depth(index))?;
        let (_, _, inst) = read_png16(&walk.truth_instance(index))?;
        quality.add(
            labels,
            ft,
            &truth.objects,
            &walk.record.camera,
            &depth,
            &inst,
            config.min_pixels,
        );
    }
    Ok(())
}

/// Where a labeling run stands, reported after every frame it labels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JobProgress {
    /// Frames of this shard handled so far, including those done before and skipped.
    pub position: usize,
    /// Frames of this shard.
    pub total: usize,
    /// Frames labeled in this run.
    pub labeled: usize,
    /// Objects kept in this run.
    pub objects: usize,
}

/// What a labeling run did.
#[derive(Debug, Clone, Default)]
pub struct JobReport {
    /// Frames labeled and written in this run.
    pub labeled: usize,
    /// Objects kept.
    pub objects: usize,
    /// Segments dropped, by why.
    pub dropped: BTreeMap<&'static str, usize>,
    /// Frames that could not be read or labeled, with why (empty under `strict`, which
    /// stops at the first).
    pub skipped: Vec<String>,
    /// Label quality against the walks' truth, when asked for.
    pub quality: Quality,
}

/// A labeling run over `items` of `inputs`.
pub struct LabelJob<'a> {
    /// The inputs, with their cameras.
    pub inputs: &'a [LabelInput],
    /// The frames to label, in order; each names its input.
    pub items: &'a [LabelItem],
    /// Thresholds and teacher settings.
    pub config: &'a LabelConfig,
    /// Teachers another planner wrote (`<stem>.json`), replacing ours where boxes overlap.
    pub teachers: Option<&'a Path>,
    /// Stop at the first frame that cannot be read or labeled instead of skipping it.
    pub strict: bool,
    /// Score the labels against the walks' truth.
    pub quality: bool,
}

impl LabelJob<'_> {
    /// The items of `shard`, in order.
    pub fn shard_items(&self, shard: Shard) -> Vec<&LabelItem> {
        self.items
            .iter()
            .enumerate()
            .filter(|(k, _)| shard.contains(*k))
            .map(|(_, i)| i)
            .collect()
    }

    /// Labels the items of `shard` that `writer` does not hold yet with `stages` (one set
    /// per input) and appends them. A missing or corrupt image or side file skips its frame
    /// unless `strict`; a broken endpoint or configuration stops the run, since every later
    /// frame would fail the same way.
    pub fn run(
        &self,
        stages: &mut [Stages],
        writer: &mut ShardWriter,
        shard: Shard,
        mut progress: impl FnMut(&JobProgress),
    ) -> Result<JobReport, JobError> {
        if stages.len() != self.inputs.len() {
            return Err(JobError::Input(format!(
                "{} stage sets for {} inputs",
                stages.len(),
                self.inputs.len()
            )));
        }
        let truths: Vec<Option<WalkTruth>> = self
            .inputs
            .iter()
            .map(|i| i.walk.as_ref().and_then(|w| w.truth().ok().flatten()))
            .collect();
        let mine = self.shard_items(shard);
        let mut report = JobReport::default();
        for (n, item) in mine.iter().enumerate() {
            if writer.is_done(&item.sequence, item.index) {
                continue;
            }
            let image = match image::open(&item.image) {
                Ok(i) => i.to_rgb8(),
                Err(e) if !self.strict => {
                    report
                        .skipped
                        .push(format!("{}: {e}", item.image.display()));
                    continue;
                }
                Err(source) => {
                    return Err(JobError::Image {
                        path: item.image.clone(),
                        source,
                    });
                }
            };
            let input = &self.inputs[item.source];
            let frame = FrameInput {
                sequence: &item.sequence,
                index: item.index,
                stem: &item.stem,
                image: &image,
                camera: &input.camera,
            };
            let mut labels = match label_frame(&frame, &mut stages[item.source], self.config) {
                Ok(l) => l,
                Err(e @ (LabelError::Bad { .. } | LabelError::Io { .. })) if !self.strict => {
                    report
                        .skipped
                        .push(format!("{}: {e}", item.image.display()));
                    continue;
                }
                Err(source) => {
                    return Err(JobError::Frame {
                        path: item.image.clone(),
                        source,
                    });
                }
            };
            if let Some(dir) = self.teachers {
                let path = dir.join(format!("{}.json", item.stem));
                if path.exists() {
                    let text =
                        std::fs::read_to_string(&path).map_err(|e| LabelError::io(&path, e))?;
                    let imported: Vec<ImportedTeacher> = serde_json::from_str(&text)
                        .map_err(|e| LabelError::bad(&path, e.to_string()))?;
                    if import(&mut labels.objects, &imported) > 0 {
                        labels.sources.teacher = format!("imported:{}", dir.display());
                    }
                }
            }
            report.objects += labels.objects.len();
            for d in &labels.dropped {
                *report.dropped.entry(d).or_default() += 1;
            }
            if let (true, Some(truth), Some(walk)) =
                (self.quality, &truths[item.source], &input.walk)
            {
                score_against_truth(
                    &mut report.quality,
                    walk,
                    truth,
                    item.index,
                    &labels,
                    self.config,
                )?;
            }
            writer.append(
                &image,
                &item.sequence,
                item.index,
                &input.camera,
                labels.objects,
                labels.sources,
            )?;
            report.labeled += 1;
            progress(&JobProgress {
                position: n + 1,
                total: mine.len(),
                labeled: report.labeled,
                objects: report.objects,
            });
        }
        Ok(report)
    }
}

/// Labels walks in memory (nothing written) with the walks' own stages degraded by
/// `degradation`, and scores the labels against their truth (`lelan bench --labels`).
pub fn label_walks_quality(
    walks: &[PathBuf],
    degradation: &Degradation,
) -> Result<Quality, JobError> {
    let config = LabelConfig::default();
    let mut quality = Quality::default();
    for root in walks {
        let walk = Walk::open(root)?;
        let truth = walk
            .truth()?
            .ok_or_else(|| JobError::Input(format!("{}: walk without truth/", root.display())))?;
        let input = LabelInput {
            camera: walk.record.camera.clone(),
            walk: Some(walk.clone()),
        };
        let choice = StageChoice {
            degradation: degradation.clone(),
            ..StageChoice::default()
        };
        let mut stages = build_stages(&choice, &input)?;
        for (i, path) in walk.frames.iter().enumerate() {
            let image = image::open(path)
                .map_err(|source| JobError::Image {
                    path: path.clone(),
                    source,
                })?
                .to_rgb8();
            let stem = format!("{i:06}");
            let frame = FrameInput {
                sequence: "walk",
                index: i,
                stem: &stem,
                image: &image,
                camera: &input.camera,
            };
            let labels = label_frame(&frame, &mut stages, &config)?;
            score_against_truth(&mut quality, &walk, &truth, i, &labels, &config)?;
        }
    }
    Ok(quality)
}
