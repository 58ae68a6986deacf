//! lelan-ros2: the LeLaN policy as a ROS 2 node, and rosbag2 (MCAP) recordings as input,
//! over pure-Rust DDS (`ros2-client` on RustDDS): nothing of ROS needs to be installed to
//! build, run or test it.
//!
//! - [`node::NodeCore`]: what the node does each tick, without a transport — the latest
//!   image and prompt in; the runtime's [`lelan_infer::Controller`] (limits, keep-the-radius
//!   clamp, arrival stop, stale-image watchdog, non-finite guard) and, with a scan and
//!   odometry, the [`lelan_infer::SafetyGuard`]; a `Twist`, a `Path` and a status out.
//! - [`dds`]: the node on DDS — topics, QoS, `ROS_DOMAIN_ID`, the run loop of `lelan ros2`.
//! - [`msg`]: the messages, with fields in IDL order, and their CDR encoding.
//! - [`bag`]: the camera frames of an MCAP bag.
//!
//! Frames (REP 103): the policy predicts in the camera frame (`x` right, `z` forward); the
//! node publishes the path in the robot's (`x` forward, `y` left) and `angular.z` positive to
//! the left.

pub mod bag;
pub mod convert;
pub mod dds;
mod error;
pub mod msg;
pub mod node;

pub use error::Ros2Error;
/// The DDS endpoints of `ros2-client`, as [`dds::Ros2`] creates them.
pub use ros2_client::{Publisher, Subscription};
