//! The official LeLaN dataset layout: every pickle of the fixture (plain Python, NumPy arrays
//! and scalars, protocols 2–5, an empty frame, a 0-byte file) decodes to exactly
//! expected.json, and the folder scan finds every frame.

use std::path::Path;

use lelan_data::format::official::{read_frame, scan};
use lelan_data::format::official_split::{OfficialDataset, Split, split_frames};

fn fixture() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/fixtures/official_dataset")
}

#[test]
fn every_pickle_decodes_to_expected_json() {
    let root = fixture();
    let text = std::fs::read_to_string(root.join("expected.json")).expect("expected.json");
    let expected: serde_json::Map<String, serde_json::Value> =
        serde_json::from_str(&text).expect("JSON");
    assert!(expected.len() >= 11);
    for (rel, want) in &expected {
        let got = read_frame(&root.join(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"));
        let got = serde_json::to_value(&got).expect("serialise");
        assert_eq!(&got, want, "{rel}");
    }
}

#[test]
fn scan_reads_the_flat_and_the_sequence_layouts() {
    let root = fixture();
    let report = scan(&root, true).expect("no corrupt pickles in the fixture");
    // 11 pickles: 2 empty (one 0-byte, one empty list is a frame without objects).
    let n_pickles = walk_count(&root);
    assert_eq!(report.frames.len() + report.empty.len(), n_pickles);
    assert_eq!(report.empty.len(), 1, "{:?}", report.empty);
    assert!(report.corrupt.is_empty() && report.missing_image.is_empty());
    let sequences: std::collections::BTreeSet<&str> =
        report.frames.iter().map(|f| f.sequence.as_str()).collect();
    assert_eq!(
        sequences.into_iter().collect::<Vec<_>>(),
        vec!["flat", "walk_a", "walk_b"]
    );
    assert!(report.frames.iter().all(|f| f.image.exists()));
}

fn walk_count(dir: &Path) -> usize {
    std::fs::read_dir(dir)
        .map(|entries| {
            entries
                .filter_map(|e| e.ok().map(|e| e.path()))
                .map(|p| {
                    if p.is_dir() {
                        walk_count(&p)
                    } else {
                        usize::from(p.extension().is_some_and(|e| e == "pkl"))
                    }
                })
                .sum()
        })
        .unwrap_or(0)
}

#[test]
fn a_corrupt_pickle_is_counted_not_fatal_unless_strict() {
    let dir = lelan_tests::scratch_dir("official-corrupt");
    let seq = dir.join("seq");
    std::fs::create_dir_all(seq.join("pickle")).expect("mkdir");
    std::fs::create_dir_all(seq.join("image")).expect("mkdir");
    std::fs::copy(
        fixture().join("walk_a/pickle/00000000.pkl"),
        seq.join("pickle/00000000.pkl"),
    )
    .expect("copy");
    std::fs::copy(
        fixture().join("walk_a/image/00000000.jpg"),
        seq.join("image/00000000.jpg"),
    )
    .expect("copy");
    std::fs::write(
        seq.join("pickle/00000001.pkl"),
        b"\x80\x04\x95\x10\x00\x00\x00not a pickle",
    )
    .expect("write");
    let report = scan(&dir, false).expect("lenient scan");
    assert_eq!((report.frames.len(), report.corrupt.len()), (1, 1));
    assert!(report.corrupt[0].path.ends_with("00000001.pkl"));
    assert!(scan(&dir, true).is_err());
}

#[test]
fn splits_follow_the_official_rules_on_the_fixture_folders() {
    let root = fixture();
    let report = scan(&root, true).expect("scan");
    let walks: Vec<_> = report
        .frames
        .iter()
        .filter(|f| f.sequence.starts_with("walk"))
        .cloned()
        .collect();
    let names = |v: Vec<&lelan_data::format::official::Frame>| {
        v.iter()
            .map(|f| format!("{}/{}", f.sequence, f.index))
            .collect::<Vec<_>>()
    };
    // walk_a has 3 pickles, walk_b 4 (one 0-byte): frames 0 … n_files − 4 keep walk_b/0 only.
    // SACSoN: the last sequence (walk_b) is the test set.
    assert_eq!(
        names(split_frames(
            OfficialDataset::Sacson,
            &root,
            &walks,
            Split::Test
        )),
        ["walk_b/0"]
    );
    assert!(split_frames(OfficialDataset::Sacson, &root, &walks, Split::Train).is_empty());
    // GO Stanford 2: int(0.1 · 2) = 0 test sequences.
    assert!(split_frames(OfficialDataset::GoStanford2, &root, &walks, Split::Test).is_empty());
    assert_eq!(
        names(split_frames(
            OfficialDataset::GoStanford2,
            &root,
            &walks,
            Split::Train
        )),
        ["walk_b/0"]
    );
    // GO Stanford 4 on the flat folder: 4 image entries, usable n < 4 − 8: nothing, as coded.
    let flat = scan(&root.join("flat"), true).expect("scan flat");
    assert_eq!(
        flat.frames.len(),
        4,
        "frame 3 is an empty list: a frame without objects"
    );
    assert!(
        split_frames(
            OfficialDataset::GoStanford4,
            &root.join("flat"),
            &flat.frames,
            Split::Train
        )
        .is_empty()
    );
}

#[test]
fn batches_from_the_fixture_have_the_policy_shapes_and_mirror_with_the_flip() {
    use lelan_data::batch::{SampleRng, Sampler, SamplerConfig};
    let root = fixture();
    let report = scan(&root, true).expect("scan");
    let sampler = Sampler::new(report.frames.iter().collect(), SamplerConfig::default());
    let mut rng = SampleRng(11);
    let draws: Vec<_> = (0..4)
        .map(|_| sampler.draw(&mut rng).expect("draw"))
        .collect();
    let device = lelan_tests::device();
    let batch = sampler
        .assemble(&draws, Some(96), &device)
        .expect("assemble");
    assert_eq!(batch.image.dims(), [4, 3, 224, 224]);
    assert_eq!(
        batch.history.as_ref().map(|h| h.dims()),
        Some([4, 6, 96, 96])
    );
    let targets = lelan_tests::values(batch.target_m.clone());
    for (d, t) in draws.iter().zip(targets.chunks(2)) {
        assert!((t[0] - d.target_m.0).abs() < 1e-6 && (t[1] - d.target_m.1).abs() < 1e-6);
    }
    // The same draw with the flip toggled: mirrored image, negated x.
    let mut flipped = draws[0].clone();
    flipped.flip = !flipped.flip;
    flipped.target_m.0 = -flipped.target_m.0;
    let a = sampler.assemble(&draws[..1], None, &device).expect("a");
    let b = sampler.assemble(&[flipped], None, &device).expect("b");
    let mirrored = lelan_tests::values(b.image.flip([3]));
    let original = lelan_tests::values(a.image);
    let worst = original
        .iter()
        .zip(&mirrored)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    assert!(worst < 1e-6, "flipped image is not the mirror: {worst}");
    assert_eq!(
        lelan_tests::values(b.target_m)[0],
        -lelan_tests::values(a.target_m)[0]
    );
}
