//! The closed loop over DDS: `lelan sim ros2-robot` (the simulator as a ROS 2 robot) and
//! `lelan ros2 --use-sim-time` (the node), two processes on loopback, drive held-out episodes
//! exactly as the in-process benchmark drives them: the same command every tick, the same
//! ending. Lock-step on the simulated clock makes the transport's timing drop out: the robot
//! waits for each tick's command, the node waits for each tick's frame.

use std::path::PathBuf;
use std::process::{Command, Stdio};

use burn::tensor::Device;
use lelan_eval::{PolicyDriver, eval_episodes, eval_rig};
use lelan_infer::{LoadOptions, Policy};
use lelan_sim::episode::{EpisodeResult, StartDraw, run_episode};
use lelan_sim::robot::RobotConfig;

fn weights() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../weights/tiny.safetensors")
}

#[test]
fn episodes_over_dds_end_as_the_in_process_benchmark_ends_them() {
    let (seed, episodes) = (0u64, 6usize);
    let dir = std::env::temp_dir().join(format!("lelan_ros2_loop_{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let out = dir.join("episodes.json");
    let domain = "73";
    let mut node = Command::new(env!("CARGO_BIN_EXE_lelan"))
        .args(["ros2", "--use-sim-time", "--weights"])
        .arg(weights())
        .env("ROS_DOMAIN_ID", domain)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("node starts");
    let robot = Command::new(env!("CARGO_BIN_EXE_lelan"))
        .args(["sim", "ros2-robot", "--seed", &seed.to_string()])
        .args(["--episodes", &episodes.to_string(), "--out"])
        .arg(&out)
        .env("ROS_DOMAIN_ID", domain)
        .output()
        .expect("robot runs");
    let _ = node.kill();
    let _ = node.wait();
    assert!(
        robot.status.success(),
        "ros2-robot failed: {}",
        String::from_utf8_lossy(&robot.stderr)
    );
    let over_dds: Vec<EpisodeResult> =
        serde_json::from_slice(&std::fs::read(&out).expect("results")).expect("json");
    let _ = std::fs::remove_dir_all(&dir);

    let robot_config = RobotConfig::default();
    let rig = eval_rig(96);
    let specs = eval_episodes(seed..seed + 1, StartDraw::Wide, &rig, &robot_config);
    let policy =
        Policy::load(&weights(), &LoadOptions::default(), &Device::flex()).expect("weights");
    let mut driver = PolicyDriver::new(policy);
    assert_eq!(over_dds.len(), episodes);
    let mut endings = Vec::new();
    for (spec, remote) in specs.iter().zip(&over_dds) {
        let local = run_episode(spec, &rig, &robot_config, &mut driver, None);
        assert_eq!(
            remote.spec.prompt.text, spec.prompt.text,
            "the same episode"
        );
        assert_eq!(
            remote.commands.len(),
            local.commands.len(),
            "{}",
            spec.prompt.text
        );
        assert_eq!(remote.commands, local.commands, "every tick's command");
        assert_eq!(remote.ending, local.ending);
        endings.push(local.ending.name());
    }
    // The episodes are not all alike: at least one arrives and one does not.
    assert!(endings.contains(&"arrived"), "{endings:?}");
    assert!(endings.iter().any(|e| *e != "arrived"), "{endings:?}");
}
