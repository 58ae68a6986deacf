//! The baselines against closed forms: driving blind straight ahead, and the classical
//! planner reaching an unobstructed target.

use lelan_eval::baseline::{ClassicalBaseline, Detector, StraightAhead};
use lelan_sim::episode::{EpisodeSpec, run_episode_in};
use lelan_sim::geometry::{Pose2, V2};
use lelan_sim::render::CameraRig;
use lelan_sim::robot::{Contact, RobotConfig};
use lelan_sim::world::{Object, World};

/// A 10 × 8 m room.
fn room() -> World {
    World::room(V2::new(-5.0, -4.0), V2::new(5.0, 4.0), Some(3.0))
}

/// A red box `side_m` wide at `at`; its instance.
fn cube(world: &mut World, at: V2, side_m: f32) -> u16 {
    world.add_object(Object::red_box(at, side_m))
}

/// A last-mile episode toward `target` from `start`.
fn spec(target: u16, start: Pose2, limit_s: f32) -> EpisodeSpec {
    EpisodeSpec::red_box(target, start, limit_s)
}

#[test]
fn straight_ahead_wins_only_the_target_in_its_lane() {
    let robot = RobotConfig::default();
    let rig = CameraRig::pinhole(32, 32, 90.0, 0.5, 0.0);
    let mut blind = StraightAhead { v_mps: 0.3 };
    // A 0.5 m cube centred 2 m ahead: its near face is at 1.75 m, so the body is within the
    // 0.2 m success radius at x = 1.75 − 0.18 − 0.2 = 1.37 m, after 4.567 s, in the tick
    // that ends at 4.6 s.
    let mut drive_to_cube_at = |centre: V2| {
        let mut world = room();
        let target = cube(&mut world, centre, 0.5);
        let start = Pose2::new(0.0, 0.0, 0.0);
        run_episode_in(
            world,
            &spec(target, start, 20.0),
            &rig,
            &robot,
            &mut blind,
            None,
        )
    };
    let r = drive_to_cube_at(V2::new(2.0, 0.0));
    assert!(r.success, "{:?}", r.collision);
    let t = r.time_to_goal_s.expect("reached");
    assert!((t - 4.6).abs() < 1e-4, "reached at {t} s");
    // The same cube 0.8 m to the left: the lane (|y| ≤ 0.18 + 0.2 of the face at y = 0.55)
    // misses it, and the robot drives on into the east wall, (5 − 0.18) / 0.3 = 16.07 s.
    let r = drive_to_cube_at(V2::new(2.0, 0.8));
    assert!(!r.success);
    assert_eq!(r.collision, Some(Contact::Structure));
    assert!(
        (r.duration_s - 16.1).abs() < 1e-4,
        "ended at {} s",
        r.duration_s
    );
}

#[test]
fn the_planner_reaches_an_unobstructed_target_on_a_near_straight_path() {
    let mut world = room();
    let target = cube(&mut world, V2::new(3.0, 0.8), 0.5);
    let robot = RobotConfig::default();
    let rig = CameraRig::pinhole(96, 96, 90.0, 0.5, 0.0);
    let start = Pose2::new(-1.0, 0.0, 0.0);
    for detector in [Detector::Oracle, Detector::Keyword] {
        let mut baseline = ClassicalBaseline::new(detector, robot.radius_m);
        let r = run_episode_in(
            world.clone(),
            &spec(target, start, 40.0),
            &rig,
            &robot,
            &mut baseline,
            None,
        );
        assert!(
            r.success && r.collision.is_none(),
            "{detector:?}: {:?}",
            r.collision
        );
        // Straight-line bound: the success region starts 0.18 + 0.2 m from the footprint,
        // whose nearest point to the start is ~3.75 m away; the geodesic on the 5 cm grid is
        // within a cell of that, and the path driven should be nearly straight.
        assert!(
            (r.shortest_path_m - (3.82 - 0.38)).abs() < 0.15,
            "shortest {}",
            r.shortest_path_m
        );
        assert!(
            r.spl > 0.9,
            "{detector:?}: SPL {} (driven {} m)",
            r.spl,
            r.path_length_m
        );
        let t = r.time_to_goal_s.unwrap_or(f32::INFINITY);
        assert!(t < r.shortest_path_m / 0.3 + 3.0, "{detector:?}: {t} s");
    }
}
