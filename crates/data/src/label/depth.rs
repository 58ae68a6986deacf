//! Depth: metric depth per pixel from 16-bit PNGs in millimetres or float `.npy` arrays.

use std::path::{Path, PathBuf};

use super::segment::read_png16;
use super::{FrameInput, LabelError};
use crate::camera::DepthKind;

/// A depth image: metres per pixel (row-major; 0 or non-finite = no depth).
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// Metres.
    pub metres: Vec<f32>,
    /// Along the axis or along the ray.
    pub kind: DepthKind,
}

/// The depth stage.
pub trait DepthSource {
    /// The depth of the frame.
    fn depth(&mut self, frame: &FrameInput) -> Result<DepthMap, LabelError>;
    /// Where depth comes from, recorded with every label.
    fn source(&self) -> String;
}

/// The file format of a depth folder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DepthFormat {
    /// `<stem>.png`, 16-bit greyscale, millimetres (0 = none).
    PngMillimetres,
    /// `<stem>.npy`, float32 or float64 `(height, width)`, metres.
    NpyMetres,
}

/// Depth images a depth estimator (or the simulator) wrote, one per frame.
#[derive(Debug, Clone)]
pub struct DepthFiles {
    /// The folder.
    pub dir: PathBuf,
    /// The file format.
    pub format: DepthFormat,
    /// What the values measure (the camera's `depth`).
    pub kind: DepthKind,
}

impl DepthSource for DepthFiles {
    fn depth(&mut self, frame: &FrameInput) -> Result<DepthMap, LabelError> {
        let (w, h) = (frame.image.width() as usize, frame.image.height() as usize);
        let (path, (dw, dh, metres)) = match self.format {
            DepthFormat::PngMillimetres => {
                let path = self.dir.join(format!("{}.png", frame.stem));
                let (dw, dh, mm) = read_png16(&path)?;
                (
                    path,
                    (dw, dh, mm.into_iter().map(|v| v as f32 / 1000.0).collect()),
                )
            }
            DepthFormat::NpyMetres => {
                let path = self.dir.join(format!("{}.npy", frame.stem));
                let bytes = std::fs::read(&path).map_err(|e| LabelError::io(&path, e))?;
                let read = read_npy(&bytes).map_err(|e| LabelError::bad(&path, e))?;
                (path, read)
            }
        };
        if (dw, dh) != (w, h) {
            return Err(LabelError::bad(
                &path,
                format!("depth is {dw}×{dh}, the frame {w}×{h}"),
            ));
        }
        Ok(DepthMap {
            width: w,
            height: h,
            metres,
            kind: self.kind,
        })
    }

    fn source(&self) -> String {
        format!("depth-files:{}", self.dir.display())
    }
}

/// Reads a 2-D little-endian float32/float64/uint16 `.npy` array (C order) as
/// `(width, height, values)`.
pub fn read_npy(bytes: &[u8]) -> Result<(usize, usize, Vec<f32>), String> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err("not a .npy file (no \\x93NUMPY magic)".into());
    }
    let (header_len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10usize),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => return Err(format!("unsupported .npy version {v}")),
    };
    let header = std::str::from_utf8(
        bytes
            .get(start..start.saturating_add(header_len))
            .ok_or("header runs past the end")?,
    )
    .map_err(|_| "header is not text")?;
    let field = |key: &str| -> Option<&str> {
        let at = header.find(&format!("'{key}':"))? + key.len() + 3;
        Some(header[at..].trim_start())
    };
    let descr = field("descr")
        .and_then(|s| s.split('\'').nth(1))
        .ok_or("no descr in header")?;
    if field("fortran_order").is_some_and(|s| s.starts_with("True")) {
        return Err("Fortran-order arrays are not supported".into());
    }
    let shape = field("shape").ok_or("no shape in header")?;
    let inner = shape
        .strip_prefix('(')
        .and_then(|s| s.split_once(')'))
        .map(|(inner, _)| inner)
        .ok_or_else(|| format!("bad shape {shape:?}: not a tuple"))?;
    let dims: Vec<usize> = inner
        .split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| {
            s.trim()
                .parse::<usize>()
                .map_err(|_| format!("bad shape {shape:?}"))
        })
        .collect::<Result<_, _>>()?;
    let [h, w] = dims[..] else {
        return Err(format!("expected a 2-D array, shape is {dims:?}"));
    };
    let data = &bytes[start + header_len..];
    let (size, read): (usize, fn(&[u8]) -> f32) = match descr {
        "<f4" => (4, |b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        "<f8" => (8, |b| {
            f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32
        }),
        "<u2" => (2, |b| u16::from_le_bytes([b[0], b[1]]) as f32),
        other => {
            return Err(format!(
                "dtype {other:?} not supported (float32, float64 or uint16)"
            ));
        }
    };
    let needed = w.checked_mul(h).and_then(|n| n.checked_mul(size));
    if needed.is_none_or(|n| data.len() < n) {
        return Err(format!(
            "{} bytes of data for a {h}×{w} {descr} array ({} needed)",
            data.len(),
            needed.map_or("more than memory holds".to_string(), |n| n.to_string())
        ));
    }
    Ok((
        w,
        h,
        data.chunks_exact(size).take(w * h).map(read).collect(),
    ))
}

/// Writes a 2-D float32 `.npy` (tests and tools).
pub fn write_npy_f32(width: usize, height: usize, values: &[f32]) -> Vec<u8> {
    let mut header =
        format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({height}, {width}), }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend((header.len() as u16).to_le_bytes());
    out.extend(header.as_bytes());
    for v in values {
        out.extend(v.to_le_bytes());
    }
    out
}

/// Reads the depth of `path` as a PNG in millimetres (helper for tools).
pub fn read_png_millimetres(path: &Path) -> Result<(usize, usize, Vec<f32>), LabelError> {
    let (w, h, mm) = read_png16(path)?;
    Ok((w, h, mm.into_iter().map(|v| v as f32 / 1000.0).collect()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_round_trip_and_errors() {
        let values = [0.5f32, 1.25, 3.0, 0.0, 7.5, 2.0];
        let bytes = write_npy_f32(3, 2, &values);
        assert_eq!((bytes.len() - 6 * 4) % 64, 0, "header padded to 64 bytes");
        assert_eq!(read_npy(&bytes), Ok((3, 2, values.to_vec())));
        assert!(read_npy(&bytes[..bytes.len() - 4]).is_err_and(|e| e.contains("bytes of data")));
        assert!(read_npy(b"not numpy at all").is_err());
    }
}
