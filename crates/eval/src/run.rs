//! Driving controllers through episodes: one method over a list of episodes, the front-end
//! rows of a policy, and the baselines.

use std::path::Path;
use std::time::Instant;

use crate::baseline::{ClassicalBaseline, Detector, StraightAhead};
use lelan_infer::{SafetyConfig, SafetyGuard};
use lelan_sim::episode::{Controller, EpisodeResult, EpisodeSpec, run_episode};
use lelan_sim::render::CameraRig;
use lelan_sim::robot::RobotConfig;

use crate::{
    EvalError, GOAL_WINDOW_S, GoalPlanner, LabelOracle, LabelSource, LookAround, LookAroundConfig,
    PolicyDriver, episode_pictures,
};

/// Where a run stands, as [`Runner`] reports it every 25 episodes and at the end.
#[derive(Debug, Clone, Copy)]
pub struct Progress<'a> {
    /// The method.
    pub method: &'a str,
    /// Episodes done.
    pub done: usize,
    /// Episodes in the run.
    pub episodes: usize,
    /// Successes so far.
    pub successes: usize,
    /// Seconds since the run started.
    pub elapsed_s: f64,
}

/// Runs methods on episodes with one camera and robot, writing the pictures of the first
/// episodes of each method and reporting progress.
pub struct Runner<'a> {
    rig: &'a CameraRig,
    robot: &'a RobotConfig,
    pictures: Option<(&'a Path, usize)>,
    progress: Option<Reporter<'a>>,
}

/// What [`Runner::with_progress`] calls.
type Reporter<'a> = Box<dyn FnMut(&Progress) + 'a>;

impl<'a> Runner<'a> {
    /// A runner with no pictures and no progress reports.
    pub fn new(rig: &'a CameraRig, robot: &'a RobotConfig) -> Self {
        Self {
            rig,
            robot,
            pictures: None,
            progress: None,
        }
    }

    /// Writes pictures of the first `count` episodes of each method into `dir`
    /// ([`episode_pictures`], named after the method and the episode index).
    pub fn with_pictures(mut self, dir: &'a Path, count: usize) -> Self {
        self.pictures = Some((dir, count));
        self
    }

    /// Calls `report` every 25 episodes and after the last.
    pub fn with_progress(mut self, report: impl FnMut(&Progress) + 'a) -> Self {
        self.progress = Some(Box::new(report));
        self
    }

    /// The camera.
    pub fn rig(&self) -> &CameraRig {
        self.rig
    }

    /// The robot.
    pub fn robot(&self) -> &RobotConfig {
        self.robot
    }

    /// Runs `controller` on every spec, in order. A controller that reports an error
    /// ([`Controller::take_error`]) fails the run with [`EvalError::ControllerFailed`].
    pub fn run(
        &mut self,
        method: &str,
        specs: &[EpisodeSpec],
        controller: &mut dyn Controller,
    ) -> Result<Vec<EpisodeResult>, EvalError> {
        self.run_with(method, specs, controller, true)
    }

    /// [`Runner::run`], without pictures when `pictures` is false (a control run of
    /// episodes already pictured).
    pub fn run_with(
        &mut self,
        method: &str,
        specs: &[EpisodeSpec],
        controller: &mut dyn Controller,
        pictures: bool,
    ) -> Result<Vec<EpisodeResult>, EvalError> {
        let t = Instant::now();
        let mut results: Vec<EpisodeResult> = Vec::with_capacity(specs.len());
        let tag: String = method
            .chars()
            .map(|c| if c.is_alphanumeric() { c } else { '_' })
            .collect();
        for (i, spec) in specs.iter().enumerate() {
            let mut first = None;
            let r = run_episode(spec, self.rig, self.robot, controller, Some(&mut first));
            if let Some(source) = controller.take_error() {
                return Err(EvalError::ControllerFailed {
                    method: method.to_string(),
                    episode: i,
                    what: format!(
                        "{} seed {}, {:?}, \"{}\"",
                        spec.scene.name(),
                        spec.scene_seed,
                        spec.kind,
                        spec.prompt.text
                    ),
                    source,
                });
            }
            if let Some((dir, count)) = self.pictures
                && pictures
                && i < count
            {
                let name = format!("{tag}_{i:03}");
                episode_pictures(&r, first.as_ref(), self.rig, self.robot, dir, &name)?;
            }
            results.push(r);
            if let Some(report) = &mut self.progress
                && ((i + 1) % 25 == 0 || i + 1 == specs.len())
            {
                report(&Progress {
                    method,
                    done: i + 1,
                    episodes: specs.len(),
                    successes: results.iter().filter(|r| r.success).count(),
                    elapsed_s: t.elapsed().as_secs_f64(),
                });
            }
        }
        Ok(results)
    }
}

/// Which front-end rows to add for each policy (`lelan eval --look-around --guard
/// --planner`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrontEnds {
    /// The policy behind the look-around ([`LookAround`]).
    pub look_around: bool,
    /// The policy behind the runtime's depth guard ([`lelan_infer::SafetyGuard`]).
    pub guard: bool,
    /// The policy's end point as the classical planner's goal ([`GoalPlanner`]).
    pub planner: bool,
    /// The planner's goal window, seconds ([`GOAL_WINDOW_S`] by default).
    pub goal_window_s: f32,
}

impl Default for FrontEnds {
    fn default() -> Self {
        Self {
            look_around: false,
            guard: false,
            planner: false,
            goal_window_s: GOAL_WINDOW_S,
        }
    }
}

impl FrontEnds {
    /// Refuses a goal window that is negative or not finite.
    pub fn check(&self) -> Result<(), EvalError> {
        if self.goal_window_s >= 0.0 && self.goal_window_s.is_finite() {
            Ok(())
        } else {
            Err(EvalError::Setting(format!(
                "goal window {} s: the window must be a finite number of seconds, 0 or more",
                self.goal_window_s
            )))
        }
    }
}

/// The rows the front ends add for one policy: the policy behind the depth guard, behind the
/// look-around, behind both; its end point driven by the classical planner, alone, on the
/// prompt-shuffled episodes when `shuffled` is given, and behind the look-around.
pub fn front_ends(
    runner: &mut Runner<'_>,
    front: &FrontEnds,
    name: &str,
    driver: &mut PolicyDriver,
    specs: &[EpisodeSpec],
    shuffled: Option<&[EpisodeSpec]>,
) -> Result<Vec<(String, Vec<EpisodeResult>)>, EvalError> {
    front.check()?;
    let robot = *runner.robot();
    let mut runs = Vec::new();
    let mut run =
        |method: String, on_shuffled: bool, c: &mut dyn Controller| -> Result<(), EvalError> {
            let results = match shuffled {
                Some(s) if on_shuffled => runner.run_with(&method, s, c, false)?,
                _ => runner.run(&method, specs, c)?,
            };
            runs.push((method, results));
            Ok(())
        };
    let search = LookAroundConfig::default();
    let window_s = front.goal_window_s;
    if front.look_around {
        run(
            format!("{name} + look-around"),
            false,
            &mut LookAround::new(&mut *driver, search),
        )?;
    }
    if front.guard {
        let config = SafetyConfig {
            radius_m: robot.radius_m as f64,
            v_max_mps: robot.v_max_mps as f64,
            w_max_radps: robot.w_max_radps as f64,
            ..SafetyConfig::default()
        };
        driver.set_guard(Some(SafetyGuard::new(config).map_err(EvalError::Guard)?));
        let guarded = (|| -> Result<(), EvalError> {
            run(format!("{name} + depth guard"), false, &mut *driver)?;
            if front.look_around {
                run(
                    format!("{name} + look-around + depth guard"),
                    false,
                    &mut LookAround::new(&mut *driver, search),
                )?;
            }
            Ok(())
        })();
        driver.set_guard(None);
        guarded?;
    }
    if front.planner {
        run(
            format!("{name} → planner"),
            false,
            &mut GoalPlanner::with_window(&mut *driver, robot.radius_m, window_s),
        )?;
        if shuffled.is_some() {
            run(
                format!("{name} → planner, prompts shuffled across episodes"),
                true,
                &mut GoalPlanner::with_window(&mut *driver, robot.radius_m, window_s),
            )?;
        }
        if front.look_around {
            run(
                format!("{name} → planner + look-around"),
                false,
                &mut LookAround::new(
                    GoalPlanner::with_window(&mut *driver, robot.radius_m, window_s),
                    search,
                ),
            )?;
        }
    }
    Ok(runs)
}

/// The baselines of `lelan eval --baselines`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Baseline {
    /// The classical planner with the oracle detector (knows the target instance).
    Oracle,
    /// The classical planner with the keyword detector (the prompt's category).
    Keyword,
    /// Blind: constant full speed straight ahead, the floor that needs no perception.
    Straight,
    /// The policy's executor fed with a label-perfect prediction ([`LabelOracle`]) of the
    /// true target pose.
    LabelTruth,
    /// … of the labeling pipeline's pose of the target.
    LabelPose,
    /// … of the labeling pipeline's pose and teacher (slow: it plans a teacher every tick).
    LabelTeacher,
}

impl Baseline {
    /// Every baseline, in table order.
    pub const ALL: [Baseline; 6] = [
        Self::Oracle,
        Self::Keyword,
        Self::Straight,
        Self::LabelTruth,
        Self::LabelPose,
        Self::LabelTeacher,
    ];

    /// By its command-line name: `oracle`, `keyword`, `straight`, `label-truth`,
    /// `label-pose` or `label-teacher`.
    pub fn from_name(name: &str) -> Result<Self, EvalError> {
        Self::ALL
            .into_iter()
            .find(|b| b.name() == name)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|b| b.name()).collect();
                EvalError::Setting(format!(
                    "unknown baseline {name:?}; {} or none",
                    names.join(", ")
                ))
            })
    }

    /// Its command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Oracle => "oracle",
            Self::Keyword => "keyword",
            Self::Straight => "straight",
            Self::LabelTruth => "label-truth",
            Self::LabelPose => "label-pose",
            Self::LabelTeacher => "label-teacher",
        }
    }

    /// Its row in the tables.
    pub fn method(self) -> &'static str {
        match self {
            Self::Oracle => "classical, oracle detector",
            Self::Keyword => "classical, keyword detector",
            Self::Straight => "blind, straight ahead",
            Self::LabelTruth => "label-perfect policy, true pose",
            Self::LabelPose => "label-perfect policy, labeled pose",
            Self::LabelTeacher => "label-perfect policy, labeled pose and teacher",
        }
    }

    /// The controller, for a robot of `robot`'s size and speed.
    pub fn controller(self, robot: &RobotConfig) -> Box<dyn Controller> {
        match self {
            Self::Oracle => Box::new(ClassicalBaseline::new(Detector::Oracle, robot.radius_m)),
            Self::Keyword => Box::new(ClassicalBaseline::new(Detector::Keyword, robot.radius_m)),
            Self::Straight => Box::new(StraightAhead {
                v_mps: robot.v_max_mps,
            }),
            Self::LabelTruth => Box::new(LabelOracle::new(LabelSource::TruePose)),
            Self::LabelPose => Box::new(LabelOracle::new(LabelSource::LabeledPose)),
            Self::LabelTeacher => Box::new(LabelOracle::new(LabelSource::Teacher)),
        }
    }

    /// Runs it on `specs`; with `planner`, the straight baseline also runs as the planner's
    /// blind floor (its goal always 0.8 m straight ahead, the newest alone: a window's median
    /// would lag it behind the robot, towards a stop).
    pub fn run(
        self,
        runner: &mut Runner<'_>,
        specs: &[EpisodeSpec],
        planner: bool,
    ) -> Result<Vec<(String, Vec<EpisodeResult>)>, EvalError> {
        let robot = *runner.robot();
        let mut c = self.controller(&robot);
        let results = runner.run(&format!("{} baseline", self.name()), specs, c.as_mut())?;
        let mut runs = vec![(self.method().to_string(), results)];
        if planner && self == Self::Straight {
            let method = "blind, straight ahead → planner".to_string();
            let mut c = GoalPlanner::with_window(
                StraightAhead {
                    v_mps: robot.v_max_mps,
                },
                robot.radius_m,
                0.0,
            );
            let results = runner.run(&method, specs, &mut c)?;
            runs.push((method, results));
        }
        Ok(runs)
    }
}
