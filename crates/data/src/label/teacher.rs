//! Teacher trajectories for J_col: an 8-waypoint collision-avoiding path toward the object's
//! pose over the estimated point cloud, in the official teacher's units (robot frame forward /
//! left, divided by the 0.12 m waypoint spacing).
//!
//! The official code samples NoMaD online; we cannot ship NoMaD, so a sampling planner stands
//! in: every candidate is two arcs of four equal steps (step length × first and second heading
//! change per step), candidates passing within the clearance of an obstacle point are dropped,
//! and the one whose waypoints come closest to the goal wins (ties: the straighter one).

use lelan_model::objective::TEACHER_WAYPOINT_SPACING_M;

/// Planner settings (in a labeling config's `[teacher]` table every field is optional).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TeacherConfig {
    /// Waypoints (the official teacher gives 8).
    pub steps: usize,
    /// Distance kept from every obstacle point, metres (robot radius + margin).
    pub clearance_m: f64,
    /// Step lengths tried, metres.
    pub step_lengths_m: Vec<f64>,
    /// Heading changes per step tried, radians.
    pub turns_rad: Vec<f64>,
    /// Pass what stands in the way on the side the image shows free: away from the obstacle
    /// points' mean offset from the line to the goal, and to the left when they sit within
    /// `side_dead_zone_m` of it (a fixed convention), so that the teacher's side does not
    /// flip between frames of the same approach. Off by default (the planner then takes the
    /// nearer-reaching side, whichever it is).
    pub side_rule: bool,
    /// See `side_rule`, metres.
    pub side_dead_zone_m: f64,
    /// Store with each label the obstacle points in the corridor to its object
    /// ([`corridor_points`]), for the clearance objective of training. Off by default (the
    /// labels are then as before).
    pub keep_obstacles: bool,
}

impl Default for TeacherConfig {
    fn default() -> Self {
        Self {
            steps: 8,
            clearance_m: 0.25,
            step_lengths_m: vec![0.06, 0.09, 0.12, 0.15],
            turns_rad: (-4..=4).map(|k| k as f64 * 0.1).collect(),
            side_rule: false,
            side_dead_zone_m: 0.05,
            keep_obstacles: false,
        }
    }
}

/// The waypoints of one candidate, metres, robot frame.
fn rollout(step_m: f64, first: f64, second: f64, steps: usize) -> Vec<[f64; 2]> {
    let (mut x, mut y, mut heading) = (0.0, 0.0, 0.0);
    (0..steps)
        .map(|k| {
            heading += if k < steps / 2 { first } else { second };
            x += step_m * heading.cos();
            y += step_m * heading.sin();
            [x, y]
        })
        .collect()
}

/// The teacher toward `goal_m` (robot frame: forward, left) avoiding `obstacles_m` (robot
/// frame ground points), in normalised units (metres / 0.12); `None` if every candidate
/// collides.
pub fn plan(
    goal_m: [f64; 2],
    obstacles_m: &[[f64; 2]],
    config: &TeacherConfig,
) -> Option<Vec<[f64; 2]>> {
    let clear = config.clearance_m * config.clearance_m;
    let side = config
        .side_rule
        .then(|| free_side(goal_m, obstacles_m, config))
        .flatten();
    let mut best: Option<(f64, Vec<[f64; 2]>)> = None;
    for &step in &config.step_lengths_m {
        for &a in &config.turns_rad {
            for &b in &config.turns_rad {
                let path = rollout(step, a, b, config.steps);
                // Segments are sampled at 3 cm, so a thin obstacle between waypoints counts.
                let mut prev = [0.0, 0.0];
                let mut hits = false;
                for p in &path {
                    for s in 1..=4 {
                        let t = s as f64 / 4.0;
                        let q = [
                            prev[0] + (p[0] - prev[0]) * t,
                            prev[1] + (p[1] - prev[1]) * t,
                        ];
                        if obstacles_m
                            .iter()
                            .any(|o| (o[0] - q[0]).powi(2) + (o[1] - q[1]).powi(2) < clear)
                        {
                            hits = true;
                            break;
                        }
                    }
                    if hits {
                        break;
                    }
                    prev = *p;
                }
                if hits {
                    continue;
                }
                let reach = path
                    .iter()
                    .map(|p| ((p[0] - goal_m[0]).powi(2) + (p[1] - goal_m[1]).powi(2)).sqrt())
                    .fold(f64::INFINITY, f64::min);
                let mut cost = reach + 0.01 * (a.abs() + b.abs());
                // The side rule: a path that swerves to the other side costs as if it ended
                // a metre further off.
                if let Some(side) = side
                    && swerve_side(goal_m, &path).is_some_and(|s| s != side)
                {
                    cost += 1.0;
                }
                if best.as_ref().is_none_or(|(c, _)| cost < *c) {
                    best = Some((cost, path));
                }
            }
        }
    }
    best.map(|(_, path)| {
        let s = TEACHER_WAYPOINT_SPACING_M;
        path.into_iter().map(|[x, y]| [x / s, y / s]).collect()
    })
}

/// Half-width of the corridor whose obstacle points [`corridor_points`] keeps, metres.
pub const CORRIDOR_HALF_WIDTH_M: f64 = 1.0;
/// Side of the cells [`corridor_points`] thins the points to, metres.
pub const CORRIDOR_CELL_M: f64 = 0.1;
/// The most points [`corridor_points`] keeps per label.
pub const CORRIDOR_MAX_POINTS: usize = 64;

/// The obstacle points a path to `goal_m` may run into (robot frame `(forward, left)`,
/// metres): those within [`CORRIDOR_HALF_WIDTH_M`] of the segment from the robot to the goal,
/// thinned to one per [`CORRIDOR_CELL_M`] cell (the cell's centre), the [`CORRIDOR_MAX_POINTS`]
/// nearest the segment, in the order of their cells.
pub fn corridor_points(goal_m: [f64; 2], obstacles_m: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let n2 = goal_m[0] * goal_m[0] + goal_m[1] * goal_m[1];
    let to_segment = |p: [f64; 2]| {
        let t = if n2 > 0.0 {
            ((p[0] * goal_m[0] + p[1] * goal_m[1]) / n2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        (p[0] - t * goal_m[0]).hypot(p[1] - t * goal_m[1])
    };
    let mut cells: Vec<(f64, (i64, i64))> = obstacles_m
        .iter()
        .filter(|p| p[0].is_finite() && p[1].is_finite())
        .map(|p| {
            let cell = (
                (p[0] / CORRIDOR_CELL_M).round() as i64,
                (p[1] / CORRIDOR_CELL_M).round() as i64,
            );
            let centre = [
                cell.0 as f64 * CORRIDOR_CELL_M,
                cell.1 as f64 * CORRIDOR_CELL_M,
            ];
            (to_segment(centre), cell)
        })
        .filter(|(d, _)| *d <= CORRIDOR_HALF_WIDTH_M)
        .collect();
    cells.sort_by_key(|c| c.1);
    cells.dedup_by_key(|c| c.1);
    if cells.len() > CORRIDOR_MAX_POINTS {
        cells.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        cells.truncate(CORRIDOR_MAX_POINTS);
        cells.sort_by_key(|c| c.1);
    }
    cells
        .into_iter()
        .map(|(_, (f, l))| [f as f64 * CORRIDOR_CELL_M, l as f64 * CORRIDOR_CELL_M])
        .collect()
}

/// Signed offset of `p` from the line from the origin to `goal` (positive: left of it).
fn left_of_line(goal: [f64; 2], p: [f64; 2]) -> f64 {
    let n = goal[0].hypot(goal[1]).max(1e-9);
    (goal[0] * p[1] - goal[1] * p[0]) / n
}

/// The side the side rule passes on (+1 left, −1 right): away from the mean offset of the
/// obstacle points in the corridor to the goal (ahead of the robot, short of the goal, within
/// twice the clearance of the line), left within the dead zone; `None` with nothing in the
/// corridor.
fn free_side(goal: [f64; 2], obstacles: &[[f64; 2]], config: &TeacherConfig) -> Option<i8> {
    let n = goal[0].hypot(goal[1]).max(1e-9);
    let (sum, count) = obstacles
        .iter()
        .filter(|o| {
            let along = (goal[0] * o[0] + goal[1] * o[1]) / n;
            along > 0.0 && along < n && left_of_line(goal, **o).abs() < 2.0 * config.clearance_m
        })
        .fold((0.0, 0usize), |(s, c), o| {
            (s + left_of_line(goal, *o), c + 1)
        });
    (count > 0).then(|| {
        let mean = sum / count as f64;
        if mean.abs() < config.side_dead_zone_m || mean < 0.0 {
            1
        } else {
            -1
        }
    })
}

/// The side a path swerves to (+1 left, −1 right): that of its waypoint farthest from the
/// line to the goal, `None` for a path within 1 cm of it.
fn swerve_side(goal: [f64; 2], path: &[[f64; 2]]) -> Option<i8> {
    let far = path
        .iter()
        .map(|p| left_of_line(goal, *p))
        .max_by(|a, b| a.abs().total_cmp(&b.abs()))?;
    (far.abs() >= 0.01).then_some(if far > 0.0 { 1 } else { -1 })
}

/// A teacher trajectory another planner wrote for one object: `<stem>.json` holds a list of
/// these, matched to a frame's labels by box overlap.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ImportedTeacher {
    /// `[top, bottom, left, right]` of the object it was planned for, pixels.
    pub bbox: [usize; 4],
    /// Waypoints (forward, left) / 0.12 m, as the official NoMaD teacher gives them.
    pub teacher: Vec<[f64; 2]>,
}

/// Intersection over union of two `[top, bottom, left, right]` boxes.
pub fn box_iou(a: [usize; 4], b: [usize; 4]) -> f64 {
    let h = a[1].min(b[1]).saturating_sub(a[0].max(b[0]));
    let w = a[3].min(b[3]).saturating_sub(a[2].max(b[2]));
    let inter = (h * w) as f64;
    let area = |r: [usize; 4]| ((r[1] - r[0]) * (r[3] - r[2])) as f64;
    let union = area(a) + area(b) - inter;
    if union > 0.0 { inter / union } else { 0.0 }
}

/// Replaces the teachers of `labels` with imported ones whose box overlaps by IoU ≥ 0.5
/// (best match each); returns how many were replaced.
pub fn import(labels: &mut [super::ObjectLabel], imported: &[ImportedTeacher]) -> usize {
    let mut replaced = 0;
    for label in labels.iter_mut() {
        let best = imported
            .iter()
            .map(|t| (box_iou(label.bbox, t.bbox), t))
            .filter(|(iou, _)| *iou >= 0.5)
            .max_by(|x, y| x.0.total_cmp(&y.0));
        if let Some((_, t)) = best {
            label.teacher = Some(t.teacher.clone());
            replaced += 1;
        }
    }
    replaced
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_overlap_is_intersection_over_union() {
        // Two 10×10 boxes overlapping in a 5×10 strip: 50 / 150.
        assert!((box_iou([0, 10, 0, 10], [0, 10, 5, 15]) - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(box_iou([0, 10, 0, 10], [20, 30, 20, 30]), 0.0);
        assert_eq!(box_iou([0, 10, 0, 10], [0, 10, 0, 10]), 1.0);
    }

    #[test]
    fn a_partial_teacher_table_keeps_the_other_defaults() {
        let config: super::super::LabelConfig =
            serde_json::from_str(r#"{"teacher": {"clearance_m": 0.4}}"#).expect("parses");
        assert_eq!(config.teacher.clearance_m, 0.4);
        assert_eq!(config.teacher.steps, 8);
        assert_eq!(config.teacher.step_lengths_m, [0.06, 0.09, 0.12, 0.15]);
        assert_eq!(config.min_pixels, 60);
        assert!(serde_json::from_str::<TeacherConfig>(r#"{"clearance": 0.4}"#).is_err());
    }

    #[test]
    fn straight_ahead_without_obstacles() {
        let t = plan([3.0, 0.0], &[], &TeacherConfig::default()).expect("a path");
        assert_eq!(t.len(), 8);
        // Longest steps straight ahead: the last waypoint 8 × 0.15 m = 1.2 m → 10 units.
        assert!(
            (t[7][0] - 10.0).abs() < 1e-9 && t[7][1].abs() < 1e-9,
            "{:?}",
            t[7]
        );
    }

    #[test]
    fn the_side_rule_passes_away_from_the_obstacle_and_left_when_it_is_centred() {
        // A box 0.3 m wide 0.8 m ahead, its centre `offset` left of the line.
        let block = |offset: f64| -> Vec<[f64; 2]> {
            (0..7)
                .flat_map(|i| {
                    (0..4).map(move |j| [0.7 + j as f64 * 0.05, offset - 0.15 + i as f64 * 0.05])
                })
                .collect()
        };
        let ruled = TeacherConfig {
            side_rule: true,
            ..TeacherConfig::default()
        };
        let side = |t: &[[f64; 2]]| {
            swerve_side(
                [3.0, 0.0],
                &t.iter()
                    .map(|p| [p[0] * 0.12, p[1] * 0.12])
                    .collect::<Vec<_>>(),
            )
        };
        for (offset, want) in [(-0.1, 1), (0.1, -1), (0.02, 1), (-0.02, 1)] {
            let t = plan([3.0, 0.0], &block(offset), &ruled).expect("a path");
            assert_eq!(
                side(&t),
                Some(want),
                "box centred {offset} m left of the line"
            );
        }
        assert_eq!(free_side([3.0, 0.0], &block(0.1), &ruled), Some(-1));
        assert_eq!(
            free_side([3.0, 0.0], &[[4.0, 0.0]], &ruled),
            None,
            "beyond the goal"
        );
        // Off by default: the planner's own choice, whichever side reaches nearer.
        assert!(!TeacherConfig::default().side_rule);
        assert!(!TeacherConfig::default().keep_obstacles);
    }

    #[test]
    fn goes_around_a_wall_of_points_and_never_through_it() {
        // A wall across the way 0.6 m ahead, from 0.4 m right to 0.4 m left.
        let wall: Vec<[f64; 2]> = (-8..=8).map(|k| [0.6, k as f64 * 0.05]).collect();
        let config = TeacherConfig::default();
        let t = plan([3.0, 0.0], &wall, &config).expect("a path around");
        for p in &t {
            let m = [p[0] * 0.12, p[1] * 0.12];
            let d = wall
                .iter()
                .map(|o| ((o[0] - m[0]).powi(2) + (o[1] - m[1]).powi(2)).sqrt())
                .fold(f64::INFINITY, f64::min);
            assert!(
                d >= config.clearance_m,
                "waypoint {m:?} is {d} m from the wall"
            );
        }
        // Boxed in on every side: no teacher.
        let ring: Vec<[f64; 2]> = (0..72)
            .map(|k| {
                let a = k as f64 * std::f64::consts::TAU / 72.0;
                [0.3 * a.cos(), 0.3 * a.sin()]
            })
            .collect();
        assert!(plan([3.0, 0.0], &ring, &config).is_none());
    }

    #[test]
    fn corridor_points_keep_what_lies_near_the_way_one_per_cell() {
        let goal = [3.0, 0.0];
        let points = [
            [1.02, 0.04],  // cell (10, 0), on the way
            [0.98, -0.04], // the same cell
            [1.5, 0.97],   // cell (15, 10): 1.0 m off the way, kept
            [1.5, 1.2],    // 1.2 m off, dropped
            [3.9, 0.0],    // 0.9 m beyond the goal, kept
            [4.5, 0.0],    // 1.5 m beyond it, dropped
            [-0.5, 0.3],   // behind the robot, 0.58 m from it, kept
            [f64::NAN, 0.0],
        ];
        let cells: Vec<(i64, i64)> = corridor_points(goal, &points)
            .iter()
            .map(|p| ((p[0] / 0.1).round() as i64, (p[1] / 0.1).round() as i64))
            .collect();
        assert_eq!(cells, vec![(-5, 3), (10, 0), (15, 10), (39, 0)]);
        // A wall of 200 cells keeps the 64 nearest the way.
        let wall: Vec<[f64; 2]> = (0..200).map(|k| [1.0, -1.0 + 0.01 * k as f64]).collect();
        let kept = corridor_points(goal, &wall);
        assert_eq!(kept.len(), 21, "one per 0.1 m cell across ±1 m");
        let many: Vec<[f64; 2]> = (0..30)
            .flat_map(|i| (0..10).map(move |j| [0.1 * i as f64, -0.45 + 0.1 * j as f64]))
            .collect();
        let kept = corridor_points(goal, &many);
        assert_eq!(kept.len(), CORRIDOR_MAX_POINTS);
        assert!(
            kept.iter().all(|p| p[1].abs() <= 0.25),
            "the nearest: {kept:?}"
        );
    }
}
