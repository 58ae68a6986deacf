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

/// Calls `/lelan/set_parameters` (rcl_interfaces/SetParameters) with `prompt`, waiting at
/// most 20 s for the answer. The request is sent again every second until one is answered (a
/// request written before discovery matched the node's reader, or its answer before the node's
/// writer matched ours, is lost; setting the same prompt twice is harmless), and nothing here
/// blocks: a node that never answers fails the test instead of hanging it.
fn set_prompt_parameter(peer: &mut Ros2, prompt: &str) {
    use ros2_client::rcl_interfaces::{SetParametersRequest, SetParametersResponse};
    use ros2_client::{Name, Parameter, ParameterValue, ServiceMapping, ServiceTypeName};
    let qos = ros2_client::QosProfile::publisher_default()
        .history(ros2_client::qos::History::KeepLast { depth: 1 });
    let client = peer
        .node_mut()
        .create_client::<SetParametersRequest, SetParametersResponse>(
            ServiceMapping::Enhanced,
            &Name::new("/lelan", "set_parameters").expect("name"),
            &ServiceTypeName::new("rcl_interfaces", "SetParameters"),
            qos.clone(),
            qos,
        )
        .expect("parameter client");
    let request = || SetParametersRequest {
        parameter: vec![
            Parameter {
                name: "prompt".into(),
                value: ParameterValue::String(prompt.into()),
            }
            .into(),
        ],
    };
    let start = Instant::now();
    let mut sent_at: Option<Instant> = None;
    let response = loop {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "the node answers set_parameters within 20 s"
        );
        if sent_at.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
            client.send_request(request()).expect("request sent");
            sent_at = Some(Instant::now());
        }
        if let Some((_, response)) = client.receive_response().expect("response") {
            break response;
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    assert!(
        response.results.iter().all(|r| r.successful),
        "the prompt parameter was refused"
    );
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
    // Graph discovery for the parameter service client.
    peer.spin_in_background().expect("peer spinner");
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

    // 2b. The `prompt` parameter, set through the node's parameter service as
    // `ros2 param set /lelan prompt "…"` does.
    // (A value other than the parameter's: the node follows the parameter's changes.)
    let green = "go to the green sofa";
    let want_green = expected(&policy, &img, green);
    assert_ne!(
        want_green, want_blue,
        "the parameter's prompt gives another command"
    );
    set_prompt_parameter(&mut peer, green);
    let by_parameter = stream(
        &|t, s| s == "moving" && *t == want_green,
        "the green command",
    );
    assert!(by_parameter.iter().all(|t| *t == want_green));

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
    let (mut first_zero_s, mut stale_age_s, mut last_moving_s) = (None, None, last_image_s);
    while start.elapsed() < Duration::from_secs(5)
        && (first_zero_s.is_none() || stale_age_s.is_none())
    {
        for s in take_all(&statuses).expect("status") {
            // The node's own measure: the image's age on the tick that stopped.
            if let Some(age) = s
                .data
                .strip_prefix("stopped: stale image (")
                .and_then(|r| r.strip_suffix(" s old)"))
            {
                stale_age_s.get_or_insert(age.parse::<f64>().expect("an age"));
            }
        }
        for t in take_all(&twists).expect("twist") {
            if t == Twist::default() {
                first_zero_s.get_or_insert(wall_time_s());
            } else if first_zero_s.is_none() {
                last_moving_s = wall_time_s();
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let period = 0.1;
    let age = stale_age_s.expect("a stale-image stop");
    assert!(
        age > 0.5 && age <= 0.5 + period + 0.03,
        "the node stopped on an image {age:.3} s old (watchdog 0.5 s, ticks 0.1 s apart)"
    );
    // Seen from here, transport and a loaded machine included.
    let first_zero_s = first_zero_s.expect("a zero command");
    assert!(
        first_zero_s - last_image_s <= 0.5 + period + 0.25,
        "the first zero command came {:.3} s after the last image",
        first_zero_s - last_image_s
    );
    assert!(last_moving_s <= first_zero_s);

    // 5. SIGINT: a zero Twist and a clean exit.
    let pid = node.0.id().to_string();
    let killed = Command::new("kill")
        .args(["-INT", &pid])
        .status()
        .expect("kill");
    assert!(killed.success());
    // Read while the node is still there (it lingers 0.2 s after its last samples): once its
    // participant is gone, samples not yet taken may go with it.
    let start = Instant::now();
    let mut last = None;
    let mut saw_shutdown = false;
    while start.elapsed() < Duration::from_secs(5) && !saw_shutdown {
        if let Some(t) = take_all(&twists).expect("twist").pop() {
            last = Some(t);
        }
        for s in take_all(&statuses).expect("status") {
            saw_shutdown |= s.data == "stopped: shut down";
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let exit = node.0.wait().expect("exits");
    assert!(exit.success(), "SIGINT ends the node cleanly: {exit:?}");
    assert!(saw_shutdown, "the node said it shut down");
    assert_eq!(last, Some(Twist::default()), "its last command is zero");
}
