//! The benchmark's bookkeeping against closed forms: a blind controller pairs with its
//! prompt-shuffled run without a discordant episode, the shuffle moves every prompt half the
//! list on, and a policy that cannot act fails the run instead of scoring as standing still.

use burn::tensor::Device;
use lelan_eval::baseline::StraightAhead;
use lelan_eval::{
    EPISODE_DRAW_PX, EvalError, PAIRED_GROUPS, PolicyDriver, Runner, benchmark_episodes,
    eval_episodes, eval_rig, method_scores, paired_columns, paper_columns, shuffled_prompts,
};
use lelan_infer::Policy;
use lelan_model::LelanConfig;
use lelan_model::text::{ClipTextConfig, ClipTokenizer, PromptEncoder};
use lelan_sim::episode::{EpisodeResult, EpisodeSpec, StartDraw, run_episode};
use lelan_sim::robot::RobotConfig;

#[test]
fn a_blind_controller_pairs_with_its_shuffled_prompt_run_without_a_discordant_episode() {
    // Driving straight ahead ignores the words, so with every prompt moved half the list
    // on each episode ends exactly as before: no episode where only one run succeeded,
    // p = 1 in every column, and the successes agree with the score table's.
    let robot = RobotConfig::default();
    let rig = eval_rig(32);
    let specs = eval_episodes(0..1, StartDraw::Narrow, &rig, &robot);
    let mut straight = StraightAhead {
        v_mps: robot.v_max_mps,
    };
    let run = |specs: &[EpisodeSpec], c: &mut StraightAhead| -> Vec<EpisodeResult> {
        specs
            .iter()
            .map(|s| run_episode(s, &rig, &robot, c, None))
            .collect()
    };
    let own = run(&specs, &mut straight);
    let shuffled = run(&shuffled_prompts(&specs), &mut straight);
    let cols = paired_columns(&own, &shuffled).expect("the same episodes, reworded");
    let names: Vec<&str> = cols.iter().map(|c| c.group.as_str()).collect();
    assert_eq!(names, PAIRED_GROUPS);
    let table = paper_columns(&own);
    for c in &cols {
        let row = table
            .iter()
            .find(|r| r.group == c.group)
            .expect("every paired column is a table column");
        let p = c.paired;
        assert_eq!(p.episodes, row.episodes, "{}", c.group);
        assert_eq!(
            (p.only_first, p.only_second, p.mcnemar_p),
            (0, 0, 1.0),
            "{}",
            c.group
        );
        assert_eq!(
            p.both,
            (row.success * row.episodes as f64).round() as usize,
            "{}",
            c.group
        );
    }
    assert!(
        cols[0].paired.both > 0,
        "straight ahead reaches some targets"
    );
    // Runs of other episodes do not pair.
    let other = run(
        &eval_episodes(1..2, StartDraw::Narrow, &rig, &robot),
        &mut straight,
    );
    assert!(paired_columns(&own, &other).is_err());
}

#[test]
fn the_benchmark_draws_its_episodes_with_the_96_pixel_camera() {
    // Visibility at the start is counted in pixels, so a draw with the camera a policy sees
    // would give a 128-pixel policy other episodes than a 96-pixel one; the benchmark draws
    // with the 96-pixel camera and runs the list with any other (`lelan eval` at another
    // camera size: crates/cli/tests/eval_camera.rs).
    let robot = RobotConfig::default();
    let specs = benchmark_episodes(0..1, StartDraw::Wide, &robot);
    assert_eq!(EPISODE_DRAW_PX, 96);
    assert_eq!(
        specs,
        eval_episodes(0..1, StartDraw::Wide, &eval_rig(96), &robot)
    );
    let at_128 = eval_episodes(0..1, StartDraw::Wide, &eval_rig(128), &robot);
    let differing = specs.iter().zip(&at_128).filter(|(a, b)| a != b).count();
    assert!(
        differing > 0 || specs.len() != at_128.len(),
        "the 128-pixel draw matches the 96-pixel one: the fixed draw no longer needed?"
    );
}

#[test]
fn multiple_object_episodes_reasked_by_the_noun_alone_keep_everything_else() {
    // `lelan eval --multiple-as-noun`: every multiple-object episode asks "go toward the
    // <noun>" of its target; every other field, and every other episode, stays.
    use lelan_eval::multiple_as_noun;
    use lelan_sim::prompt::PromptKind;
    let robot = RobotConfig::default();
    let specs = eval_episodes(0..1, StartDraw::Narrow, &eval_rig(32), &robot);
    let mut reasked = specs.clone();
    multiple_as_noun(&mut reasked);
    let mut multiple = 0;
    for (a, b) in specs.iter().zip(&reasked) {
        let mut same_text = b.clone();
        same_text.prompt.text = a.prompt.text.clone();
        assert_eq!(a, &same_text, "only the words change");
        if a.prompt.kind == PromptKind::Multiple {
            let world = a.world();
            let noun = world
                .object(a.prompt.target)
                .expect("target")
                .category
                .info()
                .noun;
            assert_eq!(b.prompt.text, format!("go toward the {noun}"));
            multiple += 1;
        } else {
            assert_eq!(a.prompt.text, b.prompt.text);
        }
    }
    assert!(multiple > 0, "no multiple-object episode in set 0");
}

#[test]
fn shuffled_prompts_move_every_prompt_half_the_list_on_and_keep_the_episodes() {
    let robot = RobotConfig::default();
    let rig = eval_rig(32);
    let specs = eval_episodes(0..1, StartDraw::Narrow, &rig, &robot);
    let n = specs.len();
    assert!(n >= 2, "{n} episodes");
    let shuffled = shuffled_prompts(&specs);
    assert_eq!(shuffled.len(), n);
    for (i, (s, t)) in specs.iter().zip(&shuffled).enumerate() {
        // The words a policy hears are another episode's: on these 45 episodes no two
        // episodes n/2 apart share their text, so every episode hears something else.
        assert_ne!(t.prompt.text, s.prompt.text, "episode {i} keeps its words");
        let source = &specs[(i + n / 2) % n];
        assert_eq!(t.prompt.text, source.prompt.text, "episode {i}");
        assert_ne!(
            (
                source.scene_seed,
                source.scene,
                source.kind,
                source.prompt.target
            ),
            (s.scene_seed, s.scene, s.kind, s.prompt.target),
            "episode {i} takes its words from another episode"
        );
        assert_eq!(
            (
                t.prompt.target,
                t.prompt.kind,
                t.kind,
                t.start,
                t.scene_seed,
                t.scene
            ),
            (
                s.prompt.target,
                s.prompt.kind,
                s.kind,
                s.start,
                s.scene_seed,
                s.scene
            ),
            "episode {i} keeps its target, start and world"
        );
    }
    let words = |v: &[EpisodeSpec]| {
        let mut w: Vec<String> = v.iter().map(|s| s.prompt.text.clone()).collect();
        w.sort();
        w
    };
    assert_eq!(words(&shuffled), words(&specs), "the same prompts, moved");
}

#[test]
fn a_policy_that_cannot_act_fails_the_run_naming_the_episode_and_the_error() {
    // An empty prompt cannot be encoded, so the network never acts. Scored as a robot that
    // stood still, the run would print a table; it must stop with the prompt error instead.
    let device = Device::flex();
    let config = LelanConfig::tiny();
    let text = PromptEncoder::new(
        ClipTokenizer::openai(),
        ClipTextConfig::tiny().init(&device),
        device.clone(),
    );
    let policy = Policy::from_parts(config.clone(), config.init(&device), text, &device)
        .expect("tiny parts fit together");
    let mut driver = PolicyDriver::new(policy);
    let robot = RobotConfig::default();
    let rig = eval_rig(driver.image_px());
    let mut specs = eval_episodes(0..1, StartDraw::Narrow, &rig, &robot);
    specs.truncate(3);
    specs[1].prompt.text = "  ".into();
    let mut runner = Runner::new(&rig, &robot);
    let err = runner
        .run("broken", &specs, &mut driver)
        .expect_err("the second episode's prompt cannot be encoded");
    match &err {
        EvalError::ControllerFailed {
            method, episode, ..
        } => assert_eq!((method.as_str(), *episode), ("broken", 1)),
        other => panic!("expected ControllerFailed, got {other}"),
    }
    let message = err.to_string();
    assert!(
        message.contains("empty after cleaning") && message.contains("\"  \""),
        "{message}"
    );
    // The same driver on the good episodes runs to the end: the error was not kept.
    specs.remove(1);
    let results = runner
        .run("ok", &specs, &mut driver)
        .expect("prompts that encode");
    assert_eq!(results.len(), 2);
    let endings: Vec<_> = results.iter().map(|r| r.ending).collect();
    let closest: Vec<_> = results.iter().map(|r| r.closest_to_target_m).collect();
    let scores = method_scores(&[("ok".into(), results)]).expect("one run pairs with nothing");
    let total = &scores[0].columns[0];
    assert_eq!(total.episodes, 2);
    // Per episode, how it ended and how near it came: the total column's endings counted.
    assert_eq!(
        (&scores[0].endings, &scores[0].closest_to_target_m),
        (&endings, &closest)
    );
    let json = serde_json::to_value(&scores[0]).expect("json");
    for (name, count) in json["columns"][0]["endings"].as_object().expect("endings") {
        let per_episode = json["endings"]
            .as_array()
            .expect("per episode")
            .iter()
            .filter(|e| e.as_str() == Some(name.as_str()))
            .count();
        assert_eq!(count.as_u64(), Some(per_episode as u64), "{name}");
    }
}

#[test]
fn the_teacher_takes_a_label_perfect_policy_around_obstacles_that_its_pose_drives_into() {
    // The label-perfect rows of `lelan eval` on the 11 obstacle episodes of held-out seed 0
    // (narrow start, 96×96): fed the labeled pose alone, the policy's executor drives the
    // arc to the target and meets the obstacle halfway in every one (measured 0 of 11, and
    // 0 of 44 over seeds 0–3); fed the labeling pipeline's teacher as well, it passes (5 of
    // 11; 21 of 44). The floors leave one episode for other CPUs' rounding.
    use lelan_eval::{LabelOracle, LabelSource};
    use lelan_sim::episode::{Ending, EpisodeKind};
    let robot = RobotConfig::default();
    let rig = eval_rig(96);
    let specs: Vec<EpisodeSpec> = eval_episodes(0..1, StartDraw::Narrow, &rig, &robot)
        .into_iter()
        .filter(|s| s.kind == EpisodeKind::Obstacle)
        .collect();
    assert_eq!(specs.len(), 11);
    let run = |source| {
        let mut c = LabelOracle::new(source);
        specs
            .iter()
            .map(|s| run_episode(s, &rig, &robot, &mut c, None))
            .collect::<Vec<_>>()
    };
    let pose = run(LabelSource::LabeledPose);
    let hit = pose
        .iter()
        .filter(|r| r.ending == Ending::HitObstacle)
        .count();
    assert!(hit >= 10, "labeled pose: {hit}/11 into the obstacle");
    let teacher = run(LabelSource::Teacher);
    let passed = teacher.iter().filter(|r| r.success).count();
    assert!(passed >= 4, "labeled pose and teacher: {passed}/11 arrived");
}

#[test]
fn policy_walks_with_relational_prompts_ask_for_a_target_among_its_kind() {
    // `lelan sim drive --prompts multiple`: the episodes of a training world ask for their
    // target by a relation, and each target shares its category with another object of the
    // world (the look-alikes whose mix-ups the frames are for).
    use lelan_eval::policy_walks;
    use lelan_sim::episode::EpisodeKind;
    use lelan_sim::prompt::PromptKind;
    let robot = RobotConfig::default();
    let rig = eval_rig(32);
    let mut straight = StraightAhead {
        v_mps: robot.v_max_mps,
    };
    let kinds = [EpisodeKind::Obstacle, EpisodeKind::LastMile];
    let mut asked = 0;
    for seed in 5..9 {
        let walks = policy_walks(
            &mut straight,
            seed,
            &kinds,
            PromptKind::Multiple,
            &rig,
            &robot,
            3,
        )
        .expect("walks");
        for w in &walks {
            assert_eq!(w.spec.prompt.kind, PromptKind::Multiple);
            let world = w.spec.world();
            let target = world.object(w.spec.prompt.target).expect("target");
            let peers = world
                .objects
                .iter()
                .filter(|o| o.instance != target.instance && o.category == target.category)
                .count();
            assert!(peers >= 1, "{:?}: {:?}", w.spec.kind, w.spec.prompt.text);
            asked += 1;
        }
    }
    assert!(asked >= 4, "{asked} relational episodes in four worlds");
    assert_eq!(PromptKind::parse("multiple"), Some(PromptKind::Multiple));
    assert_eq!(
        PromptKind::parse("multiple objects"),
        Some(PromptKind::Multiple)
    );
    assert_eq!(PromptKind::parse("relational"), None);
}

#[test]
fn policy_walks_film_every_nth_tick_where_the_robot_stood() {
    // Driving blind through the obstacle and last-mile episodes of a training world: each
    // walk holds the frames of ticks 0, 3, 6, … of its episode, taken at the poses the
    // episode's trajectory records for those ticks, in the episode's own world.
    use lelan_eval::policy_walks;
    use lelan_sim::episode::EpisodeKind;
    use lelan_sim::render::Renderer;
    use lelan_sim::world::Split;
    let robot = RobotConfig::default();
    let rig = eval_rig(32);
    let mut straight = StraightAhead {
        v_mps: robot.v_max_mps,
    };
    let kinds = [EpisodeKind::Obstacle, EpisodeKind::LastMile];
    let walks = policy_walks(
        &mut straight,
        5,
        &kinds,
        lelan_sim::prompt::PromptKind::Simple,
        &rig,
        &robot,
        3,
    )
    .expect("walks");
    assert_eq!(walks.len(), 2);
    for w in &walks {
        assert_eq!(w.spec.split, Split::Train);
        let ticks = w.result.commands.len();
        assert_eq!(w.frames.len(), ticks.div_ceil(3), "{:?}", w.spec.kind);
        let world = w.spec.world();
        let mut renderer = Renderer::new(rig);
        for (k, f) in w.frames.iter().enumerate() {
            assert_eq!(f.pose, w.result.trajectory[3 * k]);
            assert!((f.time_s - 0.3 * k as f32).abs() < 1e-4);
            if w.spec.motion.is_none() {
                assert_eq!(f.frame, renderer.render(&world, &f.pose));
            }
        }
    }
}
