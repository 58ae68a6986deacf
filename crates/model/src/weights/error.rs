//! What can go wrong reading or writing weights; every message names the key, shapes, path
//! or byte offset involved.

use std::path::PathBuf;

/// A failure to read, write or apply a weight file.
#[derive(Debug, thiserror::Error)]
pub enum WeightError {
    /// The file could not be opened, read or written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        error: std::io::Error,
    },
    /// The bytes are not a safetensors file (bad header, bad JSON, bad offsets).
    #[error("{path}: not a safetensors file: {reason}")]
    NotSafetensors {
        /// The file.
        path: PathBuf,
        /// What is wrong, with byte offsets.
        reason: String,
    },
    /// The file ends before the data its header declares.
    #[error(
        "{path}: truncated: tensor `{key}` needs bytes {start}..{end} of the data section (file byte {file_end}), but the file has {file_len} bytes"
    )]
    Truncated {
        /// The file.
        path: PathBuf,
        /// First tensor that does not fit.
        key: String,
        /// Its start offset in the data section.
        start: usize,
        /// Its end offset in the data section.
        end: usize,
        /// The absolute file offset its data would end at.
        file_end: usize,
        /// Actual file length.
        file_len: usize,
    },
    /// A tensor the model needs is not in the file.
    #[error("{path}: missing tensor `{key}` (expected shape {expected:?}){hint}")]
    MissingKey {
        /// The file.
        path: PathBuf,
        /// The key looked for, in the file's naming.
        key: String,
        /// The shape it should have.
        expected: Vec<usize>,
        /// A likely cause, if known.
        hint: String,
    },
    /// A tensor has another shape than the model's parameter.
    #[error("{path}: tensor `{key}` has shape {found:?}, the model expects {expected:?}")]
    ShapeMismatch {
        /// The file.
        path: PathBuf,
        /// The key, in the file's naming.
        key: String,
        /// The model's shape (in the file's layout).
        expected: Vec<usize>,
        /// The file's shape.
        found: Vec<usize>,
    },
    /// A tensor's dtype cannot be turned into f32.
    #[error(
        "{path}: tensor `{key}` has dtype {dtype}, expected a float type (F16, BF16, F32, F64)"
    )]
    UnsupportedDtype {
        /// The file.
        path: PathBuf,
        /// The key.
        key: String,
        /// The dtype found.
        dtype: String,
    },
    /// A tensor holds NaN or infinity.
    #[error(
        "{path}: tensor `{key}` holds {value} at flat index {index} ({count} non-finite values in all)"
    )]
    NonFinite {
        /// The file.
        path: PathBuf,
        /// The key.
        key: String,
        /// First bad flat index.
        index: usize,
        /// The bad value.
        value: f32,
        /// How many are bad.
        count: usize,
    },
    /// The file has tensors that belong to no part of this model.
    #[error("{path}: {} tensor(s) not part of the `{config}` graph, e.g. `{}`{hint}", keys.len(), keys.first().map(String::as_str).unwrap_or(""))]
    UnexpectedKeys {
        /// The file.
        path: PathBuf,
        /// The config the model was built from.
        config: String,
        /// The unexpected keys.
        keys: Vec<String>,
        /// A likely cause, if known.
        hint: String,
    },
    /// A native file lacks or has a bad embedded config.
    #[error("{path}: {reason}")]
    BadConfig {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A PyTorch `.pth` checkpoint could not be decoded.
    #[error("{path}: not a readable PyTorch checkpoint: {reason}")]
    Pth {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}
