//! What can go wrong in a benchmark run.

use std::path::PathBuf;

use lelan_sim::episode::ControllerError;
use lelan_sim::scores::PairingError;

/// A benchmark run that could not finish; every variant names what failed.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A controller (a policy's network, usually) could not compute a command: the run stops
    /// instead of scoring it as a robot that stood still.
    #[error("{method}: episode {episode} ({what}) failed: {source}")]
    ControllerFailed {
        /// The method being run.
        method: String,
        /// Index of the episode in the run.
        episode: usize,
        /// The episode: scene, world seed, kind, prompt.
        what: String,
        /// What the controller reported.
        source: ControllerError,
    },
    /// An episode picture could not be written.
    #[error("writing {}: {source}", path.display())]
    Picture {
        /// The file.
        path: PathBuf,
        /// Why.
        source: image::ImageError,
    },
    /// Two runs to pair were not run on the same episodes.
    #[error(transparent)]
    Pairing(#[from] PairingError),
    /// The depth guard's settings were refused.
    #[error("depth guard: {0}")]
    Guard(lelan_infer::InferError),
    /// A front-end setting was refused.
    #[error("{0}")]
    Setting(String),
}
