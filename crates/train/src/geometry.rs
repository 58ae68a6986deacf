//! What a validation says about where the predicted paths go: the end error split along and
//! across the way to the target, how the predicted bearing follows the true one, whether the
//! first turn goes to the target's side, and whether the first poses follow the teacher —
//! overall and binned by the target's distance and bearing.

use lelan_data::format::official::left_of_line_m;
use serde::Serialize;

/// Targets this far off the axis or more count as off-axis for [`Geometry::first_turn_correct`],
/// radians.
pub const OFF_AXIS_RAD: f64 = 0.2;
/// A path follows its teacher when every one of its first poses is this close to the
/// teacher's waypoint of the same step, metres (the teacher's clearance).
pub const TEACHER_FOLLOW_M: f64 = 0.25;
/// J_col's mask: samples whose target is this far ahead or nearer have no teacher term,
/// metres ([`lelan_model::objective::COLLISION_MASK_MAX_Z_M`]).
const MASK_Z_M: f64 = lelan_model::objective::COLLISION_MASK_MAX_Z_M;

/// A teacher swerves when its last waypoint lies this far or farther from the straight line to
/// the target, metres (as `min_teacher_offset_m` selects in a run file).
pub const SWERVE_M: f64 = 0.3;
/// Distance bins of [`geometry_bins`], metres (upper ends; the last is open).
pub const DISTANCE_BINS_M: [f64; 3] = [1.5, 3.0, f64::INFINITY];
/// Bearing-magnitude bins of [`geometry_bins`], radians (upper ends; the last is open).
pub const BEARING_BINS_RAD: [f64; 3] = [0.2, 0.5, f64::INFINITY];

/// A path's first poses and the teacher's waypoints of the same steps, robot frame
/// `(forward, left)` metres.
pub type TaughtPath = (Vec<[f64; 2]>, Vec<[f64; 2]>);

/// One validation sample, camera frame (`x` right, `z` forward), metres.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleGeometry {
    /// The label's target `(x, z)`.
    pub target_m: [f64; 2],
    /// The predicted end point `(x, z)`.
    pub end_m: [f64; 2],
    /// The first predicted angular velocity, rad/s, + = left.
    pub first_w_radps: f64,
    /// The first predicted poses and the teacher's waypoints of the same steps, robot frame
    /// `(forward, left)` metres; `None` without a teacher.
    pub teacher: Option<TaughtPath>,
    /// With obstacle points in the labels' corridor to the target: whether a pose of the
    /// whole predicted path comes within [`PATH_CLEARANCE_M`] of one; `None` without points.
    pub path_hits: Option<bool>,
}

/// The clearance of [`Geometry::path_hits`], metres (the teacher planner's).
pub const PATH_CLEARANCE_M: f64 = 0.25;

impl SampleGeometry {
    /// The target's bearing, radians, + = right (`atan2(x, z)`).
    pub fn bearing_rad(&self) -> f64 {
        self.target_m[0].atan2(self.target_m[1])
    }

    /// The target's distance, metres.
    pub fn distance_m(&self) -> f64 {
        self.target_m[0].hypot(self.target_m[1])
    }
}

/// Summary of a set of samples.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Geometry {
    /// Samples.
    pub samples: usize,
    /// Mean distance from the end point to the target, metres.
    pub end_error_m: f64,
    /// Mean signed error along the line from the robot to the target, metres: + beyond it,
    /// − short of it.
    pub along_track_m: f64,
    /// Mean unsigned error across that line, metres.
    pub cross_track_m: f64,
    /// Least-squares slope of the end point's bearing against the target's (1: bearings
    /// followed in full, 0: ignored); NaN with fewer than two distinct bearings.
    pub bearing_slope: f64,
    /// Of the samples with the target at least [`OFF_AXIS_RAD`] off the axis, the fraction
    /// whose first command turns towards its side; NaN if there are none.
    pub first_turn_correct: f64,
    /// Off-axis samples of `first_turn_correct`.
    pub off_axis: usize,
    /// Of the samples with a teacher whose target is beyond J_col's 1 m mask, the fraction
    /// whose first poses all stay within [`TEACHER_FOLLOW_M`] of it; NaN if there are none.
    pub teacher_followed: f64,
    /// Samples of `teacher_followed`.
    pub with_teacher: usize,
    /// Of those, the ones whose teacher swerves ([`SWERVE_M`]): the teacher's offset from
    /// the straight line to the target at its last waypoint.
    pub swerves: usize,
    /// Of the swerves, the fraction whose path is off the line to the teacher's side at the
    /// same step; NaN if there are none.
    pub swerve_side_correct: f64,
    /// Least-squares slope of the path's signed offset against the teacher's over the
    /// swerves (1: swerves followed in full, 0: straight through); NaN with fewer than two.
    pub swerve_gain: f64,
    /// Of the samples with obstacle points in the corridor to a target beyond J_col's 1 m
    /// mask, the fraction whose predicted path comes within [`PATH_CLEARANCE_M`] of one
    /// (the teacher keeps that clearance); NaN if there are none.
    pub path_hits: f64,
    /// Samples of `path_hits`.
    pub with_points: usize,
}

/// The summary of `samples` ([`Geometry`]).
pub fn geometry(samples: &[SampleGeometry]) -> Geometry {
    let n = samples.len();
    let mean = |f: &dyn Fn(&SampleGeometry) -> f64| {
        if n == 0 {
            f64::NAN
        } else {
            samples.iter().map(f).sum::<f64>() / n as f64
        }
    };
    // Error vector split along the unit direction to the target and across it.
    let split = |s: &SampleGeometry| {
        let d = s.distance_m().max(1e-9);
        let (ux, uz) = (s.target_m[0] / d, s.target_m[1] / d);
        let (ex, ez) = (s.end_m[0] - s.target_m[0], s.end_m[1] - s.target_m[1]);
        (ex * ux + ez * uz, ex * uz - ez * ux)
    };
    let end_error_m = mean(&|s| (s.end_m[0] - s.target_m[0]).hypot(s.end_m[1] - s.target_m[1]));
    let along_track_m = mean(&|s| split(s).0);
    let cross_track_m = mean(&|s| split(s).1.abs());
    let pairs: Vec<(f64, f64)> = samples
        .iter()
        .map(|s| (s.bearing_rad(), s.end_m[0].atan2(s.end_m[1])))
        .collect();
    let bearing_slope = slope(&pairs);
    let off: Vec<&SampleGeometry> = samples
        .iter()
        .filter(|s| s.bearing_rad().abs() >= OFF_AXIS_RAD)
        .collect();
    // A target to the right (x > 0) needs a right turn (ω < 0).
    let right = off
        .iter()
        .filter(|s| s.first_w_radps * s.target_m[0] < 0.0)
        .count();
    let taught: Vec<&TaughtPath> = samples
        .iter()
        .filter(|s| s.target_m[1] > MASK_Z_M)
        .filter_map(|s| s.teacher.as_ref())
        .collect();
    let followed = taught
        .iter()
        .filter(|(path, teacher)| {
            path.iter()
                .zip(teacher)
                .all(|(p, t)| (p[0] - t[0]).hypot(p[1] - t[1]) <= TEACHER_FOLLOW_M)
        })
        .count();
    // Signed offsets (+ = left) from the straight line to the target of the teacher's last
    // waypoint and of the path's pose at the same step, for the swerving teachers.
    let swerve_pairs: Vec<(f64, f64)> = samples
        .iter()
        .filter(|s| s.target_m[1] > MASK_Z_M)
        .filter_map(|s| {
            let (path, teacher) = s.teacher.as_ref()?;
            let step = path.len().min(teacher.len()).checked_sub(1)?;
            let left_of = |q: [f64; 2]| left_of_line_m(s.target_m, q);
            let taught = left_of(teacher[step]);
            (taught.abs() >= SWERVE_M).then(|| (taught, left_of(path[step])))
        })
        .collect();
    let side = swerve_pairs.iter().filter(|(t, p)| t * p > 0.0).count();
    let hits: Vec<bool> = samples
        .iter()
        .filter(|s| s.target_m[1] > MASK_Z_M)
        .filter_map(|s| s.path_hits)
        .collect();
    let rate = |k: usize, of: usize| {
        if of == 0 {
            f64::NAN
        } else {
            k as f64 / of as f64
        }
    };
    Geometry {
        samples: n,
        end_error_m,
        along_track_m,
        cross_track_m,
        bearing_slope,
        first_turn_correct: rate(right, off.len()),
        off_axis: off.len(),
        teacher_followed: rate(followed, taught.len()),
        with_teacher: taught.len(),
        swerves: swerve_pairs.len(),
        swerve_side_correct: rate(side, swerve_pairs.len()),
        swerve_gain: slope(&swerve_pairs),
        path_hits: rate(hits.iter().filter(|h| **h).count(), hits.len()),
        with_points: hits.len(),
    }
}

/// Least-squares slope of `y` on `x`; NaN when `x` does not vary.
fn slope(pairs: &[(f64, f64)]) -> f64 {
    let n = pairs.len() as f64;
    if pairs.len() < 2 {
        return f64::NAN;
    }
    let (mx, my) = (
        pairs.iter().map(|p| p.0).sum::<f64>() / n,
        pairs.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let sxx: f64 = pairs.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = pairs.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    if sxx < 1e-12 { f64::NAN } else { sxy / sxx }
}

/// One bin of [`geometry_bins`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GeometryBin {
    /// Target distance range, metres `[from, to)`.
    pub distance_m: [f64; 2],
    /// Target bearing magnitude range, radians `[from, to)`.
    pub bearing_rad: [f64; 2],
    /// The summary of the bin's samples.
    pub geometry: Geometry,
}

/// The samples' summaries by target distance ([`DISTANCE_BINS_M`]) × bearing magnitude
/// ([`BEARING_BINS_RAD`]), empty bins left out.
pub fn geometry_bins(samples: &[SampleGeometry]) -> Vec<GeometryBin> {
    let mut bins = Vec::new();
    let mut from_d = 0.0;
    for &to_d in &DISTANCE_BINS_M {
        let mut from_b = 0.0;
        for &to_b in &BEARING_BINS_RAD {
            let inside: Vec<SampleGeometry> = samples
                .iter()
                .filter(|s| (from_d..to_d).contains(&s.distance_m()))
                .filter(|s| (from_b..to_b).contains(&s.bearing_rad().abs()))
                .cloned()
                .collect();
            if !inside.is_empty() {
                bins.push(GeometryBin {
                    distance_m: [from_d, to_d],
                    bearing_rad: [from_b, to_b],
                    geometry: geometry(&inside),
                });
            }
            from_b = to_b;
        }
        from_d = to_d;
    }
    bins
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(target: [f64; 2], end: [f64; 2], w: f64) -> SampleGeometry {
        SampleGeometry {
            target_m: target,
            end_m: end,
            first_w_radps: w,
            teacher: None,
            path_hits: None,
        }
    }

    #[test]
    fn errors_split_along_and_across_the_way_and_bearings_give_their_slope() {
        // Target 2 m ahead: an end 0.5 m short and 0.3 m right is −0.5 along, 0.3 across.
        let g = geometry(&[sample([0.0, 2.0], [0.3, 1.5], 0.0)]);
        assert!((g.along_track_m + 0.5).abs() < 1e-12);
        assert!((g.cross_track_m - 0.3).abs() < 1e-12);
        assert!((g.end_error_m - 0.3f64.hypot(0.5)).abs() < 1e-12);
        // Target 3 m to the right at 45°, end 1 m beyond it on the same line: +1 along, 0 across.
        let d = std::f64::consts::FRAC_1_SQRT_2;
        let g = geometry(&[sample([3.0 * d, 3.0 * d], [4.0 * d, 4.0 * d], -0.2)]);
        assert!((g.along_track_m - 1.0).abs() < 1e-12 && g.cross_track_m < 1e-12);
        // End bearings half the targets': slope 0.5 (bearings 0.1, 0.3, 0.6 at 2 m).
        let samples: Vec<_> = [0.1f64, 0.3, 0.6]
            .iter()
            .map(|&b| {
                let e = b / 2.0;
                sample([2.0 * b.sin(), 2.0 * b.cos()], [e.sin(), e.cos()], 0.0)
            })
            .collect();
        assert!((geometry(&samples).bearing_slope - 0.5).abs() < 1e-12);
    }

    #[test]
    fn first_turns_count_off_axis_targets_only_and_teachers_count_beyond_the_mask() {
        let right = [2.0 * 0.5f64.sin(), 2.0 * 0.5f64.cos()];
        let left = [-right[0], right[1]];
        let samples = vec![
            sample(right, right, -0.3), // right target, right turn: counted, right
            sample(left, left, -0.3),   // left target, right turn: counted, wrong
            sample(left, left, 0.4),    // right
            sample([0.1, 2.0], [0.1, 2.0], 0.5), // 0.05 rad off: not counted
        ];
        let g = geometry(&samples);
        assert_eq!(g.off_axis, 3);
        assert!((g.first_turn_correct - 2.0 / 3.0).abs() < 1e-12);
        assert!(g.teacher_followed.is_nan() && g.with_teacher == 0);
        let path = vec![[0.1, 0.0], [0.2, 0.0]];
        let mut near = sample([0.0, 2.0], [0.0, 2.0], 0.0);
        near.teacher = Some((path.clone(), vec![[0.1, 0.2], [0.2, 0.24]]));
        let mut far = near.clone();
        far.teacher = Some((path.clone(), vec![[0.1, 0.2], [0.2, 0.26]]));
        let mut masked = far.clone();
        masked.target_m = [0.0, 0.9];
        let g = geometry(&[near, far, masked]);
        assert_eq!(g.with_teacher, 2);
        assert!((g.teacher_followed - 0.5).abs() < 1e-12);
    }

    #[test]
    fn bins_partition_the_samples() {
        let samples: Vec<_> = (0..40)
            .map(|k| {
                let (d, b) = (0.5 + 0.1 * k as f64, -0.7 + 0.035 * k as f64);
                let t = [d * b.sin(), d * b.cos()];
                sample(t, t, 0.0)
            })
            .collect();
        let bins = geometry_bins(&samples);
        assert_eq!(bins.iter().map(|b| b.geometry.samples).sum::<usize>(), 40);
        for b in &bins {
            assert!(b.geometry.end_error_m.abs() < 1e-12);
        }
    }

    #[test]
    fn swerves_count_teachers_off_the_line_and_the_gain_is_the_paths_share_of_their_offset() {
        // Targets 2 m straight ahead; teachers end 0.4 m left, 0.6 m right or 0.1 m left of
        // the line (not a swerve). Paths end 0.2 m left, 0.3 m right (half of each swerve) and
        // on the line.
        let taught = |teacher_left: f64, path_left: f64| {
            let mut s = sample([0.0, 2.0], [0.0, 2.0], 0.0);
            s.teacher = Some((
                vec![[0.5, 0.0], [1.0, path_left]],
                vec![[0.5, 0.0], [1.0, teacher_left]],
            ));
            s
        };
        let g = geometry(&[taught(0.4, 0.2), taught(-0.6, -0.3), taught(0.1, 0.0)]);
        assert_eq!(g.swerves, 2);
        assert!((g.swerve_side_correct - 1.0).abs() < 1e-12);
        assert!((g.swerve_gain - 0.5).abs() < 1e-12, "{}", g.swerve_gain);
        // Straight through both: the side is right for none, the gain 0.
        let g = geometry(&[taught(0.4, 0.0), taught(-0.6, 0.0)]);
        assert!(g.swerve_side_correct.abs() < 1e-12 && g.swerve_gain.abs() < 1e-12);
        // A target 45° to the right (x = z): a teacher ending on the way there is no swerve.
        let d = std::f64::consts::FRAC_1_SQRT_2;
        let mut diagonal = sample([2.0 * d, 2.0 * d], [2.0 * d, 2.0 * d], 0.0);
        diagonal.teacher = Some((vec![[1.0, -1.0]], vec![[1.0, -1.0]]));
        assert_eq!(geometry(&[diagonal]).swerves, 0);
    }

    #[test]
    fn path_hits_count_the_samples_with_points_beyond_the_mask() {
        let with = |z: f64, hits: Option<bool>| SampleGeometry {
            path_hits: hits,
            ..sample([0.0, z], [0.0, z], 0.0)
        };
        let g = geometry(&[
            with(2.0, Some(true)),
            with(2.0, Some(false)),
            with(3.0, Some(false)),
            with(2.0, None),
            with(0.8, Some(true)),
        ]);
        assert_eq!(g.with_points, 3);
        assert!((g.path_hits - 1.0 / 3.0).abs() < 1e-12, "{}", g.path_hits);
        assert!(geometry(&[with(2.0, None)]).path_hits.is_nan());
    }
}
