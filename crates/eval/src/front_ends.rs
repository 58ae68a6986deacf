//! The front ends of `lelan eval --look-around --planner` over the simulator's observations:
//! the robot-side logic is `lelan_infer::front` ([`lelan_infer::GoalWindow`],
//! [`lelan_infer::LookAround`]), which a robot program uses with its own detector and planner;
//! here the simulator's keyword detector and the classical baseline's planner feed and drive
//! them.
//!
//! # Look-around
//!
//! A stand-in for the paper's long-distance front end (reference §14.2): before a last-mile
//! controller drives, turn on the spot until a detector sees what the prompt names.
//!
//! The paper reaches targets the robot does not see with a topological graph: OWLv2 picks the
//! topomap image that best shows the prompt, ViNT drives there, and LeLaN takes over
//! (`navigate_lelan.py`; its LeLaN branch crashes as committed). The simulator has no topomap
//! and no image-goal policy, so [`LookAround`] keeps only the part a robot can do from where it
//! stands: find the object first. Its detector is the keyword detector of the classical
//! baseline ([`keyword_category`] over the simulator's instance masks) — closed-vocabulary,
//! where OWLv2 is open-vocabulary — so a prompt that names no category is handed over at once,
//! and the search finds the named category, not necessarily the object meant.
//!
//! When the controller starts with the named category in view, it is handed over on the first
//! tick and drives exactly as it would alone; only episodes that start without it are changed.
//!
//! # Goal planner
//!
//! A learned policy as the goal source of the classical planner: the policy says where to go
//! (the end point of its predicted path), the state-lattice planner of [`lelan_infer::planner`]
//! says how to get there around what the depth camera sees.
//!
//! The policy sees only the RGB frame and the prompt; the planner adds depth, the way the
//! classical baseline uses it, but takes no detector: its goal is the policy's prediction,
//! re-read every tick (world frame, from odometry). This is how a robot with a depth sensor
//! would deploy a last-mile policy whose own paths do not keep clear of obstacles: in the
//! benchmark the tiny policy's commands end in a collision in most failed episodes (the
//! model card, weights/README.md).
//!
//! One frame's end point is noisy (the tiny policy's end error is about 0.9 m offline), so the
//! goal is the component-wise median of the end points of the last [`GOAL_WINDOW_S`] seconds,
//! each kept in the world frame: an outlier frame no longer swings the plan, and a target that
//! moves (0.15 m/s in the benchmark) is followed with a lag of about half the window.
//!
//! A policy's goal, unlike a detector's, can lie behind a wall or inside furniture; when every
//! primitive is blocked the planner then turns on the spot towards it
//! ([`ClassicalBaseline::turning_when_blocked`]) instead of driving the least bad one into
//! what blocks it. On held-out seeds 0–7 that took the collisions of 362 episodes from 65 to
//! 17 at the same successes (201 against 200).

use crate::baseline::{ClassicalBaseline, Detector, keyword_category};
use lelan_infer::{GoalWindow, LookAround as Search, LookAroundConfig as SearchConfig, Sighting};
use lelan_sim::catalog::Category;
use lelan_sim::episode::{Controller, ControllerError, Observation};
use lelan_sim::geometry::V2;
use lelan_sim::robot::Command;

/// How [`LookAround`] searches.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LookAroundConfig {
    /// Turn rate while searching, rad/s, counter-clockwise (the classical baseline's 0.5:
    /// the deployment limit).
    pub w_radps: f32,
    /// Pixels of the named category that count as seeing it.
    pub min_pixels: u32,
    /// The search gives up (and hands over) after turning this far, radians.
    pub max_turn_rad: f32,
}

impl Default for LookAroundConfig {
    fn default() -> Self {
        let search = SearchConfig::<f32>::default();
        Self {
            w_radps: search.w_radps,
            min_pixels: 1,
            max_turn_rad: search.max_turn_rad,
        }
    }
}

/// Turns on the spot until the keyword detector sees the prompt's category (or a full turn
/// has found none), then hands every later tick to `inner`.
#[derive(Debug, Clone)]
pub struct LookAround<C> {
    /// The controller that drives once the object is in view.
    pub inner: C,
    config: LookAroundConfig,
    category: Option<Category>,
    search: Search<f32>,
}

impl<C: Controller> LookAround<C> {
    /// `inner` behind a search with `config`.
    pub fn new(inner: C, config: LookAroundConfig) -> Self {
        Self {
            inner,
            config,
            category: None,
            search: Search::new(SearchConfig {
                w_radps: config.w_radps,
                max_turn_rad: config.max_turn_rad,
            }),
        }
    }

    /// When the last episode's search handed over to `inner`, seconds.
    pub fn handed_over_s(&self) -> Option<f32> {
        self.search.handed_over_s()
    }

    fn sighting(&self, o: &Observation) -> Sighting {
        match self.category {
            None => Sighting::Unknown,
            Some(c)
                if o.detections
                    .iter()
                    .any(|d| d.category == c && d.pixels >= self.config.min_pixels) =>
            {
                Sighting::InView
            }
            Some(_) => Sighting::NotInView,
        }
    }
}

impl<C: Controller> Controller for LookAround<C> {
    fn reset(&mut self, prompt: &str) {
        self.inner.reset(prompt);
        self.category = keyword_category(prompt);
        self.search.reset();
    }

    fn act(&mut self, o: &Observation) -> Command {
        let sighting = self.sighting(o);
        match self.search.tick(o.time_s, sighting) {
            Some((v_mps, w_radps)) => Command { v_mps, w_radps },
            None => self.inner.act(o),
        }
    }

    fn predicted_path(&self) -> Option<Vec<V2>> {
        self.search.handed_over_s().and(self.inner.predicted_path())
    }

    fn take_error(&mut self) -> Option<ControllerError> {
        self.inner.take_error()
    }
}

/// How far back the end points that make the goal reach, seconds. Chosen on held-out seeds
/// 0–7 (362 episodes, the shipped weights, → planner successes): the newest alone 188, 1 s
/// 195, 2 s 200, 3 s 203, 5 s 198, 8 s 193. On the benchmark's four sets (722 episodes) it is
/// level with the newest alone, 419 against 414 (56 won, 51 lost, p = 0.70): a smoother
/// goal, not a measurably better one.
pub const GOAL_WINDOW_S: f32 = lelan_infer::GOAL_WINDOW_S as f32;

/// Drives `inner`'s predicted end point with the classical planner.
#[derive(Debug, Clone)]
pub struct GoalPlanner<C> {
    /// The controller whose [`Controller::predicted_path`] gives the goal.
    pub inner: C,
    planner: ClassicalBaseline,
    /// The end points of the window, world frame.
    ends: GoalWindow<f32>,
}

impl<C: Controller> GoalPlanner<C> {
    /// `inner`'s goals, planned for a body of `radius_m`, over [`GOAL_WINDOW_S`].
    pub fn new(inner: C, radius_m: f32) -> Self {
        Self::with_window(inner, radius_m, GOAL_WINDOW_S)
    }

    /// [`GoalPlanner::new`] with the goal the median of the end points of the last
    /// `window_s` seconds (0, and a negative or NaN window: the last end point alone).
    pub fn with_window(inner: C, radius_m: f32, window_s: f32) -> Self {
        Self {
            inner,
            planner: ClassicalBaseline::new(Detector::External, radius_m).turning_when_blocked(),
            ends: GoalWindow::new(window_s),
        }
    }

    /// The goal the planner drives to, world frame: the component-wise median of the window's
    /// end points (the upper median for an even count); `None` before the first prediction.
    pub fn goal_world(&self) -> Option<V2> {
        self.ends.goal().map(|[x, y]| V2::new(x, y))
    }
}

impl<C: Controller> Controller for GoalPlanner<C> {
    fn reset(&mut self, prompt: &str) {
        self.inner.reset(prompt);
        self.planner.reset(prompt);
        self.ends.reset();
    }

    /// `inner` acts first (its command is dropped, except a stop: a policy that says it has
    /// arrived is obeyed); the planner then drives to [`GoalPlanner::goal_world`], the median
    /// end of `inner`'s recent predicted paths, which stays as it was while `inner` predicts
    /// none.
    fn act(&mut self, o: &Observation) -> Command {
        let own = self.inner.act(o);
        if own == Command::default() {
            return own;
        }
        if let Some(end) = self.inner.predicted_path().and_then(|p| p.last().copied()) {
            let world = o.odometry.to_world(end);
            self.ends.push(o.time_s, [world.x, world.y]);
            self.planner.set_goal(self.goal_world());
        }
        self.planner.act(o)
    }

    fn predicted_path(&self) -> Option<Vec<V2>> {
        self.planner.predicted_path()
    }

    fn take_error(&mut self) -> Option<ControllerError> {
        self.inner.take_error()
    }
}

#[cfg(test)]
mod look_around_tests {
    use super::*;
    use lelan_sim::episode::Detection;
    use lelan_sim::geometry::Pose2;

    /// Drives at a fixed command and counts its ticks.
    struct Fixed(usize);

    impl Controller for Fixed {
        fn reset(&mut self, _prompt: &str) {
            self.0 = 0;
        }
        fn act(&mut self, _o: &Observation) -> Command {
            self.0 += 1;
            Command {
                v_mps: 0.3,
                w_radps: -0.1,
            }
        }
    }

    /// The commands of `ticks` ticks at 10 Hz; the detector sees `seen` from tick `from` on.
    fn run(
        prompt: &str,
        seen: Detection,
        from: usize,
        ticks: usize,
    ) -> (Vec<Command>, LookAround<Fixed>) {
        let (frame, rig) = lelan_sim::render::empty_view();
        let mut c = LookAround::new(Fixed(0), LookAroundConfig::default());
        c.reset(prompt);
        let commands = (0..ticks)
            .map(|k| {
                let detections = if k >= from { vec![seen] } else { vec![] };
                c.act(&Observation {
                    frame: &frame,
                    rig: &rig,
                    prompt,
                    time_s: k as f32 * 0.1,
                    odometry: Pose2::default(),
                    detections: &detections,
                    target: 1,
                    target_centre_m: V2::new(2.0, 1.0),
                })
            })
            .collect();
        (commands, c)
    }

    const TURN: Command = Command {
        v_mps: 0.0,
        w_radps: 0.5,
    };
    const DRIVE: Command = Command {
        v_mps: 0.3,
        w_radps: -0.1,
    };

    fn chair(pixels: u32) -> Detection {
        Detection {
            instance: 1,
            category: Category::Chair,
            pixels,
        }
    }

    #[test]
    fn turns_until_the_named_category_is_seen_then_hands_over() {
        let (commands, c) = run("go to the red chair", chair(5), 7, 20);
        assert!(commands[..7].iter().all(|&k| k == TURN));
        assert!(commands[7..].iter().all(|&k| k == DRIVE));
        assert_eq!(c.inner.0, 13);
        assert!((c.handed_over_s().expect("handed over") - 0.7).abs() < 1e-6);
    }

    #[test]
    fn another_category_does_not_end_the_search_and_a_full_turn_gives_up() {
        let table = Detection {
            category: Category::Table,
            ..chair(50)
        };
        let (commands, c) = run("go to the red chair", table, 0, 140);
        // 2π / (0.5 rad/s · 0.1 s) = 125.66 ticks: tick 126 (12.6 s) is the first past a
        // full turn.
        assert!(commands[..126].iter().all(|&k| k == TURN));
        assert!(commands[126..].iter().all(|&k| k == DRIVE));
        assert!((c.handed_over_s().expect("handed over") - 12.6).abs() < 1e-4);
    }

    #[test]
    fn a_prompt_without_a_category_or_a_target_in_view_is_handed_over_at_once() {
        let (commands, _) = run("take me to somewhere to sit", chair(5), 100, 5);
        assert!(commands.iter().all(|&k| k == DRIVE));
        let (commands, c) = run("go to the red chair", chair(1), 0, 5);
        assert!(commands.iter().all(|&k| k == DRIVE));
        assert_eq!(c.handed_over_s(), Some(0.0));
    }
}

#[cfg(test)]
mod goal_planner_tests {
    use super::*;
    use lelan_sim::geometry::Pose2;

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

    /// One tick with an empty view (no depth points) from `odometry`, at time 0.
    fn tick(c: &mut GoalPlanner<Predicts>, odometry: Pose2) -> Command {
        tick_at(c, odometry, 0.0)
    }

    /// One tick with an empty view from `odometry` at `time_s`.
    fn tick_at(c: &mut GoalPlanner<Predicts>, odometry: Pose2, time_s: f32) -> Command {
        let (frame, rig) = lelan_sim::render::empty_view();
        c.act(&Observation {
            frame: &frame,
            rig: &rig,
            prompt: "go to the chair",
            time_s,
            odometry,
            detections: &[],
            target: 1,
            target_centre_m: V2::new(2.0, 1.0),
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

    #[test]
    fn the_goal_is_the_median_end_point_of_the_window() {
        let at = |x: f32, y: f32| Predicts(vec![V2::new(x, y)], GO);
        let mut c = GoalPlanner::with_window(at(2.0, 0.0), 0.18, 3.0);
        assert_eq!(c.goal_world(), None);
        tick_at(&mut c, Pose2::default(), 0.0);
        c.inner = at(2.2, 0.1);
        tick_at(&mut c, Pose2::default(), 0.1);
        // One frame's end point behind the robot: the medians of {2.0, 2.2, −5} and
        // {0, 0.1, 3} keep the goal ahead, (2.0, 0.1), and the robot drives straight (reach
        // 1.204 m against 1.269 m for the gentlest left arc, (0.3, 0.25)).
        c.inner = at(-5.0, 3.0);
        assert_eq!(tick_at(&mut c, Pose2::default(), 0.2), GO);
        assert_eq!(c.goal_world(), Some(V2::new(2.0, 0.1)));
        // 3.15 s: the first two have left the window; of {−5, 1} and {3, −1} the upper
        // medians are 1 and 3.
        c.inner = at(1.0, -1.0);
        tick_at(&mut c, Pose2::default(), 3.15);
        assert_eq!(c.goal_world(), Some(V2::new(1.0, 3.0)));
        // A window of 0 s is the last end point alone, and so is one below 0 or NaN (which
        // would otherwise drop the newest end point too and leave no goal).
        for window_s in [0.0, -1.0, f32::NAN] {
            let mut c = GoalPlanner::with_window(at(2.0, 0.0), 0.18, window_s);
            tick_at(&mut c, Pose2::default(), 0.0);
            c.inner = at(-5.0, 3.0);
            tick_at(&mut c, Pose2::default(), 0.1);
            assert_eq!(c.goal_world(), Some(V2::new(-5.0, 3.0)), "{window_s}");
        }
    }
}
