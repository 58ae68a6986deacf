//! The DDS side: a ROS 2 node over `ros2-client` (RustDDS), its topics and QoS, and the loop
//! that feeds a [`NodeCore`] and publishes what it answers.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use ros2_client::{
    Context, ContextOptions, MessageTypeName, Name, Node, NodeName, NodeOptions, ParameterValue,
    Publisher, QosProfile, Subscription,
    qos::{Durability, History, WhenFull},
};

use crate::Ros2Error;
use crate::bag::depth_to_mm;
use crate::convert::{
    DepthMount, compressed_to_rgb, depth_points, guard_odometry, image_to_rgb, scan_points,
};
use crate::msg::{
    CameraInfo, Clock, CompressedImage, Image, LaserScan, Odometry, Path, RosMessage, StringMsg,
    Twist,
};
use crate::node::{NodeCore, Status};

/// The ROS domain from `ROS_DOMAIN_ID` (0 when unset), as `rcl` reads it: an integer 0–232.
pub fn domain_id_from_env() -> Result<u16, Ros2Error> {
    match std::env::var("ROS_DOMAIN_ID") {
        Err(_) => Ok(0),
        Ok(s) if s.trim().is_empty() => Ok(0),
        Ok(s) => s
            .trim()
            .parse::<u16>()
            .ok()
            .filter(|d| *d <= 232)
            .ok_or_else(|| {
                Ros2Error::Config(format!("ROS_DOMAIN_ID={s:?} is not a domain id 0–232"))
            }),
    }
}

/// Camera topics: best effort, volatile, keep last 1 (what camera drivers offer; a reliable
/// publisher matches it too).
pub const SENSOR_QOS: QosProfile = QosProfile::subscription_default();

/// Commands, paths, status and prompts: reliable, volatile, keep last 10 (ROS 2's default).
pub const RELIABLE_QOS: QosProfile = QosProfile::publisher_default()
    .reliability_reliable(WhenFull::DEFAULT)
    .durability(Durability::Volatile)
    .history(History::KeepLast { depth: 10 });

/// The topics of `lelan ros2`, with their defaults.
#[derive(Debug, Clone)]
pub struct Topics {
    /// `sensor_msgs/Image` (rgb8, bgr8, rgba8, bgra8, mono8), sensor QoS.
    pub image: String,
    /// `sensor_msgs/CompressedImage` (jpeg, png), sensor QoS; none by default.
    pub compressed_image: Option<String>,
    /// `std_msgs/String` prompts, reliable: a new one switches target, an empty one stops.
    pub prompt: String,
    /// `geometry_msgs/Twist` commands, reliable.
    pub cmd_vel: String,
    /// `nav_msgs/Path`, the predicted path in the robot's frame, reliable.
    pub path: String,
    /// `std_msgs/String` status ("moving", "stopped: stale image (0.600 s old)", …), reliable.
    pub status: String,
    /// `sensor_msgs/LaserScan` for the collision guard (with `odom`); none by default.
    pub scan: Option<String>,
    /// `sensor_msgs/Image` depth (16UC1 mm, 32FC1 m) for the collision guard (with `odom`
    /// and `depth_info`); none by default.
    pub depth: Option<String>,
    /// `sensor_msgs/CameraInfo` of the depth camera.
    pub depth_info: String,
    /// `nav_msgs/Odometry` for the collision guard.
    pub odom: String,
    /// `rosgraph_msgs/Clock`, read with `use_sim_time`.
    pub clock: String,
}

impl Default for Topics {
    fn default() -> Self {
        Self {
            image: "/camera/image_raw".into(),
            compressed_image: None,
            prompt: "/lelan/prompt".into(),
            cmd_vel: "/cmd_vel".into(),
            path: "/lelan/path".into(),
            status: "/lelan/status".into(),
            scan: None,
            depth: None,
            depth_info: "/camera/depth/camera_info".into(),
            odom: "/odom".into(),
            clock: "/clock".into(),
        }
    }
}

/// A fully qualified topic name (`/camera/image_raw`) as `ros2-client`'s namespace and base.
pub fn topic_name(topic: &str) -> Result<Name, Ros2Error> {
    let absolute = if topic.starts_with('/') {
        topic.to_string()
    } else {
        format!("/{topic}")
    };
    let (ns, base) = absolute.rsplit_once('/').unwrap_or(("", &absolute));
    let ns = if ns.is_empty() { "/" } else { ns };
    Name::new(ns, base).map_err(|e| Ros2Error::Config(format!("topic {topic:?}: {e:?}")))
}

/// A ROS 2 participant and node on one domain.
pub struct Ros2 {
    node: Node,
}

impl Ros2 {
    /// A node named `name` on `domain`, with a `prompt` string parameter.
    pub fn new(domain: u16, name: &str, prompt: Option<&str>) -> Result<Self, Ros2Error> {
        let context = Context::with_options(ContextOptions::new().domain_id(domain))
            .map_err(|e| Ros2Error::Dds(format!("domain {domain}: {e:?}")))?;
        let options = NodeOptions::new().enable_rosout(false).declare_parameter(
            "prompt",
            ParameterValue::String(prompt.unwrap_or_default().to_string()),
        );
        let node = context
            .new_node(
                NodeName::new("/", name).map_err(|e| Ros2Error::Config(format!("{e:?}")))?,
                options,
            )
            .map_err(|e| Ros2Error::Dds(format!("node {name}: {e:?}")))?;
        Ok(Self { node })
    }

    /// Runs the node's spinner (graph, parameter services) on its own thread.
    pub fn spin_in_background(&mut self) -> Result<(), Ros2Error> {
        let spinner = self
            .node
            .spinner()
            .map_err(|e| Ros2Error::Dds(format!("spinner: {e:?}")))?;
        std::thread::Builder::new()
            .name("ros2-spinner".into())
            .spawn(move || {
                // Ends when the node is dropped.
                let _ = futures::executor::block_on(spinner.spin());
            })
            .map_err(|e| Ros2Error::Dds(format!("spinner thread: {e}")))?;
        Ok(())
    }

    /// The node.
    pub fn node(&self) -> &Node {
        &self.node
    }

    /// The node, to create other endpoints (service clients) on it.
    pub fn node_mut(&mut self) -> &mut Node {
        &mut self.node
    }

    /// The DDS topic of `M` on `topic`.
    fn topic<M: RosMessage>(
        &self,
        topic: &str,
        qos: &QosProfile,
    ) -> Result<rustdds::Topic, Ros2Error> {
        self.node
            .create_topic(
                &topic_name(topic)?,
                MessageTypeName::new(M::TYPE.0, M::TYPE.1),
                qos,
            )
            .map_err(|e| Ros2Error::Dds(format!("topic {topic}: {e:?}")))
    }

    /// A publisher of `M` on `topic`.
    pub fn publisher<M: RosMessage>(
        &mut self,
        topic: &str,
        qos: QosProfile,
    ) -> Result<Publisher<M>, Ros2Error> {
        let t = self.topic::<M>(topic, &qos)?;
        self.node
            .create_publisher::<M>(&t, Some(qos))
            .map_err(|e| Ros2Error::Dds(format!("publisher on {topic}: {e:?}")))
    }

    /// A subscription to `M` on `topic`.
    pub fn subscription<M: RosMessage + 'static>(
        &mut self,
        topic: &str,
        qos: QosProfile,
    ) -> Result<Subscription<M>, Ros2Error> {
        let t = self.topic::<M>(topic, &qos)?;
        self.node
            .create_subscription::<M>(&t, Some(qos))
            .map_err(|e| Ros2Error::Dds(format!("subscription to {topic}: {e:?}")))
    }

    /// Waits until `topic` has at least one publisher (`publishers`) or subscription
    /// (otherwise) elsewhere on the domain, for at most `timeout`.
    pub fn wait_for_peer(
        &self,
        topic: &str,
        publishers: bool,
        timeout: Duration,
    ) -> Result<(), Ros2Error> {
        let topic = if topic.starts_with('/') {
            topic.to_string()
        } else {
            format!("/{topic}")
        };
        let start = Instant::now();
        loop {
            let n = if publishers {
                self.node.publisher_count(&topic)
            } else {
                self.node.subscription_count(&topic)
            };
            // Our own endpoints on the topic are counted too: wait for one more.
            if n > 0 {
                return Ok(());
            }
            if start.elapsed() > timeout {
                return Err(Ros2Error::Dds(format!(
                    "no {} on {topic} after {:.1} s",
                    if publishers {
                        "publisher"
                    } else {
                        "subscription"
                    },
                    timeout.as_secs_f64()
                )));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// The `prompt` parameter's value (`ros2 param set <node> prompt "…"`).
    pub fn prompt_parameter(&self) -> Option<String> {
        match self.node.get_parameter("prompt") {
            Some(ParameterValue::String(s)) => Some(s),
            _ => None,
        }
    }
}

/// Takes every message waiting on `sub`, newest last; transport errors are returned.
pub fn take_all<M: RosMessage + 'static>(sub: &Subscription<M>) -> Result<Vec<M>, Ros2Error> {
    let mut out = Vec::new();
    loop {
        match sub.take() {
            Ok(Some((m, _))) => out.push(m),
            Ok(None) => return Ok(out),
            Err(e) => return Err(Ros2Error::Dds(format!("take: {e:?}"))),
        }
    }
}

/// Publishes, naming the topic when it fails.
pub fn publish<M: RosMessage>(p: &Publisher<M>, m: M, topic: &str) -> Result<(), Ros2Error> {
    p.publish(m)
        .map_err(|e| Ros2Error::Dds(format!("publishing on {topic}: {e:?}")))
}

/// Seconds since the Unix epoch (ROS time without a simulator).
pub fn wall_time_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// How `lelan ros2` runs.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Take time from `/clock` (a simulator): a tick falls due each period of simulated time
    /// and waits for the image stamped at or after it (at most `sim_image_wait`), so a
    /// simulator in lock-step gets the command for the frame it just sent.
    pub use_sim_time: bool,
    /// See `use_sim_time`.
    pub sim_image_wait: Duration,
    /// Where the laser sits in the robot's frame (`x` forward, `y` left), metres.
    pub laser_offset_m: (f64, f64),
    /// Where the depth camera sits, and which heights count as obstacles.
    pub depth_mount: DepthMount,
    /// Stop after this many ticks (tests); `None`: until `stop` is set.
    pub max_ticks: Option<u64>,
}

impl Default for RunOptions {
    fn default() -> Self {
        Self {
            use_sim_time: false,
            sim_image_wait: Duration::from_secs(1),
            laser_offset_m: (0.0, 0.0),
            depth_mount: DepthMount::default(),
            max_ticks: None,
        }
    }
}

/// Prints a line on standard error once per distinct text (a bad image stream repeats).
#[derive(Default)]
struct Once(std::collections::HashSet<String>);

impl Once {
    fn warn(&mut self, text: String) {
        if self.0.insert(text.clone()) {
            eprintln!("lelan ros2: {text}");
        }
    }
}

/// Runs the node until `stop` is set (SIGINT) or `max_ticks`: reads the camera, prompts,
/// scans and odometry, ticks at the controller's rate, publishes the command, the path and
/// the status, and sends a zero command before returning.
pub fn run_node(
    ros: &mut Ros2,
    core: &mut NodeCore,
    topics: &Topics,
    options: &RunOptions,
    stop: &Arc<AtomicBool>,
) -> Result<(), Ros2Error> {
    let images = ros.subscription::<Image>(&topics.image, SENSOR_QOS)?;
    let compressed = topics
        .compressed_image
        .as_deref()
        .map(|t| ros.subscription::<CompressedImage>(t, SENSOR_QOS))
        .transpose()?;
    let prompts = ros.subscription::<StringMsg>(&topics.prompt, RELIABLE_QOS)?;
    let scans = topics
        .scan
        .as_deref()
        .map(|t| ros.subscription::<LaserScan>(t, SENSOR_QOS))
        .transpose()?;
    let depths = topics
        .depth
        .as_deref()
        .map(|t| ros.subscription::<Image>(t, SENSOR_QOS))
        .transpose()?;
    let depth_infos = depths
        .as_ref()
        .map(|_| ros.subscription::<CameraInfo>(&topics.depth_info, SENSOR_QOS))
        .transpose()?;
    let odoms = (scans.is_some() || depths.is_some())
        .then(|| ros.subscription::<Odometry>(&topics.odom, SENSOR_QOS))
        .transpose()?;
    let mut depth_info: Option<CameraInfo> = None;
    let clocks = options
        .use_sim_time
        .then(|| ros.subscription::<Clock>(&topics.clock, SENSOR_QOS))
        .transpose()?;
    let cmd_vel = ros.publisher::<Twist>(&topics.cmd_vel, RELIABLE_QOS)?;
    let paths = ros.publisher::<Path>(&topics.path, RELIABLE_QOS)?;
    let status = ros.publisher::<StringMsg>(&topics.status, RELIABLE_QOS)?;
    let period = core.config().controller.rate_hz.recip();
    if !(period.is_finite() && period > 0.0) {
        return Err(Ros2Error::Config(format!(
            "rate {} Hz is not a positive rate",
            core.config().controller.rate_hz
        )));
    }
    let mut once = Once::default();
    let mut parameter = ros.prompt_parameter();
    if let Some(p) = &parameter {
        core.set_prompt(p);
    }
    let mut sim_clock: Option<f64> = None;
    let mut next_tick_s: Option<f64> = None;
    let mut due: Option<(f64, Instant)> = None;
    let mut newest_stamp = f64::NEG_INFINITY;
    let mut ticks = 0u64;
    let mut last_status = String::new();
    let wall_start = Instant::now();
    let wall_epoch = wall_time_s();
    while !stop.load(Ordering::Relaxed) {
        // Inputs.
        let now_wall = wall_epoch + wall_start.elapsed().as_secs_f64();
        let receipt = if options.use_sim_time {
            sim_clock.unwrap_or(0.0)
        } else {
            now_wall
        };
        for m in take_all(&prompts)? {
            core.set_prompt(&m.data);
            let event = match core.prompt() {
                Some(p) => format!("prompt: {p}"),
                None => "prompt cleared".to_string(),
            };
            publish(&status, StringMsg { data: event }, &topics.status)?;
        }
        let mut frames: Vec<(f64, Result<image::RgbImage, Ros2Error>, &str)> = take_all(&images)?
            .iter()
            .map(|m| {
                (
                    m.header.stamp.as_secs_f64(),
                    image_to_rgb(m),
                    topics.image.as_str(),
                )
            })
            .collect();
        if let (Some(sub), Some(topic)) = (&compressed, topics.compressed_image.as_deref()) {
            frames.extend(
                take_all(sub)?
                    .iter()
                    .map(|m| (m.header.stamp.as_secs_f64(), compressed_to_rgb(m), topic)),
            );
        }
        for (stamp, rgb, topic) in frames {
            let stamp = stamp_or(stamp, receipt);
            match rgb {
                Ok(rgb) => {
                    newest_stamp = newest_stamp.max(stamp);
                    core.on_image(stamp, rgb);
                }
                Err(e) => {
                    once.warn(format!("{topic}: {e}"));
                    core.on_bad_image(&e);
                }
            }
        }
        if let Some(sub) = &odoms
            && let Some(o) = take_all(sub)?.last()
        {
            core.on_odometry(guard_odometry(o));
        }
        if let Some(sub) = &scans {
            for s in take_all(sub)? {
                let t = stamp_or(s.header.stamp.as_secs_f64(), receipt);
                core.on_ranges(t, &scan_points(&s, options.laser_offset_m))?;
            }
        }
        if let Some(sub) = &depth_infos
            && let Some(info) = take_all(sub)?.pop()
        {
            depth_info = Some(info);
        }
        if let Some(sub) = &depths {
            for d in take_all(sub)? {
                let t = stamp_or(d.header.stamp.as_secs_f64(), receipt);
                let Some(info) = &depth_info else {
                    once.warn(format!(
                        "depth on {} waits for its camera info on {}",
                        topics.depth.as_deref().unwrap_or(""),
                        topics.depth_info
                    ));
                    continue;
                };
                match depth_to_mm(&d).and_then(|mm| depth_points(&mm, info, &options.depth_mount)) {
                    Ok(points) => core.on_ranges(t, &points)?,
                    Err(e) => once.warn(format!("{}: {e}", topics.depth.as_deref().unwrap_or(""))),
                }
            }
        }
        // Is a tick due?
        let tick_at = if let Some(sub) = &clocks {
            for c in take_all(sub)? {
                let t = c.clock.as_secs_f64();
                if sim_clock.is_some_and(|old| t < old) {
                    // The simulator restarted its clock: start timing afresh.
                    next_tick_s = None;
                    due = None;
                    newest_stamp = f64::NEG_INFINITY;
                }
                sim_clock = Some(t);
                // Half a period of slack: a simulator's clock in f32 steps rounds either way.
                if next_tick_s.is_none_or(|n| t >= n - period / 2.0) {
                    due = Some((t, Instant::now()));
                    next_tick_s = Some(t + period);
                }
            }
            match due {
                Some((t, since))
                    if newest_stamp >= t - 1e-9 || since.elapsed() >= options.sim_image_wait =>
                {
                    due = None;
                    Some(t)
                }
                _ => None,
            }
        } else {
            let next = *next_tick_s.get_or_insert(now_wall);
            (now_wall >= next).then(|| {
                // Keep the phase; skip ticks missed while the policy ran.
                let mut n = next + period;
                while n <= now_wall {
                    n += period;
                }
                next_tick_s = Some(n);
                now_wall
            })
        };
        let Some(now_s) = tick_at else {
            std::thread::sleep(Duration::from_micros(500));
            continue;
        };
        // The parameter once a tick, not every pass of the input loop (a lock and a copy).
        let p = ros.prompt_parameter();
        if p != parameter {
            if let Some(p) = &p {
                core.set_prompt(p);
            }
            parameter = p;
        }
        let out = core.tick(now_s);
        publish(&cmd_vel, out.twist, &topics.cmd_vel)?;
        if let Some(path) = out.path {
            publish(&paths, path, &topics.path)?;
        }
        let text = out.status.to_string();
        if let Status::Error(e) = &out.status {
            once.warn(e.clone());
        }
        publish(&status, StringMsg { data: text.clone() }, &topics.status)?;
        if text != last_status {
            eprintln!("lelan ros2: {text}");
            last_status = text;
        }
        ticks += 1;
        if options.max_ticks.is_some_and(|m| ticks >= m) {
            break;
        }
    }
    // Leave the robot standing.
    publish(&cmd_vel, Twist::default(), &topics.cmd_vel)?;
    publish(
        &status,
        StringMsg {
            data: "stopped: shut down".into(),
        },
        &topics.status,
    )?;
    // Give the reliable writers a moment to deliver the last samples.
    std::thread::sleep(Duration::from_millis(200));
    Ok(())
}

/// A header stamp, or the receipt time for drivers that leave it zero.
fn stamp_or(stamp_s: f64, receipt_s: f64) -> f64 {
    if stamp_s > 0.0 { stamp_s } else { receipt_s }
}
