//! Front ends a robot puts around a policy, independent of where observations come from:
//!
//! * [`GoalWindow`]: the policy's predicted end points of the last seconds, kept in the
//!   odometry frame, and their component-wise median, the goal a planner (one that steers
//!   around what a depth sensor sees) drives to. One frame's end point is noisy; the median
//!   of a window is not swung by an outlier and follows a moving target with a lag of about
//!   half the window.
//! * [`LookAround`]: before the policy drives, turn on the spot until a detector sees what
//!   the prompt names (or a full turn has not), then hand over: the part of the paper's
//!   long-distance front end a robot can do from where it stands.
//!
//! Both are generic over the float of their times and coordinates ([`Scalar`]: `f64` for a
//! robot's clock, `f32` for the simulator's, whose benchmark figures were made with it).

use std::cmp::Ordering;
use std::ops::{Mul, Sub};

/// The floats the front ends compute in: `f32` or `f64`.
pub trait Scalar: Copy + PartialOrd + Sub<Output = Self> + Mul<Output = Self> {
    /// Zero.
    const ZERO: Self;
    /// This value of an `f64`, rounded.
    fn of(v: f64) -> Self;
    /// The absolute value.
    fn abs(self) -> Self;
    /// IEEE total order (as `f64::total_cmp`).
    fn total_cmp(&self, other: &Self) -> Ordering;
    /// Whether the value is neither infinite nor NaN.
    fn is_finite(self) -> bool;
}

macro_rules! scalar {
    ($t:ty) => {
        impl Scalar for $t {
            const ZERO: Self = 0.0;
            fn of(v: f64) -> Self {
                v as $t
            }
            fn abs(self) -> Self {
                <$t>::abs(self)
            }
            fn total_cmp(&self, other: &Self) -> Ordering {
                <$t>::total_cmp(self, other)
            }
            fn is_finite(self) -> bool {
                <$t>::is_finite(self)
            }
        }
    };
}
scalar!(f32);
scalar!(f64);

/// How far back a [`GoalWindow`] reaches by default, seconds (chosen in the simulator's
/// benchmark; the model card has the figures).
pub const GOAL_WINDOW_S: f64 = 3.0;

/// The median of a policy's recent predicted end points, in the odometry frame.
#[derive(Debug, Clone, PartialEq)]
pub struct GoalWindow<T: Scalar = f64> {
    window_s: T,
    /// End points with the time they were predicted, oldest first.
    ends: Vec<(T, [T; 2])>,
}

impl<T: Scalar> GoalWindow<T> {
    /// A window of the end points of the last `window_s` seconds; 0, a negative or a
    /// non-finite window keeps the newest alone.
    pub fn new(window_s: T) -> Self {
        let window_s = if window_s.is_finite() && window_s > T::ZERO {
            window_s
        } else {
            T::ZERO
        };
        Self {
            window_s,
            ends: Vec::new(),
        }
    }

    /// The window, seconds.
    pub fn window_s(&self) -> T {
        self.window_s
    }

    /// Forgets every end point (a new prompt, a new episode).
    pub fn reset(&mut self) {
        self.ends.clear();
    }

    /// Adds the end point `end` (odometry frame, metres) of the path predicted at `time_s`,
    /// and drops those older than the window before it; the newest always stays.
    pub fn push(&mut self, time_s: T, end: [T; 2]) {
        self.ends.push((time_s, end));
        let window_s = self.window_s;
        self.ends.retain(|(t, _)| time_s - *t <= window_s);
    }

    /// The end points in the window.
    pub fn len(&self) -> usize {
        self.ends.len()
    }

    /// Whether there is none (before the first prediction).
    pub fn is_empty(&self) -> bool {
        self.ends.is_empty()
    }

    /// The goal: the component-wise median of the window's end points (the upper median for
    /// an even count), odometry frame; `None` before the first end point.
    pub fn goal(&self) -> Option<[T; 2]> {
        if self.ends.is_empty() {
            return None;
        }
        let median = |axis: usize| {
            let mut v: Vec<T> = self.ends.iter().map(|(_, p)| p[axis]).collect();
            v.sort_by(T::total_cmp);
            v[v.len() / 2]
        };
        Some([median(0), median(1)])
    }
}

/// How a [`LookAround`] searches.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LookAroundConfig<T: Scalar = f64> {
    /// Turn rate while searching, rad/s, counter-clockwise (0.5: the official deployment
    /// limit).
    pub w_radps: T,
    /// The search hands over after turning this far, radians (a full turn).
    pub max_turn_rad: T,
}

impl<T: Scalar> Default for LookAroundConfig<T> {
    fn default() -> Self {
        Self {
            w_radps: T::of(0.5),
            max_turn_rad: T::of(std::f64::consts::TAU),
        }
    }
}

/// What a detector says of the prompt's target in this tick's frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sighting {
    /// The target is in view.
    InView,
    /// It is not.
    NotInView,
    /// No detector can tell for this prompt (it names nothing the detector knows).
    Unknown,
}

/// Turns on the spot until the target is in view (or a full turn has not brought it), then
/// hands every later tick to the policy.
#[derive(Debug, Clone, PartialEq)]
pub struct LookAround<T: Scalar = f64> {
    config: LookAroundConfig<T>,
    searching_since_s: Option<T>,
    handed_over_s: Option<T>,
}

impl<T: Scalar> LookAround<T> {
    /// A search with `config`.
    pub fn new(config: LookAroundConfig<T>) -> Self {
        Self {
            config,
            searching_since_s: None,
            handed_over_s: None,
        }
    }

    /// Starts a new search (a new prompt).
    pub fn reset(&mut self) {
        self.searching_since_s = None;
        self.handed_over_s = None;
    }

    /// This tick's turn `(v, ω)` while searching, or `None` once the search has handed over
    /// to the policy: the target in view, a prompt no detector can search for, or a full turn
    /// without it.
    pub fn tick(&mut self, time_s: T, sighting: Sighting) -> Option<(T, T)> {
        if self.handed_over_s.is_some() {
            return None;
        }
        let since = *self.searching_since_s.get_or_insert(time_s);
        let turned = self.config.w_radps.abs() * (time_s - since);
        if sighting != Sighting::NotInView || turned >= self.config.max_turn_rad {
            self.handed_over_s = Some(time_s);
            return None;
        }
        Some((T::ZERO, self.config.w_radps))
    }

    /// When the search handed over, seconds (`None` while searching or before the first
    /// tick).
    pub fn handed_over_s(&self) -> Option<T> {
        self.handed_over_s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_goal_is_the_median_of_the_window_and_the_newest_always_stays() {
        let mut w = GoalWindow::new(3.0);
        assert_eq!(w.goal(), None);
        w.push(0.0, [2.0, 0.0]);
        w.push(0.1, [2.2, 0.1]);
        // An outlier behind: the medians of {2, 2.2, −5} and {0, 0.1, 3}.
        w.push(0.2, [-5.0, 3.0]);
        assert_eq!(w.goal(), Some([2.0, 0.1]));
        // 3.15 s: the first two are out; the upper medians of {−5, 1} and {3, −1}.
        w.push(3.15, [1.0, -1.0]);
        assert_eq!((w.len(), w.goal()), (2, Some([1.0, 3.0])));
        // 0, negative and NaN windows keep the newest alone.
        for window_s in [0.0, -1.0, f64::NAN] {
            let mut w = GoalWindow::new(window_s);
            w.push(0.0, [2.0, 0.0]);
            w.push(0.1, [-5.0, 3.0]);
            assert_eq!((w.window_s(), w.goal()), (0.0, Some([-5.0, 3.0])));
        }
    }

    #[test]
    fn the_search_turns_until_the_target_is_seen_or_a_full_turn_is_done() {
        let mut s = LookAround::<f64>::new(LookAroundConfig::default());
        let at = |k: u32| f64::from(k) * 0.1;
        for k in 0..7 {
            assert_eq!(s.tick(at(k), Sighting::NotInView), Some((0.0, 0.5)));
        }
        assert_eq!(s.tick(at(7), Sighting::InView), None);
        assert_eq!(s.handed_over_s(), Some(at(7)));
        // Handed over, it stays so.
        assert_eq!(s.tick(at(8), Sighting::NotInView), None);
        // 2π / (0.5 rad/s) = 12.57 s: the tick at 12.6 s is the first past a full turn.
        s.reset();
        let first_past = (0..200)
            .find(|&k| s.tick(at(k), Sighting::NotInView).is_none())
            .expect("gives up");
        assert_eq!(first_past, 126);
        // A prompt no detector can search for is handed over at once.
        s.reset();
        assert_eq!(s.tick(0.0, Sighting::Unknown), None);
    }
}
