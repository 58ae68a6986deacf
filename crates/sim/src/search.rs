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

use crate::baseline::keyword_category;
use crate::catalog::Category;
use crate::episode::{Controller, ControllerError, Observation};
use crate::geometry::V2;
use crate::robot::Command;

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
        Self {
            w_radps: 0.5,
            min_pixels: 1,
            max_turn_rad: std::f32::consts::TAU,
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
    /// When the search began, seconds; `None` once handed over.
    searching_since_s: Option<f32>,
    /// When it handed over, seconds (`None` while searching or before the first tick).
    handed_over_s: Option<f32>,
}

impl<C: Controller> LookAround<C> {
    /// `inner` behind a search with `config`.
    pub fn new(inner: C, config: LookAroundConfig) -> Self {
        Self {
            inner,
            config,
            category: None,
            searching_since_s: None,
            handed_over_s: None,
        }
    }

    /// When the last episode's search handed over to `inner`, seconds.
    pub fn handed_over_s(&self) -> Option<f32> {
        self.handed_over_s
    }

    fn sees_category(&self, o: &Observation) -> bool {
        self.category.is_some_and(|c| {
            o.detections
                .iter()
                .any(|d| d.category == c && d.pixels >= self.config.min_pixels)
        })
    }
}

impl<C: Controller> Controller for LookAround<C> {
    fn reset(&mut self, prompt: &str) {
        self.inner.reset(prompt);
        self.category = keyword_category(prompt);
        self.searching_since_s = None;
        self.handed_over_s = None;
    }

    fn act(&mut self, o: &Observation) -> Command {
        if self.handed_over_s.is_none() {
            let since = *self.searching_since_s.get_or_insert(o.time_s);
            let turned = self.config.w_radps.abs() * (o.time_s - since);
            if self.category.is_none()
                || self.sees_category(o)
                || turned >= self.config.max_turn_rad
            {
                self.handed_over_s = Some(o.time_s);
            } else {
                return Command {
                    v_mps: 0.0,
                    w_radps: self.config.w_radps,
                };
            }
        }
        self.inner.act(o)
    }

    fn predicted_path(&self) -> Option<Vec<V2>> {
        self.handed_over_s.and(self.inner.predicted_path())
    }

    fn take_error(&mut self) -> Option<ControllerError> {
        self.inner.take_error()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::Detection;
    use crate::geometry::Pose2;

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
        let (frame, rig) = crate::render::empty_view();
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
