//! `lelan eval` (the closed-loop benchmark for a policy file and the baselines, in the paper's
//! table layout) and `lelan demo` (the default policy driving to a few prompts, with pictures):
//! arguments and printing over `lelan_eval`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use lelan_eval::{
    Baseline, FrontEnds, GOAL_WINDOW_S, GoalPlanner, PolicyDriver, Progress, Runner,
    benchmark_episodes, describe_ending, episode_pictures, eval_rig, front_ends, method_scores,
    multiple_as_noun, multiple_as_simple, paper_markdown, shuffled_prompts,
};
use lelan_infer::PrepareOptions;
use lelan_sim::episode::{EpisodeKind, EpisodeResult, StartDraw, run_episode};
use lelan_sim::prompt::PromptKind;
use lelan_sim::robot::RobotConfig;
use lelan_sim::world::SceneKind;

/// Loads a policy file for `lelan eval` / `lelan demo` on a backend by name.
pub fn load_driver(
    weights: &Path,
    clip: Option<&Path>,
    backend: &str,
    options: PrepareOptions,
) -> anyhow::Result<PolicyDriver> {
    Ok(PolicyDriver::new(crate::backend::load_policy(
        weights, clip, backend, options,
    )?))
}

/// Prints a run's progress on stderr.
fn progress(p: &Progress) {
    eprintln!(
        "  {}: {}/{} episodes, {} successes, {:.0} s",
        p.method, p.done, p.episodes, p.successes, p.elapsed_s
    );
}

/// Arguments of `lelan eval`.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Policy files to evaluate (native bundles; official checkpoints with --clip).
    #[arg(long, value_delimiter = ',')]
    pub weights: Vec<PathBuf>,
    /// Text encoder weights for files without one: CLIP for official checkpoints, MiniLM's
    /// model.safetensors for a policy trained on MiniLM features.
    #[arg(long)]
    pub clip: Option<PathBuf>,
    /// Baselines to run as well: oracle, keyword (the classical planner with either
    /// detector), straight (blind: constant full speed ahead, the floor that needs no
    /// perception), label-truth and label-pose (the policy's executor fed with a
    /// label-perfect prediction of the true or the labeled target pose: the ceiling of a
    /// policy that learns its labels), label-teacher (… of the labeled pose and the labeling
    /// pipeline's teacher; slow); comma-separated, "none" for none.
    #[arg(
        long,
        default_value = "oracle,keyword,straight,label-truth,label-pose",
        value_delimiter = ','
    )]
    pub baselines: Vec<String>,
    /// How far from facing their target episodes start, comma-separated, each its own table:
    /// wide (bearing within ±0.6 rad: the target anywhere in the central part of the 90°
    /// view) or narrow (±0.25 rad, the benchmark before 2026-12-21, where driving blind
    /// straight ahead wins most episodes without an obstacle).
    #[arg(long, default_value = "wide", value_delimiter = ',', value_parser = parse_start)]
    pub start: Vec<StartDraw>,
    /// Held-out world seeds per scene kind.
    #[arg(long, default_value_t = 4)]
    pub seeds: u64,
    /// First world seed: `--first-seed 100 --seeds 4` runs seeds 100–103, a second episode
    /// set drawn the same way (179 episodes against the 183 of seeds 0–3), for checking on
    /// fresh episodes a choice made on the first.
    #[arg(long, default_value_t = 0)]
    pub first_seed: u64,
    /// Camera image side, pixels (default: the first policy's input size, else 96); a policy
    /// of another input side sees the image resized. The episodes are the same at every side
    /// (drawn with the 96-pixel camera: `lelan_eval::EPISODE_DRAW_PX`).
    #[arg(long)]
    pub size: Option<usize>,
    /// Output folder (eval.md, eval.json, pictures).
    #[arg(long, default_value = "eval")]
    pub out: PathBuf,
    /// Episode pictures per method.
    #[arg(long, default_value_t = 4)]
    pub pictures: usize,
    /// Backend for the policies.
    #[arg(long, default_value = "flex")]
    pub backend: String,
    /// On a CPU backend, run the FiLM residual convolutions by Winograd F(2×2, 3×3) (faster,
    /// rounding differently; docs/speed.md).
    #[arg(long)]
    pub winograd: bool,
    /// Also run every policy with each episode's prompt swapped for another episode's (same
    /// targets and success rule; [`shuffled_prompts`]): a policy that listens loses successes,
    /// one that steers by the image alone scores the same.
    #[arg(long)]
    pub shuffled_prompts: bool,
    /// Also run every policy behind a look-around front end (`lelan_eval::LookAround`): turn on
    /// the spot until the keyword detector sees the category the prompt names, then drive
    /// with the policy — a stand-in for the paper's topological graph on long-distance
    /// episodes, which start with the target out of view.
    #[arg(long)]
    pub look_around: bool,
    /// Also run every policy behind the runtime's collision guard
    /// (`lelan_infer::SafetyGuard`, default settings) fed with the camera's depth: it
    /// replaces a command that would bring the body within 3 cm of a seen point in the
    /// next 0.12 m by the nearest one that does not. With --look-around, a row with both.
    #[arg(long)]
    pub guard: bool,
    /// Asks for the target of every multiple-object episode by its colour and noun in a plain
    /// template ("go to the red chair", `lelan_sim::prompt::colour_prompt`) where no peer
    /// shares its colour, instead of by a relation: how much of that column is the relation.
    /// The episodes are otherwise the same.
    #[arg(long)]
    pub multiple_as_simple: bool,
    /// Asks for the target of every multiple-object episode by its noun alone in a plain
    /// template ("go to the chair", `lelan_sim::prompt::noun_prompt`): what the relation adds
    /// over naming the kind. The episodes are otherwise the same.
    #[arg(long, conflicts_with = "multiple_as_simple")]
    pub multiple_as_noun: bool,
    /// A history policy's history frame is the one of this many control ticks (0.1 s) before
    /// (default `lelan_infer::HISTORY_TICKS`, the official node's 1 s).
    #[arg(long, default_value_t = lelan_infer::HISTORY_TICKS)]
    pub history_ticks: usize,
    /// Also run every policy as the goal source of the classical planner
    /// (`lelan_eval::GoalPlanner`): each tick the median of the policy's predicted end points
    /// of the last --goal-window-s becomes the state-lattice planner's goal, planned around
    /// what the depth camera sees (the baseline's planner without its detector, turning on
    /// the spot when every primitive is blocked). With --look-around, a row with both; with
    /// --shuffled-prompts, its language control; with the straight baseline, the planner
    /// with a blind goal 0.8 m straight ahead (its floor).
    #[arg(long)]
    pub planner: bool,
    /// With --planner: the planner's goal is the median of the policy's end points of the
    /// last this many seconds (0: the newest alone; `lelan_eval::GOAL_WINDOW_S`).
    /// The blind floor's goal is noise-free and always uses its newest.
    #[arg(long, default_value_t = GOAL_WINDOW_S)]
    pub goal_window_s: f32,
}

/// Parses a `--start` value.
pub fn parse_start(name: &str) -> Result<StartDraw, String> {
    StartDraw::parse(name).ok_or_else(|| format!("unknown start draw {name:?}; wide or narrow"))
}

/// Runs `lelan eval`.
pub fn eval(a: EvalArgs) -> anyhow::Result<()> {
    let front = FrontEnds {
        look_around: a.look_around,
        guard: a.guard,
        planner: a.planner,
        goal_window_s: a.goal_window_s,
    };
    front.check().map_err(|_| {
        anyhow::anyhow!(
            "--goal-window-s {}: the window must be a finite number of seconds, 0 or more",
            a.goal_window_s
        )
    })?;
    let baselines = a
        .baselines
        .iter()
        .filter(|b| b.as_str() != "none")
        .map(|b| Baseline::from_name(b))
        .collect::<Result<Vec<_>, _>>()?;
    let robot = RobotConfig::default();
    let mut drivers = Vec::new();
    for w in &a.weights {
        let options = PrepareOptions {
            winograd: a.winograd,
        };
        let mut driver = load_driver(w, a.clip.as_deref(), &a.backend, options)?;
        driver.set_history_ticks(a.history_ticks);
        drivers.push((w.display().to_string(), driver));
    }
    let size = a
        .size
        .or_else(|| drivers.first().map(|d| d.1.image_px()))
        .unwrap_or(96);
    let rig = eval_rig(size);
    let seeds = a.first_seed..a.first_seed + a.seeds;
    let seed_names = if a.seeds == 1 {
        format!("seed {}", seeds.start)
    } else {
        format!("seeds {}–{}", seeds.start, seeds.end.saturating_sub(1))
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut md = String::new();
    let mut json = Vec::new();
    for &draw in &a.start {
        let t = Instant::now();
        let mut specs = benchmark_episodes(seeds.clone(), draw, &robot);
        if a.multiple_as_simple {
            multiple_as_simple(&mut specs);
        }
        if a.multiple_as_noun {
            multiple_as_noun(&mut specs);
        }
        anyhow::ensure!(
            !specs.is_empty(),
            "no episodes to run: --seeds {} gives no world seeds",
            a.seeds
        );
        let heading = format!(
            "{} start: {} held-out episodes ({seed_names} × 4 scene kinds, {size}×{size} camera)",
            draw.name(),
            specs.len()
        );
        println!("{heading}, drawn in {:.1} s", t.elapsed().as_secs_f64());
        let pictures = a.out.join(draw.name());
        std::fs::create_dir_all(&pictures)
            .with_context(|| format!("creating {}", pictures.display()))?;
        let mut runner = Runner::new(&rig, &robot)
            .with_pictures(&pictures, a.pictures)
            .with_progress(progress);
        let runs = run_methods(&mut runner, &a, &front, &baselines, &mut drivers, &specs)?;
        let methods = method_scores(&runs)?;
        md += &format!("## {heading}\n\n{}\n", paper_markdown(&methods));
        let episodes: Vec<_> = specs
            .iter()
            .map(|s| {
                serde_json::json!({
                    "seed": s.scene_seed,
                    "scene": s.scene.name(),
                    "kind": s.kind.name(),
                    "prompt_kind": s.prompt.kind.name(),
                    "prompt": s.prompt.text,
                })
            })
            .collect();
        json.push(serde_json::json!({
            "start": draw.name(),
            "episodes": episodes,
            "methods": methods,
        }));
    }
    std::fs::write(a.out.join("eval.md"), &md).context("writing eval.md")?;
    std::fs::write(
        a.out.join("eval.json"),
        serde_json::to_string_pretty(&json)?,
    )
    .context("writing eval.json")?;
    println!("{md}");
    println!(
        "wrote eval.md, eval.json and pictures (one folder per start draw) to {}",
        a.out.display()
    );
    Ok(())
}

/// Every method of `lelan eval` on one episode list, in table order; the first is the
/// reference of the paired table.
fn run_methods(
    runner: &mut Runner<'_>,
    a: &EvalArgs,
    front: &FrontEnds,
    baselines: &[Baseline],
    drivers: &mut [(String, PolicyDriver)],
    specs: &[lelan_sim::episode::EpisodeSpec],
) -> anyhow::Result<Vec<(String, Vec<EpisodeResult>)>> {
    let mut runs: Vec<(String, Vec<EpisodeResult>)> = Vec::new();
    let shuffled = a.shuffled_prompts.then(|| shuffled_prompts(specs));
    for (name, driver) in drivers.iter_mut() {
        let results = runner.run(name, specs, driver)?;
        runs.push((name.clone(), results));
        if let Some(shuffled) = &shuffled {
            let control = format!("{name}, prompts shuffled across episodes");
            let results = runner.run_with(&control, shuffled, driver, false)?;
            runs.push((control, results));
        }
        let shuffled = shuffled.as_deref();
        runs.extend(front_ends(runner, front, name, driver, specs, shuffled)?);
    }
    for &b in baselines {
        runs.extend(b.run(runner, specs, a.planner)?);
    }
    Ok(runs)
}

/// Arguments of `lelan demo`.
#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    /// Policy file (default: the shipped weights/tiny.safetensors).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Where the pictures go.
    #[arg(long, default_value = "demo")]
    pub out: PathBuf,
    /// Backend.
    #[arg(long, default_value = "flex")]
    pub backend: String,
}

/// The shipped default policy.
pub fn default_weights() -> PathBuf {
    let local = PathBuf::from("weights/tiny.safetensors");
    if local.exists() {
        return local;
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../weights/tiny.safetensors")
}

/// Runs `lelan demo`: held-out worlds, one simple prompt, one noisy prompt and one with two
/// similar objects; prints whether the robot arrived and when; writes the first frame with the
/// predicted path and the top-down path of each.
pub fn demo(a: DemoArgs) -> anyhow::Result<()> {
    let weights = a.weights.clone().unwrap_or_else(default_weights);
    let mut driver = load_driver(&weights, None, &a.backend, PrepareOptions::default())?;
    let robot = RobotConfig::default();
    let rig = eval_rig(driver.image_px());
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    println!(
        "policy {} in held-out worlds ({1}×{1} pinhole 90° camera at 0.5 m)",
        weights.display(),
        driver.image_px()
    );
    let mut rng = lelan_data::batch::SampleRng(0xde30);
    let mut totals = [0usize; 2];
    for (k, (kind, scene)) in [
        (PromptKind::Simple, SceneKind::Home),
        (PromptKind::Noisy, SceneKind::Office),
        (PromptKind::Multiple, SceneKind::EntranceHall),
    ]
    .into_iter()
    .enumerate()
    {
        let spec = (0..20u64)
            .find_map(|seed| {
                lelan_sim::episode::sample_episode(
                    1000 + seed,
                    lelan_sim::world::Split::Eval,
                    scene,
                    EpisodeKind::LastMile,
                    kind,
                    StartDraw::Narrow,
                    &rig,
                    &robot,
                    &mut rng,
                )
            })
            .with_context(|| format!("no {} episode found", kind.name()))?;
        let name = format!("{}_{}", k + 1, kind.name().replace(' ', "_"));
        println!(
            "  {:<16} {:<13} \"{}\"",
            kind.name(),
            scene.name(),
            spec.prompt.text
        );
        for planned in [false, true] {
            let mut first = None;
            let r = if planned {
                let mut c = GoalPlanner::new(&mut driver, robot.radius_m);
                run_episode(&spec, &rig, &robot, &mut c, Some(&mut first))
            } else {
                run_episode(&spec, &rig, &robot, &mut driver, Some(&mut first))
            };
            if let Some(e) = lelan_sim::episode::Controller::take_error(&mut driver) {
                anyhow::bail!("the policy failed on \"{}\": {e}", spec.prompt.text);
            }
            let (label, file) = if planned {
                ("→ planner", format!("{name}_planner"))
            } else {
                ("the policy", name.clone())
            };
            episode_pictures(&r, first.as_ref(), &rig, &robot, &a.out, &file)?;
            totals[planned as usize] += r.success as usize;
            println!(
                "    {label:<10} {} (path {:.1} m, shortest {:.1} m)",
                describe_ending(&spec, &r),
                r.path_length_m,
                r.shortest_path_m
            );
        }
    }
    println!(
        "the policy alone arrived {}/3, → planner {}/3; pictures (first frame with the \
         predicted path, top-down path; *_planner_*: → planner) in {}",
        totals[0],
        totals[1],
        a.out.display()
    );
    Ok(())
}
