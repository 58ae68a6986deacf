//! The released LeLaN dataset (reference §13): one pickle per frame beside an 8-digit JPEG,
//! each a list of candidate objects with `bbox` [top, bottom, left, right] (pixels),
//! `obj_detect`, `pose_median` [x, y, z] (camera frame, metres) and `prompt` (list of str).
//!
//! The released files come from several tools, so values arrive as plain Python floats and
//! lists, NumPy arrays (float64 / float32, via `_reconstruct` or `_frombuffer`), or NumPy
//! scalars inside lists, in pickle protocols 2–5. All decode to the same [`OfficialObject`].
//! A 0-byte pickle (the official loader skips it) is `Ok(None)`; a corrupt one is an error
//! that [`scan`] counts and skips unless it is strict.

use std::path::{Path, PathBuf};

use lelan_model::weights::pickle::{self, Value};
use serde::Serialize;

/// One candidate object of a frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OfficialObject {
    /// `[top, bottom, left, right]`, pixels of the stored image.
    pub bbox: [f64; 4],
    /// Whether the object passed the VLM/LLM confidence filter.
    pub obj_detect: bool,
    /// Median of the masked point cloud `[x right, y down, z forward]`, metres, camera frame.
    pub pose_median: [f64; 3],
    /// Prompts; an element that was not a string (the loader treats it as invalid) is `None`.
    pub prompt: Vec<Option<String>>,
    /// Teacher waypoints (forward, left) / 0.12 m for J_col: our format only (the official
    /// code runs NoMaD online instead).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub teacher: Option<Vec<[f64; 2]>>,
    /// Obstacle points in the corridor to the object, robot frame `(forward, left)`, metres,
    /// for the clearance objective: our format only, and only when labeled with `[teacher]
    /// keep_obstacles` (empty otherwise).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub obstacles_m: Vec<[f64; 2]>,
    /// The labeling pipeline's description of the object ("white and grey chair"), from which
    /// the sampler can make relational prompts ([`crate::relation`]): our format only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
}

impl OfficialObject {
    /// How far the teacher's last waypoint lies from the straight line through the robot and
    /// the object (its pose's ground-plane bearing), metres; `None` without a teacher. Large
    /// values mark the frames where J_col teaches a swerve rather than the straight way.
    pub fn teacher_offset_m(&self) -> Option<f64> {
        let end = self.teacher.as_ref()?.last()?;
        let spacing = lelan_model::objective::TEACHER_WAYPOINT_SPACING_M;
        let [x_right_m, _, z_forward_m] = self.pose_median;
        let end_m = [end[0] * spacing, end[1] * spacing];
        Some(left_of_line_m([x_right_m, z_forward_m], end_m).abs())
    }
}

/// How far `point_m` (robot frame: forward, left) lies to the left (+) or right (−) of the
/// straight line from the robot through `target_m` (camera frame: x right, z forward),
/// metres; its distance from the robot when the target is at the robot.
pub fn left_of_line_m(target_m: [f64; 2], point_m: [f64; 2]) -> f64 {
    let [x_right_m, z_forward_m] = target_m;
    let range_m = x_right_m.hypot(z_forward_m);
    if range_m == 0.0 {
        return point_m[0].hypot(point_m[1]);
    }
    // The line's direction is (forward, left) = (z, −x) / range.
    (z_forward_m * point_m[1] + x_right_m * point_m[0]) / range_m
}

/// Why a frame's pickle could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{path}: {reason}")]
pub struct FrameError {
    /// The pickle file.
    pub path: PathBuf,
    /// What was wrong.
    pub reason: String,
}

/// A Python value after NumPy arrays and scalars are turned into plain values.
#[derive(Debug, Clone, PartialEq)]
enum Plain {
    Float(f64),
    Int(i64),
    Bool(bool),
    Str(String),
    List(Vec<Plain>),
    Dict(Vec<(String, Plain)>),
    None,
    Other(String),
}

fn numpy_dtype(v: &Value) -> Option<String> {
    let v = match v {
        Value::Build { object, .. } => object.as_ref(),
        other => other,
    };
    match v.call_target() {
        Some((_, "dtype", args)) => args.items()?.first()?.as_str().map(str::to_owned),
        _ => None,
    }
}

fn numbers(dtype: &str, bytes: &[u8]) -> Result<Vec<Plain>, String> {
    let chunk = |n: usize| bytes.chunks_exact(n);
    Ok(match dtype.trim_start_matches(['<', '=', '|']) {
        "f8" => chunk(8)
            .map(|c| Plain::Float(f64::from_le_bytes(c.try_into().unwrap_or_default())))
            .collect(),
        "f4" => chunk(4)
            .map(|c| Plain::Float(f32::from_le_bytes(c.try_into().unwrap_or_default()) as f64))
            .collect(),
        "i8" => chunk(8)
            .map(|c| Plain::Int(i64::from_le_bytes(c.try_into().unwrap_or_default())))
            .collect(),
        "i4" => chunk(4)
            .map(|c| Plain::Int(i32::from_le_bytes(c.try_into().unwrap_or_default()) as i64))
            .collect(),
        "b1" | "?" => bytes.iter().map(|&b| Plain::Bool(b != 0)).collect(),
        other => return Err(format!("NumPy dtype {other:?} is not supported")),
    })
}

fn plain(v: &Value) -> Result<Plain, String> {
    Ok(match v {
        Value::None => Plain::None,
        Value::Bool(b) => Plain::Bool(*b),
        Value::Int(i) => Plain::Int(*i),
        Value::Float(f) => Plain::Float(*f),
        Value::Str(s) => Plain::Str(s.clone()),
        Value::List(items) | Value::Tuple(items) => {
            Plain::List(items.iter().map(plain).collect::<Result<_, _>>()?)
        }
        Value::Dict(entries) => Plain::Dict(
            entries
                .iter()
                .map(|(k, v)| {
                    Ok((
                        k.as_str().ok_or("dict key is not a string")?.to_owned(),
                        plain(v)?,
                    ))
                })
                .collect::<Result<_, String>>()?,
        ),
        // numpy scalar: scalar(dtype, raw bytes).
        Value::Call { .. } if matches!(v.call_target(), Some((_, "scalar", _))) => {
            let args = v
                .call_target()
                .and_then(|(_, _, a)| a.items())
                .ok_or("bad NumPy scalar")?;
            let dtype = args
                .first()
                .and_then(numpy_dtype)
                .ok_or("NumPy scalar without dtype")?;
            let Some(Value::Bytes(raw)) = args.get(1) else {
                return Err("NumPy scalar without bytes".into());
            };
            numbers(&dtype, raw)?
                .into_iter()
                .next()
                .ok_or("empty NumPy scalar")?
        }
        // numpy array, protocol ≤ 4: _reconstruct(ndarray, (0,), b'b') + BUILD (version, shape,
        // dtype, fortran, raw bytes).
        Value::Build { object, state }
            if matches!(object.call_target(), Some((_, "_reconstruct", _))) =>
        {
            let state = state.items().ok_or("NumPy array state is not a tuple")?;
            let dtype = state
                .get(2)
                .and_then(numpy_dtype)
                .ok_or("NumPy array without dtype")?;
            match state.get(4) {
                Some(Value::Bytes(raw)) => Plain::List(numbers(&dtype, raw)?),
                Some(Value::List(items)) => {
                    Plain::List(items.iter().map(plain).collect::<Result<_, _>>()?)
                }
                _ => return Err("NumPy array without data".into()),
            }
        }
        // numpy array, protocol 5: _frombuffer(buffer, dtype, shape, order).
        Value::Call { .. } if matches!(v.call_target(), Some((_, "_frombuffer", _))) => {
            let args = v
                .call_target()
                .and_then(|(_, _, a)| a.items())
                .ok_or("bad _frombuffer")?;
            let dtype = args
                .get(1)
                .and_then(numpy_dtype)
                .ok_or("_frombuffer without dtype")?;
            let Some(Value::Bytes(raw)) = args.first() else {
                return Err("_frombuffer without bytes".into());
            };
            Plain::List(numbers(&dtype, raw)?)
        }
        other => Plain::Other(format!("{other:?}").chars().take(80).collect()),
    })
}

fn float(p: &Plain) -> Option<f64> {
    match p {
        Plain::Float(f) => Some(*f),
        Plain::Int(i) => Some(*i as f64),
        _ => None,
    }
}

fn floats<const N: usize>(p: Option<&Plain>, key: &str) -> Result<[f64; N], String> {
    let Some(Plain::List(items)) = p else {
        return Err(format!("`{key}` is missing or not a list"));
    };
    if items.len() != N {
        return Err(format!("`{key}` has {} values, expected {N}", items.len()));
    }
    let mut out = [0.0; N];
    for (o, item) in out.iter_mut().zip(items) {
        *o = float(item).ok_or_else(|| format!("`{key}` holds a non-number {item:?}"))?;
    }
    Ok(out)
}

/// Decodes one frame's pickle bytes; `Ok(None)` for an empty (0-byte) file.
pub fn decode_frame(bytes: &[u8], path: &Path) -> Result<Option<Vec<OfficialObject>>, FrameError> {
    let err = |reason: String| FrameError {
        path: path.to_owned(),
        reason,
    };
    if bytes.is_empty() {
        return Ok(None);
    }
    let value = pickle::parse(bytes).map_err(|e| err(e.to_string()))?;
    let Plain::List(objects) = plain(&value).map_err(err)? else {
        return Err(err("the pickle is not a list of objects".into()));
    };
    let mut out = Vec::with_capacity(objects.len());
    for (i, o) in objects.iter().enumerate() {
        let Plain::Dict(entries) = o else {
            return Err(err(format!("object {i} is not a dict")));
        };
        let get = |k: &str| entries.iter().find(|(key, _)| key == k).map(|(_, v)| v);
        let at = |reason: String| err(format!("object {i}: {reason}"));
        let obj_detect = match get("obj_detect") {
            Some(Plain::Bool(b)) => *b,
            Some(Plain::Int(i)) => *i != 0,
            _ => return Err(at("`obj_detect` is missing or not a bool".into())),
        };
        let prompt = match get("prompt") {
            Some(Plain::List(items)) => items
                .iter()
                .map(|p| {
                    if let Plain::Str(s) = p {
                        Some(s.clone())
                    } else {
                        None
                    }
                })
                .collect(),
            _ => return Err(at("`prompt` is missing or not a list".into())),
        };
        out.push(OfficialObject {
            bbox: floats(get("bbox"), "bbox").map_err(at)?,
            obj_detect,
            pose_median: floats(get("pose_median"), "pose_median").map_err(at)?,
            prompt,
            teacher: None,
            obstacles_m: Vec::new(),
            description: None,
        });
    }
    Ok(Some(out))
}

/// Reads and decodes one frame's pickle file.
pub fn read_frame(path: &Path) -> Result<Option<Vec<OfficialObject>>, FrameError> {
    let bytes = std::fs::read(path).map_err(|e| FrameError {
        path: path.to_owned(),
        reason: e.to_string(),
    })?;
    decode_frame(&bytes, path)
}

/// One frame of a dataset folder: its image and its labels.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Sequence folder relative to the dataset root (empty for the flat layout).
    pub sequence: String,
    /// Frame number (the 8-digit file stem).
    pub index: usize,
    /// The JPEG.
    pub image: PathBuf,
    /// The decoded objects (empty for a frame without objects).
    pub objects: Vec<OfficialObject>,
}

/// What [`scan`] read and what it skipped.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ScanReport {
    /// Frames read.
    pub frames: Vec<Frame>,
    /// Empty (0-byte) pickles, skipped as the official loader does.
    pub empty: Vec<PathBuf>,
    /// Pickles that could not be decoded, with why.
    pub corrupt: Vec<FrameError>,
    /// Pickles without their JPEG.
    pub missing_image: Vec<PathBuf>,
}

/// Every `pickle/` folder under `root` (the flat GO Stanford 4 layout has it at the root; the
/// sequence layouts at `<seq>/pickle` or `<seq>/<subseq>/pickle`), in sorted order.
fn pickle_dirs(root: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_owned()];
    while let Some(dir) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        let mut subdirs: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir())
            .collect();
        subdirs.sort();
        for d in subdirs {
            if d.file_name().is_some_and(|n| n == "pickle") {
                out.push(d);
            } else if d.file_name().is_some_and(|n| n != "image") {
                stack.push(d);
            }
        }
    }
    out.sort();
    out
}

/// Reads a dataset folder in any of the released layouts. Corrupt pickles are counted and
/// skipped; with `strict` the first one is an error.
pub fn scan(root: &Path, strict: bool) -> Result<ScanReport, FrameError> {
    let mut report = ScanReport::default();
    for dir in pickle_dirs(root) {
        let seq_dir = dir.parent().unwrap_or(root);
        let sequence = seq_dir
            .strip_prefix(root)
            .unwrap_or(Path::new(""))
            .to_string_lossy()
            .into_owned();
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        let mut files: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "pkl"))
            .collect();
        files.sort();
        for pkl in files {
            let Some(index) = pkl
                .file_stem()
                .and_then(|s| s.to_str())
                .and_then(|s| s.parse::<usize>().ok())
            else {
                continue;
            };
            match read_frame(&pkl) {
                Ok(None) => report.empty.push(pkl),
                Ok(Some(objects)) => {
                    let image = seq_dir.join("image").join(format!("{index:08}.jpg"));
                    if image.exists() {
                        report.frames.push(Frame {
                            sequence: sequence.clone(),
                            index,
                            image,
                            objects,
                        });
                    } else {
                        report.missing_image.push(pkl);
                    }
                }
                Err(e) if strict => return Err(e),
                Err(e) => report.corrupt.push(e),
            }
        }
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corrupt_pickles_are_errors_that_name_the_file() {
        let e = decode_frame(b"\x80\x04\x95garbage", Path::new("x.pkl")).expect_err("corrupt");
        assert!(e.to_string().starts_with("x.pkl: "), "{e}");
        // A list with a dict lacking `bbox`.
        let missing = b"\x80\x02]q\x00}q\x01(X\n\x00\x00\x00obj_detectq\x02\x88X\x06\x00\x00\x00promptq\x03]q\x04ua.";
        let e = decode_frame(missing, Path::new("y.pkl")).expect_err("no bbox");
        assert!(e.reason.contains("bbox"), "{e}");
        assert_eq!(decode_frame(b"", Path::new("z.pkl")), Ok(None));
    }

    #[test]
    fn the_teacher_offset_is_the_distance_of_its_end_from_the_line_to_the_object() {
        let object = |pose_median: [f64; 3], end_m: [f64; 2]| OfficialObject {
            bbox: [0.0; 4],
            obj_detect: true,
            pose_median,
            prompt: vec![],
            teacher: Some(vec![[0.0, 0.0], [end_m[0] / 0.12, end_m[1] / 0.12]]),
            obstacles_m: Vec::new(),
            description: None,
        };
        // An object 45° to the left, 2√2 m away: the line is forward = left. The end 1 m
        // forward, 0 m left lies 1/√2 m off it; an end on the line, 0 m.
        let left = object([-2.0, 0.3, 2.0], [1.0, 0.0]);
        assert!((left.teacher_offset_m().expect("a teacher") - 0.5f64.sqrt()).abs() < 1e-12);
        let on = object([-2.0, 0.3, 2.0], [0.7, 0.7]);
        assert!(on.teacher_offset_m().expect("a teacher").abs() < 1e-12);
        // Straight ahead: the offset is the end's lateral distance, on either side.
        let ahead = object([0.0, 0.3, 3.0], [0.9, -0.4]);
        assert!((ahead.teacher_offset_m().expect("a teacher") - 0.4).abs() < 1e-12);
        let none = OfficialObject {
            teacher: None,
            ..ahead
        };
        assert_eq!(none.teacher_offset_m(), None);
    }
}
