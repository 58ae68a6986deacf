//! `lelan act`: one image, one prompt → the command, the predicted path, a picture.

use std::path::PathBuf;

use anyhow::Context;
use lelan_infer::image::read_image;
use lelan_infer::{Controller, ControllerConfig};

/// Arguments of `lelan act`.
#[derive(clap::Args, Debug)]
pub struct ActArgs {
    /// Policy file: native bundle, official `.pth`, or converted safetensors.
    #[arg(long)]
    pub weights: PathBuf,
    /// Text encoder weights (CLIP, or MiniLM's model.safetensors), when the policy file has
    /// no text encoder.
    #[arg(long)]
    pub clip: Option<PathBuf>,
    /// The current camera image (PNG or JPEG, any size, read as RGB).
    #[arg(long, required_unless_present = "bag", conflicts_with = "bag")]
    pub image: Option<PathBuf>,
    /// A rosbag2 recording (MCAP) to replay through the policy instead of one image: the
    /// node's loop at `--rate-hz` on the frames of `--image-topic`, written to `--out` (a
    /// folder) as `commands.csv` and `frames/<tick>.png` with the path drawn.
    #[arg(long)]
    pub bag: Option<PathBuf>,
    /// Camera topic of `--bag` (`sensor_msgs/Image` or `CompressedImage`).
    #[arg(long, default_value = "/camera/image_raw")]
    pub image_topic: String,
    /// Control rate of the replay, Hz.
    #[arg(long, default_value_t = 10.0)]
    pub rate_hz: f64,
    /// With `--bag`, draw every this many acted frames (0: none).
    #[arg(long, default_value_t = 1)]
    pub draw_every: usize,
    /// The frame from about 1 s before (policies with a history encoder).
    #[arg(long)]
    pub history: Option<PathBuf>,
    /// What to go to.
    #[arg(long)]
    pub prompt: String,
    /// Where to write the image with the predicted path drawn on it (with `--bag`: the
    /// output folder; default `act_bag`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Horizontal field of view of the camera, degrees, for drawing the path.
    #[arg(long, default_value_t = 90.0)]
    pub fov_deg: f64,
    /// Camera height above the floor, metres, for drawing the path.
    #[arg(long, default_value_t = 0.5)]
    pub camera_height_m: f64,
    /// Backend to run on.
    #[arg(long, default_value = "flex")]
    pub backend: String,
    /// On a CPU backend, run the FiLM residual convolutions by Winograd F(2×2, 3×3): ~1.08×
    /// faster for `official()`, rounding differently (one parity fixture lands at 1.8e-4
    /// instead of 9e-5; docs/speed.md).
    #[arg(long)]
    pub winograd: bool,
}

/// Projects a floor point `(x right, z forward)` metres into a pinhole image.
pub fn project_floor(
    x_m: f64,
    z_m: f64,
    width: u32,
    height: u32,
    fov_deg: f64,
    camera_height_m: f64,
) -> Option<(f64, f64)> {
    if z_m <= 0.05 {
        return None;
    }
    let f = width as f64 / 2.0 / (fov_deg.to_radians() / 2.0).tan();
    Some((
        width as f64 / 2.0 + f * x_m / z_m,
        height as f64 / 2.0 + f * camera_height_m / z_m,
    ))
}

/// The predicted end point in words: how far ahead, and how far to which side (camera frame
/// in: `x` right, `z` forward, metres).
pub fn describe_end_point(x_m: f32, z_m: f32) -> String {
    let ahead = if z_m >= 0.0 { "ahead" } else { "behind" };
    let side = if x_m >= 0.0 { "right" } else { "left" };
    format!(
        "{:.3} m {ahead}, {:.3} m to the {side} (camera frame: x = {x_m:.3}, z = {z_m:.3})",
        z_m.abs(),
        x_m.abs()
    )
}

/// Draws a path (camera frame: `x` right, `z` forward, metres) on a picture as discs from
/// orange to red.
pub fn draw_path(
    picture: &mut image::RgbImage,
    x_m: &[f32],
    z_m: &[f32],
    fov_deg: f64,
    camera_height_m: f64,
) {
    let (w, h) = (picture.width(), picture.height());
    let r = (w.max(h) as f64 / 150.0).max(2.0);
    for (k, (x, z)) in x_m.iter().zip(z_m).enumerate() {
        if let Some((u, v)) = project_floor(*x as f64, *z as f64, w, h, fov_deg, camera_height_m) {
            let t = k as f64 / x_m.len() as f64;
            lelan_sim::draw::disc(
                picture,
                (u as f32, v as f32),
                r as f32,
                [255, (220.0 * (1.0 - t)) as u8, 0],
            );
        }
    }
}

/// Runs the command.
pub fn run(args: ActArgs) -> anyhow::Result<()> {
    let options = lelan_infer::PrepareOptions {
        winograd: args.winograd,
    };
    let policy =
        crate::backend::load_policy(&args.weights, args.clip.as_deref(), &args.backend, options)?;
    if let Some(bag) = args.bag.clone() {
        return replay_bag(policy, &bag, &args);
    }
    let image_path = args.image.clone().context("--image or --bag")?;
    let out = args.out.clone().unwrap_or_else(|| "act.png".into());
    let current = read_image(&image_path)?;
    let history = args.history.as_deref().map(read_image).transpose()?;
    let action = policy.act_rgb(&current, history.as_ref(), &args.prompt)?;
    if action.dropped_tokens > 0 {
        eprintln!(
            "warning: the prompt is {} BPE tokens over CLIP's 77-token context; they were dropped",
            action.dropped_tokens
        );
    }
    let mut controller = Controller::new(ControllerConfig::default());
    let command = controller.tick(0.0, Some(&action.prediction(0.0)));
    println!(
        "policy {} on {}",
        policy.config().name,
        image_path.display()
    );
    println!(
        "command: v = {:.3} m/s, ω = {:.3} rad/s (first step {:.3} / {:.3}, clamped to 0.3 m/s, 0.5 rad/s keeping the radius){}",
        command.v_mps,
        command.w_radps,
        action.v_mps[0],
        action.w_radps[0],
        command
            .stop
            .as_ref()
            .map(|s| format!("; stop: {s:?}"))
            .unwrap_or_default()
    );
    println!("  step  v (m/s)  ω (rad/s)  x (m)   z (m)");
    for k in 0..action.v_mps.len() {
        println!(
            "  {k:>4}  {:>7.3}  {:>9.3}  {:>6.3}  {:>6.3}",
            action.v_mps[k], action.w_radps[k], action.x_m[k], action.z_m[k]
        );
    }
    let (fx, fz) = action.final_position_m();
    println!("predicted end point: {}", describe_end_point(fx, fz));
    let mut picture = current.clone();
    draw_path(
        &mut picture,
        &action.x_m,
        &action.z_m,
        args.fov_deg,
        args.camera_height_m,
    );
    picture
        .save(&out)
        .with_context(|| format!("writing {}", out.display()))?;
    println!("wrote {}", out.display());
    Ok(())
}

/// `lelan act --bag`: the node's loop over a recording. Ticks at `--rate-hz` from the first
/// frame's stamp; a tick acts on the newest frame stamped at or before it (once per frame),
/// exactly as `lelan ros2` would live; every tick is a row of `commands.csv`.
fn replay_bag(
    policy: lelan_infer::Policy,
    bag_path: &std::path::Path,
    args: &ActArgs,
) -> anyhow::Result<()> {
    use lelan_ros2::node::{NodeConfig, NodeCore};
    use std::io::Write;
    anyhow::ensure!(
        args.rate_hz.is_finite() && args.rate_hz > 0.0,
        "--rate-hz {} must be positive",
        args.rate_hz
    );
    let out = args.out.clone().unwrap_or_else(|| "act_bag".into());
    let frames_dir = out.join("frames");
    std::fs::create_dir_all(&frames_dir)
        .with_context(|| format!("creating {}", frames_dir.display()))?;
    let bag = lelan_ros2::bag::Bag::open(bag_path)?;
    let mut config = NodeConfig::default();
    config.controller.rate_hz = args.rate_hz;
    let period = args.rate_hz.recip();
    let mut core = NodeCore::new(policy, config)?;
    core.set_prompt(&args.prompt);
    let csv_path = out.join("commands.csv");
    let mut csv = std::io::BufWriter::new(
        std::fs::File::create(&csv_path)
            .with_context(|| format!("creating {}", csv_path.display()))?,
    );
    writeln!(
        csv,
        "tick,time_s,frame,frame_stamp_s,v_mps,w_radps,end_forward_m,end_left_m,status"
    )?;
    let mut next_tick: Option<f64> = None;
    let mut tick = 0usize;
    let mut acted = 0usize;
    // The newest frame handed to the node: (index, stamp, pixels).
    let mut newest: Option<(usize, f64, image::RgbImage)> = None;
    let mut end = (f64::NAN, f64::NAN);
    let mut do_tick = |core: &mut NodeCore,
                       t: f64,
                       newest: &Option<(usize, f64, image::RgbImage)>,
                       csv: &mut dyn Write|
     -> anyhow::Result<()> {
        let o = core.tick(t);
        let (frame, stamp) = newest.as_ref().map_or((String::new(), String::new()), |f| {
            (f.0.to_string(), format!("{:.6}", f.1))
        });
        if let Some(path) = &o.path {
            if let Some(last) = path.poses.last() {
                end = (last.pose.position.x, last.pose.position.y);
            }
            if let Some((index, _, rgb)) = newest
                && args.draw_every > 0
                && acted.is_multiple_of(args.draw_every)
            {
                let (x, z): (Vec<f32>, Vec<f32>) = path
                    .poses
                    .iter()
                    .map(|p| (-p.pose.position.y as f32, p.pose.position.x as f32))
                    .unzip();
                let mut picture = rgb.clone();
                draw_path(&mut picture, &x, &z, args.fov_deg, args.camera_height_m);
                let file = frames_dir.join(format!("{tick:06}_frame{index:06}.png"));
                picture
                    .save(&file)
                    .with_context(|| format!("writing {}", file.display()))?;
            }
            acted += 1;
        }
        writeln!(
            csv,
            "{tick},{t:.6},{frame},{stamp},{:.6},{:.6},{:.4},{:.4},\"{}\"",
            o.twist.linear.x, o.twist.angular.z, end.0, end.1, o.status
        )?;
        tick += 1;
        Ok(())
    };
    // Tick k falls at start + k·period (not a running sum, which drifts); a frame stamped
    // within a microsecond of a tick counts as there for it.
    let mut k = 0u64;
    let frames = bag.for_each_frame(&args.image_topic, |f| {
        let start = *next_tick.get_or_insert(f.stamp_s);
        while start + k as f64 * period < f.stamp_s - 1e-6 {
            do_tick(&mut core, start + k as f64 * period, &newest, &mut csv)
                .map_err(|e| lelan_ros2::Ros2Error::Config(format!("{e:#}")))?;
            k += 1;
        }
        core.on_image(f.stamp_s, f.rgb.clone());
        newest = Some((f.index, f.stamp_s, f.rgb));
        Ok(())
    })?;
    if let Some(start) = next_tick {
        do_tick(&mut core, start + k as f64 * period, &newest, &mut csv)?;
    }
    csv.flush()?;
    println!(
        "replayed {frames} frames of {} from {}: {tick} ticks at {} Hz, policy ran on {acted}; wrote {} and {}",
        args.image_topic,
        bag_path.display(),
        args.rate_hz,
        csv_path.display(),
        frames_dir.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floor_points_project_as_a_pinhole_does() {
        // 90° FOV on 200 px: f = 100 px. A point 2 m ahead, 1 m right, camera 0.5 m up:
        // u = 100 + 100·1/2 = 150, v = 75 + 100·0.5/2 = 100.
        let (u, v) = project_floor(1.0, 2.0, 200, 150, 90.0, 0.5).expect("in front");
        assert!(
            (u - 150.0).abs() < 1e-9 && (v - 100.0).abs() < 1e-9,
            "({u}, {v})"
        );
        assert_eq!(
            project_floor(0.0, -1.0, 200, 150, 90.0, 0.5),
            None,
            "behind the camera"
        );
    }

    #[test]
    fn the_end_point_names_its_side_not_the_axis() {
        // x is the camera's right: a negative x is to the left.
        assert_eq!(
            describe_end_point(-0.925, 2.1),
            "2.100 m ahead, 0.925 m to the left (camera frame: x = -0.925, z = 2.100)"
        );
        assert_eq!(
            describe_end_point(0.5, -0.25),
            "0.250 m behind, 0.500 m to the right (camera frame: x = 0.500, z = -0.250)"
        );
    }
}
