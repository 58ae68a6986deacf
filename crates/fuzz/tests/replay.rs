//! Every kept fuzz input through its target, and a short deterministic mutation round per
//! target: the CI smoke run of the fuzz targets (libFuzzer itself runs under `cargo +nightly
//! fuzz` in `fuzz/`, see fuzz/README.md).

use std::path::{Path, PathBuf};

use lelan_fuzz::TARGETS;

fn fuzz_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz")
}

fn inputs(kind: &str, target: &str) -> Vec<(PathBuf, Vec<u8>)> {
    let dir = fuzz_dir().join(kind).join(target);
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Vec::new();
    };
    let mut paths: Vec<PathBuf> = entries.filter_map(|e| Some(e.ok()?.path())).collect();
    paths.sort();
    paths
        .into_iter()
        .filter(|p| p.is_file())
        .map(|p| {
            let bytes = std::fs::read(&p).expect("readable input");
            (p, bytes)
        })
        .collect()
}

/// Runs `f` on `data`, turning a panic into an error that names the input.
fn check(name: &str, f: fn(&[u8]), data: &[u8], what: &str) -> Result<(), String> {
    std::panic::catch_unwind(|| f(data)).map_err(|e| {
        let why = e
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_default();
        let hex: String = data.iter().take(256).map(|b| format!("{b:02x}")).collect();
        format!("{name}: {what} ({} bytes, first: {hex}): {why}", data.len())
    })
}

#[test]
fn every_kept_input_passes_its_target() {
    let mut failures = Vec::new();
    for &(name, f) in TARGETS {
        let corpus = inputs("corpus", name);
        assert!(!corpus.is_empty(), "fuzz/corpus/{name} holds no seed");
        for (path, data) in corpus.iter().chain(&inputs("regressions", name)) {
            if let Err(e) = check(name, f, data, &path.display().to_string()) {
                failures.push(e);
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// xorshift64*: the same mutations on every run.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// One to four of: flip a bit, set a byte to an edge value, insert or delete a run, copy a run
/// of another input in, truncate.
fn mutate(rng: &mut Rng, data: &mut Vec<u8>, other: &[u8]) {
    for _ in 0..1 + rng.below(4) {
        let at = rng.below(data.len() + 1);
        match rng.below(6) {
            0 if !data.is_empty() => {
                let i = at.min(data.len() - 1);
                data[i] ^= 1 << rng.below(8);
            }
            1 if !data.is_empty() => {
                let i = at.min(data.len() - 1);
                data[i] = [0x00, 0xff, 0x7f, 0x80, b'0', b'9', b'"', b'['][rng.below(8)];
            }
            2 => {
                let n = 1 + rng.below(8);
                let b = rng.next() as u8;
                data.splice(at..at, std::iter::repeat_n(b, n));
            }
            3 if !data.is_empty() => {
                let end = (at + 1 + rng.below(16)).min(data.len());
                data.drain(at.min(data.len() - 1)..end);
            }
            4 if !other.is_empty() => {
                let from = rng.below(other.len());
                let n = (1 + rng.below(32)).min(other.len() - from);
                data.splice(at..at, other[from..from + n].iter().copied());
            }
            _ => data.truncate(at),
        }
    }
}

#[test]
fn a_short_mutation_round_on_every_target() {
    const ROUNDS: usize = 3000;
    let mut failures = Vec::new();
    for (k, &(name, f)) in TARGETS.iter().enumerate() {
        let corpus = inputs("corpus", name);
        let mut rng = Rng(0x9e37_79b9_7f4a_7c15 ^ k as u64);
        for round in 0..ROUNDS {
            let base = &corpus[rng.below(corpus.len())].1;
            let other = &corpus[rng.below(corpus.len())].1;
            let mut data = base.clone();
            mutate(&mut rng, &mut data, other);
            if let Err(e) = check(name, f, &data, &format!("mutation round {round}")) {
                failures.push(e);
                break;
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
