//! The node's tick logic against the runtime it wraps: the command it sends for an image is
//! `Policy::act` plus the controller on that image, bit for bit.

use std::path::PathBuf;

use burn::tensor::Device;
use image::RgbImage;
use lelan_infer::{Controller, ControllerConfig, LoadOptions, Policy};
use lelan_ros2::msg::Twist;
use lelan_ros2::node::{NodeConfig, NodeCore, Status};

fn weights() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../weights/tiny.safetensors")
}

fn policy() -> Policy {
    Policy::load(&weights(), &LoadOptions::default(), &Device::flex()).expect("default weights")
}

/// A picture with something off to one side, so that the command turns.
fn picture(seed: u8) -> RgbImage {
    RgbImage::from_fn(64, 48, |x, y| {
        if x > 40 && y > 20 {
            image::Rgb([200, 30 + seed, 30])
        } else {
            image::Rgb([(x * 3) as u8, (y * 4) as u8, 120])
        }
    })
}

fn expected(
    image: &RgbImage,
    prompt: &str,
    controller: &mut Controller,
    now_s: f64,
    stamp_s: f64,
) -> Twist {
    let action = policy().act_rgb(image, None, prompt).expect("acts");
    let c = controller.tick(now_s, Some(&action.prediction(stamp_s)));
    Twist::planar(c.v_mps, c.w_radps)
}

#[test]
fn the_command_is_the_policy_and_the_controller_on_that_image() {
    let mut core = NodeCore::new(policy(), NodeConfig::default()).expect("node");
    let mut reference = Controller::new(ControllerConfig::default());
    assert_eq!(core.tick(0.0).status, Status::NoPrompt);
    core.set_prompt("go to the red chair");
    assert_eq!(core.tick(0.0).status, Status::NoImage);
    let img = picture(0);
    core.on_image(10.0, img.clone());
    let out = core.tick(10.05);
    assert_eq!(out.status, Status::Moving);
    assert_eq!(
        out.twist,
        expected(&img, "go to the red chair", &mut reference, 10.05, 10.0)
    );
    assert_ne!(out.twist, Twist::default(), "this picture makes it move");
    let path = out.path.expect("a new image gives a path");
    assert_eq!(path.poses.len(), 24);
    assert_eq!(path.header.frame_id, "base_link");
    // No new image: the same prediction, no new path.
    let again = core.tick(10.15);
    assert_eq!(again.path, None);
    assert_eq!(
        again.twist,
        expected(&img, "go to the red chair", &mut reference, 10.15, 10.0)
    );
}

#[test]
fn a_stale_image_stops_on_the_first_tick_past_the_watchdog() {
    let mut core = NodeCore::new(policy(), NodeConfig::default()).expect("node");
    core.set_prompt("go to the red chair");
    core.on_image(5.0, picture(0));
    // The watchdog allows 0.5 s: at 0.5 s it still drives, the next tick (0.6 s) stops.
    assert_eq!(core.tick(5.0).status, Status::Moving);
    assert_eq!(core.tick(5.5).status, Status::Moving);
    let stale = core.tick(5.6);
    assert!(
        matches!(stale.status, Status::StaleImage { age_s } if (age_s - 0.6).abs() < 1e-9),
        "{:?}",
        stale.status
    );
    assert_eq!(stale.twist, Twist::default());
    // A fresh frame drives again.
    core.on_image(5.7, picture(0));
    assert_eq!(core.tick(5.7).status, Status::Moving);
}

#[test]
fn a_new_prompt_switches_target_at_once_and_an_empty_one_stops() {
    let mut core = NodeCore::new(policy(), NodeConfig::default()).expect("node");
    let img = picture(3);
    core.set_prompt("go to the red chair");
    core.on_image(1.0, img.clone());
    let first = core.tick(1.0);
    // The next tick, with no new image, already acts on the new prompt.
    core.set_prompt("go to the blue trash can");
    let switched = core.tick(1.1);
    let mut reference = Controller::new(ControllerConfig::default());
    assert_eq!(
        switched.twist,
        expected(&img, "go to the blue trash can", &mut reference, 1.1, 1.0)
    );
    assert!(switched.path.is_some(), "acted again on the last image");
    assert_ne!(
        first.twist, switched.twist,
        "the prompt changes the command"
    );
    core.set_prompt("   ");
    let stopped = core.tick(1.2);
    assert_eq!(
        (stopped.status, stopped.twist),
        (Status::NoPrompt, Twist::default())
    );
}

#[test]
fn a_bad_image_stops_and_says_why() {
    let mut core = NodeCore::new(policy(), NodeConfig::default()).expect("node");
    core.set_prompt("go to the red chair");
    core.on_image(1.0, picture(0));
    assert_eq!(core.tick(1.0).status, Status::Moving);
    let bad = lelan_ros2::msg::Image {
        encoding: "yuv422".into(),
        width: 2,
        height: 2,
        step: 4,
        data: vec![0; 8],
        ..Default::default()
    };
    let e = lelan_ros2::convert::image_to_rgb(&bad).expect_err("yuv422");
    core.on_bad_image(&e);
    let out = core.tick(1.1);
    assert_eq!(out.twist, Twist::default());
    assert!(
        matches!(&out.status, Status::Error(t) if t.contains("yuv422")),
        "{:?}",
        out.status
    );
    // It does not drive on the older prediction afterwards either.
    assert_eq!(core.tick(1.2).status, Status::NoImage);
}

#[test]
fn with_range_points_and_odometry_the_guard_replaces_a_command_into_a_wall() {
    let mut core = NodeCore::new(policy(), NodeConfig::default()).expect("node");
    core.set_prompt("go to the red chair");
    let img = picture(0);
    core.on_image(1.0, img.clone());
    let free = core.tick(1.0);
    assert_eq!(free.status, Status::Moving, "no range data: no guard");
    assert!(free.twist.linear.x > 0.0);
    // A wall 0.22 m ahead (body radius 0.18 m, margin 0.03 m, 0.4 s rolled out): the body is
    // 0.04 m from it, so any forward command above 0.025 m/s comes within the margin (the
    // shipped policy's is 0.10 m/s on this picture).
    core.on_odometry(lelan_infer::Odometry::default());
    let wall: Vec<[f64; 2]> = (-30..=30).map(|k| [0.22, k as f64 * 0.01]).collect();
    core.on_ranges(1.0, &wall).expect("observed");
    core.on_image(1.1, img);
    let guarded = core.tick(1.1);
    assert_eq!(
        guarded.status,
        Status::Guarded,
        "free {:?}, guarded {:?}",
        free.twist,
        guarded.twist
    );
    assert_eq!(
        guarded.command.v_mps, free.command.v_mps,
        "the controller's own command"
    );
    assert!(
        guarded.twist.linear.x < free.twist.linear.x,
        "slowed: {} against {}",
        guarded.twist.linear.x,
        free.twist.linear.x
    );
}
