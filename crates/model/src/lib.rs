//! LeLaN (Hirose et al., CoRL 2024) as backend-free burn modules.
//!
//! The policy maps an ImageNet-normalised RGB image and a prompt's text feature to 24
//! (linear, angular) velocity commands and the poses they reach. Everything is built from a
//! [`LelanConfig`]; [`weights`] loads the official PyTorch checkpoints (converted to
//! safetensors, or straight from `.pth`) and our own native files.
//!
//! ```no_run
//! use burn::tensor::{Device, Tensor};
//! use lelan_model::{LelanConfig, PolicyInput};
//!
//! let device = Device::flex();
//! let config = LelanConfig::tiny();
//! let policy = config.init(&device);
//! let out = policy.forward(PolicyInput {
//!     image: Tensor::zeros([1, 3, 96, 96], &device),
//!     text: Tensor::zeros([1, config.text_dim], &device),
//!     history: None,
//! });
//! assert_eq!(out.v_mps.dims(), [1, 24]);
//! ```

pub mod config;
pub mod flops;
pub mod grounding;
pub mod grow;
pub mod head;
pub mod kinematics;
pub mod objective;
pub mod policy;
pub mod preprocess;
pub mod text;
pub mod transformer;
pub mod vision;
pub mod weights;

pub use config::{HistoryConfig, LelanConfig};
pub use grounding::{
    GroundingHead, GroundingHeadConfig, box_target, grounding_objective, pointing,
};
pub use grow::{Growth, grow};
pub use kinematics::{CameraTrajectory, integrate};
pub use objective::{
    COLLISION_MASK_MAX_Z_M, Clearance, ObjectiveWeights, Objectives, SampleLabels,
    clearance_objective, collision_objective, collision_objective_masked, per_sample_objective,
    pose_objective, smooth_objective,
};
pub use policy::{HistoryEncoder, LelanPolicy, PolicyInput, PolicyOutput};
pub use weights::{LoadReport, WeightError};
