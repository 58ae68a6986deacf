//! `lelan eval` runs the benchmark's episodes whatever the camera: with a 128-pixel camera it
//! lists the episodes of the 96-pixel tables (a draw with the 128-pixel camera would give others
//! from seed 0 on: `the_benchmark_draws_its_episodes_with_the_96_pixel_camera`), and driving
//! blind, which ignores the image, ends each of them as it does at 96.

use std::path::Path;
use std::process::Command;

/// `lelan eval` of the blind baseline on seed 0's wide start, camera side `size`; its eval.json.
fn eval_straight(out: &Path, size: usize) -> serde_json::Value {
    let status = Command::new(env!("CARGO_BIN_EXE_lelan"))
        .args([
            "eval",
            "--baselines",
            "straight",
            "--seeds",
            "1",
            "--start",
            "wide",
        ])
        .args(["--pictures", "0", "--size", &size.to_string(), "--out"])
        .arg(out)
        .output()
        .expect("run lelan eval");
    assert!(
        status.status.success(),
        "lelan eval --size {size}: {}",
        String::from_utf8_lossy(&status.stderr)
    );
    let text = std::fs::read_to_string(out.join("eval.json")).expect("eval.json");
    serde_json::from_str(&text).expect("eval.json parses")
}

#[test]
fn eval_at_another_camera_size_runs_the_same_episodes() {
    let dir = std::env::temp_dir().join(format!("lelan_eval_camera_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let at_96 = eval_straight(&dir.join("96"), 96);
    let at_128 = eval_straight(&dir.join("128"), 128);
    let block = |v: &serde_json::Value| v[0].clone();
    let (a, b) = (block(&at_96), block(&at_128));
    assert_eq!(a["start"], "wide");
    let episodes = a["episodes"].as_array().expect("episode list");
    assert!(episodes.len() > 40, "{} episodes", episodes.len());
    let other = b["episodes"].as_array().expect("episode list");
    let differing: Vec<usize> = (0..episodes.len().max(other.len()))
        .filter(|&i| episodes.get(i) != other.get(i))
        .collect();
    assert!(
        differing.is_empty(),
        "{} of {} episodes differ at 128 px, first {:?}",
        differing.len(),
        episodes.len(),
        differing.first().map(|&i| (&episodes[i], other.get(i)))
    );
    let successes = |v: &serde_json::Value| v["methods"][0]["successes"].clone();
    assert_eq!(successes(&a).as_array().map(Vec::len), Some(episodes.len()));
    assert_eq!(successes(&a), successes(&b));
    let _ = std::fs::remove_dir_all(&dir);
}
