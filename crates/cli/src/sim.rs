//! `lelan sim`: look at worlds, film walks, run the classical baselines through the
//! closed-loop benchmark, and time the renderer.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use image::{Luma, Rgb, RgbImage};
use lelan_data::batch::SampleRng;
use lelan_sim::draw::{TopDown, palette};
use lelan_sim::episode::{EpisodeKind, StartDraw};
use lelan_sim::geometry::Pose2;
use lelan_sim::prompt::PromptKind;
use lelan_sim::render::{CameraRig, Renderer};
use lelan_sim::robot::RobotConfig;
use lelan_sim::scores;
use lelan_sim::walk::{self, Carrier};
use lelan_sim::world::{SceneKind, Split, World};

/// `lelan sim` subcommands.
#[derive(clap::Subcommand, Debug)]
pub enum SimCommand {
    /// Render one world: the egocentric frame, depth, instance mask and a top-down map (PNG).
    View(ViewArgs),
    /// Film an action-free walk for labeling (frames + intrinsics; ground truth apart).
    Walk(WalkArgs),
    /// Drive a policy through episodes in training worlds and film the frames it visits as
    /// walks (on-policy data: label them with `lelan label --walk` like any other walk).
    Drive(DriveArgs),
    /// Run the classical baselines through the closed-loop benchmark on held-out worlds.
    Eval(EvalArgs),
    /// Renderer frames per second at 224×224 and 96×96, one thread and both cores.
    Bench(BenchArgs),
    /// Held-out episodes as a ROS 2 robot: camera, odometry and clock out, `cmd_vel` in, in
    /// lock-step with a node run with `--use-sim-time` (`lelan ros2`).
    Ros2Robot(crate::ros2_robot::Ros2RobotArgs),
}

fn parse_scene(s: &str) -> anyhow::Result<SceneKind> {
    SceneKind::parse(s).with_context(|| {
        format!(
            "unknown scene kind {s:?}; one of {}",
            SceneKind::ALL.map(|k| k.name()).join(", ")
        )
    })
}

fn parse_split(s: &str) -> anyhow::Result<Split> {
    match s {
        "train" => Ok(Split::Train),
        "eval" => Ok(Split::Eval),
        _ => bail!("unknown split {s:?}; train or eval"),
    }
}

/// A named camera: `robot` (pinhole 90°, 0.5 m), `human` (pinhole 70°, 1.6 m, 15° down),
/// `fisheye` (equidistant 200°, 0.5 m).
fn named_rig(name: &str, size: usize) -> anyhow::Result<CameraRig> {
    Ok(match name {
        "robot" => CameraRig::pinhole(size, size, 90.0, 0.5, 0.0),
        "human" => CameraRig::pinhole(size, size, 70.0, 1.6, 15.0),
        "fisheye" => CameraRig::fisheye(size, size, 200.0, 0.5, 0.0),
        _ => bail!("unknown camera {name:?}; robot, human or fisheye"),
    })
}

/// Arguments of `lelan sim view`.
#[derive(clap::Args, Debug)]
pub struct ViewArgs {
    /// World seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Scene kind: office, entrance_hall, home, outside.
    #[arg(long, default_value = "office")]
    pub scene: String,
    /// train or eval worlds.
    #[arg(long, default_value = "eval")]
    pub split: String,
    /// Camera: robot, human or fisheye.
    #[arg(long, default_value = "robot")]
    pub camera: String,
    /// Image side, pixels.
    #[arg(long, default_value_t = 224)]
    pub size: usize,
    /// Output folder.
    #[arg(long, default_value = "sim_view")]
    pub out: PathBuf,
}

/// Arguments of `lelan sim walk`.
#[derive(clap::Args, Debug)]
pub struct WalkArgs {
    /// World seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Scene kind.
    #[arg(long, default_value = "office")]
    pub scene: String,
    /// train or eval worlds (labels for training come from train worlds).
    #[arg(long, default_value = "train")]
    pub split: String,
    /// Who carries the camera: robot or human (camera drawn at random for the carrier).
    #[arg(long, default_value = "robot")]
    pub carrier: String,
    /// Lens of a robot carrier: pinhole or fisheye (default: drawn, 30 % fisheye).
    #[arg(long)]
    pub lens: Option<String>,
    /// Frames to film.
    #[arg(long, default_value_t = 100)]
    pub frames: usize,
    /// Seconds between frames.
    #[arg(long, default_value_t = 0.5)]
    pub interval_s: f32,
    /// Image side, pixels.
    #[arg(long, default_value_t = 224)]
    pub size: usize,
    /// Floor obstacles (boxes, cones, suitcases, trash cans) put in front of random objects
    /// before filming, so that the labels' teachers have things to plan around.
    #[arg(long, default_value_t = 0)]
    pub clutter: usize,
    /// Film approaches instead of a random walk: start behind one of the clutter obstacles
    /// and walk at the object it stands in front of, again and again (needs --clutter).
    #[arg(long)]
    pub approach: bool,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
}

/// Arguments of `lelan sim eval`.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Baselines to run: oracle, keyword (comma-separated).
    #[arg(long, default_value = "oracle,keyword", value_delimiter = ',')]
    pub baseline: Vec<String>,
    /// Number of held-out world seeds per scene kind (seeds 0..N of the eval split).
    #[arg(long, default_value_t = 4)]
    pub seeds: u64,
    /// First world seed: `--first-seed 100 --seeds 4` runs seeds 100–103, a second episode
    /// set drawn the same way.
    #[arg(long, default_value_t = 0)]
    pub first_seed: u64,
    /// Image side of the robot camera (pinhole 90°, 0.5 m), pixels.
    #[arg(long, default_value_t = 96)]
    pub size: usize,
    /// Episode-maps to write per baseline.
    #[arg(long, default_value_t = 6)]
    pub pictures: usize,
    /// Output folder (scores.json, scores.md, pictures).
    #[arg(long, default_value = "sim_eval")]
    pub out: PathBuf,
    /// How far from facing the target episodes start: wide (bearing within ±0.6 rad) or
    /// narrow (±0.25 rad, the benchmark before 2026-12-21).
    #[arg(long, default_value = "wide", value_parser = crate::eval::parse_start)]
    pub start: StartDraw,
}

/// Arguments of `lelan sim drive`.
#[derive(clap::Args, Debug)]
pub struct DriveArgs {
    /// The policy that drives (a native bundle).
    #[arg(long)]
    pub weights: PathBuf,
    /// First training-world seed.
    #[arg(long, default_value_t = 0)]
    pub first_seed: u64,
    /// Training worlds (seeds `first_seed..first_seed + seeds`; scene kind `seed % 4`).
    #[arg(long, default_value_t = 8)]
    pub seeds: u64,
    /// Episode kinds driven in each world, one episode each (wide start).
    #[arg(long, default_value = "obstacle,last_mile", value_delimiter = ',')]
    pub kinds: Vec<String>,
    /// Prompt kinds: each episode kind is driven once per prompt kind (simple, noisy,
    /// multiple). `multiple` asks for the target by a relation among objects of its kind,
    /// so the frames hold the policy's mistakes between look-alikes; worlds without two of
    /// a kind give no such episode.
    #[arg(long, default_value = "simple", value_delimiter = ',')]
    pub prompts: Vec<String>,
    /// Camera image side, pixels (pinhole 90° at 0.5 m, the evaluation camera; the policy
    /// sees it shrunk to its input size).
    #[arg(long, default_value_t = 224)]
    pub size: usize,
    /// A frame every this many control ticks.
    #[arg(long, default_value_t = 3)]
    pub every: usize,
    /// Output folder: one walk per episode, `p<seed>_<kind>`.
    #[arg(long)]
    pub out: PathBuf,
}

/// Arguments of `lelan sim bench`.
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// Frames per measurement.
    #[arg(long, default_value_t = 400)]
    pub frames: usize,
}

/// Runs a `lelan sim` subcommand.
pub fn run(command: SimCommand) -> anyhow::Result<()> {
    match command {
        SimCommand::View(a) => view(a),
        SimCommand::Walk(a) => walk_cmd(a),
        SimCommand::Drive(a) => drive(a),
        SimCommand::Eval(a) => eval(a),
        SimCommand::Bench(a) => bench(a),
        SimCommand::Ros2Robot(a) => crate::ros2_robot::run(a),
    }
}

fn save(img: &RgbImage, path: &Path) -> anyhow::Result<()> {
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

fn view(a: ViewArgs) -> anyhow::Result<()> {
    let world = World::generate(a.seed, parse_split(&a.split)?, parse_scene(&a.scene)?);
    let rig = named_rig(&a.camera, a.size)?;
    let pose = world.random_free_pose(&mut SampleRng(a.seed), 0.6);
    let frame = Renderer::new(rig).render(&world, &pose);
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    save(&frame.rgb_image(), &a.out.join("frame.png"))?;
    let (w, h) = (frame.width as u32, frame.height as u32);
    let depth = image::ImageBuffer::from_fn(w, h, |x, y| {
        let d = frame.depth_m[(y * w + x) as usize];
        Luma([if d.is_finite() {
            (255.0 * (1.0 - d / 12.0)).clamp(0.0, 255.0) as u8
        } else {
            0
        }])
    });
    depth
        .save(a.out.join("depth.png"))
        .with_context(|| format!("writing {}", a.out.join("depth.png").display()))?;
    let mask = RgbImage::from_fn(w, h, |x, y| {
        let id = frame.instance[(y * w + x) as usize];
        match world.object(id) {
            Some(o) => Rgb(o.colour.rgb().map(|c| (c * 255.0) as u8)),
            None => Rgb([0, 0, 0]),
        }
    });
    save(&mask, &a.out.join("mask.png"))?;
    let mut map = TopDown::new(&world, 40.0);
    map.pose(&pose, 0.18, palette::START);
    save(&map.image, &a.out.join("map.png"))?;
    let visible = lelan_sim::episode::detections(&world, &frame);
    println!(
        "{} world {} ({:?}): {} objects, {} visible from ({:.2}, {:.2}, {:.0}°); wrote frame.png, depth.png, mask.png, map.png to {}",
        world.kind.name(),
        a.seed,
        world.split,
        world.objects.len(),
        visible.len(),
        pose.x_m,
        pose.y_m,
        pose.yaw_rad.to_degrees(),
        a.out.display()
    );
    for d in visible {
        if let Some(o) = world.object(d.instance) {
            println!(
                "  #{:<3} {:<24} {} px",
                d.instance,
                lelan_sim::prompt::colour_noun(o, true),
                d.pixels
            );
        }
    }
    Ok(())
}

fn walk_cmd(a: WalkArgs) -> anyhow::Result<()> {
    let mut world = World::generate(a.seed, parse_split(&a.split)?, parse_scene(&a.scene)?);
    let mut clutter_rng = SampleRng(a.seed ^ 0x636c_7574);
    let clutter = lelan_sim::episode::add_clutter(&mut world, a.clutter, &mut clutter_rng);
    if clutter.len() < a.clutter {
        eprintln!(
            "warning: room for {} of {} clutter obstacles",
            clutter.len(),
            a.clutter
        );
    }
    if a.approach && clutter.is_empty() {
        bail!(
            "--approach films walks up to clutter obstacles: give --clutter N (N > 0) in a world with room for them"
        );
    }
    let carrier = Carrier::parse(&a.carrier)
        .with_context(|| format!("unknown carrier {:?}; robot or human", a.carrier))?;
    let mut rng = SampleRng(a.seed ^ 0x77616c6b);
    let fisheye = match a.lens.as_deref() {
        None => None,
        Some("pinhole") => Some(false),
        Some("fisheye") => Some(true),
        Some(other) => bail!("unknown --lens {other:?}; pinhole or fisheye"),
    };
    let rig = carrier.random_rig_with(&mut rng, a.size, a.size, fisheye);
    let t = Instant::now();
    let frames = if a.approach {
        walk::film_approaches(
            &world,
            &rig,
            carrier,
            &clutter,
            a.frames,
            a.interval_s,
            &mut rng,
        )
    } else {
        walk::film(&world, &rig, carrier, a.frames, a.interval_s, &mut rng)
    };
    if frames.is_empty() {
        bail!(
            "no free start behind any clutter obstacle in world {} ({})",
            a.seed,
            a.scene
        );
    }
    walk::write_walk(&a.out, &world, &rig, carrier, a.interval_s, &frames)?;
    println!(
        "filmed {} frames ({}, {:?} camera at {:.2} m) in {:.1} s; wrote {}",
        frames.len(),
        carrier.name(),
        walk::camera_spec(&rig).model,
        rig.height_m,
        t.elapsed().as_secs_f32(),
        a.out.display()
    );
    Ok(())
}

fn drive(a: DriveArgs) -> anyhow::Result<()> {
    let kinds = a
        .kinds
        .iter()
        .map(|k| {
            EpisodeKind::parse(k).with_context(|| {
                format!("unknown episode kind {k:?}; last_mile, dynamic, obstacle or long_distance")
            })
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let prompt_kinds = a
        .prompts
        .iter()
        .map(|k| {
            PromptKind::parse(k)
                .with_context(|| format!("unknown prompt kind {k:?}; simple, noisy or multiple"))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut driver = crate::eval::load_driver(
        &a.weights,
        None,
        "flex",
        lelan_infer::PrepareOptions::default(),
    )?;
    let robot = RobotConfig::default();
    let rig = lelan_eval::eval_rig(a.size);
    let interval_s = a.every.max(1) as f32 / robot.control_hz;
    let t = Instant::now();
    let (mut episodes, mut arrived, mut frames) = (0, 0, 0);
    for seed in a.first_seed..a.first_seed + a.seeds {
        for &prompt_kind in &prompt_kinds {
            let walks = lelan_eval::policy_walks(
                &mut driver,
                seed,
                &kinds,
                prompt_kind,
                &rig,
                &robot,
                a.every,
            )
            .map_err(|e| anyhow::anyhow!("the policy failed in training world {seed}: {e}"))?;
            for w in walks {
                // Simple prompts keep the names of the rounds before prompt kinds were a choice.
                let dir = match prompt_kind {
                    PromptKind::Simple => a.out.join(format!("p{seed}_{}", w.spec.kind.name())),
                    k => a
                        .out
                        .join(format!("p{seed}_{}_{}", w.spec.kind.name(), k.slug())),
                };
                walk::write_walk(
                    &dir,
                    &w.spec.world(),
                    &rig,
                    Carrier::Robot,
                    interval_s,
                    &w.frames,
                )?;
                episodes += 1;
                arrived += w.result.success as usize;
                frames += w.frames.len();
            }
        }
        if (seed - a.first_seed + 1).is_multiple_of(10) {
            eprintln!(
                "  {} worlds: {episodes} episodes, {arrived} arrived, {frames} frames, {:.0} s",
                seed - a.first_seed + 1,
                t.elapsed().as_secs_f64()
            );
        }
    }
    println!(
        "drove {episodes} episodes in {} training worlds ({arrived} arrived), filmed {frames} frames in {:.0} s; wrote {}",
        a.seeds,
        t.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(())
}

fn eval(a: EvalArgs) -> anyhow::Result<()> {
    let robot = RobotConfig::default();
    let rig = lelan_eval::eval_rig(a.size);
    let t = Instant::now();
    let seeds = a.first_seed..a.first_seed + a.seeds;
    let specs = lelan_eval::benchmark_episodes(seeds, a.start, &robot);
    println!(
        "{} held-out episodes from {} seeds (from {}) × 4 scene kinds, {} start ({:.1} s)",
        specs.len(),
        a.seeds,
        a.first_seed,
        a.start.name(),
        t.elapsed().as_secs_f32()
    );
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut markdown = String::new();
    let mut json = serde_json::Map::new();
    let mut runner = lelan_eval::Runner::new(&rig, &robot)
        .with_pictures(&a.out, a.pictures)
        .with_progress(|p| {
            eprintln!(
                "  {}: {}/{} episodes, {} successes, {:.0} s",
                p.method, p.done, p.episodes, p.successes, p.elapsed_s
            )
        });
    for name in &a.baseline {
        let baseline = lelan_eval::Baseline::from_name(name)?;
        let mut controller = baseline.controller(&robot);
        let results = runner.run(name, &specs, controller.as_mut())?;
        let rows = scores::table(&results);
        let title = format!("{name} baseline, {} held-out episodes", results.len());
        markdown += &scores::markdown(&title, &rows);
        markdown.push('\n');
        json.insert(name.clone(), serde_json::to_value(&rows)?);
    }
    std::fs::write(a.out.join("scores.md"), &markdown).with_context(|| "writing scores.md")?;
    std::fs::write(
        a.out.join("scores.json"),
        serde_json::to_string_pretty(&json)?,
    )
    .with_context(|| "writing scores.json")?;
    println!("{markdown}");
    println!(
        "wrote scores.md, scores.json and pictures to {}",
        a.out.display()
    );
    Ok(())
}

fn frames_per_second(rig: CameraRig, world: &World, frames: usize, threads: usize) -> f64 {
    let poses: Vec<Pose2> = {
        let mut rng = SampleRng(5);
        (0..frames)
            .map(|_| world.random_free_pose(&mut rng, 0.4))
            .collect()
    };
    let t = Instant::now();
    std::thread::scope(|s| {
        for chunk in poses.chunks(frames.div_ceil(threads)) {
            s.spawn(move || {
                let mut r = Renderer::new(rig);
                let mut sum = 0usize;
                for p in chunk {
                    sum += r.render(world, p).rgb[0] as usize;
                }
                sum
            });
        }
    });
    frames as f64 / t.elapsed().as_secs_f64()
}

fn bench(a: BenchArgs) -> anyhow::Result<()> {
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let worlds: Vec<World> = SceneKind::ALL
        .iter()
        .map(|&k| World::generate(1, Split::Eval, k))
        .collect();
    println!(
        "renderer frames per second over the four scene kinds ({} frames each; {cores} cores)",
        a.frames
    );
    println!(
        "{:<28} {:>10} {:>12} {:>7}",
        "camera",
        "1 thread",
        format!("{cores} threads"),
        "ratio"
    );
    for (name, rig) in [
        (
            "pinhole 90° 224×224",
            CameraRig::pinhole(224, 224, 90.0, 0.5, 0.0),
        ),
        (
            "pinhole 90° 96×96",
            CameraRig::pinhole(96, 96, 90.0, 0.5, 0.0),
        ),
        (
            "fisheye 200° 224×224",
            CameraRig::fisheye(224, 224, 200.0, 0.5, 0.0),
        ),
        (
            "fisheye 200° 96×96",
            CameraRig::fisheye(96, 96, 200.0, 0.5, 0.0),
        ),
    ] {
        let per_world = |threads| {
            let rates: Vec<f64> = worlds
                .iter()
                .map(|w| frames_per_second(rig, w, a.frames / 4, threads))
                .collect();
            rates.len() as f64 / rates.iter().map(|r| 1.0 / r).sum::<f64>()
        };
        let (one, all) = (per_world(1), per_world(cores));
        println!("{name:<28} {one:>10.0} {all:>12.0} {:>6.2}×", all / one);
    }
    Ok(())
}
