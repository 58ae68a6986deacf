//! Reading PyTorch `torch.save` zip checkpoints without Python: the zip container, the
//! `data.pkl` pickle of the state dict, and the raw storages it points to.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

use super::WeightError;
use super::pickle::{self, Value};
use super::safetensors_io::HostTensor;

/// Reads every tensor of a `torch.save(state_dict)` file as contiguous f32 (fp16, bf16 and f64
/// are converted; strided views are gathered).
pub fn read_pth(path: &Path) -> Result<BTreeMap<String, HostTensor>, WeightError> {
    let file = std::fs::File::open(path).map_err(|error| WeightError::Io {
        path: path.to_owned(),
        error,
    })?;
    read_pth_from(file, path)
}

/// [`read_pth`] of an open reader (a file, or bytes in a `Cursor`); `path` is only used in
/// messages.
pub fn read_pth_from<R: Read + std::io::Seek>(
    reader: R,
    path: &Path,
) -> Result<BTreeMap<String, HostTensor>, WeightError> {
    let bad = |reason: String| WeightError::Pth {
        path: path.to_owned(),
        reason,
    };
    let mut zip = zip::ZipArchive::new(reader).map_err(|e| {
        bad(format!(
            "not a zip archive ({e}); legacy non-zip torch.save files are not supported"
        ))
    })?;
    let names: Vec<String> = (0..zip.len())
        .filter_map(|i| {
            zip.name_for_index(i)
                .and_then(|n| n.ok())
                .map(|n| n.to_string())
        })
        .collect();
    let pkl = names
        .iter()
        .find(|n| n.ends_with("/data.pkl") || n.as_str() == "data.pkl")
        .cloned()
        .ok_or_else(|| bad("no data.pkl in the archive".into()))?;
    let prefix = pkl.trim_end_matches("data.pkl").to_owned();
    let mut read = |name: &str| -> Result<Vec<u8>, WeightError> {
        let mut entry = zip
            .by_name(name)
            .map_err(|e| bad(format!("entry {name}: {e}")))?;
        // The size is the archive's claim: reserve no more than 64 MiB up front on its word.
        let mut buf = Vec::with_capacity(entry.size().min(1 << 26) as usize);
        entry
            .read_to_end(&mut buf)
            .map_err(|e| bad(format!("entry {name}: {e}")))?;
        Ok(buf)
    };
    if names.iter().any(|n| *n == format!("{prefix}byteorder")) {
        let order = read(&format!("{prefix}byteorder"))?;
        if order != b"little" {
            return Err(bad(format!(
                "byte order {:?} is not supported",
                String::from_utf8_lossy(&order)
            )));
        }
    }
    let root = pickle::parse(&read(&pkl)?).map_err(|e| bad(format!("{pkl}: {e}")))?;
    let entries = state_dict_entries(&root)
        .ok_or_else(|| bad("data.pkl does not hold a state dict".into()))?;
    let mut storages: BTreeMap<String, Vec<u8>> = BTreeMap::new();
    let mut out = BTreeMap::new();
    for (key, value) in entries {
        let Some(key) = key.as_str() else { continue };
        let spec =
            TensorSpec::from_value(value).map_err(|r| bad(format!("tensor `{key}`: {r}")))?;
        if !storages.contains_key(&spec.storage) {
            let bytes = read(&format!("{prefix}data/{}", spec.storage))?;
            storages.insert(spec.storage.clone(), bytes);
        }
        let bytes = &storages[&spec.storage];
        let data = spec
            .gather(bytes)
            .map_err(|r| bad(format!("tensor `{key}`: {r}")))?;
        out.insert(
            key.to_owned(),
            HostTensor {
                shape: spec.shape.clone(),
                data,
                stored_dtype: spec.dtype.name().into(),
            },
        );
    }
    Ok(out)
}

fn state_dict_entries(root: &Value) -> Option<&[(Value, Value)]> {
    let Value::Dict(entries) = root else {
        return None;
    };
    let is_tensor = |v: &Value| TensorSpec::from_value(v).is_ok();
    if entries.iter().any(|(_, v)| is_tensor(v)) {
        return Some(entries);
    }
    // {"state_dict": {...}} or {"model": {...}} wrappers.
    entries.iter().find_map(|(k, v)| match (k.as_str(), v) {
        (Some("state_dict" | "model" | "model_state_dict"), Value::Dict(inner)) => {
            Some(inner.as_slice())
        }
        _ => None,
    })
}

#[derive(Debug, Clone, Copy)]
enum StorageDtype {
    F32,
    F16,
    BF16,
    F64,
}

impl StorageDtype {
    fn from_class(name: &str) -> Option<Self> {
        Some(match name {
            "FloatStorage" => Self::F32,
            "HalfStorage" => Self::F16,
            "BFloat16Storage" => Self::BF16,
            "DoubleStorage" => Self::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Self::F32 => 4,
            Self::F16 | Self::BF16 => 2,
            Self::F64 => 8,
        }
    }
    fn name(self) -> &'static str {
        match self {
            Self::F32 => "F32",
            Self::F16 => "F16",
            Self::BF16 => "BF16",
            Self::F64 => "F64",
        }
    }
    fn read(self, b: &[u8]) -> f32 {
        match self {
            Self::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
            Self::F16 => half::f16::from_le_bytes([b[0], b[1]]).to_f32(),
            Self::BF16 => half::bf16::from_le_bytes([b[0], b[1]]).to_f32(),
            Self::F64 => {
                f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32
            }
        }
    }
}

struct TensorSpec {
    storage: String,
    dtype: StorageDtype,
    offset: usize,
    shape: Vec<usize>,
    stride: Vec<usize>,
}

impl TensorSpec {
    fn from_value(v: &Value) -> Result<Self, String> {
        let (module, name, args) = v.call_target().ok_or("not a tensor")?;
        let args = args.items().ok_or("tensor arguments are not a tuple")?;
        match (module, name) {
            ("torch._utils", "_rebuild_parameter") => {
                return Self::from_value(args.first().ok_or("empty _rebuild_parameter")?);
            }
            ("torch._utils", "_rebuild_tensor_v2" | "_rebuild_tensor") => {}
            _ => {
                return Err(format!(
                    "{module}.{name} is not a supported tensor constructor"
                ));
            }
        }
        let Some(Value::PersistentId(pid)) = args.first() else {
            return Err("tensor has no storage reference".into());
        };
        let pid = pid.items().ok_or("storage reference is not a tuple")?;
        let class = match pid.get(1) {
            Some(Value::Global { name, .. }) => name.as_str(),
            _ => return Err("storage reference has no storage type".into()),
        };
        let dtype = StorageDtype::from_class(class)
            .ok_or_else(|| format!("storage type {class} is not a float type"))?;
        let storage = pid
            .get(2)
            .and_then(Value::as_str)
            .ok_or("storage key missing")?
            .to_owned();
        let int = |v: Option<&Value>, what: &str| -> Result<usize, String> {
            v.and_then(Value::as_int)
                .and_then(|i| usize::try_from(i).ok())
                .ok_or_else(|| format!("bad {what}"))
        };
        let offset = int(args.get(1), "storage offset")?;
        let dims = |v: Option<&Value>, what: &str| -> Result<Vec<usize>, String> {
            v.and_then(Value::items)
                .ok_or_else(|| format!("bad {what}"))?
                .iter()
                .map(|d| int(Some(d), what))
                .collect()
        };
        let shape = dims(args.get(2), "size")?;
        let stride = dims(args.get(3), "stride")?;
        if shape.len() != stride.len() {
            return Err(format!(
                "size {shape:?} and stride {stride:?} differ in rank"
            ));
        }
        Ok(Self {
            storage,
            dtype,
            offset,
            shape,
            stride,
        })
    }

    fn gather(&self, bytes: &[u8]) -> Result<Vec<f32>, String> {
        let elem = self.dtype.size();
        let view = || {
            format!(
                "view (offset {}, size {:?}, stride {:?})",
                self.offset, self.shape, self.stride
            )
        };
        // A view holds no more values than its storage: a broadcast (stride-0) view claiming
        // terabytes of a few bytes is refused before anything is allocated.
        let n = self
            .shape
            .iter()
            .try_fold(1usize, |n, &d| n.checked_mul(d))
            .filter(|&n| n <= bytes.len() / elem)
            .ok_or_else(|| {
                format!(
                    "{} holds more values than its storage of {} bytes",
                    view(),
                    bytes.len()
                )
            })?;
        let max_index = self
            .shape
            .iter()
            .zip(&self.stride)
            .try_fold(self.offset, |m, (d, s)| {
                m.checked_add(d.saturating_sub(1).checked_mul(*s)?)
            });
        if n > 0
            && max_index
                .and_then(|m| m.checked_add(1)?.checked_mul(elem))
                .is_none_or(|end| end > bytes.len())
        {
            return Err(format!(
                "view (offset {}, size {:?}, stride {:?}) reads past its storage of {} bytes",
                self.offset,
                self.shape,
                self.stride,
                bytes.len()
            ));
        }
        let mut out = Vec::with_capacity(n);
        let mut index = vec![0usize; self.shape.len()];
        for _ in 0..n {
            let flat = self.offset
                + index
                    .iter()
                    .zip(&self.stride)
                    .map(|(i, s)| i * s)
                    .sum::<usize>();
            out.push(self.dtype.read(&bytes[flat * elem..(flat + 1) * elem]));
            for axis in (0..index.len()).rev() {
                index[axis] += 1;
                if index[axis] < self.shape[axis] {
                    break;
                }
                index[axis] = 0;
            }
        }
        Ok(out)
    }
}
