//! `lelan label` and `lelan train` killed with SIGKILL at random points and restarted end with
//! exactly the dataset and the weights of an uninterrupted run, and leave nothing behind that
//! a later run could take for a finished file.
//!
//! The kills land wherever the clock puts them (delays drawn from a fixed seed), so some fall
//! inside an image, label-line or checkpoint write; a kill that left a temporary file behind is
//! counted as one that hit a write. Whatever they hit, the final files must match.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn lelan() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_lelan"));
    c.stdout(Stdio::null()).stderr(Stdio::null());
    c
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lelan-kill-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    std::fs::create_dir_all(&dir).expect("scratch folder");
    dir
}

/// Every file under `root`, relative path → bytes (no run may be writing).
fn files(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    names(root)
        .into_iter()
        .map(|rel| {
            let bytes = std::fs::read(root.join(&rel))
                .unwrap_or_else(|e| panic!("reading {}: {e}", rel.display()));
            (rel, bytes)
        })
        .collect()
}

/// Every file name under `root`, relative (files may come and go while a run writes).
fn names(root: &Path) -> std::collections::BTreeSet<PathBuf> {
    let mut out = std::collections::BTreeSet::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for path in entries.flatten().map(|e| e.path()) {
            if path.is_dir() {
                stack.push(path);
            } else if let Ok(rel) = path.strip_prefix(root) {
                out.insert(rel.to_path_buf());
            }
        }
    }
    out
}

/// xorshift64*: the kill delays, the same sequence on every run.
struct Delays(u64);

impl Delays {
    fn next_ms(&mut self, from: u64, to: u64) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        from + self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) % (to - from)
    }
}

/// Runs `command()` until it exits by itself, killing it after each delay first: `kills`
/// times (or until it finishes on its own). Returns how many kills landed and how many of
/// them left a temporary file (a name `is_temporary` accepts) under `out`.
fn kill_until_done(
    mut command: impl FnMut() -> Command,
    kills: usize,
    delays_ms: (u64, u64),
    out: &Path,
    is_temporary: impl Fn(&Path) -> bool,
) -> (usize, usize) {
    let mut delays = Delays(0x5eed_1e1a_u64);
    let (mut landed, mut in_write) = (0, 0);
    let mut left = std::collections::BTreeSet::new();
    let temporaries = |out: &Path| -> std::collections::BTreeSet<PathBuf> {
        names(out).into_iter().filter(|p| is_temporary(p)).collect()
    };
    for _ in 0..kills {
        let mut child = command().spawn().expect("lelan starts");
        let deadline =
            Instant::now() + Duration::from_millis(delays.next_ms(delays_ms.0, delays_ms.1));
        let finished = loop {
            if let Some(status) = child.try_wait().expect("child status") {
                assert!(status.success(), "a run exited with {status}");
                break true;
            }
            if Instant::now() >= deadline {
                break false;
            }
            std::thread::sleep(Duration::from_millis(2));
        };
        if finished {
            return (landed, in_write);
        }
        child.kill().expect("SIGKILL");
        child.wait().expect("reaped");
        landed += 1;
        // A temporary file that was not there after the previous kill: this one hit a write.
        let now = temporaries(out);
        if now.difference(&left).next().is_some() {
            in_write += 1;
        }
        left = now;
    }
    let status = command().status().expect("lelan runs");
    assert!(status.success(), "the last run exited with {status}");
    (landed, in_write)
}

fn temporary_name(p: &Path) -> bool {
    let name = p
        .file_name()
        .map(|n| n.to_string_lossy())
        .unwrap_or_default();
    name.starts_with('.') || name.contains(".tmp") || name.contains(".part")
}

#[test]
fn killed_labeling_and_training_end_as_uninterrupted_runs() {
    let dir = scratch("resume");
    // Eight walks of 40 frames at 224×224: about ten seconds of labeling on two cores.
    let walks: Vec<PathBuf> = (0..8)
        .map(|s| {
            let walk = dir.join(format!("walks/w{s}"));
            let scene = ["office", "entrance_hall", "home", "outside"][s % 4];
            let status = lelan()
                .args(["sim", "walk", "--seed", &s.to_string(), "--scene", scene])
                .args(["--carrier", "robot", "--frames", "40", "--size", "224"])
                .arg("--out")
                .arg(&walk)
                .status()
                .expect("lelan sim walk");
            assert!(status.success());
            walk
        })
        .collect();
    let walk_list = walks
        .iter()
        .map(|w| w.display().to_string())
        .collect::<Vec<_>>()
        .join(",");
    let label = |out: &Path| {
        let mut c = lelan();
        c.args(["label", "--walk", &walk_list])
            .arg("--out")
            .arg(out);
        c
    };
    let straight = dir.join("straight");
    assert!(label(&straight).status().expect("lelan label").success());
    let killed = dir.join("killed");
    let (label_kills, label_in_write) =
        kill_until_done(|| label(&killed), 20, (15, 200), &killed, temporary_name);
    eprintln!("lelan label: {label_kills} kills, {label_in_write} left a temporary file");
    assert!(label_kills >= 20, "only {label_kills} kills landed");
    let (a, b) = (files(&straight), files(&killed));
    assert_eq!(
        a.keys().collect::<Vec<_>>(),
        b.keys().collect::<Vec<_>>(),
        "the killed dataset holds other files"
    );
    for (path, bytes) in &a {
        assert!(b[path] == *bytes, "{} differs", path.display());
    }

    // Training on that dataset: 160 steps, a checkpoint every 4.
    let run_file = |name: &str| {
        let path = dir.join(format!("{name}.toml"));
        std::fs::write(
            &path,
            format!(
                "out_dir = \"{name}\"\nevery = 4\nvalidation_batches = 1\ngrounding_frames = 0\n\
                 [trainer]\npreset = \"tiny\"\nbatch_size = 8\ntotal_steps = 160\nwarmup_steps = 4\nseed = 3\n\
                 collision_weight = 10.0\n[[dataset]]\nkind = \"ours\"\npath = \"straight\"\nheld_out = 0.2\n"
            ),
        )
        .expect("run file");
        path
    };
    let (plain, resumed) = (run_file("train_straight"), run_file("train_killed"));
    assert!(
        lelan()
            .arg("train")
            .arg("--config")
            .arg(&plain)
            .status()
            .expect("lelan train")
            .success()
    );
    let out = dir.join("train_killed");
    let train = || {
        let mut c = lelan();
        c.arg("train").arg("--config").arg(&resumed);
        if out.join("checkpoint.safetensors").exists() {
            c.arg("--resume");
        }
        c
    };
    let (train_kills, train_in_write) =
        kill_until_done(train, 20, (200, 900), &out, temporary_name);
    eprintln!("lelan train: {train_kills} kills, {train_in_write} left a temporary file");
    assert!(train_kills >= 20, "only {train_kills} kills landed");
    let straight_run = dir.join("train_straight");
    // The weights, the logs and the pictures, byte for byte.
    for name in [
        "policy.safetensors",
        "metrics.csv",
        "validation_bins.csv",
        "loss.png",
        "bearing.png",
    ] {
        let a = std::fs::read(straight_run.join(name)).expect("uninterrupted output");
        let b = std::fs::read(out.join(name)).expect("resumed output");
        assert!(a == b, "{name} differs from the uninterrupted run's");
    }
    // The checkpoint: the same tensors; its optimiser state and metadata name the parameters
    // by the ids of the process that wrote them, which differ from run to run.
    let read = |p: &Path| {
        lelan_model::weights::read_file(&p.join("checkpoint.safetensors")).expect("checkpoint")
    };
    let (mut a, mut b) = (read(&straight_run), read(&out));
    for file in [&mut a, &mut b] {
        file.tensors.remove("__optimizer_burnpack");
    }
    assert!(a.tensors.len() > 10);
    assert_eq!(a.tensors, b.tensors);
    let without_ids = |m: &BTreeMap<String, String>| {
        let mut m = m.clone();
        m.remove("param_ids");
        m
    };
    assert_eq!(without_ids(&a.metadata), without_ids(&b.metadata));
    let leftovers: Vec<_> = files(&out)
        .into_keys()
        .filter(|p| temporary_name(p))
        .collect();
    assert!(leftovers.is_empty(), "left behind: {leftovers:?}");
    std::fs::remove_dir_all(&dir).ok();
}
