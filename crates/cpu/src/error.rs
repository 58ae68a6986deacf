//! Errors of the CPU path.

/// Why a network could not be prepared or run on the host; the message names the layer and
/// the shape or setting that does not fit.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CpuError {
    /// A layer the host path cannot run (its shape, padding, dilation or groups), or an input
    /// that does not fit it.
    #[error("{0}")]
    Layer(String),
    /// A backward was asked of a loss that does not depend on what the tape recorded.
    #[error("the loss does not depend on the FiLM features")]
    Detached,
}

impl CpuError {
    /// A [`CpuError::Layer`] with this message.
    pub fn layer(message: impl Into<String>) -> Self {
        Self::Layer(message.into())
    }
}

impl From<String> for CpuError {
    fn from(message: String) -> Self {
        Self::Layer(message)
    }
}
