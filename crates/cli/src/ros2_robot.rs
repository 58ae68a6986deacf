//! `lelan sim ros2-robot`: held-out benchmark episodes as a ROS 2 robot. Each control tick it
//! publishes the camera frame, odometry and the simulated clock, waits for the `cmd_vel` of
//! that tick, and drives the unicycle with it; at the end of an episode it publishes how the
//! episode ended. A node run with `--use-sim-time` (`lelan ros2`) drives it in lock-step, so
//! its episodes end as the in-process `lelan eval` episodes do.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use lelan_ros2::convert::rgb_to_image;
use lelan_ros2::dds::{RELIABLE_QOS, Ros2, Topics, domain_id_from_env, publish, take_all};
use lelan_ros2::msg::{
    Clock, Header, Image, Odometry, Point, Pose, PoseWithCovariance, Quaternion, StringMsg, Time,
    Twist,
};
use lelan_sim::episode::{Controller, ControllerError, EpisodeResult, Observation, StartDraw};
use lelan_sim::robot::{Command, RobotConfig};

/// Arguments of `lelan sim ros2-robot`.
#[derive(clap::Args, Debug)]
pub struct Ros2RobotArgs {
    /// Held-out world seed: its episodes are those `lelan eval --first-seed N --seeds 1` runs.
    #[arg(long)]
    pub seed: u64,
    /// First episode of the seed's list to run.
    #[arg(long, default_value_t = 0)]
    pub first_episode: usize,
    /// Episodes to run.
    #[arg(long, default_value_t = 1)]
    pub episodes: usize,
    /// Start draw: wide or narrow.
    #[arg(long, default_value = "wide", value_parser = crate::eval::parse_start)]
    pub start: StartDraw,
    /// Camera image side, pixels (pinhole 90° at 0.5 m; `lelan eval` uses the policy's input
    /// size, 96 for the default weights). The episodes are the same at every side.
    #[arg(long, default_value_t = 96)]
    pub size: usize,
    /// How long to wait for the node's command each tick, seconds.
    #[arg(long, default_value_t = 10.0)]
    pub command_timeout_s: f64,
    /// Write the episodes' results here (JSON, as `lelan eval` keeps them).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Topic the robot publishes each episode's ending on.
pub const EPISODE_TOPIC: &str = "/lelan/episode";

/// The simulated clock starts here, seconds: a zero stamp means "unstamped" to the node.
const CLOCK_START_S: f64 = 1.0;

struct Link {
    ros: Ros2,
    images: lelan_ros2::Publisher<Image>,
    clock: lelan_ros2::Publisher<Clock>,
    odom: lelan_ros2::Publisher<Odometry>,
    prompt: lelan_ros2::Publisher<StringMsg>,
    episode: lelan_ros2::Publisher<StringMsg>,
    twists: lelan_ros2::Subscription<Twist>,
    status: lelan_ros2::Subscription<StringMsg>,
    topics: Topics,
}

/// The node on the other side of DDS, as the simulator's controller.
struct Remote<'a> {
    link: &'a Link,
    /// Seconds added to the episode's time (the clock runs on across episodes).
    offset_s: f64,
    timeout: Duration,
    error: Option<String>,
}

impl Controller for Remote<'_> {
    fn reset(&mut self, _prompt: &str) {}

    fn act(&mut self, o: &Observation) -> Command {
        if self.error.is_some() {
            return Command::default();
        }
        match self.exchange(o) {
            Ok(t) => Command {
                v_mps: t.linear.x as f32,
                w_radps: t.angular.z as f32,
            },
            Err(e) => {
                self.error = Some(format!("{e:#}"));
                Command::default()
            }
        }
    }

    fn take_error(&mut self) -> Option<ControllerError> {
        self.error.take().map(|e| e.into())
    }
}

impl Remote<'_> {
    fn exchange(&mut self, o: &Observation) -> anyhow::Result<Twist> {
        let l = self.link;
        let t = self.offset_s + o.time_s as f64;
        let header = |frame: &str| Header {
            stamp: Time::from_secs_f64(t),
            frame_id: frame.into(),
        };
        // Anything left over is not this tick's answer.
        take_all(&l.twists)?;
        let image = rgb_to_image(&o.frame.rgb_image(), header("camera"));
        let odom = Odometry {
            header: header("odom"),
            child_frame_id: "base_link".into(),
            pose: PoseWithCovariance {
                pose: Pose {
                    position: Point {
                        x: o.odometry.x_m as f64,
                        y: o.odometry.y_m as f64,
                        z: 0.0,
                    },
                    orientation: Quaternion::from_yaw(o.odometry.yaw_rad as f64),
                },
                ..Default::default()
            },
            ..Default::default()
        };
        let clock = Clock {
            clock: Time::from_secs_f64(t),
        };
        let send = || -> anyhow::Result<()> {
            publish(&l.images, image.clone(), &l.topics.image)?;
            publish(&l.odom, odom.clone(), &l.topics.odom)?;
            publish(&l.clock, clock, &l.topics.clock)?;
            Ok(())
        };
        send()?;
        let start = Instant::now();
        let mut sent = Instant::now();
        loop {
            if let Some(twist) = take_all(&l.twists)?.into_iter().next() {
                return Ok(twist);
            }
            // Camera and clock are best effort on the node's side: a lost sample is sent
            // again (the node ticks once per clock time, so a repeat is harmless).
            if sent.elapsed() > Duration::from_millis(250) {
                send()?;
                sent = Instant::now();
            }
            anyhow::ensure!(
                start.elapsed() < self.timeout,
                "no command on {} within {:.1} s of the frame at t = {t:.3} s",
                l.topics.cmd_vel,
                self.timeout.as_secs_f64()
            );
            std::thread::sleep(Duration::from_micros(200));
        }
    }
}

impl Link {
    fn new(domain: u16) -> anyhow::Result<Self> {
        // The node's default topics.
        let topics = Topics::default();
        let mut ros = Ros2::new(domain, "lelan_sim_robot", None)?;
        Ok(Self {
            images: ros.publisher(&topics.image, RELIABLE_QOS)?,
            clock: ros.publisher(&topics.clock, RELIABLE_QOS)?,
            odom: ros.publisher(&topics.odom, RELIABLE_QOS)?,
            prompt: ros.publisher(&topics.prompt, RELIABLE_QOS)?,
            episode: ros.publisher(EPISODE_TOPIC, RELIABLE_QOS)?,
            twists: ros.subscription(&topics.cmd_vel, RELIABLE_QOS)?,
            status: ros.subscription(&topics.status, RELIABLE_QOS)?,
            ros,
            topics,
        })
    }

    /// Waits until the node's endpoints are discovered.
    fn wait_for_node(&self, timeout: Duration) -> anyhow::Result<()> {
        let t = &self.topics;
        self.ros.wait_for_peer(&t.cmd_vel, true, timeout)?;
        self.ros.wait_for_peer(&t.image, false, timeout)?;
        self.ros.wait_for_peer(&t.clock, false, timeout)?;
        self.ros.wait_for_peer(&t.prompt, false, timeout)?;
        Ok(())
    }

    /// Sends the prompt until the node says it has it (`prompt: …` on its status).
    fn hand_over(&self, prompt: &str, timeout: Duration) -> anyhow::Result<()> {
        let want = format!("prompt: {}", prompt.trim());
        let start = Instant::now();
        let mut sent: Option<Instant> = None;
        while start.elapsed() < timeout {
            if sent.is_none_or(|s| s.elapsed() > Duration::from_millis(500)) {
                publish(
                    &self.prompt,
                    StringMsg {
                        data: prompt.to_string(),
                    },
                    &self.topics.prompt,
                )?;
                sent = Some(Instant::now());
            }
            if take_all(&self.status)?.iter().any(|s| s.data == want) {
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        anyhow::bail!(
            "the node did not take the prompt {prompt:?} within {:.0} s (no `{want}` on {})",
            timeout.as_secs_f64(),
            self.topics.status
        )
    }
}

/// Runs the episodes over DDS.
pub fn run(a: Ros2RobotArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.command_timeout_s.is_finite() && a.command_timeout_s > 0.0,
        "--command-timeout-s must be positive"
    );
    let robot = RobotConfig::default();
    let rig = lelan_eval::eval_rig(a.size);
    let specs = lelan_eval::benchmark_episodes(a.seed..a.seed + 1, a.start, &robot);
    anyhow::ensure!(
        a.first_episode < specs.len(),
        "seed {} has {} episodes; --first-episode {} is past them",
        a.seed,
        specs.len(),
        a.first_episode
    );
    let chosen = &specs[a.first_episode..(a.first_episode + a.episodes).min(specs.len())];
    let domain = domain_id_from_env()?;
    let link = Link::new(domain)?;
    eprintln!(
        "lelan sim ros2-robot: domain {domain}, seed {} ({} start): episodes {}..{} of {}; waiting for a node",
        a.seed,
        a.start.name(),
        a.first_episode,
        a.first_episode + chosen.len(),
        specs.len()
    );
    link.wait_for_node(Duration::from_secs(60))
        .context("is `lelan ros2 --use-sim-time` running on this domain?")?;
    let mut offset_s = CLOCK_START_S;
    let mut results: Vec<EpisodeResult> = Vec::new();
    for (k, spec) in chosen.iter().enumerate() {
        link.hand_over(&spec.prompt.text, Duration::from_secs(30))?;
        let mut remote = Remote {
            link: &link,
            offset_s,
            timeout: Duration::from_secs_f64(a.command_timeout_s),
            error: None,
        };
        let r = lelan_sim::episode::run_episode(spec, &rig, &robot, &mut remote, None);
        if let Some(e) = remote.take_error() {
            anyhow::bail!("episode {}: {e}", a.first_episode + k);
        }
        let line = format!(
            "episode {} ({}, \"{}\"): {} after {:.1} s",
            a.first_episode + k,
            spec.kind.name(),
            spec.prompt.text,
            r.ending.name(),
            r.duration_s
        );
        println!("{line}");
        publish(&link.episode, StringMsg { data: line }, EPISODE_TOPIC)?;
        offset_s += r.duration_s as f64 + 1.0;
        results.push(r);
    }
    if let Some(out) = &a.out {
        std::fs::write(out, serde_json::to_string(&results)?)
            .with_context(|| format!("writing {}", out.display()))?;
    }
    // Let the last messages leave before the participant goes.
    std::thread::sleep(Duration::from_millis(200));
    Ok(())
}
