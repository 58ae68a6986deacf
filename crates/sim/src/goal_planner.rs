//! A learned policy as the goal source of the classical planner: the policy says where to go
//! (the end point of its predicted path), the state-lattice planner of [`crate::baseline`]
//! says how to get there around what the depth camera sees.
//!
//! The policy sees only the RGB frame and the prompt; the planner adds depth, the way the
//! classical baseline uses it, but takes no detector: its goal is the policy's prediction,
//! re-read every tick (world frame, from odometry). This is how a robot with a depth sensor
//! would deploy a last-mile policy whose own paths do not keep clear of obstacles: in the
//! benchmark the tiny policy's commands end in a collision in most failed episodes (the
//! model card, weights/README.md).

use crate::baseline::{ClassicalBaseline, Detector};
use crate::episode::{Controller, Observation};
use crate::geometry::V2;
use crate::robot::Command;

/// Drives `inner`'s predicted end point with the classical planner.
#[derive(Debug, Clone)]
pub struct GoalPlanner<C> {
    /// The controller whose [`Controller::predicted_path`] gives the goal.
    pub inner: C,
    planner: ClassicalBaseline,
}

impl<C: Controller> GoalPlanner<C> {
    /// `inner`'s goals, planned for a body of `radius_m`.
    pub fn new(inner: C, radius_m: f32) -> Self {
        Self {
            inner,
            planner: ClassicalBaseline::new(Detector::External, radius_m),
        }
    }
}

impl<C: Controller> Controller for GoalPlanner<C> {
    fn reset(&mut self, prompt: &str) {
        self.inner.reset(prompt);
        self.planner.reset(prompt);
    }

    /// `inner` acts first (its command is dropped, except a stop: a policy that says it has
    /// arrived is obeyed); the planner then drives to the end of `inner`'s predicted path,
    /// or keeps the last goal when `inner` predicts none.
    fn act(&mut self, o: &Observation) -> Command {
        let own = self.inner.act(o);
        if own == Command::default() {
            return own;
        }
        if let Some(end) = self.inner.predicted_path().and_then(|p| p.last().copied()) {
            self.planner.set_goal(Some(o.odometry.to_world(end)));
        }
        self.planner.act(o)
    }

    fn predicted_path(&self) -> Option<Vec<V2>> {
        self.planner.predicted_path()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose2;

    /// Predicts a fixed path (robot frame) and drives `command`.
    struct Predicts(Vec<V2>, Command);

    impl Controller for Predicts {
        fn reset(&mut self, _prompt: &str) {}
        fn act(&mut self, _o: &Observation) -> Command {
            self.1
        }
        fn predicted_path(&self) -> Option<Vec<V2>> {
            Some(self.0.clone())
        }
    }

    const GO: Command = Command {
        v_mps: 0.3,
        w_radps: 0.0,
    };

    /// One tick with an empty view (no depth points) from `odometry`.
    fn tick(c: &mut GoalPlanner<Predicts>, odometry: Pose2) -> Command {
        let (frame, rig) = crate::render::empty_view();
        c.act(&Observation {
            frame: &frame,
            rig: &rig,
            prompt: "go to the chair",
            time_s: 0.0,
            odometry,
            detections: &[],
            target: 1,
        })
    }

    #[test]
    fn drives_the_primitive_that_comes_closest_to_the_predicted_end_point() {
        // End point 2 m ahead: straight at full speed gets within 2 − 0.3·8·0.333 = 1.2 m;
        // every curved primitive stays farther.
        let mut c = GoalPlanner::new(
            Predicts(vec![V2::new(1.0, 0.0), V2::new(2.0, 0.0)], GO),
            0.18,
        );
        assert_eq!(tick(&mut c, Pose2::default()), GO);
        // End point (0.6, 0.6): the arc of (0.3, 0.5), radius 0.6 m, ends after 8 × 0.333 s
        // at (0.6 sin 1.332, 0.6 (1 − cos 1.332)) = (0.583, 0.458), 0.14 m from it; the
        // next best, (0.2, 0.5) (radius 0.4 about (0, 0.4)), passes 0.632 − 0.4 = 0.23 m off.
        let mut c = GoalPlanner::new(Predicts(vec![V2::new(0.6, 0.6)], GO), 0.18);
        let left = tick(&mut c, Pose2::default());
        assert_eq!((left.v_mps, left.w_radps), (0.3, 0.5));
    }

    #[test]
    fn the_goal_is_held_in_the_world_frame_and_a_stop_is_obeyed() {
        // The robot faces +y; the policy's end point 2 m ahead is world (0, 2): straight on.
        let facing_y = Pose2::new(0.0, 0.0, std::f32::consts::FRAC_PI_2);
        let mut c = GoalPlanner::new(Predicts(vec![V2::new(2.0, 0.0)], GO), 0.18);
        assert_eq!(tick(&mut c, facing_y), GO);
        // With no new prediction the world goal stays: from a pose facing +x at the origin it
        // lies 2 m to the left, so the planner turns left.
        c.inner.0.clear();
        let turn = tick(&mut c, Pose2::default());
        assert!(turn.w_radps > 0.0, "{turn:?}");
        // A policy that stops (arrival) stops the robot.
        c.inner.1 = Command::default();
        assert_eq!(tick(&mut c, Pose2::default()), Command::default());
    }
}
