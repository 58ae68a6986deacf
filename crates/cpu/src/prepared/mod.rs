//! Networks with their weights prepared once for inference on a CPU device.

pub mod efficientnet;
pub mod film;
