//! `lelan ros2` in its own process against a publisher and subscriber in this one, over
//! RustDDS on loopback only: the Twist it sends for an image is `Policy::act` plus the
//! controller on that image; a new prompt changes it at once; an empty prompt stops it; the
//! watchdog stops it within one tick of the image going stale; SIGINT sends a zero Twist.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use burn::tensor::Device;
use image::RgbImage;
use lelan_infer::{Controller, ControllerConfig, LoadOptions, Policy};
use lelan_ros2::convert::rgb_to_image;
use lelan_ros2::dds::{RELIABLE_QOS, Ros2, SENSOR_QOS, publish, take_all, wall_time_s};
use lelan_ros2::msg::{Header, Image, Path, StringMsg, Time, Twist};

fn weights() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../weights/tiny.safetensors")
}

/// The node's process, killed if the test fails before it stops.
struct Node(Child);

impl Drop for Node {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn_node(domain: u16, extra: &[&str]) -> Node {
    let child = Command::new(env!("CARGO_BIN_EXE_lelan"))
        .arg("ros2")
        .arg("--weights")
        .arg(weights())
        .args(extra)
        .env("ROS_DOMAIN_ID", domain.to_string())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("lelan ros2 starts");
    Node(child)
}

fn picture() -> RgbImage {
    RgbImage::from_fn(96, 96, |x, y| {
        if x > 60 && (30..70).contains(&y) {
            image::Rgb([210, 40, 40])
        } else {
            image::Rgb([(x * 2) as u8, (y * 2) as u8, 110])
        }
    })
}

fn expected(policy: &Policy, image: &RgbImage, prompt: &str) -> Twist {
    let action = policy.act_rgb(image, None, prompt).expect("acts");
    let c = Controller::new(ControllerConfig::default()).tick(0.0, Some(&action.prediction(0.0)));
    assert!(
        c.stop.is_none(),
        "the reference does not stop: {:?}",
        c.stop
    );
    Twist::planar(c.v_mps, c.w_radps)
}

#[test]
fn the_node_over_dds_sends_the_policy_command_switches_prompts_and_stops() {
    let domain = 71;
    let policy =
        Policy::load(&weights(), &LoadOptions::default(), &Device::flex()).expect("weights");
    let img = picture();
    let (red, blue) = ("go to the red chair", "go to the blue trash can");
    let (want_red, want_blue) = (expected(&policy, &img, red), expected(&policy, &img, blue));
    assert_ne!(want_red, want_blue, "the two prompts give two commands");

    let mut peer = Ros2::new(domain, "lelan_test_peer", None).expect("peer node");
    let images = peer
        .publisher::<Image>("/camera/image_raw", SENSOR_QOS)
        .expect("image publisher");
    let prompts = peer
        .publisher::<StringMsg>("/lelan/prompt", RELIABLE_QOS)
        .expect("prompt publisher");
    let twists = peer
        .subscription::<Twist>("/cmd_vel", RELIABLE_QOS)
        .expect("cmd_vel");
    let paths = peer
        .subscription::<Path>("/lelan/path", RELIABLE_QOS)
        .expect("path");
    let statuses = peer
        .subscription::<StringMsg>("/lelan/status", RELIABLE_QOS)
        .expect("status");
    let mut node = spawn_node(domain, &["--prompt", red]);
    // Discovery: wait for the node's endpoints, never a fixed sleep.
    peer.wait_for_peer("/cmd_vel", true, Duration::from_secs(20))
        .expect("the node's cmd_vel publisher is discovered");
    peer.wait_for_peer("/camera/image_raw", false, Duration::from_secs(20))
        .expect("the node's camera subscription is discovered");

    let send_image = |stamp_s: f64| {
        let header = Header {
            stamp: Time::from_secs_f64(stamp_s),
            frame_id: "camera".into(),
        };
        publish(&images, rgb_to_image(&img, header), "/camera/image_raw").expect("image");
    };
    // Streams images at 10 Hz until `until` holds for a received (twist, status); returns
    // the twists of the ticks that matched.
    let stream = |want: &dyn Fn(&Twist, &str) -> bool, what: &str| -> Vec<Twist> {
        let start = Instant::now();
        let mut last_status = String::new();
        let mut matched = Vec::new();
        let mut next_image = Instant::now();
        while start.elapsed() < Duration::from_secs(20) {
            if Instant::now() >= next_image {
                send_image(wall_time_s());
                next_image += Duration::from_millis(100);
            }
            for s in take_all(&statuses).expect("status") {
                last_status = s.data;
            }
            for t in take_all(&twists).expect("twist") {
                if want(&t, &last_status) {
                    matched.push(t);
                }
            }
            if matched.len() >= 3 {
                return matched;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        panic!("{what}: not seen in 20 s (last status {last_status:?})");
    };

    // 1. The command for the image is the policy's first command, clamped.
    let moving = stream(&|t, _| *t != Twist::default(), "a moving command");
    for t in &moving {
        assert_eq!(
            *t, want_red,
            "the node's Twist is Policy::act + the controller"
        );
    }
    let path = take_all(&paths)
        .expect("paths")
        .pop()
        .expect("a path was published");
    assert_eq!(path.poses.len(), 24);
    assert_eq!(path.header.frame_id, "base_link");

    // 2. A new prompt changes the command at once.
    publish(&prompts, StringMsg { data: blue.into() }, "/lelan/prompt").expect("prompt");
    let switched = stream(&|t, s| s == "moving" && *t == want_blue, "the blue command");
    assert!(switched.iter().all(|t| *t == want_blue));

    // 3. An empty prompt stops it.
    publish(
        &prompts,
        StringMsg {
            data: String::new(),
        },
        "/lelan/prompt",
    )
    .expect("prompt");
    stream(
        &|t, s| s == "stopped: no prompt" && *t == Twist::default(),
        "the stop on an empty prompt",
    );

    // 4. The watchdog: images stop; within one tick past 0.5 s the commands are zero.
    publish(&prompts, StringMsg { data: red.into() }, "/lelan/prompt").expect("prompt");
    stream(&|t, _| *t == want_red, "moving again");
    let last_image_s = wall_time_s();
    send_image(last_image_s);
    let start = Instant::now();
    let mut last_moving_s = last_image_s;
    let mut stale_at = None;
    let mut status = String::new();
    while start.elapsed() < Duration::from_secs(5) && stale_at.is_none() {
        for s in take_all(&statuses).expect("status") {
            status = s.data;
        }
        for t in take_all(&twists).expect("twist") {
            let now = wall_time_s();
            if t == Twist::default() && status.starts_with("stopped: stale image") {
                stale_at.get_or_insert(now);
            } else if t != Twist::default() {
                last_moving_s = now;
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let stale_at = stale_at.expect("a stale-image stop");
    let period = 0.1;
    assert!(
        stale_at - last_image_s <= 0.5 + period + 0.05,
        "stopped {:.3} s after the last image (watchdog 0.5 s, one tick 0.1 s)",
        stale_at - last_image_s
    );
    assert!(
        last_moving_s - last_image_s <= 0.5 + 0.05,
        "moved {:.3} s after the last image",
        last_moving_s - last_image_s
    );

    // 5. SIGINT: a zero Twist and a clean exit.
    let pid = node.0.id().to_string();
    let killed = Command::new("kill")
        .args(["-INT", &pid])
        .status()
        .expect("kill");
    assert!(killed.success());
    let exit = node.0.wait().expect("exits");
    assert!(exit.success(), "SIGINT ends the node cleanly: {exit:?}");
    let start = Instant::now();
    let mut last = None;
    let mut saw_shutdown = false;
    while start.elapsed() < Duration::from_secs(2) && !saw_shutdown {
        if let Some(t) = take_all(&twists).expect("twist").pop() {
            last = Some(t);
        }
        for s in take_all(&statuses).expect("status") {
            eprintln!("after SIGINT: {}", s.data);
            saw_shutdown |= s.data == "stopped: shut down";
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(saw_shutdown, "the node said it shut down");
    assert_eq!(last, Some(Twist::default()), "its last command is zero");
}
