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
//! stays more than `margin_m` from each remembered point or comes no closer to that point
//! than it is now (turning on the spot always is). An inadmissible command is replaced by the admissible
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
    fn is_finite(&self) -> bool {
        self.x_m.is_finite() && self.y_m.is_finite() && self.yaw_rad.is_finite()
    }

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
    /// The latest finite observation time, seconds (what a non-finite stamp is read as).
    latest_s: Option<f64>,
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
            latest_s: None,
        })
    }

    /// Its settings.
    pub fn config(&self) -> &SafetyConfig {
        &self.config
    }

    /// Forgets every point (a new episode, or odometry was reset).
    pub fn reset(&mut self) {
        self.cells.clear();
        self.latest_s = None;
    }

    /// Points remembered now.
    pub fn remembered(&self) -> usize {
        self.cells.len()
    }

    /// Records obstacle points seen at `time_s` from `pose`: robot frame (`x` forward, `y`
    /// left), metres, already restricted to heights the body can hit. Points older than
    /// `memory_s` at `time_s` are forgotten; a cell keeps its latest sighting, so a stamp that
    /// goes back in time forgets nothing seen later.
    ///
    /// Faults never make the guard forget what it saw: non-finite points are skipped; a
    /// non-finite pose skips the whole scan (the points cannot be placed); a non-finite
    /// `time_s` records the points at the latest finite stamp and forgets nothing.
    pub fn observe(&mut self, time_s: f64, pose: &Odometry, points_robot_m: &[[f64; 2]]) {
        if !pose.is_finite() {
            return;
        }
        let stamp_s = if time_s.is_finite() {
            self.latest_s = Some(self.latest_s.map_or(time_s, |t| t.max(time_s)));
            time_s
        } else {
            self.latest_s.unwrap_or(0.0)
        };
        let cell = self.config.cell_m;
        for p in points_robot_m {
            let w = pose.to_odometry_frame(*p);
            if !w.iter().all(|v| v.is_finite()) {
                continue;
            }
            let key = ((w[0] / cell).round() as i64, (w[1] / cell).round() as i64);
            let seen = self.cells.entry(key).or_insert(stamp_s);
            *seen = seen.max(stamp_s);
        }
        if time_s.is_finite() {
            let memory = self.config.memory_s;
            self.cells.retain(|_, seen| time_s - *seen <= memory);
        }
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

    /// Whether `(v, ω)` is admissible among `points` (robot frame): at every sample of the
    /// arc, each point is beyond the margin or no nearer than it is now.
    fn admissible(&self, points: &[[f64; 2]], v: f64, w: f64) -> bool {
        let c = &self.config;
        let horizon_s = c.lookahead_m / c.v_max_mps;
        // Samples 1 cm of travel apart (of the centre or of the body's rim when turning).
        let travel = (v.abs() + w.abs() * c.radius_m) * horizon_s;
        let n = ((travel / 0.01).ceil() as usize).max(1);
        (1..=n).all(|k| {
            let t = horizon_s * k as f64 / n as f64;
            let (x, y) = arc(v, w, t);
            points.iter().all(|p| {
                let gap = (p[0] - x).hypot(p[1] - y) - c.radius_m;
                gap > c.margin_m || gap >= p[0].hypot(p[1]) - c.radius_m - 1e-9
            })
        })
    }

    /// The command to send instead of `(v_mps, w_radps)` at `pose`: unchanged when it is
    /// within the guard's limits and admissible. A command beyond the limits is first clamped
    /// keeping its radius (`clamp_keep_radius`); a non-finite command or pose gives zero
    /// velocity (where the robot is, the remembered points cannot be placed).
    pub fn guard(&self, pose: &Odometry, v_mps: f64, w_radps: f64) -> Guarded {
        let c = &self.config;
        if !(pose.is_finite() && v_mps.is_finite() && w_radps.is_finite()) {
            return Guarded {
                v_mps: 0.0,
                w_radps: 0.0,
                intervened: true,
            };
        }
        let (v_in, w_in) = (v_mps, w_radps);
        let (v_mps, w_radps) = crate::clamp_keep_radius(v_in, w_in, c.v_max_mps, c.w_max_radps);
        let clamped = (v_mps, w_radps) != (v_in, w_in);
        let points = self.nearby(pose);
        if self.admissible(&points, v_mps, w_radps) {
            return Guarded {
                v_mps,
                w_radps,
                intervened: clamped,
            };
        }
        let turns = (0..11)
            // Exactly ±ω_max at the ends, within the limit in between (rounding included).
            .map(|k| c.w_max_radps * ((k as f64 - 5.0) / 5.0))
            .chain([w_radps]);
        let mut best = (f64::INFINITY, 0.0, w_radps);
        for w in turns {
            for scale in [1.0, 2.0 / 3.0, 1.0 / 3.0, 0.0] {
                let v = v_mps * scale;
                let cost =
                    ((v - v_mps) / c.v_max_mps).powi(2) + ((w - w_radps) / c.w_max_radps).powi(2);
                if cost < best.0 && self.admissible(&points, v, w) {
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
        assert!(g.admissible(&pts, out.v_mps, out.w_radps));
        let cost = (((out.v_mps - 0.3) / 0.3).powi(2)) + (out.w_radps / 0.5).powi(2);
        for k in 0..11 {
            let w: f64 = -0.5 + 0.1 * k as f64;
            for s in [1.0f64, 2.0 / 3.0, 1.0 / 3.0, 0.0] {
                let c: f64 = ((0.3 * s - 0.3) / 0.3f64).powi(2) + (w / 0.5f64).powi(2);
                if c < cost - 1e-12 {
                    assert!(!g.admissible(&pts, 0.3 * s, w), "missed ({}, {w})", 0.3 * s);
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

    #[test]
    fn faults_found_by_the_property_tests_stay_fixed() {
        // A non-finite command used to come back as (0, NaN); a huge one hung the roll-out.
        let g = guard_with(&[[0.25, 0.0]]);
        let pose = Odometry::default();
        for (v, w) in [(f64::NAN, 0.0), (0.1, f64::INFINITY)] {
            let out = g.guard(&pose, v, w);
            assert_eq!((out.v_mps, out.w_radps, out.intervened), (0.0, 0.0, true));
        }
        let out = g.guard(&pose, 1e300, 0.0);
        assert!(out.intervened && out.v_mps.abs() <= 0.3 && out.w_radps.abs() <= 0.5);
        // A non-finite pose: the points cannot be placed, so stand still.
        let lost = Odometry {
            x_m: f64::NAN,
            ..pose
        };
        assert_eq!(g.guard(&lost, 0.3, 0.0).v_mps, 0.0);
        // A scan from a non-finite pose is skipped, one with a NaN stamp kept, and neither
        // forgets what was seen.
        let mut g = guard_with(&[[0.25, 0.0]]);
        g.observe(1.0, &lost, &[[0.0, 0.3]]);
        assert_eq!(g.remembered(), 1);
        g.observe(f64::NAN, &pose, &[[0.0, 0.3], [f64::INFINITY, 0.0]]);
        assert_eq!(g.remembered(), 2);
        // A stamp that goes back in time keeps each cell's latest sighting.
        g.observe(-20.0, &pose, &[]);
        assert_eq!(g.remembered(), 2);
        // The ends of the turn candidates are ±ω_max exactly (they were 1 ulp over).
        let w_max = 0.935_608_062_637_683_3;
        let g = SafetyGuard::new(SafetyConfig {
            w_max_radps: w_max,
            ..SafetyConfig::default()
        })
        .expect("valid settings");
        let mut g = g;
        g.observe(
            0.0,
            &pose,
            &[[0.2, 0.0], [0.0, 0.2], [-0.2, 0.0], [0.0, -0.2]],
        );
        let out = g.guard(&pose, 0.3, 100.0);
        assert!(out.w_radps.abs() <= w_max, "{out:?}");
        // Touching one point no longer licenses driving towards another within the margin:
        // the body overlaps a point behind it, and straight on comes within 0.03 m of one
        // ahead.
        let g = guard_with(&[[-0.16, 0.0], [0.32, 0.0]]);
        let out = g.guard(&pose, 0.3, 0.0);
        assert!(out.intervened && out.v_mps < 0.3, "{out:?}");
    }
}
