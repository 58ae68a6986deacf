//! A full disk: `lelan label` and `lelan train` writing into a small tmpfs (mounted in a
//! private mount namespace with `unshare`, so no root is needed and nothing outlives the
//! test) stop with an error that names the file they could not write; what they wrote before
//! stays readable, and a resumed run on a roomy disk ends with exactly the files of a run that
//! never ran out of space.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn lelan() -> Command {
    Command::new(env!("CARGO_BIN_EXE_lelan"))
}

fn scratch(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lelan_full_disk_{tag}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

/// Runs `lelan <args>` with `mount` a tmpfs of `size` (e.g. `300k`), then copies `mount`'s
/// contents to `copy` (the tmpfs goes with the namespace).
fn on_small_disk(mount: &Path, size: &str, args: &[String], copy: &Path) -> Output {
    std::fs::create_dir_all(mount).expect("mount point");
    let script = r#"mount -t tmpfs -o "size=$2" tmpfs "$1" || exit 90
cd "$1" || exit 91
shift 3
"$LELAN" "$@"; status=$?
cp -a "$MNT/." "$COPY" || exit 92
exit $status"#;
    // A user namespace maps us to root for the mount; where those are off, root can still
    // make a private mount namespace.
    let run = |flags: &str| {
        Command::new("unshare")
            .args([flags, "sh", "-c", script, "sh"])
            .arg(mount)
            .arg(size)
            .arg("--")
            .args(args)
            .env("LELAN", env!("CARGO_BIN_EXE_lelan"))
            .env("MNT", mount)
            .env("COPY", copy)
            .output()
            .expect("unshare runs")
    };
    let mut out = run("-rm");
    if String::from_utf8_lossy(&out.stderr).starts_with("unshare:") {
        out = run("-m");
    }
    let code = out.status.code();
    assert!(
        !matches!(code, Some(90..=92)),
        "the tmpfs could not be set up ({code:?}; `unshare -rm` or, as root, `unshare -m`): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn files(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut dirs = vec![root.to_path_buf()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).expect("dir").flatten() {
            let p = e.path();
            if p.is_dir() {
                dirs.push(p);
            } else {
                let rel = p.strip_prefix(root).expect("inside").to_path_buf();
                out.insert(rel, std::fs::read(&p).expect("file"));
            }
        }
    }
    out
}

fn same_files(a: &Path, b: &Path, skip: &[&str]) {
    let keep = |m: BTreeMap<PathBuf, Vec<u8>>| -> BTreeMap<PathBuf, Vec<u8>> {
        m.into_iter()
            .filter(|(p, _)| !skip.iter().any(|s| p.to_string_lossy().ends_with(s)))
            .collect()
    };
    let (fa, fb) = (keep(files(a)), keep(files(b)));
    assert_eq!(
        fa.keys().collect::<Vec<_>>(),
        fb.keys().collect::<Vec<_>>(),
        "{} and {} hold other files",
        a.display(),
        b.display()
    );
    for (p, bytes) in &fa {
        assert!(fb[p] == *bytes, "{} differs", p.display());
    }
}

fn no_space(out: &Output, what: &str) -> String {
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        !out.status.success(),
        "{what} on a full disk must fail: {err}"
    );
    assert!(
        err.contains("No space left on device"),
        "{what} says the disk is full: {err}"
    );
    err
}

#[test]
fn a_full_disk_stops_labeling_and_training_with_the_file_named_and_nothing_lost() {
    let dir = scratch("run");
    let walks: Vec<String> = (0..3)
        .map(|s| {
            let walk = dir.join(format!("walks/w{s}"));
            let status = lelan()
                .args([
                    "sim",
                    "walk",
                    "--seed",
                    &s.to_string(),
                    "--carrier",
                    "robot",
                ])
                .args(["--frames", "30", "--size", "96", "--clutter", "3", "--out"])
                .arg(&walk)
                .status()
                .expect("lelan sim walk");
            assert!(status.success());
            walk.display().to_string()
        })
        .collect();
    let walks = walks.join(",");

    // Labeling: the straight run, then one into 150 kB.
    let straight = dir.join("straight");
    let status = lelan()
        .args(["label", "--walk", &walks, "--image-format", "png", "--out"])
        .arg(&straight)
        .status()
        .expect("lelan label");
    assert!(status.success());
    let full = files(&straight).values().map(Vec::len).sum::<usize>();
    assert!(
        full > 300_000,
        "the dataset ({full} bytes) is larger than the disk"
    );
    let (mount, copy) = (dir.join("mnt_label"), dir.join("label_copy"));
    std::fs::create_dir_all(&copy).expect("copy dir");
    let args: Vec<String> = [
        "label",
        "--walk",
        &walks,
        "--image-format",
        "png",
        "--out",
        "ds",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let out = on_small_disk(&mount, "150k", &args, &copy);
    let err = no_space(&out, "lelan label");
    assert!(err.contains("ds/"), "the error names the file: {err}");
    // What was written before reads as a dataset, checksums and all.
    let partial = lelan_data::format::ours::read_dataset(&copy.join("ds"), true, true)
        .expect("the partial dataset reads strictly");
    assert!(
        !partial.records.is_empty(),
        "some frames were labeled before the disk filled"
    );
    // Resumed on a roomy disk, it ends as the straight run.
    let status = lelan()
        .args(["label", "--walk", &walks, "--image-format", "png", "--out"])
        .arg(copy.join("ds"))
        .status()
        .expect("lelan label");
    assert!(status.success());
    same_files(&straight, &copy.join("ds"), &[]);

    // Training: a checkpoint (46 MB) and the policy (15 MB) fit in 80 MB once; the second
    // checkpoint's temporary file does not.
    let run = |out_dir: &str| {
        format!(
            "out_dir = \"{out_dir}\"\nevery = 4\nvalidation_batches = 1\ngrounding_frames = 0\n\
             [trainer]\npreset = \"tiny\"\nbatch_size = 4\ntotal_steps = 8\nwarmup_steps = 2\nseed = 3\n\
             [[dataset]]\nkind = \"ours\"\npath = \"{}\"\nheld_out = 0.2\n",
            straight.display()
        )
    };
    std::fs::write(dir.join("straight.toml"), run("train_straight")).expect("run file");
    let status = lelan()
        .arg("train")
        .arg("--config")
        .arg(dir.join("straight.toml"))
        .status()
        .expect("lelan train");
    assert!(status.success());
    // Every row of the log, with or without validation, has the header's columns.
    let metrics = std::fs::read_to_string(dir.join("train_straight/metrics.csv")).expect("log");
    let columns: Vec<usize> = metrics.lines().map(|l| l.split(',').count()).collect();
    assert_eq!(columns.len(), 9, "header and 8 steps");
    assert!(columns.iter().all(|c| *c == columns[0]), "{columns:?}");
    let (mount, copy) = (dir.join("mnt_train"), dir.join("train_copy"));
    std::fs::create_dir_all(&copy).expect("copy dir");
    std::fs::write(
        dir.join("small.toml"),
        run(&mount.join("out").display().to_string()),
    )
    .expect("run file");
    let args: Vec<String> = vec![
        "train".into(),
        "--config".into(),
        dir.join("small.toml").display().to_string(),
    ];
    let out = on_small_disk(&mount, "80m", &args, &copy);
    let err = no_space(&out, "lelan train");
    assert!(
        err.contains("checkpoint"),
        "the error names the checkpoint: {err}"
    );
    // The step-4 checkpoint is intact: resumed on a roomy disk, the run ends as the straight
    // one, byte for byte (the loss chart aside, it is drawn from the same numbers).
    std::fs::write(
        dir.join("resume.toml"),
        run(&copy.join("out").display().to_string()),
    )
    .expect("run file");
    let status = lelan()
        .args(["train", "--resume", "--config"])
        .arg(dir.join("resume.toml"))
        .status()
        .expect("lelan train --resume");
    assert!(status.success());
    same_files(
        &dir.join("train_straight"),
        &copy.join("out"),
        &["checkpoint.safetensors"],
    );
    // The checkpoint: the same tensors (its optimiser state names parameters by per-process
    // ids, as crates/cli/tests/kill_resume.rs explains).
    let tensors = |d: &Path| {
        let mut f =
            lelan_model::weights::read_file(&d.join("checkpoint.safetensors")).expect("checkpoint");
        f.tensors.remove("__optimizer_burnpack");
        f.tensors
    };
    assert_eq!(
        tensors(&dir.join("train_straight")),
        tensors(&copy.join("out"))
    );
    let _ = std::fs::remove_dir_all(&dir);
}
