//! A collision guard between the policy and the motors: it vetoes a command that would bring
//! the body into something a range sensor (depth camera, lidar) has seen, and sends the
//! admissible command nearest to it instead.
//!
//! New with respect to the official code, which sends the policy's command whatever is in the
//! way (reference §14.1). The policy itself sees only RGB; the guard needs obstacle points
//! from another sensor, in the robot frame, and odometry to remember points that have left the
//! sensor's view (a 90° camera no longer sees what the robot passes beside, nor anything
//! lower than itself within about half a metre).
//!
//! Every tick, [`SafetyGuard::guard`] rolls the command out as a unicycle arc for
//! `lookahead_m / v_max` seconds; the command is admissible when along the whole arc the body
//! stays more than `margin_m` from every remembered point, or never comes closer than it is
//! now (turning on the spot always is). An inadmissible command is replaced by the admissible
//! one of least normalised change `((v' − v)/v_max)² + ((ω' − ω)/ω_max)²` among speeds
//! `v·{1, ⅔, ⅓, 0}` and 11 turn rates across `[−ω_max, ω_max]` (plus `ω` itself).
//!
//! The defaults keep `lookahead_m + margin_m` (0.15 m) inside the simulator's 0.2 m success
//! radius, so the guard never stops the robot short of a target it is driving into: it only
//! steps in within the last 0.15 m before contact.

use std::collections::HashMap;

use crate::InferError;

/// Settings of a [`SafetyGuard`].
#[derive(Debug, Clone, PartialEq)]
pub struct SafetyConfig {
    /// Body radius, metres (the simulator's robot: 0.18).
    pub radius_m: f64,
    /// Least gap kept between the body and any point, metres.
    pub margin_m: f64,
    /// How far ahead a command is rolled out at full speed, metres.
    pub lookahead_m: f64,
    /// How long a point is remembered after it was last seen, seconds.
    pub memory_s: f64,
    /// Side of the world-frame grid points are remembered on, metres.
    pub cell_m: f64,
    /// Linear velocity limit, m/s (the controller's 0.3).
    pub v_max_mps: f64,
    /// Angular velocity limit, rad/s (the controller's 0.5).
    pub w_max_radps: f64,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        Self {
            radius_m: 0.18,
            margin_m: 0.03,
            lookahead_m: 0.12,
            memory_s: 10.0,
            cell_m: 0.02,
            v_max_mps: 0.3,
            w_max_radps: 0.5,
        }
    }
}

/// A planar pose from odometry: position, metres, and heading, radians (counter-clockwise
/// from the odometry frame's `x`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Odometry {
    /// Position `x`, metres.
    pub x_m: f64,
    /// Position `y`, metres.
    pub y_m: f64,
    /// Heading, radians.
    pub yaw_rad: f64,
}

impl Odometry {
    fn to_odometry_frame(self, p: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.yaw_rad.sin_cos();
        [
            self.x_m + c * p[0] - s * p[1],
            self.y_m + s * p[0] + c * p[1],
        ]
    }

    fn to_robot_frame(self, p: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.yaw_rad.sin_cos();
        let (dx, dy) = (p[0] - self.x_m, p[1] - self.y_m);
        [c * dx + s * dy, -s * dx + c * dy]
    }
}

/// What [`SafetyGuard::guard`] sends.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Guarded {
    /// Linear velocity, m/s.
    pub v_mps: f64,
    /// Angular velocity, rad/s.
    pub w_radps: f64,
    /// Whether the command was replaced.
    pub intervened: bool,
}

/// Remembers obstacle points and vetoes commands that would run into them.
#[derive(Debug, Clone)]
pub struct SafetyGuard {
    config: SafetyConfig,
    /// Occupied cells of the odometry frame and when each was last seen, seconds.
    cells: HashMap<(i64, i64), f64>,
}

impl SafetyGuard {
    /// A guard with `config`; every setting must be finite and positive.
    pub fn new(config: SafetyConfig) -> Result<Self, InferError> {
        for (field, value) in [
            ("radius_m", config.radius_m),
            ("margin_m", config.margin_m),
            ("lookahead_m", config.lookahead_m),
            ("memory_s", config.memory_s),
            ("cell_m", config.cell_m),
            ("v_max_mps", config.v_max_mps),
            ("w_max_radps", config.w_max_radps),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(InferError::SafetyConfig { field, value });
            }
        }
        Ok(Self {
            config,
            cells: HashMap::new(),
        })
    }

    /// Its settings.
    pub fn config(&self) -> &SafetyConfig {
        &self.config
    }

    /// Forgets every point (a new episode, or odometry was reset).
    pub fn reset(&mut self) {
        self.cells.clear();
    }

    /// Points remembered now.
    pub fn remembered(&self) -> usize {
        self.cells.len()
    }

    /// Records obstacle points seen at `time_s` from `pose`: robot frame (`x` forward, `y`
    /// left), metres, already restricted to heights the body can hit. Non-finite points are
    /// skipped; points older than `memory_s` are forgotten.
    pub fn observe(&mut self, time_s: f64, pose: &Odometry, points_robot_m: &[[f64; 2]]) {
        let cell = self.config.cell_m;
        for p in points_robot_m
            .iter()
            .filter(|p| p.iter().all(|v| v.is_finite()))
        {
            let w = pose.to_odometry_frame(*p);
            let key = ((w[0] / cell).round() as i64, (w[1] / cell).round() as i64);
            self.cells.insert(key, time_s);
        }
        let memory = self.config.memory_s;
        self.cells.retain(|_, seen| time_s - *seen <= memory);
    }

    /// The remembered points near the body, robot frame.
    fn nearby(&self, pose: &Odometry) -> Vec<[f64; 2]> {
        let c = &self.config;
        let reach = c.radius_m + c.margin_m + c.lookahead_m + c.cell_m;
        self.cells
            .keys()
            .map(|&(i, j)| pose.to_robot_frame([i as f64 * c.cell_m, j as f64 * c.cell_m]))
            .filter(|p| p[0].hypot(p[1]) <= reach)
            .collect()
    }

    /// Whether `(v, ω)` is admissible among `points` (robot frame), `gap_now_m` being the
    /// body's gap to them now.
    fn admissible(&self, points: &[[f64; 2]], gap_now_m: f64, v: f64, w: f64) -> bool {
        let c = &self.config;
        let horizon_s = c.lookahead_m / c.v_max_mps;
        // Samples 1 cm of travel apart (of the centre or of the body's rim when turning).
        let travel = (v.abs() + w.abs() * c.radius_m) * horizon_s;
        let n = ((travel / 0.01).ceil() as usize).max(1);
        (1..=n).all(|k| {
            let t = horizon_s * k as f64 / n as f64;
            let (x, y) = arc(v, w, t);
            let gap = points
                .iter()
                .map(|p| (p[0] - x).hypot(p[1] - y))
                .fold(f64::INFINITY, f64::min)
                - c.radius_m;
            gap > c.margin_m || gap >= gap_now_m - 1e-9
        })
    }

    /// The command to send instead of `(v_mps, w_radps)` at `pose` (unchanged when it is
    /// admissible).
    pub fn guard(&self, pose: &Odometry, v_mps: f64, w_radps: f64) -> Guarded {
        let points = self.nearby(pose);
        let c = &self.config;
        let gap_now = points
            .iter()
            .map(|p| p[0].hypot(p[1]))
            .fold(f64::INFINITY, f64::min)
            - c.radius_m;
        if self.admissible(&points, gap_now, v_mps, w_radps) {
            return Guarded {
                v_mps,
                w_radps,
                intervened: false,
            };
        }
        let turns = (0..11)
            .map(|k| -c.w_max_radps + 2.0 * c.w_max_radps * k as f64 / 10.0)
            .chain([w_radps]);
        let mut best = (f64::INFINITY, 0.0, w_radps);
        for w in turns {
            for scale in [1.0, 2.0 / 3.0, 1.0 / 3.0, 0.0] {
                let v = v_mps * scale;
                let cost =
                    ((v - v_mps) / c.v_max_mps).powi(2) + ((w - w_radps) / c.w_max_radps).powi(2);
                if cost < best.0 && self.admissible(&points, gap_now, v, w) {
                    best = (cost, v, w);
                }
            }
        }
        Guarded {
            v_mps: best.1,
            w_radps: best.2,
            intervened: true,
        }
    }
}

/// The robot-frame position after `t` seconds of `(v, ω)` from the origin.
fn arc(v: f64, w: f64, t: f64) -> (f64, f64) {
    if w.abs() < 1e-9 {
        (v * t, 0.0)
    } else {
        let r = v / w;
        (r * (w * t).sin(), r * (1.0 - (w * t).cos()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn guard_with(points: &[[f64; 2]]) -> SafetyGuard {
        let mut g = SafetyGuard::new(SafetyConfig::default()).expect("default settings are valid");
        g.observe(0.0, &Odometry::default(), points);
        g
    }

    #[test]
    fn a_clear_path_passes_unchanged() {
        let g = guard_with(&[[2.0, 0.0], [0.0, 1.0]]);
        let out = g.guard(&Odometry::default(), 0.3, 0.1);
        assert_eq!((out.v_mps, out.w_radps, out.intervened), (0.3, 0.1, false));
    }

    #[test]
    fn a_wall_ahead_inside_the_lookahead_is_avoided_by_the_least_change() {
        // A point 0.30 m ahead: the body (0.18) is 0.12 m from it. Straight on at 0.3 m/s for
        // 0.4 s closes to −0.00 m < the 0.03 m margin: vetoed.
        let g = guard_with(&[[0.30, 0.0]]);
        let out = g.guard(&Odometry::default(), 0.3, 0.0);
        assert!(out.intervened);
        // The replacement is admissible and no other candidate is closer to (0.3, 0).
        let pts = g.nearby(&Odometry::default());
        assert!(g.admissible(&pts, 0.12, out.v_mps, out.w_radps));
        let cost = (((out.v_mps - 0.3) / 0.3).powi(2)) + (out.w_radps / 0.5).powi(2);
        for k in 0..11 {
            let w: f64 = -0.5 + 0.1 * k as f64;
            for s in [1.0f64, 2.0 / 3.0, 1.0 / 3.0, 0.0] {
                let c: f64 = ((0.3 * s - 0.3) / 0.3f64).powi(2) + (w / 0.5f64).powi(2);
                if c < cost - 1e-12 {
                    assert!(
                        !g.admissible(&pts, 0.12, 0.3 * s, w),
                        "missed ({}, {w})",
                        0.3 * s
                    );
                }
            }
        }
    }

    #[test]
    fn the_veto_starts_exactly_where_the_arc_comes_within_the_margin() {
        // Straight ahead the gap after the 0.4 s horizon is d − 0.18 − 0.12: admissible while
        // that exceeds 0.03, i.e. for a point farther than 0.33 m (cell rounding aside: the
        // points lie on the 2 cm grid).
        for (d, vetoed) in [(0.36, false), (0.34, false), (0.32, true), (0.30, true)] {
            let out = guard_with(&[[d, 0.0]]).guard(&Odometry::default(), 0.3, 0.0);
            assert_eq!(out.intervened, vetoed, "point at {d} m");
        }
    }

    #[test]
    fn points_are_remembered_in_the_odometry_frame_and_forgotten_after_memory_s() {
        let mut g = SafetyGuard::new(SafetyConfig::default()).expect("default settings are valid");
        // Seen 0.5 m ahead from the origin; the robot then stands 0.3 m to the right of it,
        // turned 90° left: the point is 0.3 m straight ahead.
        g.observe(0.0, &Odometry::default(), &[[0.5, 0.0]]);
        let pose = Odometry {
            x_m: 0.5,
            y_m: -0.3,
            yaw_rad: std::f64::consts::FRAC_PI_2,
        };
        let p = g.nearby(&pose);
        assert_eq!(p.len(), 1);
        assert!(
            (p[0][0] - 0.3).abs() < 1e-9 && p[0][1].abs() < 1e-9,
            "{p:?}"
        );
        // Straight on at full speed closes the gap below the margin, so the guard steps in.
        assert!(g.guard(&pose, 0.3, 0.0).intervened);
        g.observe(10.5, &pose, &[]);
        assert_eq!(g.remembered(), 0);
        assert!(!g.guard(&pose, 0.3, 0.0).intervened);
    }

    #[test]
    fn turning_on_the_spot_is_always_admissible_and_bad_settings_are_named() {
        let g = guard_with(&[[0.2, 0.0], [0.0, 0.2], [-0.2, 0.0], [0.0, -0.2]]);
        let out = g.guard(&Odometry::default(), 0.3, 0.5);
        assert_eq!((out.v_mps, out.w_radps), (0.0, 0.5));
        let err = SafetyGuard::new(SafetyConfig {
            margin_m: f64::NAN,
            ..SafetyConfig::default()
        })
        .expect_err("a NaN margin is refused");
        assert_eq!(
            err.to_string(),
            "safety guard: margin_m must be finite and positive, got NaN"
        );
    }
}
