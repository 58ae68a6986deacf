//! Our dataset format: shards of frames (JPEG or PNG) with one JSON line of labels per frame.
//!
//! ```text
//! DATASET/
//!   dataset.json                       {"schema": "lelan-rs-dataset/1"}
//!   shard-00000-of-00004/
//!     frames/<sequence>/<index:08>.jpg
//!     labels.jsonl                     one FrameRecord per line, in labeling order
//! ```
//!
//! Each line carries the schema version, the frame's key and camera, the SHA-256 of its
//! image file, and its objects (box, pose, description, prompts, teacher, the source of every
//! label). Labeling is resumable: an image is written under a temporary name and renamed, then
//! its line is appended and synced; a run killed at any point leaves at most a partial last
//! line, which [`ShardWriter::open`] cuts off, and frames already in the file are skipped —
//! nothing is written twice or lost. `--shard i/n` labels every n-th frame starting at i, so
//! many machines can label one corpus into one dataset folder.

use std::collections::HashSet;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use image::RgbImage;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::camera::CameraSpec;
use crate::format::official::{Frame, OfficialObject};
use crate::label::{ObjectLabel, Sources};

/// Format tag of `dataset.json`.
pub const DATASET_SCHEMA: &str = "lelan-rs-dataset/1";
/// Version of each line's layout.
pub const RECORD_VERSION: u32 = 1;

/// Which part of a corpus a labeling run takes: frames `k` with `k % count == index`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    /// This shard, `0..count`.
    pub index: usize,
    /// Number of shards.
    pub count: usize,
}

impl Shard {
    /// The whole corpus.
    pub const ALL: Shard = Shard { index: 0, count: 1 };

    /// Parses `i/n`.
    pub fn parse(s: &str) -> Result<Self, String> {
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| format!("shard {s:?} is not i/n"))?;
        let (index, count) = (
            i.trim()
                .parse::<usize>()
                .map_err(|_| format!("shard {s:?}: {i:?} is not a number"))?,
            n.trim()
                .parse::<usize>()
                .map_err(|_| format!("shard {s:?}: {n:?} is not a number"))?,
        );
        if count == 0 || index >= count {
            return Err(format!("shard {s:?}: need 0 ≤ i < n"));
        }
        Ok(Self { index, count })
    }

    /// Whether the `k`-th frame of the corpus is in this shard.
    pub fn contains(&self, k: usize) -> bool {
        k % self.count == self.index
    }

    /// Folder name of the shard.
    pub fn folder(&self) -> String {
        format!("shard-{:05}-of-{:05}", self.index, self.count)
    }
}

/// One line of `labels.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    /// [`RECORD_VERSION`].
    pub version: u32,
    /// Sequence (video) name.
    pub sequence: String,
    /// Frame index in the sequence.
    pub index: usize,
    /// Image path relative to the shard folder.
    pub image: String,
    /// SHA-256 of the image file, hex.
    pub sha256: String,
    /// The camera.
    pub camera: CameraSpec,
    /// Objects.
    pub objects: Vec<ObjectLabel>,
    /// Where the labels came from.
    pub sources: Sources,
}

/// Image file format of a shard's frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    /// JPEG, quality 95.
    Jpeg,
    /// PNG (lossless).
    Png,
}

/// Errors of our format.
pub use super::FileError as DatasetError;

fn io(path: &Path) -> impl Fn(std::io::Error) -> DatasetError + '_ {
    move |error| DatasetError::Io {
        path: path.to_path_buf(),
        error,
    }
}

/// Hex SHA-256 of bytes.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Appends labeled frames to one shard of a dataset, resuming where an earlier run stopped.
pub struct ShardWriter {
    dir: PathBuf,
    labels: File,
    done: HashSet<(String, usize)>,
    format: ImageFormat,
    /// Bytes cut off the end of `labels.jsonl` when opening (a partial line from a killed run).
    pub truncated_bytes: u64,
}

impl ShardWriter {
    /// Opens (or creates) `root/<shard folder>`, cutting off a partial last line and noting
    /// the frames already labeled.
    pub fn open(root: &Path, shard: Shard, format: ImageFormat) -> Result<Self, DatasetError> {
        std::fs::create_dir_all(root).map_err(io(root))?;
        let meta = root.join("dataset.json");
        if !meta.exists() {
            let tmp = root.join(format!(".dataset.json.{}", std::process::id()));
            std::fs::write(&tmp, format!("{{\"schema\": \"{DATASET_SCHEMA}\"}}\n"))
                .map_err(io(&tmp))?;
            std::fs::rename(&tmp, &meta).map_err(io(&meta))?;
        } else {
            check_schema(root)?;
        }
        let dir = root.join(shard.folder());
        std::fs::create_dir_all(dir.join("frames")).map_err(io(&dir))?;
        let path = dir.join("labels.jsonl");
        let mut done = HashSet::new();
        let mut truncated_bytes = 0;
        if path.exists() {
            let bytes = std::fs::read(&path).map_err(io(&path))?;
            let keep = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
            if keep < bytes.len() {
                truncated_bytes = (bytes.len() - keep) as u64;
                let f = OpenOptions::new()
                    .write(true)
                    .open(&path)
                    .map_err(io(&path))?;
                f.set_len(keep as u64).map_err(io(&path))?;
                f.sync_all().map_err(io(&path))?;
            }
            for (n, line) in String::from_utf8_lossy(&bytes[..keep]).lines().enumerate() {
                let r: FrameRecord =
                    serde_json::from_str(line).map_err(|e| DatasetError::Format {
                        path: path.clone(),
                        reason: format!("line {}: {e}", n + 1),
                    })?;
                done.insert((r.sequence, r.index));
            }
        }
        let labels = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(io(&path))?;
        Ok(Self {
            dir,
            labels,
            done,
            format,
            truncated_bytes,
        })
    }

    /// Whether this frame is already in the shard.
    pub fn is_done(&self, sequence: &str, index: usize) -> bool {
        self.done.contains(&(sequence.to_string(), index))
    }

    /// Frames in the shard.
    pub fn len(&self) -> usize {
        self.done.len()
    }

    /// Whether the shard has no frames yet.
    pub fn is_empty(&self) -> bool {
        self.done.is_empty()
    }

    /// Writes the image and appends its line (synced); a frame already present is skipped.
    pub fn append(
        &mut self,
        image: &RgbImage,
        sequence: &str,
        index: usize,
        camera: &CameraSpec,
        objects: Vec<ObjectLabel>,
        sources: Sources,
    ) -> Result<bool, DatasetError> {
        if self.is_done(sequence, index) {
            return Ok(false);
        }
        let ext = match self.format {
            ImageFormat::Jpeg => "jpg",
            ImageFormat::Png => "png",
        };
        let seq_dir = if sequence.is_empty() {
            "_".to_string()
        } else {
            sequence.replace(['/', '\\'], "_")
        };
        let rel = format!("frames/{seq_dir}/{index:08}.{ext}");
        let path = self.dir.join(&rel);
        let parent = path.parent().unwrap_or(&self.dir).to_path_buf();
        std::fs::create_dir_all(&parent).map_err(io(&parent))?;
        let mut bytes = Vec::new();
        let encoded = match self.format {
            ImageFormat::Jpeg => image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 95)
                .encode_image(image),
            ImageFormat::Png => image.write_to(
                &mut std::io::Cursor::new(&mut bytes),
                image::ImageFormat::Png,
            ),
        };
        encoded.map_err(|e| DatasetError::Format {
            path: path.clone(),
            reason: format!("encoding: {e}"),
        })?;
        let tmp = path.with_extension(format!("{ext}.tmp"));
        std::fs::write(&tmp, &bytes).map_err(io(&tmp))?;
        std::fs::rename(&tmp, &path).map_err(io(&path))?;
        let record = FrameRecord {
            version: RECORD_VERSION,
            sequence: sequence.to_string(),
            index,
            image: rel,
            sha256: sha256_hex(&bytes),
            camera: camera.clone(),
            objects,
            sources,
        };
        let mut line = serde_json::to_string(&record).map_err(|e| DatasetError::Format {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        line.push('\n');
        let labels_path = self.dir.join("labels.jsonl");
        self.labels
            .write_all(line.as_bytes())
            .map_err(io(&labels_path))?;
        self.labels.sync_data().map_err(io(&labels_path))?;
        self.done.insert((sequence.to_string(), index));
        Ok(true)
    }
}

fn check_schema(root: &Path) -> Result<(), DatasetError> {
    let meta = root.join("dataset.json");
    let text = std::fs::read_to_string(&meta).map_err(io(&meta))?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| DatasetError::Format {
        path: meta.clone(),
        reason: e.to_string(),
    })?;
    match v["schema"].as_str() {
        Some(DATASET_SCHEMA) => Ok(()),
        other => Err(DatasetError::Format {
            path: meta,
            reason: format!("schema {other:?}, expected {DATASET_SCHEMA:?}"),
        }),
    }
}

/// A dataset read back: frames in the layout training samples from, and what was wrong.
#[derive(Debug, Default)]
pub struct DatasetReport {
    /// Frames (sequence names prefixed by nothing; images as absolute paths).
    pub frames: Vec<Frame>,
    /// The records, in the same order as `frames`.
    pub records: Vec<FrameRecord>,
    /// Lines that did not parse (`path:line: why`).
    pub bad_lines: Vec<String>,
    /// Images whose SHA-256 did not match, or that are missing (only when verifying).
    pub bad_images: Vec<PathBuf>,
}

/// Reads every shard of `root`; `verify` re-hashes every image. Bad lines and images are
/// reported and skipped unless `strict`.
pub fn read_dataset(
    root: &Path,
    verify: bool,
    strict: bool,
) -> Result<DatasetReport, DatasetError> {
    check_schema(root)?;
    let mut shards: Vec<PathBuf> = std::fs::read_dir(root)
        .map_err(io(root))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_dir()
                && p.file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with("shard-"))
        })
        .collect();
    shards.sort();
    let mut report = DatasetReport::default();
    for shard in shards {
        let path = shard.join("labels.jsonl");
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
            Err(e) => return Err(io(&path)(e)),
        };
        for (n, line) in text.lines().enumerate() {
            let record: FrameRecord = match serde_json::from_str(line) {
                Ok(r) => r,
                Err(e) => {
                    let why = format!("{}:{}: {e}", path.display(), n + 1);
                    if strict {
                        return Err(DatasetError::Format {
                            path: path.clone(),
                            reason: why,
                        });
                    }
                    report.bad_lines.push(why);
                    continue;
                }
            };
            let image = shard.join(&record.image);
            if verify {
                let ok = std::fs::read(&image)
                    .map(|b| sha256_hex(&b) == record.sha256)
                    .unwrap_or(false);
                if !ok {
                    if strict {
                        return Err(DatasetError::Format {
                            path: image,
                            reason: "missing or its SHA-256 differs from labels.jsonl".into(),
                        });
                    }
                    report.bad_images.push(image);
                    continue;
                }
            }
            report.frames.push(Frame {
                sequence: record.sequence.clone(),
                index: record.index,
                image,
                objects: record
                    .objects
                    .iter()
                    .map(|o| OfficialObject {
                        bbox: o.bbox.map(|v| v as f64),
                        obj_detect: true,
                        pose_median: o.pose_median,
                        prompt: o.prompts.iter().cloned().map(Some).collect(),
                        teacher: o.teacher.clone(),
                        obstacles_m: o.obstacles_m.clone(),
                        description: Some(o.description.clone()),
                    })
                    .collect(),
            });
            report.records.push(record);
        }
    }
    Ok(report)
}
