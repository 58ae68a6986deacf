//! The classical baseline of the paper's appendix: a detector, the target pose from the
//! masked depth median, and a 15-primitive state-lattice planner.
//!
//! The planner scores each primitive — a constant `(v, ω)` held for 8 steps of 0.333 s — by the
//! smallest squared distance of its 8 poses to the goal plus 1000 if any pose comes within the
//! body radius (plus a margin) of an obstacle point from the depth image, and sends the best
//! primitive's first command at the control rate (receding horizon). The reference text we
//! port from does not reproduce the paper's 15 `(v, ω)` pairs, so the grid
//! `v ∈ {0.1, 0.2, 0.3} m/s × ω ∈ {−0.5, −0.25, 0, 0.25, 0.5} rad/s` stands in for them.
//! With no goal yet (target never seen), it turns on the spot to search.

use std::collections::HashMap;

use lelan_data::camera::{masked_median, point_cloud};

use crate::catalog::Category;
use crate::episode::{Controller, Observation};
use crate::geometry::{Pose2, V2, V3};
use crate::robot::{Command, integrate};
use crate::world::BODY_TOP_M;

/// Which object the baseline believes the prompt means.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Detector {
    /// Knows the true target (an upper bound for the planner).
    Oracle,
    /// Finds the first category noun in the prompt and takes the largest visible object of
    /// that category, ignoring every other word — what a brittle detector does with
    /// synonyms, implicit descriptions and relations.
    Keyword,
    /// Sees nothing itself: the goal is whatever [`ClassicalBaseline::set_goal`] last gave
    /// (a learned policy's predicted end point, say).
    External,
}

/// The planner's primitives.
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

/// The blind floor of the benchmark: drive straight ahead at a constant speed, whatever the
/// camera sees or the prompt says. Episodes that start facing their target are won without
/// perception; a policy is only as good as what it adds to this row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StraightAhead {
    /// The constant forward speed, m/s.
    pub v_mps: f32,
}

impl Controller for StraightAhead {
    fn reset(&mut self, _prompt: &str) {}

    fn act(&mut self, _observation: &Observation) -> Command {
        Command {
            v_mps: self.v_mps,
            w_radps: 0.0,
        }
    }

    fn predicted_path(&self) -> Option<Vec<V2>> {
        Some(
            (1..=STEPS)
                .map(|k| V2::new(self.v_mps * STEP_S * k as f32, 0.0))
                .collect(),
        )
    }
}

/// The classical baseline as a [`Controller`].
#[derive(Debug, Clone)]
pub struct ClassicalBaseline {
    detector: Detector,
    radius_m: f32,
    goal: Option<V2>,
    plan: Vec<V2>,
    prompt: String,
    /// Obstacle cells (world frame, 5 cm) with the time they were last seen: the camera sees
    /// 90°, so what the robot passes beside has left the image but not the room.
    memory: HashMap<(i32, i32), f32>,
    /// When every primitive is blocked: turn on the spot towards the goal instead of driving
    /// the blocked primitive that comes closest to it (the paper's planner, the default).
    turn_when_blocked: bool,
}

/// How long an obstacle point is remembered after it leaves the image, seconds.
pub const MEMORY_S: f32 = 10.0;
const CELL_M: f32 = 0.05;

impl ClassicalBaseline {
    /// A baseline with `detector` for a robot of `radius_m`.
    pub fn new(detector: Detector, radius_m: f32) -> Self {
        Self {
            detector,
            radius_m,
            goal: None,
            plan: Vec::new(),
            prompt: String::new(),
            memory: HashMap::new(),
            turn_when_blocked: false,
        }
    }

    /// The same planner, turning on the spot towards the goal (at the primitives' 0.5 rad/s)
    /// when every primitive would come within clearance of an obstacle point. A goal that lies
    /// behind a wall then turns the robot along it instead of into it; the paper's planner,
    /// whose goals come from a detector and so lie on a seen object, drives its best blocked
    /// primitive.
    pub fn turning_when_blocked(mut self) -> Self {
        self.turn_when_blocked = true;
        self
    }

    /// The instance the detector picks in this observation, if any.
    pub fn detect(&self, observation: &Observation) -> Option<u16> {
        match self.detector {
            Detector::Oracle => observation
                .detections
                .iter()
                .find(|d| d.instance == observation.target)
                .map(|d| d.instance),
            Detector::Keyword => {
                let category = keyword_category(&self.prompt)?;
                observation
                    .detections
                    .iter()
                    .filter(|d| d.category == category)
                    .max_by_key(|d| d.pixels)
                    .map(|d| d.instance)
            }
            Detector::External => None,
        }
    }

    /// The goal, world frame, for [`Detector::External`].
    pub fn set_goal(&mut self, goal_world: Option<V2>) {
        self.goal = goal_world;
    }
}

/// The first category noun in `prompt` (longest noun wins at the same position).
pub fn keyword_category(prompt: &str) -> Option<Category> {
    let text = format!(
        " {} ",
        prompt
            .to_lowercase()
            .replace(|c: char| !c.is_alphanumeric(), " ")
    );
    Category::ALL
        .iter()
        .filter_map(|c| {
            let noun = c.info().noun;
            text.find(&format!(" {noun} "))
                .map(|at| (at, std::cmp::Reverse(noun.len()), *c))
        })
        .min()
        .map(|(_, _, c)| c)
}

/// The world-frame floor positions of the camera points (`point_cloud` of the observation's
/// frame) the body can hit: above the floor (3 cm) and below the body's top, except the pixels
/// `skip` names.
pub fn obstacle_points(
    o: &Observation,
    points: &[Option<nalgebra::Point3<f64>>],
    skip: impl Fn(usize) -> bool,
) -> Vec<V2> {
    let rotation = o.rig.rotation(&o.odometry);
    let centre = o.rig.position(&o.odometry);
    points
        .iter()
        .enumerate()
        .filter(|(i, _)| !skip(*i))
        .filter_map(|(_, p)| {
            let p = p.as_ref()?;
            let w = centre + rotation * V3::new(p.x as f32, p.y as f32, p.z as f32);
            (w.z > 0.03 && w.z < BODY_TOP_M).then(|| V2::new(w.x, w.y))
        })
        .collect()
}

/// The pose after `k` steps of a primitive from the robot-frame origin.
fn rollout(v: f32, w: f32) -> Vec<Pose2> {
    let mut p = Pose2::default();
    (0..STEPS)
        .map(|_| {
            p = integrate(
                &p,
                Command {
                    v_mps: v,
                    w_radps: w,
                },
                STEP_S,
            );
            p
        })
        .collect()
}

impl Controller for ClassicalBaseline {
    fn reset(&mut self, prompt: &str) {
        self.goal = None;
        self.plan.clear();
        self.prompt = prompt.to_string();
        self.memory.clear();
    }

    fn act(&mut self, o: &Observation) -> Command {
        let frame = o.frame;
        let rotation = o.rig.rotation(&o.odometry);
        let centre = o.rig.position(&o.odometry);
        let points = point_cloud(o.rig.model(), &frame.depth_m, frame.depth_kind);
        let chosen = self.detect(o);
        let mask: Vec<bool> = frame
            .instance
            .iter()
            .map(|&i| Some(i) == chosen && i != 0)
            .collect();
        if chosen.is_some()
            && let Some(p) = masked_median(&points, &mask)
        {
            let w = centre + rotation * V3::new(p.x as f32, p.y as f32, p.z as f32);
            self.goal = Some(V2::new(w.x, w.y));
        }
        let Some(goal_world) = self.goal else {
            self.plan.clear();
            return Command {
                v_mps: 0.0,
                w_radps: 0.5,
            };
        };
        let goal = o.odometry.to_local(goal_world);
        if goal.norm() < self.radius_m + 0.12 {
            self.plan.clear();
            return Command::default();
        }
        // Obstacle points: everything above the floor and below the robot's top that is not
        // the target, on a 5 cm world grid, remembered for a while.
        for w in obstacle_points(o, &points, |i| mask[i]) {
            let cell = ((w.x / CELL_M).round() as i32, (w.y / CELL_M).round() as i32);
            self.memory.insert(cell, o.time_s);
        }
        self.memory.retain(|_, seen| o.time_s - *seen <= MEMORY_S);
        let obstacles: Vec<V2> = self
            .memory
            .keys()
            .map(|&(i, j)| {
                o.odometry
                    .to_local(V2::new(i as f32 * CELL_M, j as f32 * CELL_M))
            })
            .filter(|l| l.norm() < 4.0)
            .collect();
        let clearance = self.radius_m + 0.08;
        // (cost, primitive, poses, blocked)
        let mut best = (f32::INFINITY, PRIMITIVES[0], Vec::new(), true);
        for &(v, w) in &PRIMITIVES {
            let poses = rollout(v, w);
            let reach = poses
                .iter()
                .map(|p| (p.position() - goal).norm_squared())
                .fold(f32::INFINITY, f32::min);
            // Stop checking poses past the goal: the obstacle beyond it does not matter.
            let blocked = poses
                .iter()
                .take_while(|p| (p.position() - goal).norm() > self.radius_m)
                .any(|p| {
                    obstacles
                        .iter()
                        .any(|q| (p.position() - q).norm() < clearance)
                });
            let cost = reach + if blocked { 1000.0 } else { 0.0 };
            if cost < best.0 {
                best = (cost, (v, w), poses, blocked);
            }
        }
        // The cheapest primitive is blocked only when all are (1000 dwarfs any reach).
        if self.turn_when_blocked && best.3 {
            self.plan.clear();
            return Command {
                v_mps: 0.0,
                w_radps: if goal.y >= 0.0 { 0.5 } else { -0.5 },
            };
        }
        self.plan = best.2.iter().map(|p| p.position()).collect();
        Command {
            v_mps: best.1.0,
            w_radps: best.1.1,
        }
    }

    fn predicted_path(&self) -> Option<Vec<V2>> {
        (!self.plan.is_empty()).then(|| self.plan.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keywords_find_the_first_category_noun() {
        assert_eq!(
            keyword_category("go to the red chair"),
            Some(Category::Chair)
        );
        assert_eq!(
            keyword_category("head to the black office chair"),
            Some(Category::OfficeChair)
        );
        assert_eq!(
            keyword_category("the chair next to the black suitcase"),
            Some(Category::Chair)
        );
        assert_eq!(keyword_category("take me to somewhere to sit"), None);
        assert_eq!(keyword_category("go to the couch"), None);
    }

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
    fn facing_a_wall_it_turns_towards_the_goal_only_when_told_to() {
        // A wall 0.3 m ahead, across the whole view: every primitive moves at least 0.19 m
        // forward in its 8 steps (the slowest arc, radius 0.2 m, ends at x = 0.2 sin 1.33), so
        // each comes within 0.3 − 0.19 = 0.11 m of it, inside the 0.26 m clearance.
        let world = crate::world::World::room(V2::new(-1.0, -2.0), V2::new(0.3, 2.0), None);
        let rig = crate::render::CameraRig::pinhole(48, 48, 90.0, 0.5, 0.0);
        let frame = crate::render::Renderer::new(rig).render(&world, &Pose2::default());
        let o = Observation {
            frame: &frame,
            rig: &rig,
            prompt: "go to the chair",
            time_s: 0.0,
            odometry: Pose2::default(),
            detections: &[],
            target: 1,
            target_centre_m: V2::new(2.0, 1.0),
        };
        let goal = Some(V2::new(2.0, 1.0));
        let mut paper = ClassicalBaseline::new(Detector::External, 0.18);
        paper.set_goal(goal);
        assert!(paper.act(&o).v_mps > 0.0);
        let mut turning = ClassicalBaseline::new(Detector::External, 0.18).turning_when_blocked();
        turning.set_goal(goal);
        let turn = turning.act(&o);
        assert_eq!((turn.v_mps, turn.w_radps), (0.0, 0.5));
        assert_eq!(turning.predicted_path(), None);
        // With the goal to the right it turns right; with the wall out of the way it drives.
        turning.set_goal(Some(V2::new(2.0, -1.0)));
        assert_eq!(turning.act(&o).w_radps, -0.5);
        let open = crate::world::World::room(V2::new(-1.0, -2.0), V2::new(4.0, 2.0), None);
        let frame = crate::render::Renderer::new(rig).render(&open, &Pose2::default());
        let mut turning = ClassicalBaseline::new(Detector::External, 0.18).turning_when_blocked();
        turning.set_goal(goal);
        assert!(turning.act(&Observation { frame: &frame, ..o }).v_mps > 0.0);
    }
}
