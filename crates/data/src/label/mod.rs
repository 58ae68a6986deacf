//! The LeLaN labeling pipeline over action-free egocentric video: segment → describe →
//! instruct, depth → masked-median pose (projected to the level camera frame), and a
//! collision-avoiding teacher trajectory, each stage behind a small trait with a real
//! implementation (files a segmenter or depth estimator wrote, OpenAI-compatible chat
//! endpoints, the offline template instructor, and a simulator walk's own masks, depth and
//! attributes). [`degrade`] wraps stages with noise so label quality can be measured
//! ([`quality`]).

pub mod chat;
pub mod degrade;
pub mod depth;
pub mod describe;
pub mod instruct;
pub mod job;
pub mod quality;
pub mod segment;
pub mod teacher;

use std::path::Path;

use image::RgbImage;
use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::camera::{CameraError, CameraSpec, masked_median, point_cloud};
use depth::DepthSource;
use describe::Describer;
use instruct::Instructor;
use segment::Segmenter;
use teacher::TeacherConfig;

/// Why labeling a frame failed.
#[derive(Debug, thiserror::Error)]
pub enum LabelError {
    /// A file could not be read or written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        error: std::io::Error,
    },
    /// A file's content is not what the stage expects.
    #[error("{path}: {reason}")]
    Bad {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// A chat endpoint failed or answered nonsense.
    #[error("{endpoint}: {reason}")]
    Http {
        /// The URL.
        endpoint: String,
        /// What happened.
        reason: String,
    },
    /// A stage is configured wrongly.
    #[error("{0}")]
    Config(String),
    /// The camera spec is unusable.
    #[error(transparent)]
    Camera(#[from] CameraError),
}

impl LabelError {
    /// An I/O error on `path`.
    pub fn io(path: &Path, error: std::io::Error) -> Self {
        Self::Io {
            path: path.display().to_string(),
            error,
        }
    }

    /// Bad content in `path`.
    pub fn bad(path: &Path, reason: impl Into<String>) -> Self {
        Self::Bad {
            path: path.display().to_string(),
            reason: reason.into(),
        }
    }
}

/// One frame handed to the stages.
#[derive(Debug, Clone, Copy)]
pub struct FrameInput<'a> {
    /// Sequence (video) name.
    pub sequence: &'a str,
    /// Frame index in the sequence.
    pub index: usize,
    /// File stem that per-frame side files (masks, depth) are named by.
    pub stem: &'a str,
    /// The image.
    pub image: &'a RgbImage,
    /// Its camera.
    pub camera: &'a CameraSpec,
}

/// The stages of a labeling run.
pub struct Stages {
    /// Masks and boxes.
    pub segment: Box<dyn Segmenter>,
    /// Descriptions.
    pub describe: Box<dyn Describer>,
    /// Prompts.
    pub instruct: Box<dyn Instructor>,
    /// Depth.
    pub depth: Box<dyn DepthSource>,
}

/// Thresholds of a labeling run (defaults: the official pipeline's where it has one).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LabelConfig {
    /// Smallest mask labeled, pixels.
    pub min_pixels: usize,
    /// Smallest segmenter score kept.
    pub min_score: f32,
    /// Objects farther than this are dropped, metres (the official loader's 10 m).
    pub max_distance_m: f64,
    /// Obstacle points are those this high above the floor or higher, metres.
    pub obstacle_min_height_m: f64,
    /// … and at most this high (the robot's top), metres.
    pub obstacle_max_height_m: f64,
    /// The teacher planner.
    pub teacher: TeacherConfig,
}

impl Default for LabelConfig {
    fn default() -> Self {
        Self {
            min_pixels: 60,
            min_score: 0.3,
            max_distance_m: 10.0,
            obstacle_min_height_m: 0.05,
            obstacle_max_height_m: 1.0,
            teacher: TeacherConfig::default(),
        }
    }
}

/// The label of one object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectLabel {
    /// `[top, bottom, left, right]`, pixels (the official box order).
    pub bbox: [usize; 4],
    /// Masked point-cloud median in the level camera frame (x right, y down along gravity,
    /// z forward along the floor), metres: the official `pose_median` with the camera's pitch
    /// undone, so `(x, z)` is the object's place on the floor.
    pub pose_median: [f64; 3],
    /// What the describe stage said.
    pub description: String,
    /// Prompts from the instruct stage.
    pub prompts: Vec<String>,
    /// Teacher waypoints (forward, left) / 0.12 m; `None` when every candidate collided.
    pub teacher: Option<Vec<[f64; 2]>>,
    /// The obstacle points in the corridor to the object ([`teacher::corridor_points`]),
    /// robot frame `(forward, left)`, metres; empty unless `[teacher] keep_obstacles`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub obstacles_m: Vec<[f64; 2]>,
    /// Mask area, pixels.
    pub area_px: usize,
    /// Segmenter score.
    pub score: f32,
    /// Instance id from the segment source, when it has one (simulator masks).
    pub instance: Option<u16>,
}

/// Where a frame's labels came from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Sources {
    /// Segment stage.
    pub segment: String,
    /// Describe stage.
    pub describe: String,
    /// Instruct stage.
    pub instruct: String,
    /// Depth stage.
    pub depth: String,
    /// Teacher.
    pub teacher: String,
}

/// A labeled frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameLabels {
    /// Objects kept.
    pub objects: Vec<ObjectLabel>,
    /// Segments dropped, with why ("small", "score", "no depth", "far", "no description",
    /// "no prompts").
    pub dropped: Vec<&'static str>,
    /// Stage sources.
    pub sources: Sources,
}

/// Side of the grid cells of [`obstacle_cells`], metres.
pub const OBSTACLE_CELL_M: f64 = 0.05;

/// The obstacle points a teacher plans around: the level-frame points (x right, y down, z
/// forward; `None` without depth) outside `skip` (the target's mask) that stand between
/// `obstacle_min_height_m` and `obstacle_max_height_m` above the floor of a camera
/// `camera_height_m` high and within 4 m, as the centres of the [`OBSTACLE_CELL_M`] cells they
/// fall in, robot frame `(forward, left)` metres, sorted, each once.
pub fn obstacle_cells(
    level: &[Option<Point3<f64>>],
    skip: &[bool],
    camera_height_m: f64,
    config: &LabelConfig,
) -> Vec<[f64; 2]> {
    let cell = |p: &Point3<f64>| {
        (
            (p.z / OBSTACLE_CELL_M).round() as i32,
            (-p.x / OBSTACLE_CELL_M).round() as i32,
        )
    };
    let obstacle = |p: &Point3<f64>| {
        let up = camera_height_m - p.y;
        up >= config.obstacle_min_height_m
            && up <= config.obstacle_max_height_m
            && p.z.hypot(p.x) < 4.0
    };
    let mut cells: Vec<(i32, i32)> = level
        .iter()
        .zip(skip)
        .filter_map(|(p, &m)| p.as_ref().filter(|p| !m && obstacle(p)).map(cell))
        .collect();
    cells.sort_unstable();
    cells.dedup();
    cells
        .into_iter()
        .map(|(f, l)| [f as f64 * OBSTACLE_CELL_M, l as f64 * OBSTACLE_CELL_M])
        .collect()
}

/// Labels one frame.
pub fn label_frame(
    frame: &FrameInput,
    stages: &mut Stages,
    config: &LabelConfig,
) -> Result<FrameLabels, LabelError> {
    let camera = frame.camera.camera_model()?;
    let (w, h) = camera.size();
    if (w, h) != (frame.image.width() as usize, frame.image.height() as usize) {
        return Err(LabelError::Config(format!(
            "frame {}/{} is {}×{}, its camera {w}×{h}",
            frame.sequence,
            frame.index,
            frame.image.width(),
            frame.image.height()
        )));
    }
    let segments = stages.segment.segment(frame)?;
    let depth = stages.depth.depth(frame)?;
    let points = point_cloud(camera.as_ref(), &depth.metres, depth.kind);
    let level: Vec<Option<Point3<f64>>> = points
        .iter()
        .map(|p| p.map(|p| frame.camera.level_from_camera(&p)))
        .collect();
    let height = frame.camera.height_m as f64;
    let mut out = FrameLabels {
        objects: Vec::new(),
        dropped: Vec::new(),
        sources: Sources {
            segment: stages.segment.source(),
            describe: stages.describe.source(),
            instruct: stages.instruct.source(),
            depth: stages.depth.source(),
            teacher: "sampling-planner".into(),
        },
    };
    for segment in &segments {
        let area = segment.mask.area();
        if area < config.min_pixels {
            out.dropped.push("small");
            continue;
        }
        if segment.score < config.min_score {
            out.dropped.push("score");
            continue;
        }
        let Some(pose) = masked_median(&level, &segment.mask.bits) else {
            out.dropped.push("no depth");
            continue;
        };
        if pose.x.hypot(pose.z) > config.max_distance_m {
            out.dropped.push("far");
            continue;
        }
        let Some(bbox) = segment.mask.bbox() else {
            out.dropped.push("small");
            continue;
        };
        let [top, bottom, left, right] = bbox;
        let crop = image::imageops::crop_imm(
            frame.image,
            left as u32,
            top as u32,
            (right - left) as u32,
            (bottom - top) as u32,
        )
        .to_image();
        let Some(description) = stages.describe.describe(&crop, segment, frame)? else {
            out.dropped.push("no description");
            continue;
        };
        let prompts = stages.instruct.instruct(&description)?;
        if prompts.is_empty() {
            out.dropped.push("no prompts");
            continue;
        }
        let obstacles = obstacle_cells(&level, &segment.mask.bits, height, config);
        let goal = [pose.z, -pose.x];
        let teacher = teacher::plan(goal, &obstacles, &config.teacher);
        let obstacles_m = if config.teacher.keep_obstacles {
            teacher::corridor_points(goal, &obstacles)
        } else {
            Vec::new()
        };
        out.objects.push(ObjectLabel {
            bbox,
            pose_median: [pose.x, pose.y, pose.z],
            description,
            prompts,
            teacher,
            obstacles_m,
            area_px: area,
            score: segment.score,
            instance: segment.instance,
        });
    }
    Ok(out)
}
