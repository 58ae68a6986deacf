//! `lelan ros2` and `lelan act --bag` against implementations nobody here wrote: Eclipse
//! Cyclone DDS (PyPI `cyclonedds`) publishing the camera and prompt and reading the command
//! and path, and a rosbag2 MCAP file written by `rosbags` (PyPI). Both run from a Python
//! virtual environment, `target/interop-venv` (made by `.ci/run`, or here when missing, from
//! PyPI), or the interpreter `LELAN_INTEROP_PYTHON` names.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;

use burn::tensor::Device;
use image::RgbImage;
use lelan_infer::{Action, Controller, ControllerConfig, LoadOptions, Policy};

/// What `.ci/run` installs, pinned.
const PACKAGES: [&str; 2] = ["cyclonedds==11.0.1", "rosbags==0.11.9"];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn weights() -> PathBuf {
    root().join("weights/tiny.safetensors")
}

/// The interop interpreter, making the environment once if it is missing.
fn python() -> &'static Path {
    static PYTHON: OnceLock<PathBuf> = OnceLock::new();
    PYTHON.get_or_init(|| {
        if let Some(p) = std::env::var_os("LELAN_INTEROP_PYTHON") {
            return PathBuf::from(p);
        }
        let venv = root().join("target/interop-venv");
        let python = venv.join("bin/python");
        let ready = |p: &Path| {
            Command::new(p)
                .args(["-c", "import cyclonedds.domain, rosbags.rosbag2"])
                .stderr(Stdio::null())
                .status()
                .is_ok_and(|s| s.success())
        };
        if !ready(&python) {
            let made = Command::new("python3")
                .args(["-m", "venv"])
                .arg(&venv)
                .status()
                .is_ok_and(|s| s.success());
            let installed = made
                && Command::new(&python)
                    .args(["-m", "pip", "install", "-q"])
                    .args(PACKAGES)
                    .status()
                    .is_ok_and(|s| s.success());
            assert!(
                installed && ready(&python),
                "no interop environment: `python3 -m venv target/interop-venv && target/interop-venv/bin/pip install {}` (what .ci/run does) failed",
                PACKAGES.join(" ")
            );
        }
        python
    })
}

fn picture() -> RgbImage {
    RgbImage::from_fn(96, 72, |x, y| {
        if x > 60 && (20..60).contains(&y) {
            image::Rgb([210, 40, 40])
        } else {
            image::Rgb([(x * 2) as u8, (y * 3) as u8, 110])
        }
    })
}

fn action(image: &RgbImage, prompt: &str) -> Action {
    Policy::load(&weights(), &LoadOptions::default(), &Device::flex())
        .expect("weights")
        .act_rgb(image, None, prompt)
        .expect("acts")
}

/// The first command the node sends for `action`: first step, clamped keeping the radius.
fn command(action: &Action) -> (f64, f64) {
    let c = Controller::new(ControllerConfig::default()).tick(0.0, Some(&action.prediction(0.0)));
    assert!(c.stop.is_none(), "{:?}", c.stop);
    (c.v_mps, c.w_radps)
}

struct Killed(std::process::Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lelan_interop_{tag}_{}", std::process::id()));
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

#[test]
fn cyclone_dds_drives_the_node_and_reads_its_twist_and_path() {
    let python = python();
    let dir = temp_dir("cyclone");
    let img = picture();
    let raw = dir.join("frame.rgb");
    std::fs::write(&raw, img.as_raw()).expect("frame");
    let prompt = "go to the red chair";
    let want = action(&img, prompt);
    let domain = "74";
    let _node = Killed(
        Command::new(env!("CARGO_BIN_EXE_lelan"))
            .arg("ros2")
            .arg("--weights")
            .arg(weights())
            .env("ROS_DOMAIN_ID", domain)
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("node"),
    );
    // Cyclone on loopback only, finding RustDDS by unicast to 127.0.0.1.
    let cyclone = r#"<CycloneDDS><Domain Id="any"><General><Interfaces><NetworkInterface name="lo" multicast="false"/></Interfaces><AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex><Peers><Peer address="127.0.0.1"/></Peers></Discovery></Domain></CycloneDDS>"#;
    let out = Command::new(python)
        .arg(root().join("tests/interop/cyclone_peer.py"))
        .args([
            domain,
            raw.to_str().expect("utf-8 path"),
            "96",
            "72",
            prompt,
            "30",
        ])
        .env("CYCLONEDDS_URI", cyclone)
        .output()
        .expect("cyclone peer runs");
    let _ = std::fs::remove_dir_all(&dir);
    assert!(
        out.status.success(),
        "cyclone peer: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json line");
    let twists = got["twists"].as_array().expect("twists");
    let moving: Vec<(f64, f64)> = twists
        .iter()
        .map(|t| {
            (
                t[0].as_f64().unwrap_or(f64::NAN),
                t[5].as_f64().unwrap_or(f64::NAN),
            )
        })
        .filter(|t| *t != (0.0, 0.0))
        .collect();
    assert!(moving.len() >= 3, "Cyclone read moving Twists: {got}");
    let (v, w) = command(&want);
    for t in &moving {
        assert_eq!(
            *t,
            (v, w),
            "the Twist Cyclone reads is the policy's command"
        );
    }
    let path = &got["paths"][0];
    assert_eq!(path["frame_id"], "base_link");
    let points = path["points"].as_array().expect("points");
    assert_eq!(points.len(), want.x_m.len());
    for (p, (x, z)) in points.iter().zip(want.x_m.iter().zip(&want.z_m)) {
        // Robot frame (REP 103): forward = camera z, left = −camera x.
        assert_eq!(p[0].as_f64(), Some(*z as f64));
        assert_eq!(p[1].as_f64(), Some(-*x as f64));
    }
}

#[test]
fn a_bag_from_rosbags_replays_through_the_policy_and_a_cut_one_is_refused() {
    let python = python();
    let dir = temp_dir("bag");
    let img = picture();
    let raw = dir.join("frame.rgb");
    std::fs::write(&raw, img.as_raw()).expect("frame");
    let png = dir.join("frame.png");
    img.save(&png).expect("png");
    let bag_dir = dir.join("bag");
    let status = Command::new(python)
        .arg(root().join("tests/interop/write_bag.py"))
        .arg(&bag_dir)
        .args([raw.to_str().expect("utf-8"), "96", "72", "12"])
        .arg(&png)
        .status()
        .expect("rosbags writer runs");
    assert!(status.success(), "rosbags wrote the bag");
    let mcap = std::fs::read_dir(&bag_dir)
        .expect("bag folder")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.extension().is_some_and(|x| x == "mcap"))
        .expect("an .mcap file in the bag folder");
    let prompt = "go to the red chair";
    let (v, w) = command(&action(&img, prompt));
    for topic in ["/camera/image_raw", "/camera/compressed"] {
        let out_dir = dir.join(topic.replace('/', "_"));
        let out = Command::new(env!("CARGO_BIN_EXE_lelan"))
            .args(["act", "--weights"])
            .arg(weights())
            .arg("--bag")
            .arg(&mcap)
            .args([
                "--image-topic",
                topic,
                "--prompt",
                prompt,
                "--draw-every",
                "5",
            ])
            .arg("--out")
            .arg(&out_dir)
            .output()
            .expect("lelan act runs");
        assert!(
            out.status.success(),
            "{topic}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let csv = std::fs::read_to_string(out_dir.join("commands.csv")).expect("commands.csv");
        let rows: Vec<Vec<String>> = csv
            .lines()
            .skip(1)
            .map(|l| l.split(',').map(str::to_string).collect())
            .collect();
        // 12 frames 0.1 s apart at 10 Hz: one tick per frame, each on a new frame.
        assert_eq!(rows.len(), 12, "{topic}: {csv}");
        for (k, r) in rows.iter().enumerate() {
            assert_eq!(r[2], k.to_string(), "{topic}: tick {k} acts on frame {k}");
            let got: (f64, f64) = (r[4].parse().expect("v"), r[5].parse().expect("w"));
            // The CSV keeps 6 decimals.
            assert!(
                (got.0 - v).abs() < 1e-6 && (got.1 - w).abs() < 1e-6,
                "{topic} tick {k}: {got:?} against {:?}",
                (v, w)
            );
        }
        let pictures = std::fs::read_dir(out_dir.join("frames"))
            .expect("frames")
            .count();
        assert_eq!(
            pictures, 3,
            "{topic}: every 5th acted frame drawn (0, 5, 10)"
        );
    }
    // Cut the file short: refused, with where it ends.
    let bytes = std::fs::read(&mcap).expect("bag");
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).expect("cut");
    let out = Command::new(env!("CARGO_BIN_EXE_lelan"))
        .args(["act", "--weights"])
        .arg(weights())
        .arg("--bag")
        .arg(&cut)
        .args(["--prompt", prompt, "--out"])
        .arg(dir.join("cut_out"))
        .output()
        .expect("lelan act runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a cut bag is refused");
    assert!(
        err.contains("truncated") && err.contains(&format!("byte {}", bytes.len() * 2 / 3)),
        "{err}"
    );
    // A topic the bag lacks names the ones it has.
    let out = Command::new(env!("CARGO_BIN_EXE_lelan"))
        .args(["act", "--weights"])
        .arg(weights())
        .arg("--bag")
        .arg(&mcap)
        .args(["--image-topic", "/nope", "--prompt", prompt, "--out"])
        .arg(dir.join("nope_out"))
        .output()
        .expect("lelan act runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("/nope") && err.contains("/camera/image_raw"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
