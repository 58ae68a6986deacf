//! lelan-train: training on an autodiff device — the objectives, AdamW with a linear warm-up
//! and a cosine decay, and checkpoints that resume exactly (DESIGN.md).
//!
//! The schedule is stepped per optimiser step. The official code's quirks are not copied:
//! its warm-up starts at lr 0 for a whole epoch and it steps the scheduler twice per epoch
//! (reference §12).

mod adamw;
mod checkpoint;
pub mod geometry;
mod grounding;
mod multi_device;
pub mod run_file;
mod schedule;
pub mod session;
mod text_fit;
mod trainer;

pub use adamw::FusedAdamW;
pub use checkpoint::CheckpointError;
pub use grounding::{
    GroundingConfig, GroundingFrame, GroundingStats, HeadCall, Pointed, RelationTally,
    blind_pointing_bound, grounding_frames, grounding_score, relation_tallies,
};
pub use multi_device::{LearnerNet, SampledLoader, TokenBatch, train_multi_device};
pub use run_file::{DatasetEntry, RunFile, RunFileError, SplitFrames};
pub use schedule::learning_rate;
pub use session::{MetricsLog, SessionError, Validation, write_bins};
pub use text_fit::{TextFit, TextTarget, drawn_prompts, ridge_fit, text_anchor_targets};
pub use trainer::{
    BatchPlan, DrawError, LOSER_SHARE, PathStats, PointingStats, StepStats, TrainModel, Trainer,
    TrainerConfig, ValidationStats, forward_backward, gradients_params, path_modes_loss,
    path_optimizer,
};
