//! Errors of the node and the bag reader, each naming what was wrong.

/// Why a message, a bag or the DDS transport could not be used.
#[derive(Debug, thiserror::Error)]
pub enum Ros2Error {
    /// The runtime failed (weights, prompt, image size).
    #[error(transparent)]
    Infer(#[from] lelan_infer::InferError),
    /// A serialized message could not be decoded.
    #[error("cannot decode {message}: {reason}")]
    Decode {
        /// Package/type.
        message: String,
        /// What was wrong.
        reason: String,
    },
    /// An image encoding the node does not read.
    #[error("image encoding `{encoding}` is not read (supported: {supported})")]
    Encoding {
        /// What the message said.
        encoding: String,
        /// What is read.
        supported: String,
    },
    /// An image whose size and buffer disagree, or that cannot be decoded.
    #[error("bad image: {0}")]
    BadImage(String),
    /// A bag file could not be read.
    #[error("{path}: {reason}")]
    Bag {
        /// The file.
        path: std::path::PathBuf,
        /// What was wrong, with the topic and byte offset where known.
        reason: String,
    },
    /// DDS could not create or use an entity.
    #[error("DDS: {0}")]
    Dds(String),
    /// A setting the node cannot run with.
    #[error("{0}")]
    Config(String),
}
