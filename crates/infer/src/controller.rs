//! Receding-horizon control: each tick sends the first predicted command, clamped to the
//! robot's limits, or zero velocity when it must stop.
//!
//! New with respect to the official node (reference §14.1), which never stops: the
//! controller stops on arrival (the predicted end point stays within `arrival_radius_m` for
//! `arrival_ticks` ticks), on a stale image (watchdog), and on any non-finite value.

/// Settings of a [`Controller`]; defaults are the official deployment's.
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerConfig {
    /// Control rate, Hz (official 10: a `rospy.Timer(0.1)`).
    pub rate_hz: f64,
    /// Linear velocity limit, m/s (official `maxv` 0.3).
    pub v_max_mps: f64,
    /// Angular velocity limit, rad/s (official `maxw` 0.5).
    pub w_max_radps: f64,
    /// Oldest image still acted on, seconds (default 0.5: five ticks at 10 Hz).
    pub max_image_age_s: f64,
    /// The target counts as reached when the predicted end point is this close, metres.
    pub arrival_radius_m: f64,
    /// Consecutive ticks within the radius before stopping (default 3).
    pub arrival_ticks: usize,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            rate_hz: 10.0,
            v_max_mps: 0.3,
            w_max_radps: 0.5,
            max_image_age_s: 0.5,
            arrival_radius_m: 0.25,
            arrival_ticks: 3,
        }
    }
}

/// Why a tick sent zero velocity.
#[derive(Debug, Clone, PartialEq)]
pub enum StopReason {
    /// No prediction has arrived yet.
    NoPrediction,
    /// The latest image is older than the watchdog allows, or stamped further than that ahead
    /// of the controller's clock (the two clocks are out of step).
    StaleImage {
        /// Its age, seconds (negative: stamped ahead of the clock).
        age_s: f64,
    },
    /// The prediction or the clock holds NaN or infinity.
    NonFinite,
    /// The predicted end point has stayed within the arrival radius.
    Arrived {
        /// Its distance, metres.
        distance_m: f64,
    },
}

/// One tick's output.
#[derive(Debug, Clone, PartialEq)]
pub struct Command {
    /// Linear velocity to send, m/s.
    pub v_mps: f64,
    /// Angular velocity to send, rad/s (+ = left, ROS `angular.z`).
    pub w_radps: f64,
    /// Why it is zero, if it was forced to zero.
    pub stop: Option<StopReason>,
}

impl Command {
    fn stop(reason: StopReason) -> Self {
        Self {
            v_mps: 0.0,
            w_radps: 0.0,
            stop: Some(reason),
        }
    }
}

/// What the controller needs of a policy prediction.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    /// First command `(v m/s, ω rad/s)`.
    pub first_command: (f64, f64),
    /// Predicted end point `(x right, z forward)` metres in the camera frame.
    pub final_position_m: (f64, f64),
    /// When the image it came from was taken, seconds on the controller's clock.
    pub image_time_s: f64,
}

/// Clamps `(v, ω)` to the limits keeping the turning radius `v/ω` where possible — the
/// official rule (reference §14.1) with its 0.6 m generalised to `v_max / ω_max`. The result
/// never exceeds the limits, rounding included.
pub fn clamp_keep_radius(v: f64, w: f64, v_max: f64, w_max: f64) -> (f64, f64) {
    let (v, w) = keep_radius(v, w, v_max, w_max);
    (v.clamp(-v_max, v_max), w.clamp(-w_max, w_max))
}

fn keep_radius(v: f64, w: f64, v_max: f64, w_max: f64) -> (f64, f64) {
    if v.abs() <= v_max && w.abs() <= w_max {
        return (v, w);
    }
    if v.abs() <= v_max {
        // Turning too fast: cap ω, shrink v to keep the radius.
        return (w_max * v.signum() * (v / w).abs(), w_max * w.signum());
    }
    if w.abs() <= 0.001 {
        return (v_max * v.signum(), 0.0);
    }
    let r = v / w;
    if r.abs() >= v_max / w_max {
        (v_max * v.signum(), v_max * w.signum() / r.abs())
    } else {
        (w_max * v.signum() * r.abs(), w_max * w.signum())
    }
}

/// The receding-horizon controller.
#[derive(Debug, Clone)]
pub struct Controller {
    /// Its settings.
    pub config: ControllerConfig,
    near_ticks: usize,
}

impl Controller {
    /// A controller with `config`.
    pub fn new(config: ControllerConfig) -> Self {
        Self {
            config,
            near_ticks: 0,
        }
    }

    /// Seconds between ticks.
    pub fn period_s(&self) -> f64 {
        1.0 / self.config.rate_hz
    }

    /// Forgets the arrival count (a new prompt or a new target).
    pub fn reset(&mut self) {
        self.near_ticks = 0;
    }

    /// One control tick at `now_s` with the latest prediction, if any. The command is zero
    /// (with the reason) without a prediction, on any non-finite value (clock included), on
    /// an image older than `max_image_age_s` or stamped more than that ahead of `now_s`, and
    /// on arrival; otherwise it is the first command clamped to the limits keeping the
    /// radius.
    pub fn tick(&mut self, now_s: f64, latest: Option<&Prediction>) -> Command {
        let Some(p) = latest else {
            return Command::stop(StopReason::NoPrediction);
        };
        let (v, w) = p.first_command;
        let (x, z) = p.final_position_m;
        if ![v, w, x, z, p.image_time_s, now_s]
            .iter()
            .all(|f| f.is_finite())
        {
            self.near_ticks = 0;
            return Command::stop(StopReason::NonFinite);
        }
        let age_s = now_s - p.image_time_s;
        if age_s.abs() > self.config.max_image_age_s {
            return Command::stop(StopReason::StaleImage { age_s });
        }
        let distance_m = x.hypot(z);
        if distance_m <= self.config.arrival_radius_m {
            self.near_ticks += 1;
        } else {
            self.near_ticks = 0;
        }
        if self.near_ticks >= self.config.arrival_ticks {
            return Command::stop(StopReason::Arrived { distance_m });
        }
        let (v, w) = clamp_keep_radius(v, w, self.config.v_max_mps, self.config.w_max_radps);
        Command {
            v_mps: v,
            w_radps: w,
            stop: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn prediction(v: f64, w: f64, end: (f64, f64), t: f64) -> Prediction {
        Prediction {
            first_command: (v, w),
            final_position_m: end,
            image_time_s: t,
        }
    }

    #[test]
    fn clamping_follows_the_official_rule_and_keeps_the_radius() {
        // Within limits: unchanged.
        assert_eq!(clamp_keep_radius(0.2, 0.3, 0.3, 0.5), (0.2, 0.3));
        // |v| ≤ 0.3, |ω| > 0.5: ω → 0.5, v → 0.5·|v/ω| = 0.5·0.2/0.8 = 0.125; radius 0.25 kept.
        let (v, w) = clamp_keep_radius(0.2, 0.8, 0.3, 0.5);
        assert!((v - 0.125).abs() < 1e-12 && (w - 0.5).abs() < 1e-12);
        assert!((v / w - 0.2 / 0.8).abs() < 1e-12);
        // |v| > 0.3 and ω ≈ 0: straight at 0.3.
        assert_eq!(clamp_keep_radius(0.5, 0.0005, 0.3, 0.5), (0.3, 0.0));
        // |v| > 0.3, radius 1.0 ≥ 0.6: v → 0.3, ω → 0.3/1.0.
        let (v, w) = clamp_keep_radius(0.5, -0.5, 0.3, 0.5);
        assert!((v - 0.3).abs() < 1e-12 && (w + 0.3).abs() < 1e-12);
        // |v| > 0.3, radius 0.4 < 0.6: ω → 0.5, v → 0.5·0.4 = 0.2.
        let (v, w) = clamp_keep_radius(0.4, 1.0, 0.3, 0.5);
        assert!((v - 0.2).abs() < 1e-12 && (w - 0.5).abs() < 1e-12);
        // Reverse is mirrored.
        let (v, _) = clamp_keep_radius(-0.4, 1.0, 0.3, 0.5);
        assert!((v + 0.2).abs() < 1e-12);
    }

    #[test]
    fn sends_the_first_command_clamped() {
        let mut c = Controller::new(ControllerConfig::default());
        let cmd = c.tick(1.0, Some(&prediction(0.45, 0.1, (0.3, 3.0), 0.95)));
        assert_eq!(cmd.stop, None);
        assert!((cmd.v_mps - 0.3).abs() < 1e-12, "clamped to 0.3 m/s");
        assert!(
            (cmd.w_radps - 0.1 * 0.3 / 0.45).abs() < 1e-12,
            "radius kept"
        );
    }

    #[test]
    fn stops_without_a_prediction_on_stale_images_and_on_nan() {
        let mut c = Controller::new(ControllerConfig::default());
        assert_eq!(c.tick(0.0, None).stop, Some(StopReason::NoPrediction));
        let stale = c.tick(2.0, Some(&prediction(0.2, 0.0, (0.0, 2.0), 1.4)));
        assert!(
            matches!(stale.stop, Some(StopReason::StaleImage { age_s }) if (age_s - 0.6).abs() < 1e-9)
        );
        assert_eq!((stale.v_mps, stale.w_radps), (0.0, 0.0));
        let fresh = c.tick(2.0, Some(&prediction(0.2, 0.0, (0.0, 2.0), 1.6)));
        assert_eq!(fresh.stop, None);
        // An image stamped 0.6 s ahead of the clock: the clocks disagree, stop.
        let ahead = c.tick(2.0, Some(&prediction(0.2, 0.0, (0.0, 2.0), 2.6)));
        assert!(
            matches!(ahead.stop, Some(StopReason::StaleImage { age_s }) if (age_s + 0.6).abs() < 1e-9)
        );
        let no_clock = c.tick(f64::NAN, Some(&prediction(0.2, 0.0, (0.0, 2.0), 1.6)));
        assert_eq!(no_clock.stop, Some(StopReason::NonFinite));
        for bad in [
            prediction(f64::NAN, 0.0, (0.0, 1.0), 2.0),
            prediction(0.1, f64::INFINITY, (0.0, 1.0), 2.0),
            prediction(0.1, 0.0, (f64::NAN, 1.0), 2.0),
        ] {
            let cmd = c.tick(2.0, Some(&bad));
            assert_eq!(
                cmd,
                Command {
                    v_mps: 0.0,
                    w_radps: 0.0,
                    stop: Some(StopReason::NonFinite)
                }
            );
        }
    }

    #[test]
    fn stops_on_arrival_after_consecutive_ticks_only() {
        let mut c = Controller::new(ControllerConfig::default());
        let near = prediction(0.05, 0.0, (0.05, 0.1), 0.0);
        let far = prediction(0.2, 0.0, (0.0, 1.5), 0.0);
        assert_eq!(c.tick(0.0, Some(&near)).stop, None);
        assert_eq!(c.tick(0.0, Some(&near)).stop, None);
        // A far prediction resets the count.
        assert_eq!(c.tick(0.0, Some(&far)).stop, None);
        assert_eq!(c.tick(0.0, Some(&near)).stop, None);
        assert_eq!(c.tick(0.0, Some(&near)).stop, None);
        let third = c.tick(0.0, Some(&near));
        assert!(
            matches!(third.stop, Some(StopReason::Arrived { distance_m }) if (distance_m - 0.05f64.hypot(0.1)).abs() < 1e-12)
        );
        assert_eq!((third.v_mps, third.w_radps), (0.0, 0.0));
    }
}
