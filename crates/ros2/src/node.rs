//! What the node does each tick, without a transport: the latest image and prompt in, a
//! velocity command, the predicted path and a status out. [`crate::dds`] wires it to topics;
//! tests drive it directly.

use image::RgbImage;
use lelan_infer::{
    Action, Command, Controller, ControllerConfig, Odometry as GuardOdometry, Policy, SafetyConfig,
    SafetyGuard, StopReason,
};

use crate::Ros2Error;
use crate::convert::path_message;
use crate::msg::{Header, Path, Time, Twist};

/// Settings of a [`NodeCore`].
#[derive(Debug, Clone)]
pub struct NodeConfig {
    /// Rate, limits, watchdog and arrival rule (defaults: the official node's 10 Hz, 0.3 m/s,
    /// 0.5 rad/s; a 0.5 s watchdog).
    pub controller: ControllerConfig,
    /// The frame of the published path (REP 105's `base_link`).
    pub frame_id: String,
    /// The collision guard's settings, used once range data (a scan) and odometry arrive.
    pub safety: SafetyConfig,
}

impl Default for NodeConfig {
    fn default() -> Self {
        Self {
            controller: ControllerConfig::default(),
            frame_id: "base_link".into(),
            safety: SafetyConfig::default(),
        }
    }
}

/// Why the node sends what it sends, published on the status topic every tick.
#[derive(Debug, Clone, PartialEq)]
pub enum Status {
    /// Driving on the policy's command.
    Moving,
    /// Driving on the guard's replacement for the policy's command.
    Guarded,
    /// No prompt (none given, or an empty one): stopped.
    NoPrompt,
    /// No image has arrived since the prompt: stopped.
    NoImage,
    /// The latest image is too old (or stamped ahead of the clock): stopped.
    StaleImage {
        /// Its age, seconds.
        age_s: f64,
    },
    /// The policy's output (or the clock) held NaN or infinity: stopped.
    NonFinite,
    /// The predicted end point has stayed within the arrival radius: stopped.
    Arrived {
        /// Its distance, metres.
        distance_m: f64,
    },
    /// An image could not be read or the policy failed: stopped.
    Error(String),
}

impl std::fmt::Display for Status {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Status::Moving => write!(f, "moving"),
            Status::Guarded => write!(f, "moving (guarded)"),
            Status::NoPrompt => write!(f, "stopped: no prompt"),
            Status::NoImage => write!(f, "stopped: no image"),
            Status::StaleImage { age_s } => write!(f, "stopped: stale image ({age_s:.3} s old)"),
            Status::NonFinite => write!(f, "stopped: non-finite output"),
            Status::Arrived { distance_m } => {
                write!(f, "stopped: arrived (end point {distance_m:.3} m away)")
            }
            Status::Error(e) => write!(f, "stopped: error: {e}"),
        }
    }
}

/// One tick's output.
#[derive(Debug, Clone, PartialEq)]
pub struct TickOutput {
    /// The command for `cmd_vel`.
    pub twist: Twist,
    /// The controller's command (before the guard), with its stop reason.
    pub command: Command,
    /// The path predicted on a new image this tick, if the policy ran.
    pub path: Option<Path>,
    /// Why.
    pub status: Status,
}

/// The node's state: policy, controller, guard, the latest inputs.
pub struct NodeCore {
    policy: Policy,
    config: NodeConfig,
    controller: Controller,
    guard: Option<SafetyGuard>,
    prompt: Option<String>,
    /// The newest image not yet acted on, with its stamp (seconds).
    pending: Option<(f64, RgbImage)>,
    /// The image acted on last (re-acted on when the prompt changes).
    last_image: Option<(f64, RgbImage)>,
    /// The policy's latest answer and its image's stamp.
    action: Option<(f64, Action)>,
    odometry: Option<GuardOdometry>,
    /// An input error to report on the next tick (a bad image).
    input_error: Option<String>,
}

impl NodeCore {
    /// A node over `policy`.
    pub fn new(policy: Policy, config: NodeConfig) -> Result<Self, Ros2Error> {
        let controller = Controller::new(config.controller.clone());
        // Checked now, used once range data arrives.
        SafetyGuard::new(config.safety.clone())?;
        Ok(Self {
            policy,
            controller,
            config,
            guard: None,
            prompt: None,
            pending: None,
            last_image: None,
            action: None,
            odometry: None,
            input_error: None,
        })
    }

    /// The policy.
    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    /// Its settings.
    pub fn config(&self) -> &NodeConfig {
        &self.config
    }

    /// The current prompt.
    pub fn prompt(&self) -> Option<&str> {
        self.prompt.as_deref()
    }

    /// A prompt starts a new approach, even in the same words as before: the target switches
    /// at once (the last image is acted on again with it on the next tick), and the arrival
    /// count and a history policy's frames start afresh. An empty or blank prompt stops the
    /// robot until the next one.
    pub fn set_prompt(&mut self, prompt: &str) {
        let prompt = prompt.trim();
        self.prompt = (!prompt.is_empty()).then(|| prompt.to_string());
        self.action = None;
        self.controller.reset();
        self.policy.reset_stream();
        if self.pending.is_none() {
            self.pending = self.last_image.take();
        }
    }

    /// A camera image stamped `stamp_s` (seconds on the node's clock).
    pub fn on_image(&mut self, stamp_s: f64, rgb: RgbImage) {
        self.pending = Some((stamp_s, rgb));
    }

    /// An image that could not be read: the node stops and says why on the next tick.
    pub fn on_bad_image(&mut self, error: &Ros2Error) {
        self.input_error = Some(error.to_string());
        self.pending = None;
        self.action = None;
    }

    /// The robot's odometry (for the guard's memory of what it has passed).
    pub fn on_odometry(&mut self, odometry: GuardOdometry) {
        self.odometry = Some(odometry);
    }

    /// Range points in the robot's frame (`x` forward, `y` left, metres) seen at `time_s`,
    /// with odometry: they switch the guard on.
    pub fn on_ranges(&mut self, time_s: f64, points_robot_m: &[[f64; 2]]) -> Result<(), Ros2Error> {
        let Some(pose) = self.odometry else {
            return Ok(());
        };
        if self.guard.is_none() {
            self.guard = Some(SafetyGuard::new(self.config.safety.clone())?);
        }
        if let Some(g) = &mut self.guard {
            g.observe(time_s, &pose, points_robot_m);
        }
        Ok(())
    }

    /// One control tick at `now_s`: acts on the newest image if there is one, then turns the
    /// latest prediction into a command (zero, with the reason, when it must stop).
    pub fn tick(&mut self, now_s: f64) -> TickOutput {
        let stop = |status: Status| TickOutput {
            twist: Twist::default(),
            command: Command {
                v_mps: 0.0,
                w_radps: 0.0,
                stop: None,
            },
            path: None,
            status,
        };
        if let Some(e) = self.input_error.take() {
            return stop(Status::Error(e));
        }
        let Some(prompt) = self.prompt.clone() else {
            return stop(Status::NoPrompt);
        };
        let mut path = None;
        if let Some((stamp_s, rgb)) = self.pending.take() {
            match self.policy.act_stream_rgb(&rgb, &prompt) {
                Ok(action) => {
                    path = Some(path_message(
                        &action.x_m,
                        &action.z_m,
                        Header {
                            stamp: Time::from_secs_f64(stamp_s),
                            frame_id: self.config.frame_id.clone(),
                        },
                    ));
                    self.action = Some((stamp_s, action));
                }
                Err(e) => {
                    self.action = None;
                    return stop(Status::Error(e.to_string()));
                }
            }
            self.last_image = Some((stamp_s, rgb));
        }
        let Some((stamp_s, action)) = &self.action else {
            return stop(Status::NoImage);
        };
        let command = self
            .controller
            .tick(now_s, Some(&action.prediction(*stamp_s)));
        let status = match &command.stop {
            None => Status::Moving,
            Some(StopReason::NoPrediction) => Status::NoImage,
            Some(StopReason::StaleImage { age_s }) => Status::StaleImage { age_s: *age_s },
            Some(StopReason::NonFinite) => Status::NonFinite,
            Some(StopReason::Arrived { distance_m }) => Status::Arrived {
                distance_m: *distance_m,
            },
        };
        let (mut v, mut w, mut status) = (command.v_mps, command.w_radps, status);
        if let (Some(guard), Some(pose), None) = (&self.guard, &self.odometry, &command.stop) {
            let g = guard.guard(pose, v, w);
            (v, w) = (g.v_mps, g.w_radps);
            if g.intervened {
                status = Status::Guarded;
            }
        }
        TickOutput {
            twist: Twist::planar(v, w),
            command,
            path,
            status,
        }
    }
}
