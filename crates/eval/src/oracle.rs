//! Label-perfect controllers: the policy's own executor (the runtime's receding-horizon
//! controller: first command each tick, clamped keeping the radius, stopping on arrival) fed
//! every tick with the prediction a policy that predicts its training labels exactly would
//! make. Their rows in `lelan eval` are the ceiling of a policy that learns its labels and
//! nothing else: what a policy adds above them comes from what the labels do not say.
//!
//! A label is the target's pose; the command sequence a perfect policy predicts for it is the
//! one that minimises J_pose + J_smooth within the head's limits: constant `(v, ω)` over the
//! horizon along the circular arc that leaves straight ahead and ends on the pose
//! ([`arc_to`]). With the teacher ([`LabelSource::Teacher`]), J_col asks the first poses to
//! follow the labeling pipeline's collision-avoiding teacher as well, so the first command
//! follows the teacher's first half (the arc to its fourth waypoint over four steps).

use lelan_data::camera::{masked_median, point_cloud};
use lelan_data::label::{LabelConfig, obstacle_cells, teacher};
use lelan_infer::{Controller as RateController, ControllerConfig, Prediction};
use lelan_model::config::LelanConfig;
use lelan_model::objective::TEACHER_WAYPOINT_SPACING_M;
use lelan_sim::episode::{Controller, Observation};
use lelan_sim::geometry::V2;
use lelan_sim::render::CameraRig;
use lelan_sim::robot::Command;
use lelan_sim::walk::camera_spec;
use nalgebra::Point3;

/// Where a label-perfect controller's label comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LabelSource {
    /// The target's true centre, every tick, seen or not (dynamic targets tracked).
    TruePose,
    /// The labeling pipeline's pose: the masked depth median of the target's pixels in the
    /// level camera frame (`lelan_data::label::label_frame` over the frame's true mask and
    /// depth). While the target is out of view, the last labeled pose carried by odometry;
    /// before it was ever seen, no prediction (the executor stops).
    LabeledPose,
    /// [`LabelSource::LabeledPose`] and the labeling pipeline's teacher toward it, planned
    /// every tick around the frame's obstacle points (`obstacle_cells`, default
    /// [`LabelConfig`]); where every teacher candidate collides, the pose alone.
    Teacher,
}

/// What the policy's head can output and over how long: a label-perfect prediction stays
/// inside it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadLimits {
    /// Commands per prediction.
    pub horizon: usize,
    /// Seconds per command.
    pub dt_s: f64,
    /// Largest linear velocity, m/s (the head outputs `[0, v_max]`).
    pub v_max_mps: f64,
    /// Largest angular velocity magnitude, rad/s.
    pub w_max_radps: f64,
}

impl HeadLimits {
    /// The head of `config`.
    pub fn of(config: &LelanConfig) -> Self {
        Self {
            horizon: config.horizon,
            dt_s: config.dt_s,
            v_max_mps: config.v_max_mps,
            w_max_radps: config.w_max_radps,
        }
    }
}

impl Default for HeadLimits {
    /// The official head (`LelanConfig::tiny()` and the released checkpoints): 24 commands of
    /// 0.333 s, v ≤ 0.5 m/s, |ω| ≤ 1 rad/s.
    fn default() -> Self {
        Self::of(&LelanConfig::tiny())
    }
}

/// A constant command held over a horizon and where it ends.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Arc {
    /// Linear velocity, m/s.
    pub v_mps: f64,
    /// Angular velocity, rad/s, + = left.
    pub w_radps: f64,
    /// Where it ends, robot frame `(forward, left)`, metres.
    pub end_m: [f64; 2],
}

/// The constant `(v, ω)` that, held for `steps` commands of `limits.dt_s`, drives the
/// circular arc leaving straight ahead from the origin to `goal_m` (robot frame forward,
/// left, metres): turn `θ = 2·atan2(left, forward)`, arc length `r·θ` with radius
/// `r = |goal|² / (2·left)` (the straight segment when `left = 0` and `forward ≥ 0`). Where
/// that needs more than the head's limits, each velocity is capped at its own limit: a far
/// goal keeps its turn and ends short, nearer the robot, so the next tick's arc re-aims it
/// (a goal behind turns at `2π / T`, not along a circle of infinite radius). A goal at the
/// origin gives the zero command.
pub fn arc_to(goal_m: [f64; 2], steps: usize, limits: &HeadLimits) -> Arc {
    let [f, l] = goal_m;
    let d2 = f * f + l * l;
    let t = steps as f64 * limits.dt_s;
    if d2 < 1e-12 || t <= 0.0 {
        return Arc {
            v_mps: 0.0,
            w_radps: 0.0,
            end_m: [0.0, 0.0],
        };
    }
    let (length_m, turn_rad) = if l.abs() < 1e-9 && f > 0.0 {
        (f, 0.0)
    } else {
        // Straight behind: any side does; left.
        let l = if l.abs() < 1e-9 { 1e-9 } else { l };
        let turn = 2.0 * l.atan2(f);
        (d2 / (2.0 * l) * turn, turn)
    };
    let v = (length_m / t).min(limits.v_max_mps);
    let w = (turn_rad / t).clamp(-limits.w_max_radps, limits.w_max_radps);
    let end_m = if (w * t).abs() < 1e-9 {
        [v * t, 0.0]
    } else {
        let a = w * t;
        [v / w * a.sin(), v / w * (1.0 - a.cos())]
    };
    Arc {
        v_mps: v,
        w_radps: w,
        end_m,
    }
}

/// The level-frame (pitch undone) points of a rig's camera-frame points, as labeling
/// computes them from the walk's camera spec.
fn level_points(rig: &CameraRig, points: &[Option<Point3<f64>>]) -> Vec<Option<Point3<f64>>> {
    let spec = camera_spec(rig);
    points
        .iter()
        .map(|p| p.map(|p| spec.level_from_camera(&p)))
        .collect()
}

/// A frame's level-frame points and the target's mask, kept for planning a teacher.
type FramePoints = (Vec<Option<Point3<f64>>>, Vec<bool>);

/// The policy's executor driven by a label-perfect prediction ([`LabelSource`]).
pub struct LabelOracle {
    source: LabelSource,
    limits: HeadLimits,
    label: LabelConfig,
    control: RateController,
    /// The last labeled pose, world frame.
    seen_world: Option<V2>,
    /// The predicted path, robot frame, for pictures.
    path: Vec<V2>,
}

impl LabelOracle {
    /// A label-perfect controller with the official head and the runtime's default executor.
    pub fn new(source: LabelSource) -> Self {
        Self {
            source,
            limits: HeadLimits::default(),
            label: LabelConfig::default(),
            control: RateController::new(ControllerConfig::default()),
            seen_world: None,
            path: Vec::new(),
        }
    }

    /// Its label source.
    pub fn source(&self) -> LabelSource {
        self.source
    }

    /// The label of this tick, robot frame `(forward, left)`, with the level-frame points and
    /// the target's mask when the pose came from the frame.
    fn pose(&mut self, o: &Observation) -> Option<(V2, Option<FramePoints>)> {
        if self.source == LabelSource::TruePose {
            let p = o.odometry.to_local(o.target_centre_m);
            return (p.x.is_finite() && p.y.is_finite()).then_some((p, None));
        }
        let frame = o.frame;
        let mask: Vec<bool> = frame.instance.iter().map(|&i| i == o.target).collect();
        let points = point_cloud(o.rig.model(), &frame.depth_m, frame.depth_kind);
        let level = level_points(o.rig, &points);
        if let Some(p) = masked_median(&level, &mask) {
            let local = V2::new(p.z as f32, -p.x as f32);
            self.seen_world = Some(o.odometry.to_world(local));
            return Some((local, Some((level, mask))));
        }
        self.seen_world
            .map(|w| (o.odometry.to_local(w), Some((level, mask))))
    }
}

impl Controller for LabelOracle {
    fn reset(&mut self, _prompt: &str) {
        self.control.reset();
        self.seen_world = None;
        self.path.clear();
    }

    fn act(&mut self, o: &Observation) -> Command {
        let Some((goal, frame_points)) = self.pose(o) else {
            self.path.clear();
            let c = self.control.tick(o.time_s as f64, None);
            return Command {
                v_mps: c.v_mps as f32,
                w_radps: c.w_radps as f32,
            };
        };
        let goal_m = [goal.x as f64, goal.y as f64];
        let whole = arc_to(goal_m, self.limits.horizon, &self.limits);
        let mut first = (whole.v_mps, whole.w_radps);
        self.path = vec![V2::new(whole.end_m[0] as f32, whole.end_m[1] as f32)];
        if self.source == LabelSource::Teacher
            && let Some((level, mask)) = &frame_points
        {
            let obstacles = obstacle_cells(level, mask, o.rig.height_m as f64, &self.label);
            if let Some(waypoints) = teacher::plan(goal_m, &obstacles, &self.label.teacher) {
                let half = waypoints.len() / 2;
                if half > 0 {
                    let w = waypoints[half - 1];
                    let to = [
                        w[0] * TEACHER_WAYPOINT_SPACING_M,
                        w[1] * TEACHER_WAYPOINT_SPACING_M,
                    ];
                    let arc = arc_to(to, half, &self.limits);
                    first = (arc.v_mps, arc.w_radps);
                    self.path = waypoints
                        .iter()
                        .map(|w| {
                            V2::new(
                                (w[0] * TEACHER_WAYPOINT_SPACING_M) as f32,
                                (w[1] * TEACHER_WAYPOINT_SPACING_M) as f32,
                            )
                        })
                        .chain(self.path.iter().copied())
                        .collect();
                }
            }
        }
        let prediction = Prediction {
            first_command: first,
            // Camera frame: x right, z forward.
            final_position_m: (-whole.end_m[1], whole.end_m[0]),
            image_time_s: o.time_s as f64,
        };
        let c = self.control.tick(o.time_s as f64, Some(&prediction));
        Command {
            v_mps: c.v_mps as f32,
            w_radps: c.w_radps as f32,
        }
    }

    fn predicted_path(&self) -> Option<Vec<V2>> {
        (!self.path.is_empty()).then(|| self.path.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The end of `(v, ω)` held for `t` seconds by small Euler steps.
    fn integrate(v: f64, w: f64, t: f64) -> [f64; 2] {
        let n = 100_000;
        let dt = t / n as f64;
        let (mut x, mut y, mut h) = (0.0f64, 0.0f64, 0.0f64);
        for _ in 0..n {
            x += v * dt * (h + 0.5 * w * dt).cos();
            y += v * dt * (h + 0.5 * w * dt).sin();
            h += w * dt;
        }
        [x, y]
    }

    #[test]
    fn arcs_end_on_reachable_goals_and_keep_their_turn_otherwise() {
        let limits = HeadLimits::default();
        let t = 24.0 * 0.333;
        for goal in [[2.0, 0.0], [2.0, 1.0], [1.0, -1.5], [0.5, 0.3], [-0.5, 1.0]] {
            let a = arc_to(goal, 24, &limits);
            assert!(a.v_mps >= 0.0 && a.v_mps <= 0.5 && a.w_radps.abs() <= 1.0);
            let end = integrate(a.v_mps, a.w_radps, t);
            assert!(
                (end[0] - goal[0]).hypot(end[1] - goal[1]) < 1e-6,
                "{goal:?}: {end:?}"
            );
            assert!((a.end_m[0] - end[0]).hypot(a.end_m[1] - end[1]) < 1e-6);
        }
        // 6 m ahead and 1 m left needs v = 6.16 m / 7.99 s = 0.77 m/s: v capped at 0.5, the
        // turn 2·atan2(1, 6) kept, and the end (of that arc) falls short.
        let a = arc_to([6.0, 1.0], 24, &limits);
        assert!((a.v_mps - 0.5).abs() < 1e-12);
        assert!((a.w_radps - 2.0 * 1f64.atan2(6.0) / t).abs() < 1e-12);
        let end = integrate(a.v_mps, a.w_radps, t);
        assert!((a.end_m[0] - end[0]).hypot(a.end_m[1] - end[1]) < 1e-6);
        assert!(end[0].hypot(end[1]) < 4.0);
        // Straight behind: a full turn over the horizon, to the left, at full speed.
        let a = arc_to([-1.0, 0.0], 24, &limits);
        assert!((a.w_radps - std::f64::consts::TAU / t).abs() < 1e-6 && a.v_mps == 0.5);
        assert_eq!(arc_to([0.0, 0.0], 24, &limits).v_mps, 0.0);
    }
}
