//! `lelan eval` (the closed-loop benchmark for a policy file and the baselines, in the paper's
//! table layout) and `lelan demo` (the default policy driving to a few prompts, with pictures).

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use image::RgbImage;
use lelan_data::camera::point_cloud;
use lelan_infer::{Controller as RateController, ControllerConfig, Policy, PrepareOptions};
use lelan_infer::{Odometry, SafetyConfig, SafetyGuard};
use lelan_sim::baseline::{ClassicalBaseline, Detector, StraightAhead, obstacle_points};
use lelan_sim::episode::{
    Controller, EpisodeKind, EpisodeResult, EpisodeSpec, Observation, run_episode,
};
use lelan_sim::geometry::V2;
use lelan_sim::goal_planner::{GOAL_WINDOW_S, GoalPlanner};
use lelan_sim::prompt::PromptKind;
use lelan_sim::render::CameraRig;
use lelan_sim::robot::{Command, RobotConfig};
use lelan_sim::scores::{Paired, PairingError, ScoreRow, endings_markdown, paired, score};
use lelan_sim::search::{LookAround, LookAroundConfig};
use lelan_sim::world::SceneKind;
use serde::Serialize;

/// A policy file driving the simulated robot: every tick it runs the network on the frame,
/// and the runtime's receding-horizon controller turns the prediction into a command (first
/// command, clamped keeping the radius; zero on arrival, stale or non-finite predictions).
pub struct PolicyDriver {
    policy: Policy,
    control: RateController,
    prompt: String,
    /// Frames of the last second, for history presets (10 Hz → the frame 10 ticks back).
    past: VecDeque<RgbImage>,
    path: Vec<V2>,
    /// The depth-camera collision guard, when it drives behind one.
    guard: Option<SafetyGuard>,
}

impl PolicyDriver {
    /// Loads `weights` (native bundle, or official with `clip`).
    pub fn load(weights: &Path, clip: Option<&Path>, backend: &str) -> anyhow::Result<Self> {
        Self::load_with(weights, clip, backend, PrepareOptions::default())
    }

    /// [`PolicyDriver::load`], prepared for a CPU backend with `options`.
    pub fn load_with(
        weights: &Path,
        clip: Option<&Path>,
        backend: &str,
        options: PrepareOptions,
    ) -> anyhow::Result<Self> {
        let policy = crate::backend::load_policy(weights, clip, backend, options)?;
        Ok(Self {
            policy,
            control: RateController::new(ControllerConfig::default()),
            prompt: String::new(),
            past: VecDeque::new(),
            path: Vec::new(),
            guard: None,
        })
    }

    /// Drives behind a [`SafetyGuard`] fed with the frame's depth (`None`: without one).
    pub fn set_guard(&mut self, guard: Option<SafetyGuard>) {
        self.guard = guard;
    }

    /// The network's input side, pixels.
    pub fn image_px(&self) -> usize {
        self.policy.config().image_size_px
    }
}

impl Controller for PolicyDriver {
    fn reset(&mut self, prompt: &str) {
        self.control.reset();
        self.prompt = prompt.to_string();
        self.past.clear();
        self.path.clear();
        if let Some(g) = &mut self.guard {
            g.reset();
        }
    }

    fn act(&mut self, o: &Observation) -> Command {
        let frame = o.frame.rgb_image();
        self.past.push_back(frame.clone());
        if self.past.len() > 11 {
            self.past.pop_front();
        }
        let history = self.past.front();
        let Ok(action) = self.policy.act_rgb(&frame, history, &self.prompt) else {
            self.path.clear();
            return Command::default();
        };
        // Camera frame (x right, z forward) → robot frame (forward, left).
        self.path = action
            .x_m
            .iter()
            .zip(&action.z_m)
            .map(|(&x, &z)| V2::new(z, -x))
            .collect();
        let c = self
            .control
            .tick(o.time_s as f64, Some(&action.prediction(o.time_s as f64)));
        let Some(guard) = &mut self.guard else {
            return Command {
                v_mps: c.v_mps as f32,
                w_radps: c.w_radps as f32,
            };
        };
        let odometry = Odometry {
            x_m: o.odometry.x_m as f64,
            y_m: o.odometry.y_m as f64,
            yaw_rad: o.odometry.yaw_rad as f64,
        };
        let camera = point_cloud(o.rig.model(), &o.frame.depth_m, o.frame.depth_kind);
        let seen: Vec<[f64; 2]> = obstacle_points(o, &camera, |_| false)
            .into_iter()
            .map(|w| {
                let p = o.odometry.to_local(w);
                [p.x as f64, p.y as f64]
            })
            .collect();
        guard.observe(o.time_s as f64, &odometry, &seen);
        let g = guard.guard(&odometry, c.v_mps, c.w_radps);
        Command {
            v_mps: g.v_mps as f32,
            w_radps: g.w_radps as f32,
        }
    }

    fn predicted_path(&self) -> Option<Vec<V2>> {
        (!self.path.is_empty()).then(|| self.path.clone())
    }
}

/// The evaluation camera: the robot's pinhole 90° at 0.5 m, at the policy's input size.
pub fn eval_rig(size: usize) -> CameraRig {
    CameraRig::pinhole(size, size, 90.0, 0.5, 0.0)
}

/// Arguments of `lelan eval`.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Policy files to evaluate (native bundles; official checkpoints with --clip).
    #[arg(long, value_delimiter = ',')]
    pub weights: Vec<PathBuf>,
    /// CLIP weights for official checkpoints.
    #[arg(long)]
    pub clip: Option<PathBuf>,
    /// Baselines to run as well: oracle, keyword (the classical planner with either
    /// detector), straight (blind: constant full speed ahead, the floor that needs no
    /// perception); comma-separated, "none" for none.
    #[arg(long, default_value = "oracle,keyword,straight", value_delimiter = ',')]
    pub baselines: Vec<String>,
    /// Held-out world seeds per scene kind.
    #[arg(long, default_value_t = 4)]
    pub seeds: u64,
    /// First world seed: `--first-seed 100 --seeds 4` runs seeds 100–103, a second episode
    /// set drawn the same way (179 episodes against the 183 of seeds 0–3), for checking on
    /// fresh episodes a choice made on the first.
    #[arg(long, default_value_t = 0)]
    pub first_seed: u64,
    /// Camera image side, pixels (default: the first policy's input size, else 96).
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
    /// rounding differently; README "Speed").
    #[arg(long)]
    pub winograd: bool,
    /// Also run every policy with each episode's prompt swapped for another episode's (same
    /// targets and success rule; [`shuffled_prompts`]): a policy that listens loses successes,
    /// one that steers by the image alone scores the same.
    #[arg(long)]
    pub shuffled_prompts: bool,
    /// Also run every policy behind a look-around front end (`lelan_sim::search`): turn on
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
    /// Also run every policy as the goal source of the classical planner
    /// (`lelan_sim::goal_planner`): each tick the median of the policy's predicted end points
    /// of the last --goal-window-s becomes the state-lattice planner's goal, planned around
    /// what the depth camera sees (the baseline's planner without its detector, turning on
    /// the spot when every primitive is blocked). With --look-around, a row with both; with
    /// --shuffled-prompts, its language control; with the straight baseline, the planner
    /// with a blind goal 0.8 m straight ahead (its floor).
    #[arg(long)]
    pub planner: bool,
    /// With --planner: the planner's goal is the median of the policy's end points of the
    /// last this many seconds (0: the newest alone; `lelan_sim::goal_planner::GOAL_WINDOW_S`).
    /// The blind floor's goal is noise-free and always uses its newest.
    #[arg(long, default_value_t = GOAL_WINDOW_S)]
    pub goal_window_s: f32,
}

/// The language control of `lelan eval --shuffled-prompts`: the same episodes, each with the
/// words of the episode half the list further on (a rotation by `n/2`, so for `n ≥ 2` no
/// episode keeps its own prompt), while target, start and success rule stay the episode's.
pub fn shuffled_prompts(specs: &[EpisodeSpec]) -> Vec<EpisodeSpec> {
    let n = specs.len();
    specs
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let mut s = s.clone();
            s.prompt.text = specs[(i + n / 2) % n].prompt.text.clone();
            s
        })
        .collect()
}

/// One method's results in the paper's layout.
#[derive(Debug, Clone, Serialize)]
pub struct MethodScores {
    /// Policy file or baseline name.
    pub method: String,
    /// Columns, each a score row (`group` names the column).
    pub columns: Vec<ScoreRow>,
    /// Paired against the first method on the same episodes, per column (empty for the
    /// first method itself).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub against_first: Vec<PairedColumn>,
    /// Success per episode, in episode order (the same for every method of a run): for
    /// pairing any two methods, not only against the first.
    pub successes: Vec<bool>,
}

/// A column of [`MethodScores::against_first`].
#[derive(Debug, Clone, Serialize)]
pub struct PairedColumn {
    /// The column.
    pub group: String,
    /// How the successes pair up (first = the reference, second = this method).
    #[serde(flatten)]
    pub paired: Paired,
}

/// A table column: its name and which episodes it holds.
type Column = (String, Box<dyn Fn(&EpisodeResult) -> bool>);

/// The paper's columns: Total; simple / noisy / multiple objects (static last-mile episodes);
/// dynamic; without obstacle (last-mile) / with obstacle; long distance; per scene kind.
fn columns() -> Vec<Column> {
    let kind = |k: EpisodeKind| -> Box<dyn Fn(&EpisodeResult) -> bool> {
        Box::new(move |r| r.spec.kind == k)
    };
    let mut cols: Vec<Column> = vec![("total".into(), Box::new(|_| true))];
    for pk in PromptKind::ALL {
        cols.push((
            pk.name().into(),
            Box::new(move |r| r.spec.kind == EpisodeKind::LastMile && r.spec.prompt.kind == pk),
        ));
    }
    cols.push(("dynamic".into(), kind(EpisodeKind::Dynamic)));
    cols.push(("without obstacle".into(), kind(EpisodeKind::LastMile)));
    cols.push(("with obstacle".into(), kind(EpisodeKind::Obstacle)));
    cols.push(("long distance".into(), kind(EpisodeKind::LongDistance)));
    for sk in SceneKind::ALL {
        cols.push((sk.name().into(), Box::new(move |r| r.spec.scene == sk)));
    }
    cols
}

fn pick<'a>(
    results: &'a [EpisodeResult],
    f: &dyn Fn(&EpisodeResult) -> bool,
) -> Vec<&'a EpisodeResult> {
    results.iter().filter(|r| f(r)).collect()
}

/// The paper's columns of `results` (see [`columns`]).
pub fn paper_columns(results: &[EpisodeResult]) -> Vec<ScoreRow> {
    columns()
        .iter()
        .map(|(name, f)| score(name, &pick(results, f)))
        .collect()
}

/// `results` paired against `reference`, run on the same episodes in the same order, for the
/// columns of the paired table: total, without and with obstacle, dynamic.
pub fn paired_columns(
    reference: &[EpisodeResult],
    results: &[EpisodeResult],
) -> Result<Vec<PairedColumn>, PairingError> {
    let columns = columns();
    PAIRED_GROUPS
        .iter()
        .filter_map(|g| columns.iter().find(|(name, _)| name == g))
        .map(|(name, f)| {
            Ok(PairedColumn {
                group: name.clone(),
                paired: paired(&pick(reference, f), &pick(results, f))?,
            })
        })
        .collect()
}

/// The columns of the paired table.
const PAIRED_GROUPS: [&str; 4] = ["total", "without obstacle", "with obstacle", "dynamic"];

/// The comparison table: one row per method, success with its 95 % interval and episode count
/// per column; then collision, wrong object and SPL for the totals; then how the episodes
/// ended, in total, without and with an obstacle.
pub fn paper_markdown(methods: &[MethodScores]) -> String {
    let Some(first) = methods.first() else {
        return String::new();
    };
    let mut s = String::from("| method |");
    for c in &first.columns {
        s += &format!(" {} |", c.group);
    }
    s += "\n|---|";
    s += &"---:|".repeat(first.columns.len());
    s.push('\n');
    for m in methods {
        s += &format!("| {} |", m.method);
        for c in &m.columns {
            s += &format!(
                " {:.2} ({:.2}–{:.2}, n={}) |",
                c.success, c.success_ci95[0], c.success_ci95[1], c.episodes
            );
        }
        s.push('\n');
    }
    s += "\n| method | collision | wrong object | SPL | time to goal (s) |\n|---|---:|---:|---:|---:|\n";
    for m in methods {
        let t = &m.columns[0];
        s += &format!(
            "| {} | {:.2} | {:.2} | {:.2} | {} |\n",
            m.method,
            t.collision,
            t.wrong_object,
            t.spl,
            t.time_to_goal_s.map_or("–".into(), |v| format!("{v:.1}"))
        );
    }
    if methods.iter().any(|m| !m.against_first.is_empty()) {
        s += &format!(
            "\nPaired against {}, episode by episode: successes gained (episodes only this \
             method succeeded in / only {} did; exact McNemar p, below 0.05 a difference at \
             the 5 % level):\n\n| method |",
            first.method, first.method
        );
        for g in PAIRED_GROUPS {
            s += &format!(" {g} |");
        }
        s += "\n|---|";
        s += &"---:|".repeat(PAIRED_GROUPS.len());
        s.push('\n');
        for m in methods.iter().filter(|m| !m.against_first.is_empty()) {
            s += &format!("| {} |", m.method);
            for c in &m.against_first {
                let p = &c.paired;
                s += &format!(
                    " {:+} ({}/{}, p={:.2}) |",
                    p.difference(),
                    p.only_second,
                    p.only_first,
                    p.mcnemar_p
                );
            }
            s.push('\n');
        }
    }
    for group in ["total", "without obstacle", "with obstacle"] {
        let rows: Vec<(&str, &ScoreRow)> = methods
            .iter()
            .filter_map(|m| {
                let c = m.columns.iter().find(|c| c.group == group)?;
                Some((m.method.as_str(), c))
            })
            .collect();
        s += &format!("\nHow the episodes ended, {group}:\n\n");
        s += &endings_markdown(&rows);
    }
    s
}

/// Runs `controller` on every spec, writing `pictures` episode pictures into `out`.
pub fn run_all(
    name: &str,
    specs: &[EpisodeSpec],
    rig: &CameraRig,
    robot: &RobotConfig,
    controller: &mut dyn Controller,
    out: &Path,
    pictures: usize,
) -> anyhow::Result<Vec<EpisodeResult>> {
    let t = Instant::now();
    let mut results: Vec<EpisodeResult> = Vec::with_capacity(specs.len());
    let tag: String = name
        .chars()
        .map(|c| if c.is_alphanumeric() { c } else { '_' })
        .collect();
    for (i, spec) in specs.iter().enumerate() {
        let mut first = None;
        let r = run_episode(spec, rig, robot, controller, Some(&mut first));
        if i < pictures {
            crate::sim::episode_pictures(
                &r,
                first.as_ref(),
                rig,
                robot,
                out,
                &format!("{tag}_{i:03}"),
            )?;
        }
        results.push(r);
        if (i + 1) % 25 == 0 || i + 1 == specs.len() {
            let ok = results.iter().filter(|r| r.success).count();
            eprintln!(
                "  {name}: {}/{} episodes, {ok} successes, {:.0} s",
                i + 1,
                specs.len(),
                t.elapsed().as_secs_f64()
            );
        }
    }
    Ok(results)
}

/// The rows `--guard`, `--look-around` and `--planner` add for one policy: the policy behind
/// the depth guard, behind the look-around, behind both; its end point driven by the
/// classical planner, alone and behind the look-around.
fn front_ends(
    a: &EvalArgs,
    name: &str,
    driver: &mut PolicyDriver,
    specs: &[EpisodeSpec],
    shuffled: Option<&[EpisodeSpec]>,
    rig: &CameraRig,
    robot: &RobotConfig,
) -> anyhow::Result<Vec<(String, Vec<EpisodeResult>)>> {
    let mut runs = Vec::new();
    let mut run =
        |method: String, on_shuffled: bool, c: &mut dyn Controller| -> anyhow::Result<()> {
            let (specs, pictures) = match shuffled {
                Some(s) if on_shuffled => (s, 0),
                _ => (specs, a.pictures),
            };
            let results = run_all(&method, specs, rig, robot, c, &a.out, pictures)?;
            runs.push((method, results));
            Ok(())
        };
    let search = LookAroundConfig::default();
    let window_s = a.goal_window_s;
    if a.look_around {
        run(
            format!("{name} + look-around"),
            false,
            &mut LookAround::new(&mut *driver, search),
        )?;
    }
    if a.guard {
        let config = SafetyConfig {
            radius_m: robot.radius_m as f64,
            v_max_mps: robot.v_max_mps as f64,
            w_max_radps: robot.w_max_radps as f64,
            ..SafetyConfig::default()
        };
        driver.set_guard(Some(SafetyGuard::new(config)?));
        run(format!("{name} + depth guard"), false, &mut *driver)?;
        if a.look_around {
            run(
                format!("{name} + look-around + depth guard"),
                false,
                &mut LookAround::new(&mut *driver, search),
            )?;
        }
        driver.set_guard(None);
    }
    if a.planner {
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
        if a.look_around {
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

/// Runs `lelan eval`.
pub fn eval(a: EvalArgs) -> anyhow::Result<()> {
    if !(a.goal_window_s >= 0.0 && a.goal_window_s.is_finite()) {
        bail!(
            "--goal-window-s {}: the window must be a finite number of seconds, 0 or more",
            a.goal_window_s
        );
    }
    let robot = RobotConfig::default();
    let mut drivers = Vec::new();
    for w in &a.weights {
        drivers.push((
            w.display().to_string(),
            PolicyDriver::load_with(
                w,
                a.clip.as_deref(),
                &a.backend,
                PrepareOptions {
                    winograd: a.winograd,
                },
            )?,
        ));
    }
    let size = a
        .size
        .or_else(|| drivers.first().map(|d| d.1.image_px()))
        .unwrap_or(96);
    let rig = eval_rig(size);
    let t = Instant::now();
    let seeds = a.first_seed..a.first_seed + a.seeds;
    let specs = crate::sim::eval_episodes(seeds.clone(), &rig, &robot);
    if specs.is_empty() {
        bail!(
            "no episodes to run: --seeds {} gives no world seeds",
            a.seeds
        );
    }
    let seed_names = if a.seeds == 1 {
        format!("seed {}", seeds.start)
    } else {
        format!("seeds {}–{}", seeds.start, seeds.end - 1)
    };
    println!(
        "{} held-out episodes ({seed_names} × 4 scene kinds, {size}×{size} camera) in {:.1} s",
        specs.len(),
        t.elapsed().as_secs_f64()
    );
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    // Every method's results, in table order; the first is the reference of the paired table.
    let mut runs: Vec<(String, Vec<EpisodeResult>)> = Vec::new();
    let shuffled = a.shuffled_prompts.then(|| shuffled_prompts(&specs));
    for (name, driver) in &mut drivers {
        let results = run_all(name, &specs, &rig, &robot, driver, &a.out, a.pictures)?;
        runs.push((name.clone(), results));
        if let Some(shuffled) = &shuffled {
            let control = format!("{name}, prompts shuffled across episodes");
            let results = run_all(&control, shuffled, &rig, &robot, driver, &a.out, 0)?;
            runs.push((control, results));
        }
        let shuffled = shuffled.as_deref();
        for (method, results) in front_ends(&a, name, driver, &specs, shuffled, &rig, &robot)? {
            runs.push((method, results));
        }
    }
    for b in a.baselines.iter().filter(|b| b.as_str() != "none") {
        let (mut baseline, method): (Box<dyn Controller>, String) = match b.as_str() {
            "oracle" => (
                Box::new(ClassicalBaseline::new(Detector::Oracle, robot.radius_m)),
                "classical, oracle detector".into(),
            ),
            "keyword" => (
                Box::new(ClassicalBaseline::new(Detector::Keyword, robot.radius_m)),
                "classical, keyword detector".into(),
            ),
            "straight" => (
                Box::new(StraightAhead {
                    v_mps: robot.v_max_mps,
                }),
                "blind, straight ahead".into(),
            ),
            other => bail!("unknown baseline {other:?}; oracle, keyword, straight or none"),
        };
        let results = run_all(
            &format!("{b} baseline"),
            &specs,
            &rig,
            &robot,
            baseline.as_mut(),
            &a.out,
            a.pictures,
        )?;
        runs.push((method, results));
        if a.planner && b == "straight" {
            // The planner's blind floor: its goal always 0.8 m straight ahead (the newest
            // alone: a window's median would lag it behind the robot, towards a stop).
            let method = "blind, straight ahead → planner".to_string();
            let mut c = GoalPlanner::with_window(
                StraightAhead {
                    v_mps: robot.v_max_mps,
                },
                robot.radius_m,
                0.0,
            );
            let results = run_all(&method, &specs, &rig, &robot, &mut c, &a.out, a.pictures)?;
            runs.push((method, results));
        }
    }
    let mut methods = Vec::with_capacity(runs.len());
    for (i, (method, results)) in runs.iter().enumerate() {
        methods.push(MethodScores {
            method: method.clone(),
            columns: paper_columns(results),
            against_first: if i == 0 {
                Vec::new()
            } else {
                paired_columns(&runs[0].1, results)?
            },
            successes: results.iter().map(|r| r.success).collect(),
        });
    }
    let md = paper_markdown(&methods);
    std::fs::write(a.out.join("eval.md"), &md).context("writing eval.md")?;
    std::fs::write(
        a.out.join("eval.json"),
        serde_json::to_string_pretty(&methods)?,
    )
    .context("writing eval.json")?;
    println!("{md}");
    println!(
        "wrote eval.md, eval.json and pictures to {}",
        a.out.display()
    );
    Ok(())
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
    let mut driver = PolicyDriver::load(&weights, None, &a.backend)?;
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
            let (label, file) = if planned {
                ("→ planner", format!("{name}_planner"))
            } else {
                ("the policy", name.clone())
            };
            crate::sim::episode_pictures(&r, first.as_ref(), &rig, &robot, &a.out, &file)?;
            totals[planned as usize] += r.success as usize;
            println!(
                "    {label:<10} {} (path {:.1} m, shortest {:.1} m)",
                outcome(&spec, &r),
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

/// One line on how an episode ended, naming what it touched.
fn outcome(spec: &EpisodeSpec, r: &EpisodeResult) -> String {
    match (&r.time_to_goal_s, &r.collision) {
        (Some(t), _) => format!("arrived in {t:.1} s"),
        (None, Some(c)) => {
            let what = match c {
                lelan_sim::robot::Contact::Structure => "a wall".to_string(),
                lelan_sim::robot::Contact::Object(id) => spec
                    .world()
                    .object(*id)
                    .map_or(format!("object {id}"), |o| {
                        format!("the {}", lelan_sim::prompt::colour_noun(o, false))
                    }),
            };
            format!("did not arrive: touched {what} after {:.1} s", r.duration_s)
        }
        (None, None) if r.wrong_object => format!(
            "did not arrive: stopped at another object after {:.1} s",
            r.duration_s
        ),
        (None, None) => format!("did not arrive within {:.0} s", r.duration_s),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_blind_controller_pairs_with_its_shuffled_prompt_run_without_a_discordant_episode() {
        // Driving straight ahead ignores the words, so with every prompt moved half the list
        // on each episode ends exactly as before: no episode where only one run succeeded,
        // p = 1 in every column, and the successes agree with the score table's.
        let robot = RobotConfig::default();
        let rig = eval_rig(32);
        let specs = crate::sim::eval_episodes(0..1, &rig, &robot);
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
            &crate::sim::eval_episodes(1..2, &rig, &robot),
            &mut straight,
        );
        assert!(paired_columns(&own, &other).is_err());
    }

    #[test]
    fn shuffled_prompts_move_every_prompt_half_the_list_on_and_keep_the_episodes() {
        let robot = RobotConfig::default();
        let rig = eval_rig(32);
        let specs = crate::sim::eval_episodes(0..1, &rig, &robot);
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
}
