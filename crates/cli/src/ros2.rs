//! `lelan ros2`: the policy as a ROS 2 node (lelan-ros2 over RustDDS).

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;
use lelan_infer::ControllerConfig;
use lelan_ros2::dds::{Ros2, RunOptions, Topics, domain_id_from_env, run_node};
use lelan_ros2::node::{NodeConfig, NodeCore};

const TOPICS_HELP: &str = "\
Topics (names are the defaults; each has a flag):
  subscribes  /camera/image_raw   sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8)  best effort, volatile, keep last 1
              --compressed-image-topic  sensor_msgs/CompressedImage (jpeg, png)       best effort, volatile, keep last 1
              /lelan/prompt       std_msgs/String: a new prompt switches target; an empty one stops   reliable, keep last 10
              --scan-topic        sensor_msgs/LaserScan: with /odom, the collision guard             best effort, keep last 1
              --depth-topic       sensor_msgs/Image depth (16UC1 mm, 32FC1 m): with its camera info and /odom, the guard
              /camera/depth/camera_info  sensor_msgs/CameraInfo (only with --depth-topic)          best effort, keep last 1
              /odom               nav_msgs/Odometry (only with --scan-topic or --depth-topic)       best effort, keep last 1
              /clock              rosgraph_msgs/Clock (only with --use-sim-time)                    best effort, keep last 1
  publishes   /cmd_vel            geometry_msgs/Twist at --rate-hz (linear.x, angular.z; REP 103)   reliable, keep last 10
              /lelan/path         nav_msgs/Path: the predicted path in --frame-id (x forward, y left), per new image
              /lelan/status       std_msgs/String: moving | stopped: arrived / stale image / no prompt / no image /
                                  non-finite output / error: ...; `prompt: ...` when a prompt arrives   reliable, keep last 10
Parameter: prompt (string), also settable with `ros2 param set /lelan prompt \"...\"`.
Domain: ROS_DOMAIN_ID (0 when unset). SIGINT or SIGTERM: a zero Twist, then exit.";

/// Arguments of `lelan ros2`.
#[derive(clap::Args, Debug)]
#[command(after_long_help = TOPICS_HELP)]
pub struct Ros2Args {
    /// Policy file: native bundle, official `.pth`, or converted safetensors.
    #[arg(long, default_value = "weights/tiny.safetensors")]
    pub weights: PathBuf,
    /// Text encoder weights (CLIP, or MiniLM's model.safetensors), when the policy file has
    /// no text encoder.
    #[arg(long)]
    pub clip: Option<PathBuf>,
    /// Backend to run on.
    #[arg(long, default_value = "flex")]
    pub backend: String,
    /// The prompt to start with (the node's `prompt` parameter); none: stopped until one
    /// arrives on the prompt topic.
    #[arg(long)]
    pub prompt: Option<String>,
    /// Node name.
    #[arg(long, default_value = "lelan")]
    pub node_name: String,
    /// Camera topic (`sensor_msgs/Image`).
    #[arg(long, default_value = "/camera/image_raw")]
    pub image_topic: String,
    /// Compressed camera topic (`sensor_msgs/CompressedImage`), read as well.
    #[arg(long)]
    pub compressed_image_topic: Option<String>,
    /// Prompt topic (`std_msgs/String`).
    #[arg(long, default_value = "/lelan/prompt")]
    pub prompt_topic: String,
    /// Command topic (`geometry_msgs/Twist`).
    #[arg(long, default_value = "/cmd_vel")]
    pub cmd_vel_topic: String,
    /// Predicted path topic (`nav_msgs/Path`).
    #[arg(long, default_value = "/lelan/path")]
    pub path_topic: String,
    /// Status topic (`std_msgs/String`).
    #[arg(long, default_value = "/lelan/status")]
    pub status_topic: String,
    /// Laser scan topic (`sensor_msgs/LaserScan`): switches the collision guard on.
    #[arg(long)]
    pub scan_topic: Option<String>,
    /// Depth topic (`sensor_msgs/Image`, 16UC1 mm or 32FC1 m): switches the collision guard
    /// on, with its camera info.
    #[arg(long)]
    pub depth_topic: Option<String>,
    /// Camera info of the depth camera (`sensor_msgs/CameraInfo`).
    #[arg(long, default_value = "/camera/depth/camera_info")]
    pub depth_info_topic: String,
    /// Where the depth camera sits: `forward,left,height` metres (looking ahead, level).
    #[arg(long, default_value = "0,0,0.5", value_parser = parse_triple)]
    pub depth_mount_m: (f64, f64, f64),
    /// Odometry topic (`nav_msgs/Odometry`), for the guard.
    #[arg(long, default_value = "/odom")]
    pub odom_topic: String,
    /// The laser's position in the robot's frame, `x,y` metres (forward, left).
    #[arg(long, default_value = "0,0", value_parser = parse_pair)]
    pub laser_offset_m: (f64, f64),
    /// Clock topic, with `--use-sim-time`.
    #[arg(long, default_value = "/clock")]
    pub clock_topic: String,
    /// Take time from the clock topic: a tick falls due each period of simulated time and
    /// waits (up to 1 s) for the frame stamped then.
    #[arg(long)]
    pub use_sim_time: bool,
    /// Frame of the published path.
    #[arg(long, default_value = "base_link")]
    pub frame_id: String,
    /// Command rate, Hz (the official node's 10).
    #[arg(long, default_value_t = 10.0)]
    pub rate_hz: f64,
    /// Linear velocity limit, m/s.
    #[arg(long, default_value_t = 0.3)]
    pub v_max_mps: f64,
    /// Angular velocity limit, rad/s.
    #[arg(long, default_value_t = 0.5)]
    pub w_max_radps: f64,
    /// Oldest image still acted on, seconds.
    #[arg(long, default_value_t = 0.5)]
    pub max_image_age_s: f64,
    /// Stop after this many ticks (tests).
    #[arg(long)]
    pub max_ticks: Option<u64>,
}

fn parse_triple(s: &str) -> Result<(f64, f64, f64), String> {
    let (a, rest) = s
        .split_once(',')
        .ok_or_else(|| format!("`{s}`: expected forward,left,height"))?;
    let (b, c) = parse_pair(rest)?;
    let (a, _) = parse_pair(&format!("{a},0"))?;
    Ok((a, b, c))
}

fn parse_pair(s: &str) -> Result<(f64, f64), String> {
    let (a, b) = s
        .split_once(',')
        .ok_or_else(|| format!("`{s}`: expected x,y"))?;
    let parse = |t: &str| {
        t.trim()
            .parse::<f64>()
            .map_err(|e| format!("`{t}`: {e}"))
            .and_then(|v| {
                v.is_finite()
                    .then_some(v)
                    .ok_or_else(|| format!("`{t}` is not finite"))
            })
    };
    Ok((parse(a)?, parse(b)?))
}

/// A flag set on SIGINT or SIGTERM. The signals are blocked in this thread (and so in every
/// thread started after it) and taken by `sigwait` on a thread of their own: a handler that
/// ran on one of RustDDS's threads would interrupt its `epoll_wait` and end its event loop,
/// so the node's last zero Twist would never leave.
fn stop_on_signals() -> anyhow::Result<Arc<AtomicBool>> {
    use nix::sys::signal::{SigSet, Signal};
    let mut set = SigSet::empty();
    set.add(Signal::SIGINT);
    set.add(Signal::SIGTERM);
    set.thread_block().context("blocking SIGINT and SIGTERM")?;
    let stop = Arc::new(AtomicBool::new(false));
    let flag = Arc::clone(&stop);
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            if set.wait().is_ok() {
                flag.store(true, Ordering::Relaxed);
            }
        })
        .context("starting the signal thread")?;
    Ok(stop)
}

/// Runs the node until SIGINT/SIGTERM (or `--max-ticks`).
pub fn run(args: Ros2Args) -> anyhow::Result<()> {
    for (name, v) in [
        ("--rate-hz", args.rate_hz),
        ("--v-max-mps", args.v_max_mps),
        ("--w-max-radps", args.w_max_radps),
        ("--max-image-age-s", args.max_image_age_s),
    ] {
        anyhow::ensure!(v.is_finite() && v > 0.0, "{name} {v} must be positive");
    }
    // Before any thread starts (policy loading, DDS), so that every thread inherits it.
    let stop = stop_on_signals()?;
    let domain = domain_id_from_env()?;
    let policy = crate::backend::load_policy(
        &args.weights,
        args.clip.as_deref(),
        &args.backend,
        Default::default(),
    )?;
    let config = NodeConfig {
        controller: ControllerConfig {
            rate_hz: args.rate_hz,
            v_max_mps: args.v_max_mps,
            w_max_radps: args.w_max_radps,
            max_image_age_s: args.max_image_age_s,
            ..ControllerConfig::default()
        },
        frame_id: args.frame_id.clone(),
        safety: lelan_infer::SafetyConfig {
            v_max_mps: args.v_max_mps,
            w_max_radps: args.w_max_radps,
            ..Default::default()
        },
    };
    let mut core = NodeCore::new(policy, config)?;
    let mut ros = Ros2::new(domain, &args.node_name, args.prompt.as_deref())?;
    ros.spin_in_background()?;
    let topics = Topics {
        image: args.image_topic,
        compressed_image: args.compressed_image_topic,
        prompt: args.prompt_topic,
        cmd_vel: args.cmd_vel_topic,
        path: args.path_topic,
        status: args.status_topic,
        scan: args.scan_topic,
        depth: args.depth_topic,
        depth_info: args.depth_info_topic,
        odom: args.odom_topic,
        clock: args.clock_topic,
    };
    eprintln!(
        "lelan ros2: node /{} on domain {domain}, policy {} ({}), camera {}, commands on {} at {} Hz{}",
        args.node_name,
        core.policy().config().name,
        args.weights.display(),
        topics.image,
        topics.cmd_vel,
        args.rate_hz,
        if args.use_sim_time {
            ", simulated time"
        } else {
            ""
        }
    );
    let options = RunOptions {
        use_sim_time: args.use_sim_time,
        laser_offset_m: args.laser_offset_m,
        depth_mount: lelan_ros2::convert::DepthMount {
            offset_m: (args.depth_mount_m.0, args.depth_mount_m.1),
            height_m: args.depth_mount_m.2,
            ..Default::default()
        },
        max_ticks: args.max_ticks,
        ..RunOptions::default()
    };
    run_node(&mut ros, &mut core, &topics, &options, &stop)?;
    eprintln!("lelan ros2: stopped");
    Ok(())
}
