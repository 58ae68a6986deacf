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
    /// CLIP weights, when the policy file has no text encoder.
    #[arg(long)]
    pub clip: Option<PathBuf>,
    /// The current camera image (PNG or JPEG, any size, read as RGB).
    #[arg(long)]
    pub image: PathBuf,
    /// The frame from about 1 s before (policies with a history encoder).
    #[arg(long)]
    pub history: Option<PathBuf>,
    /// What to go to.
    #[arg(long)]
    pub prompt: String,
    /// Where to write the image with the predicted path drawn on it.
    #[arg(long, default_value = "act.png")]
    pub out: PathBuf,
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

/// Runs the command.
pub fn run(args: ActArgs) -> anyhow::Result<()> {
    let options = lelan_infer::PrepareOptions {
        winograd: args.winograd,
    };
    let policy =
        crate::backend::load_policy(&args.weights, args.clip.as_deref(), &args.backend, options)?;
    let current = read_image(&args.image)?;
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
        args.image.display()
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
    let (w, h) = (picture.width(), picture.height());
    let r = (w.max(h) as f64 / 150.0).max(2.0);
    for (k, (x, z)) in action.x_m.iter().zip(&action.z_m).enumerate() {
        if let Some((u, v)) = project_floor(
            *x as f64,
            *z as f64,
            w,
            h,
            args.fov_deg,
            args.camera_height_m,
        ) {
            let t = k as f64 / action.x_m.len() as f64;
            lelan_sim::draw::disc(
                &mut picture,
                (u as f32, v as f32),
                r as f32,
                [255, (220.0 * (1.0 - t)) as u8, 0],
            );
        }
    }
    picture
        .save(&args.out)
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!("wrote {}", args.out.display());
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
