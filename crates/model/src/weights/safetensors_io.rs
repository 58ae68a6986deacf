//! Reading and writing safetensors files with errors that locate the fault.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, TensorView};

use super::WeightError;

/// One tensor as f32, row-major, with the dtype it was stored in.
#[derive(Debug, Clone, PartialEq)]
pub struct HostTensor {
    /// Shape, outermost first.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
    /// Stored dtype (`F16`, `F32`, …).
    pub stored_dtype: String,
}

impl HostTensor {
    /// A tensor from f32 values; panics if the length does not match the shape.
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Self {
        assert_eq!(
            shape.iter().product::<usize>(),
            data.len(),
            "shape {shape:?} vs {} values",
            data.len()
        );
        Self {
            shape,
            data,
            stored_dtype: "F32".into(),
        }
    }
}

/// A whole file's tensors by name, and its `__metadata__`.
#[derive(Debug, Clone, Default)]
pub struct TensorFile {
    /// Tensors by key.
    pub tensors: BTreeMap<String, HostTensor>,
    /// String metadata.
    pub metadata: BTreeMap<String, String>,
}

/// Reads a safetensors file from disk.
pub fn read_file(path: &Path) -> Result<TensorFile, WeightError> {
    let bytes = std::fs::read(path).map_err(|error| WeightError::Io {
        path: path.to_owned(),
        error,
    })?;
    read_bytes(&bytes, path)
}

/// Parses safetensors bytes; `path` is only used in messages.
pub fn read_bytes(bytes: &[u8], path: &Path) -> Result<TensorFile, WeightError> {
    let not = |reason: String| WeightError::NotSafetensors {
        path: path.to_owned(),
        reason,
    };
    if bytes.len() < 8 {
        return Err(not(format!(
            "{} bytes, shorter than the 8-byte header length",
            bytes.len()
        )));
    }
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap_or_default());
    if header_len > 100_000_000 || 8 + header_len as usize > bytes.len() {
        return Err(not(format!(
            "header length field (bytes 0..8) says {header_len} bytes, the file has {} bytes after it",
            bytes.len() - 8
        )));
    }
    let header_end = 8 + header_len as usize;
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(&bytes[8..header_end]).map_err(|e| {
            not(format!(
                "header (bytes 8..{header_end}) is not a JSON object: {e}"
            ))
        })?;
    // Check every declared range before handing the buffer to the safetensors crate, so a
    // truncated download is reported with the tensor and offsets that do not fit.
    let data_len = bytes.len() - header_end;
    let mut ranges: Vec<(usize, usize, String)> = Vec::new();
    for (key, info) in &header {
        if key == "__metadata__" {
            continue;
        }
        let offsets = info.get("data_offsets").and_then(|o| o.as_array());
        let (Some(start), Some(end)) = (
            offsets.and_then(|o| o.first()).and_then(|v| v.as_u64()),
            offsets.and_then(|o| o.get(1)).and_then(|v| v.as_u64()),
        ) else {
            return Err(not(format!(
                "tensor `{key}` has no valid data_offsets in the header"
            )));
        };
        ranges.push((start as usize, end as usize, key.clone()));
    }
    ranges.sort();
    if let Some((start, end, key)) = ranges.iter().find(|(_, end, _)| *end > data_len) {
        return Err(WeightError::Truncated {
            path: path.to_owned(),
            key: key.clone(),
            start: *start,
            end: *end,
            file_end: header_end + end,
            file_len: bytes.len(),
        });
    }
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| not(e.to_string()))?;
    let mut file = TensorFile::default();
    if let Some(meta) = header.get("__metadata__").and_then(|m| m.as_object()) {
        for (k, v) in meta {
            if let Some(s) = v.as_str() {
                file.metadata.insert(k.clone(), s.to_owned());
            }
        }
    }
    for (key, view) in st.tensors() {
        let data = to_f32(&view).ok_or_else(|| WeightError::UnsupportedDtype {
            path: path.to_owned(),
            key: key.clone(),
            dtype: format!("{:?}", view.dtype()),
        })?;
        let stored_dtype = format!("{:?}", view.dtype());
        file.tensors.insert(
            key,
            HostTensor {
                shape: view.shape().to_vec(),
                data,
                stored_dtype,
            },
        );
    }
    Ok(file)
}

fn to_f32(view: &TensorView<'_>) -> Option<Vec<f32>> {
    let b = view.data();
    Some(match view.dtype() {
        Dtype::F32 => b
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        Dtype::F16 => b
            .chunks_exact(2)
            .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        Dtype::BF16 => b
            .chunks_exact(2)
            .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        Dtype::F64 => b
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap_or_default()) as f32)
            .collect(),
        // Integer and bool tensors (e.g. Hugging Face `position_ids`) are read as values so a
        // file that holds them still opens; a parameter loaded from one is refused later.
        Dtype::I64 => b
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap_or_default()) as f32)
            .collect(),
        Dtype::I32 => b
            .chunks_exact(4)
            .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32)
            .collect(),
        Dtype::I16 => b
            .chunks_exact(2)
            .map(|c| i16::from_le_bytes([c[0], c[1]]) as f32)
            .collect(),
        Dtype::I8 => b.iter().map(|&v| v as i8 as f32).collect(),
        Dtype::U8 | Dtype::BOOL => b.iter().map(|&v| v as f32).collect(),
        _ => return None,
    })
}

/// Whether a stored dtype holds floating-point values.
pub fn is_float_dtype(stored: &str) -> bool {
    matches!(stored, "F16" | "BF16" | "F32" | "F64")
}

/// Serialises f32 tensors (sorted by key) with string metadata.
pub fn to_bytes(
    tensors: &BTreeMap<String, HostTensor>,
    metadata: &BTreeMap<String, String>,
) -> Vec<u8> {
    to_bytes_with_blobs(tensors, &[], metadata)
}

/// [`to_bytes`] plus opaque byte blobs stored as 1-D `U8` tensors (e.g. an optimiser state).
pub fn to_bytes_with_blobs(
    tensors: &BTreeMap<String, HostTensor>,
    blobs: &[(&str, &[u8])],
    metadata: &BTreeMap<String, String>,
) -> Vec<u8> {
    let raw: Vec<(&String, Vec<u8>, &Vec<usize>)> = tensors
        .iter()
        .map(|(k, t)| {
            (
                k,
                t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
                &t.shape,
            )
        })
        .collect();
    fn view<'b>(k: &str, dtype: Dtype, shape: Vec<usize>, bytes: &'b [u8]) -> TensorView<'b> {
        TensorView::new(dtype, shape.clone(), bytes)
            .unwrap_or_else(|e| panic!("tensor `{k}`: shape {shape:?} does not fit its data: {e}"))
    }
    let mut views: Vec<(String, TensorView<'_>)> = raw
        .iter()
        .map(|(k, bytes, shape)| ((*k).clone(), view(k, Dtype::F32, (*shape).clone(), bytes)))
        .collect();
    views.extend(blobs.iter().map(|(k, bytes)| {
        (
            (*k).to_owned(),
            view(k, Dtype::U8, vec![bytes.len()], bytes),
        )
    }));
    // safetensors 0.8 sizes the header map by tensors plus metadata entries, so no tensors and
    // an empty metadata map come out as `{},"__metadata__":{}}`, not JSON: leave the empty map
    // out then (every other file keeps its bytes).
    let meta = (!(views.is_empty() && metadata.is_empty())).then(|| {
        metadata
            .clone()
            .into_iter()
            .collect::<std::collections::HashMap<String, String>>()
    });
    let bytes = safetensors::serialize(views, meta)
        .unwrap_or_else(|e| panic!("safetensors serialisation failed: {e}"));
    canonical_header(bytes)
}

/// The same file with its JSON header's keys sorted: safetensors writes the metadata in a
/// hash map's order, which changes from process to process, so the same tensors and metadata
/// would give other bytes in another run. Offsets are relative to the data, so only the
/// header (padded with spaces to a multiple of 8, as the format asks) changes.
fn canonical_header(bytes: Vec<u8>) -> Vec<u8> {
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8-byte length")) as usize;
    let header: serde_json::Value =
        serde_json::from_slice(&bytes[8..8 + n]).expect("safetensors wrote a JSON header");
    // serde_json's map is ordered by key (no `preserve_order` feature).
    let mut json = serde_json::to_vec(&header).expect("JSON serialises");
    json.resize(json.len().div_ceil(8) * 8, b' ');
    let mut out = Vec::with_capacity(8 + json.len() + bytes.len() - 8 - n);
    out.extend((json.len() as u64).to_le_bytes());
    out.extend(json);
    out.extend_from_slice(&bytes[8 + n..]);
    out
}

/// Writes `bytes` to `path` atomically: a temporary file beside it, fsync, then rename, so an
/// interrupted write leaves any previous file intact.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WeightError> {
    use std::io::Write;
    let io = |error| WeightError::Io {
        path: path.to_owned(),
        error,
    };
    let file_name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp: PathBuf = path.with_file_name(format!(".{file_name}.tmp-{}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(io)?;
    // Temporary files of this name left by writers that were killed mid-write: never taken
    // for the file itself (their names differ), removed once a write has succeeded.
    let stale = format!(".{file_name}.tmp-");
    if let Some(dir) = path.parent().and_then(|d| std::fs::read_dir(d).ok()) {
        for entry in dir.flatten() {
            if entry.file_name().to_string_lossy().starts_with(&stale) {
                let _ = std::fs::remove_file(entry.path());
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_tensors_and_no_metadata_write_a_file_that_reads_back_empty() {
        // The fuzzer's input `\x02\0\0\0\0\0\0\0{}` read as an empty file, and writing that
        // again panicked: safetensors 0.8 wrote a header that is not JSON.
        let bytes = to_bytes(&BTreeMap::new(), &BTreeMap::new());
        assert_eq!(&bytes[8..], b"{}      ");
        let back = read_bytes(&bytes, Path::new("empty.safetensors")).expect("reads");
        assert!(back.tensors.is_empty() && back.metadata.is_empty());
        // Metadata without tensors, and tensors without metadata, still round-trip.
        let meta = BTreeMap::from([("k".to_string(), "v".to_string())]);
        let back = read_bytes(&to_bytes(&BTreeMap::new(), &meta), Path::new("m")).expect("reads");
        assert_eq!(back.metadata, meta);
        let one = BTreeMap::from([("t".to_string(), HostTensor::new(vec![1], vec![2.0]))]);
        let back = read_bytes(&to_bytes(&one, &BTreeMap::new()), Path::new("t")).expect("reads");
        assert_eq!(back.tensors["t"].data, vec![2.0]);
    }

    #[test]
    fn the_same_tensors_and_metadata_give_the_same_bytes() {
        let tensors: BTreeMap<String, HostTensor> = (0..5)
            .map(|k| {
                (
                    format!("t{k}"),
                    HostTensor::new(vec![2], vec![k as f32, 0.5]),
                )
            })
            .collect();
        let metadata: BTreeMap<String, String> = (0..40)
            .map(|k| (format!("key{k}"), format!("value {k}")))
            .collect();
        // Each serialisation builds a hash map with its own random order.
        let first = to_bytes(&tensors, &metadata);
        for _ in 0..8 {
            assert!(to_bytes(&tensors, &metadata) == first);
        }
        let n = u64::from_le_bytes(first[..8].try_into().expect("8 bytes")) as usize;
        assert_eq!(n % 8, 0);
        let file = read_bytes(&first, Path::new("t.safetensors")).expect("valid file");
        assert_eq!((file.tensors, file.metadata), (tensors, metadata));
    }

    #[test]
    fn a_write_clears_the_temporary_files_killed_writers_left() {
        let dir = std::env::temp_dir().join(format!("lelan-atomic-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("scratch folder");
        let path = dir.join("w.safetensors");
        std::fs::write(dir.join(".w.safetensors.tmp-1"), b"half a file").expect("written");
        std::fs::write(dir.join(".other.tmp-1"), b"not ours").expect("written");
        write_atomic(&path, b"whole").expect("atomic write");
        let mut names: Vec<String> = std::fs::read_dir(&dir)
            .expect("listing")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(names, [".other.tmp-1", "w.safetensors"]);
        std::fs::remove_dir_all(&dir).ok();
    }
}
