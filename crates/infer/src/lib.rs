//! lelan-infer: the runtime a robot embeds. Load a policy file, act on a camera image and a
//! prompt, and turn the prediction into a safe velocity command at a fixed rate. It depends
//! on the model crate, burn and `image` only: no training, simulator or dataset code.
//!
//! ```no_run
//! use burn::tensor::Device;
//! use lelan_infer::{Controller, ControllerConfig, ImageRef, LoadOptions, PixelLayout, Policy};
//!
//! # fn main() -> Result<(), lelan_infer::InferError> {
//! let device = Device::flex();
//! // On a CPU device the encoders run the prepared path (same outputs, 1.5–1.9× faster).
//! let options = LoadOptions::default();
//! let policy = Policy::load("weights/tiny.safetensors".as_ref(), &options, &device)?;
//! let mut controller = Controller::new(ControllerConfig::default());
//! let frame = vec![0u8; 640 * 480 * 3]; // from the camera, BGR as OpenCV gives it
//! let image = ImageRef::new(&frame, 640, 480, PixelLayout::Bgr8)?;
//! // One call per tick: a history policy keeps its frame of 1 s before itself.
//! let action = policy.act_stream(image, "go to the red chair")?;
//! let command = controller.tick(0.0, Some(&action.prediction(0.0)));
//! println!("v = {} m/s, ω = {} rad/s", command.v_mps, command.w_radps);
//! # Ok(()) }
//! ```

pub mod controller;
mod cpu_path;
mod error;
mod frame_tokens;
pub mod front;
pub mod image;
pub mod planner;
mod policy;
pub mod safety;

pub use controller::{
    Command, Controller, ControllerConfig, Prediction, StopReason, clamp_keep_radius,
};
pub use error::InferError;
pub use frame_tokens::HistoryCacheStats;
pub use front::{GOAL_WINDOW_S, GoalWindow, LookAround, LookAroundConfig, Sighting};
pub use image::{ImageRef, PixelLayout};
#[cfg(feature = "cpu")]
pub use lelan_cpu::PrepareOptions;
pub use planner::{LatticePlanner, Plan};
pub use policy::{
    Action, CpuPath, HISTORY_TICKS, LoadOptions, Observation, Policy, is_host_device, minilm_beside,
};
pub use safety::{Guarded, Odometry, SafetyConfig, SafetyGuard};
