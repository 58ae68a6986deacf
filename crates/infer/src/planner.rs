//! A state-lattice planner toward a goal around remembered obstacle points: the classical
//! baseline's planner (the paper's appendix), usable by a robot with a depth sensor as the
//! planner behind a policy's goal ([`crate::GoalWindow`]).
//!
//! Each tick it scores 15 primitives — a constant `(v, ω)` held for [`STEPS`] steps of
//! [`STEP_S`] — by the smallest squared distance of their poses to the goal, plus 1000 when a
//! pose short of the goal comes within the body radius + 8 cm of a remembered obstacle point,
//! and sends the best one's command (receding horizon). The reference we port from does not
//! give the paper's 15 `(v, ω)` pairs, so the grid `v ∈ {0.1, 0.2, 0.3} m/s ×
//! ω ∈ {−0.5, −0.25, 0, 0.25, 0.5} rad/s` stands in for them.
//!
//! Obstacle points are kept on a [`CELL_M`] grid of the odometry frame for [`MEMORY_S`]
//! seconds after they were last seen: a 90° camera loses what the robot passes beside, the
//! room keeps it. It computes in `f32`, as the simulator's benchmark figures were made.

use std::collections::HashMap;

/// The planner's primitives, `(v m/s, ω rad/s)`.
pub const PRIMITIVES: [(f32, f32); 15] = {
    let mut p = [(0.0, 0.0); 15];
    let v = [0.1, 0.2, 0.3];
    let w = [-0.5, -0.25, 0.0, 0.25, 0.5];
    let mut i = 0;
    while i < 15 {
        p[i] = (v[i / 5], w[i % 5]);
        i += 1;
    }
    p
};
/// Steps per primitive.
pub const STEPS: usize = 8;
/// Step length, seconds (the official integrator's dt).
pub const STEP_S: f32 = 0.333;
/// How long an obstacle point is remembered after it was last seen, seconds.
pub const MEMORY_S: f32 = 10.0;
/// The side of the obstacle memory's cells, metres.
pub const CELL_M: f32 = 0.05;
/// Remembered points farther than this from the robot are left out of the plan, metres.
pub const PLAN_RANGE_M: f32 = 4.0;
/// Clearance kept beyond the body radius, metres.
pub const MARGIN_M: f32 = 0.08;
/// The goal counts as reached within the body radius plus this, metres.
pub const ARRIVAL_MARGIN_M: f32 = 0.12;
/// Turn rate of the search and of [`LatticePlanner::turning_when_blocked`], rad/s.
pub const TURN_RADPS: f32 = 0.5;

/// A planar pose, `f32`: position, metres, heading, radians (counter-clockwise from `x`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose {
    /// Position `x`, metres.
    pub x_m: f32,
    /// Position `y`, metres.
    pub y_m: f32,
    /// Heading, radians.
    pub yaw_rad: f32,
}

impl Pose {
    /// A pose.
    pub fn new(x_m: f32, y_m: f32, yaw_rad: f32) -> Self {
        Self { x_m, y_m, yaw_rad }
    }

    /// A point of the odometry frame in this pose's frame (`x` forward, `y` left).
    pub fn to_local(&self, p: [f32; 2]) -> [f32; 2] {
        let (s, c) = self.yaw_rad.sin_cos();
        let (dx, dy) = (p[0] - self.x_m, p[1] - self.y_m);
        [c * dx + s * dy, -s * dx + c * dy]
    }

    /// A point of this pose's frame in the odometry frame.
    pub fn to_world(&self, p: [f32; 2]) -> [f32; 2] {
        let (s, c) = self.yaw_rad.sin_cos();
        [
            self.x_m + (c * p[0] - s * p[1]),
            self.y_m + (s * p[0] + c * p[1]),
        ]
    }

    /// The pose after `(v, ω)` held for `dt_s`: the exact unicycle arc (its chord along the
    /// mean heading).
    pub fn integrate(&self, v_mps: f32, w_radps: f32, dt_s: f32) -> Self {
        let dtheta = w_radps * dt_s;
        let half = dtheta / 2.0;
        let sinc = if half.abs() < 1e-4 {
            1.0 - half * half / 6.0
        } else {
            half.sin() / half
        };
        let chord = v_mps * dt_s * sinc;
        let heading = self.yaw_rad + half;
        Self::new(
            self.x_m + chord * heading.cos(),
            self.y_m + chord * heading.sin(),
            self.yaw_rad + dtheta,
        )
    }
}

/// Squared distance.
fn distance(p: [f32; 2], q: [f32; 2]) -> f32 {
    let (dx, dy) = (p[0] - q[0], p[1] - q[1]);
    dx * dx + dy * dy
}

/// The poses of primitive `(v, ω)` from the robot-frame origin, one per step.
pub fn rollout(v_mps: f32, w_radps: f32) -> Vec<Pose> {
    let mut p = Pose::default();
    (0..STEPS)
        .map(|_| {
            p = p.integrate(v_mps, w_radps, STEP_S);
            p
        })
        .collect()
}

/// What one [`LatticePlanner::plan`] decided.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// Linear velocity, m/s.
    pub v_mps: f32,
    /// Angular velocity, rad/s.
    pub w_radps: f32,
    /// The chosen primitive's poses, robot frame (`x` forward, `y` left), metres; empty when
    /// it stops, searches or turns on the spot.
    pub path_m: Vec<[f32; 2]>,
}

/// The planner with its obstacle memory.
#[derive(Debug, Clone)]
pub struct LatticePlanner {
    radius_m: f32,
    /// Obstacle cells (odometry frame, [`CELL_M`]) with the time they were last seen.
    memory: HashMap<(i32, i32), f32>,
    turn_when_blocked: bool,
}

impl LatticePlanner {
    /// A planner for a body of `radius_m`.
    pub fn new(radius_m: f32) -> Self {
        Self {
            radius_m,
            memory: HashMap::new(),
            turn_when_blocked: false,
        }
    }

    /// The same planner, turning on the spot towards the goal (at [`TURN_RADPS`]) when every
    /// primitive would come within clearance of an obstacle point. A goal that lies behind a
    /// wall then turns the robot along it instead of into it; the paper's planner, whose
    /// goals come from a detector and so lie on a seen object, drives its best blocked
    /// primitive.
    pub fn turning_when_blocked(mut self) -> Self {
        self.turn_when_blocked = true;
        self
    }

    /// Forgets every obstacle point (a new episode).
    pub fn reset(&mut self) {
        self.memory.clear();
    }

    /// Points remembered now.
    pub fn remembered(&self) -> usize {
        self.memory.len()
    }

    /// Records obstacle points seen at `time_s`, odometry frame (floor positions of what
    /// the body can hit), and forgets those last seen more than [`MEMORY_S`] before it.
    /// Non-finite points are skipped; a non-finite `time_s` records and forgets nothing.
    pub fn remember(&mut self, time_s: f32, points_odom_m: impl IntoIterator<Item = [f32; 2]>) {
        if !time_s.is_finite() {
            return;
        }
        for w in points_odom_m {
            if !(w[0].is_finite() && w[1].is_finite()) {
                continue;
            }
            let cell = (
                (w[0] / CELL_M).round() as i32,
                (w[1] / CELL_M).round() as i32,
            );
            self.memory.insert(cell, time_s);
        }
        self.memory.retain(|_, seen| time_s - *seen <= MEMORY_S);
    }

    /// Whether the body at `pose` is within [`ARRIVAL_MARGIN_M`] of `goal_odom_m` (where
    /// [`LatticePlanner::plan`] stops).
    pub fn arrived(&self, pose: &Pose, goal_odom_m: [f32; 2]) -> bool {
        self.reached(pose.to_local(goal_odom_m))
    }

    /// Whether a goal at `goal` (robot frame) is within reach of arrival.
    fn reached(&self, goal: [f32; 2]) -> bool {
        distance(goal, [0.0, 0.0]).sqrt() < self.radius_m + ARRIVAL_MARGIN_M
    }

    /// The command toward `goal_odom_m` (odometry frame) from `pose`: stop within
    /// [`ARRIVAL_MARGIN_M`] of the body, else the best primitive (or, when told to and all
    /// are blocked, a turn on the spot towards the goal); with no goal, a turn on the spot
    /// to the left to search. A non-finite goal or pose stops.
    pub fn plan(&self, pose: &Pose, goal_odom_m: Option<[f32; 2]>) -> Plan {
        let turn = |w_radps| Plan {
            v_mps: 0.0,
            w_radps,
            path_m: Vec::new(),
        };
        let Some(goal_odom_m) = goal_odom_m else {
            return turn(TURN_RADPS);
        };
        let goal = pose.to_local(goal_odom_m);
        if !(goal[0].is_finite() && goal[1].is_finite()) || self.reached(goal) {
            return turn(0.0);
        }
        let obstacles: Vec<[f32; 2]> = self
            .memory
            .keys()
            .map(|&(i, j)| pose.to_local([i as f32 * CELL_M, j as f32 * CELL_M]))
            .filter(|l| distance(*l, [0.0, 0.0]).sqrt() < PLAN_RANGE_M)
            .collect();
        let clearance = self.radius_m + MARGIN_M;
        // (cost, primitive, poses, blocked)
        let mut best = (f32::INFINITY, PRIMITIVES[0], Vec::new(), true);
        for &(v, w) in &PRIMITIVES {
            let poses = rollout(v, w);
            let at = |p: &Pose| [p.x_m, p.y_m];
            let reach = poses
                .iter()
                .map(|p| distance(at(p), goal))
                .fold(f32::INFINITY, f32::min);
            // Poses past the goal are not checked: the obstacle beyond it does not matter.
            let blocked = poses
                .iter()
                .take_while(|p| distance(at(p), goal).sqrt() > self.radius_m)
                .any(|p| {
                    obstacles
                        .iter()
                        .any(|q| distance(at(p), *q).sqrt() < clearance)
                });
            let cost = reach + if blocked { 1000.0 } else { 0.0 };
            if cost < best.0 {
                best = (cost, (v, w), poses, blocked);
            }
        }
        // The cheapest primitive is blocked only when all are (1000 dwarfs any reach).
        if self.turn_when_blocked && best.3 {
            return turn(if goal[1] >= 0.0 {
                TURN_RADPS
            } else {
                -TURN_RADPS
            });
        }
        Plan {
            v_mps: best.1.0,
            w_radps: best.1.1,
            path_m: best.2.iter().map(|p| [p.x_m, p.y_m]).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn primitives_are_the_grid_and_roll_out_exact_arcs() {
        assert_eq!(PRIMITIVES.len(), 15);
        assert_eq!(PRIMITIVES[0], (0.1, -0.5));
        assert_eq!(PRIMITIVES[14], (0.3, 0.5));
        let straight = rollout(0.3, 0.0);
        assert!((straight[7].x_m - 0.3 * 8.0 * STEP_S).abs() < 1e-5);
        let arc = rollout(0.3, 0.5);
        let (r, theta) = (0.6f32, 0.5 * 8.0 * STEP_S);
        assert!((arc[7].x_m - r * theta.sin()).abs() < 1e-4);
        assert!((arc[7].y_m - r * (1.0 - theta.cos())).abs() < 1e-4);
    }

    #[test]
    fn it_drives_straight_at_a_clear_goal_and_around_a_point_in_the_way() {
        let pose = Pose::new(1.0, 2.0, std::f32::consts::FRAC_PI_2);
        // 3 m ahead of a robot facing +y.
        let goal = pose.to_world([3.0, 0.0]);
        let mut planner = LatticePlanner::new(0.18);
        let clear = planner.plan(&pose, Some(goal));
        assert_eq!((clear.v_mps, clear.w_radps), (0.3, 0.0));
        assert_eq!(clear.path_m.len(), STEPS);
        // A point 0.6 m ahead blocks the straight primitives (clearance 0.26 m).
        planner.remember(0.0, [pose.to_world([0.6, 0.0])]);
        assert_eq!(planner.remembered(), 1);
        let around = planner.plan(&pose, Some(goal));
        assert!(around.w_radps != 0.0, "{around:?}");
        let o = pose.to_local(pose.to_world([0.6, 0.0]));
        for p in &around.path_m {
            assert!((p[0] - o[0]).hypot(p[1] - o[1]) >= 0.26, "{p:?} too near");
        }
        // Forgotten MEMORY_S after it was last seen, not before.
        planner.remember(MEMORY_S, []);
        assert_eq!(planner.remembered(), 1);
        planner.remember(MEMORY_S + 0.01, []);
        assert_eq!(planner.remembered(), 0);
    }

    #[test]
    fn it_searches_without_a_goal_stops_at_it_and_on_faults() {
        let mut planner = LatticePlanner::new(0.18);
        let pose = Pose::default();
        let search = planner.plan(&pose, None);
        assert_eq!((search.v_mps, search.w_radps), (0.0, TURN_RADPS));
        let near = planner.plan(&pose, Some([0.29, 0.0]));
        assert_eq!((near.v_mps, near.w_radps), (0.0, 0.0));
        assert!(planner.plan(&pose, Some([0.31, 0.0])).v_mps > 0.0);
        let nan = planner.plan(&pose, Some([f32::NAN, 0.0]));
        assert_eq!((nan.v_mps, nan.w_radps), (0.0, 0.0));
        planner.remember(f32::NAN, [[1.0, 0.0]]);
        planner.remember(0.0, [[f32::INFINITY, 0.0]]);
        assert_eq!(planner.remembered(), 0);
    }

    #[test]
    fn walled_in_it_turns_towards_the_goal_only_when_told_to() {
        // A wall of points 0.3 m ahead across ±2 m: every primitive moves at least 0.19 m
        // forward in its 8 steps (the slowest arc, radius 0.2 m, ends at x = 0.2 sin 1.33),
        // so each comes within 0.11 m of it, inside the 0.26 m clearance.
        let wall: Vec<[f32; 2]> = (-40..=40).map(|k| [0.3, k as f32 * 0.05]).collect();
        let pose = Pose::default();
        let mut paper = LatticePlanner::new(0.18);
        paper.remember(0.0, wall.iter().copied());
        assert!(paper.plan(&pose, Some([2.0, 1.0])).v_mps > 0.0);
        let mut turning = LatticePlanner::new(0.18).turning_when_blocked();
        turning.remember(0.0, wall.iter().copied());
        let left = turning.plan(&pose, Some([2.0, 1.0]));
        assert_eq!((left.v_mps, left.w_radps), (0.0, TURN_RADPS));
        assert!(left.path_m.is_empty());
        assert_eq!(turning.plan(&pose, Some([2.0, -1.0])).w_radps, -TURN_RADPS);
    }
}
