//! The baselines of the benchmark: driving blind straight ahead, and the classical baseline
//! of the paper's appendix (a detector, the target pose from the masked depth median, and the
//! 15-primitive state-lattice planner of [`lelan_infer::planner`], which a robot deploys as
//! it is). With no goal yet (target never seen), the classical baseline turns on the spot to
//! search.

use lelan_data::camera::{masked_median, point_cloud};
use lelan_infer::planner::{LatticePlanner, Pose, STEP_S, STEPS};
use lelan_sim::catalog::Category;
use lelan_sim::episode::{Controller, Observation};
use lelan_sim::geometry::{Pose2, V2, V3};
use lelan_sim::robot::Command;
use lelan_sim::world::BODY_TOP_M;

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
    goal: Option<V2>,
    plan: Vec<V2>,
    prompt: String,
    /// The planner and its obstacle memory (world frame): the camera sees 90°, so what the
    /// robot passes beside has left the image but not the room.
    planner: LatticePlanner,
}

/// The planner's pose of a simulator pose.
fn pose(p: &Pose2) -> Pose {
    Pose::new(p.x_m, p.y_m, p.yaw_rad)
}

impl ClassicalBaseline {
    /// A baseline with `detector` for a robot of `radius_m`.
    pub fn new(detector: Detector, radius_m: f32) -> Self {
        Self {
            detector,
            goal: None,
            plan: Vec::new(),
            prompt: String::new(),
            planner: LatticePlanner::new(radius_m),
        }
    }

    /// The same planner, turning on the spot towards the goal when every primitive is
    /// blocked ([`LatticePlanner::turning_when_blocked`]).
    pub fn turning_when_blocked(mut self) -> Self {
        self.planner = self.planner.turning_when_blocked();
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

impl Controller for ClassicalBaseline {
    fn reset(&mut self, prompt: &str) {
        self.goal = None;
        self.plan.clear();
        self.prompt = prompt.to_string();
        self.planner.reset();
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
        let at = pose(&o.odometry);
        let goal = self.goal.map(|g| [g.x, g.y]);
        // Obstacle points: everything above the floor and below the robot's top that is not
        // the target, remembered while there is a goal not yet reached.
        if goal.is_some_and(|g| !self.planner.arrived(&at, g)) {
            let seen = obstacle_points(o, &points, |i| mask[i]);
            self.planner
                .remember(o.time_s, seen.iter().map(|w| [w.x, w.y]));
        }
        let plan = self.planner.plan(&at, goal);
        self.plan = plan.path_m.iter().map(|p| V2::new(p[0], p[1])).collect();
        Command {
            v_mps: plan.v_mps,
            w_radps: plan.w_radps,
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
    fn facing_a_wall_it_turns_towards_the_goal_only_when_told_to() {
        // A wall 0.3 m ahead, across the whole view: every primitive moves at least 0.19 m
        // forward in its 8 steps (the slowest arc, radius 0.2 m, ends at x = 0.2 sin 1.33), so
        // each comes within 0.3 − 0.19 = 0.11 m of it, inside the 0.26 m clearance.
        let world = lelan_sim::world::World::room(V2::new(-1.0, -2.0), V2::new(0.3, 2.0), None);
        let rig = lelan_sim::render::CameraRig::pinhole(48, 48, 90.0, 0.5, 0.0);
        let frame = lelan_sim::render::Renderer::new(rig).render(&world, &Pose2::default());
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
        let open = lelan_sim::world::World::room(V2::new(-1.0, -2.0), V2::new(4.0, 2.0), None);
        let frame = lelan_sim::render::Renderer::new(rig).render(&open, &Pose2::default());
        let mut turning = ClassicalBaseline::new(Detector::External, 0.18).turning_when_blocked();
        turning.set_goal(goal);
        assert!(turning.act(&Observation { frame: &frame, ..o }).v_mps > 0.0);
    }
}
