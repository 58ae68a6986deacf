//! The shipped default policy in closed loop: on a small fixed set of held-out episodes it
//! must reach at least the floor set from its measured score (weights/README.md).

use lelan_eval::baseline::StraightAhead;
use lelan_eval::{GoalPlanner, PolicyDriver, benchmark_episodes, eval_rig};
use lelan_sim::catalog::Category;
use lelan_sim::episode::{EpisodeKind, EpisodeSpec, StartDraw, run_episode, run_episode_in};
use lelan_sim::geometry::{Pose2, V2};
use lelan_sim::prompt::{Prompt, PromptKind};
use lelan_sim::render::CameraRig;
use lelan_sim::robot::RobotConfig;
use lelan_sim::world::{HELD_OUT_VARIANT, Object, SceneKind, Split, World};

/// Measured when the weights were committed (2026-12-22, relational prompts after a fourth
/// on-policy round): 10 of these 12 wide-start episodes (0.83; the three weights before them:
/// 10, 8 and 8; driving blind straight ahead: 3). The floor leaves two episodes of margin, for
/// other CPUs whose SIMD rounding steers a closed loop elsewhere.
const FLOOR: f64 = 8.0 / 12.0;

/// The shipped weights, the default robot and the evaluation camera.
fn shipped_policy() -> (PolicyDriver, RobotConfig, CameraRig) {
    let weights =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../weights/tiny.safetensors");
    let options = lelan_infer::LoadOptions::default();
    let policy = lelan_infer::Policy::load(&weights, &options, &burn::tensor::Device::flex())
        .expect("weights/tiny.safetensors loads");
    let driver = PolicyDriver::new(policy);
    let rig = eval_rig(driver.image_px());
    (driver, RobotConfig::default(), rig)
}

#[test]
fn the_default_policy_reaches_its_floor_on_held_out_episodes() {
    let (mut driver, robot, rig) = shipped_policy();
    // Seed 0 of the held-out worlds, static last-mile episodes from the benchmark's wide start
    // (12 of them: 4 scene kinds × 3 prompt kinds).
    let specs: Vec<_> = benchmark_episodes(0..1, StartDraw::Wide, &robot)
        .into_iter()
        .filter(|s| s.kind == EpisodeKind::LastMile)
        .collect();
    assert_eq!(specs.len(), 12);
    let successes = specs
        .iter()
        .filter(|s| run_episode(s, &rig, &robot, &mut driver, None).success)
        .count();
    let mut blind = StraightAhead {
        v_mps: robot.v_max_mps,
    };
    let straight = specs
        .iter()
        .filter(|s| run_episode(s, &rig, &robot, &mut blind, None).success)
        .count();
    let rate = successes as f64 / specs.len() as f64;
    eprintln!(
        "default policy: {successes}/{} wide-start last-mile episodes of held-out seed 0 (straight ahead {straight})",
        specs.len()
    );
    assert!(
        rate >= FLOOR,
        "success {successes}/{} = {rate:.2} below the floor {FLOOR}",
        specs.len()
    );
    // Driving blind is deterministic: 3 of these 12.
    assert_eq!(straight, 3);
    assert!(successes > straight, "{successes} against blind {straight}");
}

/// One object `distance_m` ahead and `bearing_rad` to the left (negative: right) of a robot at
/// the origin heading +x, alone in a 10 × 8 m room, held-out shape variant.
fn lone_object_episode(
    category: Category,
    bearing_rad: f32,
    distance_m: f32,
) -> (World, EpisodeSpec) {
    let mut world = World::room(V2::new(-5.0, -4.0), V2::new(5.0, 4.0), Some(3.0));
    let info = category.info();
    let colour = info.colours[0];
    let mut object = Object::new(
        0,
        category,
        HELD_OUT_VARIANT,
        colour,
        info.secondary[0],
        info.finishes[0],
        1.0,
    );
    object.position_m = V2::new(bearing_rad.cos(), bearing_rad.sin()) * distance_m;
    object.yaw_rad = bearing_rad + std::f32::consts::PI;
    let target = world.add_object(object);
    let spec = EpisodeSpec {
        scene_seed: 0,
        split: Split::Eval,
        scene: SceneKind::Home,
        kind: EpisodeKind::LastMile,
        prompt: Prompt {
            text: format!("go to the {} {}", colour.word(), info.noun),
            kind: PromptKind::Simple,
            target,
        },
        start: Pose2::new(0.0, 0.0, 0.0),
        time_limit_s: 40.0,
        motion: None,
        obstacle: None,
    };
    (world, spec)
}

#[test]
fn the_default_policy_steers_to_an_object_off_its_heading() {
    // A policy that ignores its camera drives straight on; these targets sit 0.45 rad (26°)
    // to either side, 2.5 m away, so straight ahead passes them 1.1 m off (checked below).
    let (mut driver, robot, rig) = shipped_policy();
    let mut reached = Vec::new();
    for category in [
        Category::Chair,
        Category::TrashCan,
        Category::Suitcase,
        Category::PottedPlant,
        Category::Box,
        Category::TrafficCone,
    ] {
        for bearing_rad in [-0.45f32, 0.45] {
            let (world, spec) = lone_object_episode(category, bearing_rad, 2.5);
            let mut blind = StraightAhead {
                v_mps: robot.v_max_mps,
            };
            let straight = run_episode_in(world.clone(), &spec, &rig, &robot, &mut blind, None);
            assert!(
                !straight.success,
                "{}: straight ahead reached it",
                spec.prompt.text
            );
            let r = run_episode_in(world, &spec, &rig, &robot, &mut driver, None);
            eprintln!(
                "{:+.2} rad \"{}\": {}",
                bearing_rad,
                spec.prompt.text,
                if r.success { "reached" } else { "missed" }
            );
            reached.push(r.success);
        }
    }
    let n = reached.iter().filter(|&&r| r).count();
    eprintln!(
        "default policy: reached {n}/{} off-heading objects",
        reached.len()
    );
    // Measured: 12/12, as for the five weights before them (those shipped before the augment
    // fix, which drove straight on whatever they saw: 2/12). The floor leaves three episodes for
    // other CPUs' rounding.
    assert!(n >= 9, "reached {n}/{} off-heading objects", reached.len());
}

/// Measured with the planner front end as it is now (its goal the median end point of 3 s,
/// turning when blocked): of the 23 obstacle episodes of held-out seeds 0–1 (narrow start),
/// the shipped policy alone reaches 10 and its goals driven by the classical planner
/// (`lelan eval --planner`) 14 (2026-12-22; the weights before: 1 and 11, and before them 1
/// and 10, 1 and 11, 0 and 10). Seed 0 alone (11 episodes) swung from 8 to 5 with a change of
/// the front end while the 44 of seeds 0–3 stayed at 22, so the test takes two seeds; the
/// floor leaves three episodes for other CPUs' rounding, as above.
const PLANNED_FLOOR: usize = 11;

#[test]
fn the_planner_takes_the_default_policy_around_obstacles() {
    let (mut driver, robot, rig) = shipped_policy();
    let specs: Vec<_> = benchmark_episodes(0..2, StartDraw::Narrow, &robot)
        .into_iter()
        .filter(|s| s.kind == EpisodeKind::Obstacle)
        .collect();
    assert_eq!(specs.len(), 23);
    let alone = specs
        .iter()
        .filter(|s| run_episode(s, &rig, &robot, &mut driver, None).success)
        .count();
    let mut planned = GoalPlanner::new(&mut driver, robot.radius_m);
    let with_planner = specs
        .iter()
        .filter(|s| run_episode(s, &rig, &robot, &mut planned, None).success)
        .count();
    eprintln!(
        "obstacle episodes of held-out seeds 0-1: policy alone {alone}/{n}, → planner {with_planner}/{n}",
        n = specs.len()
    );
    assert!(
        with_planner >= PLANNED_FLOOR && with_planner > alone,
        "→ planner {with_planner}/{n} (floor {PLANNED_FLOOR}), alone {alone}/{n}",
        n = specs.len()
    );
}
