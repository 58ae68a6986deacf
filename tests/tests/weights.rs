//! Weight files: the `.pth` reader against the official converter fixture, native round
//! trips, and an error that names the problem for every kind of bad file.

use std::collections::BTreeMap;
use std::path::Path;

use lelan_model::weights::{
    HostTensor, WeightError, convert_pth, load_native, load_official, native_tensors, read_file,
    save_native, to_bytes, write_atomic,
};
use lelan_model::{LelanConfig, PolicyInput};
use lelan_tests::{device, formula_weights, parity_dir, scratch_dir, values};

#[test]
fn pth_converts_to_exactly_the_expected_tensors() {
    let dir = scratch_dir("convert");
    let out = dir.join("subset.safetensors");
    let n = convert_pth(&parity_dir().join("official_subset.pth"), &out).expect("convert");
    let ours = read_file(&out).expect("read converted").tensors;
    let expected = read_file(&parity_dir().join("official_subset_expected.safetensors"))
        .expect("fixture")
        .tensors;
    assert_eq!(n, expected.len());
    assert_eq!(
        ours.keys().collect::<Vec<_>>(),
        expected.keys().collect::<Vec<_>>()
    );
    for (key, e) in &expected {
        let o = &ours[key];
        assert_eq!(o.shape, e.shape, "{key}");
        // Bit-exact: fp16 → f32 is exact, and views are gathered, not recomputed.
        let same = o
            .data
            .iter()
            .zip(&e.data)
            .all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(same, "{key}: values differ");
    }
    // The fixture has a 0-d tensor, an fp16 tensor and a transposed view.
    assert_eq!(ours["text_encoder.logit_scale"].shape, Vec::<usize>::new());
    assert!(expected.contains_key("misc.transposed_view"));
}

#[test]
fn native_save_load_is_bit_exact() {
    let dir = scratch_dir("native");
    let device = device();
    for config in [LelanConfig::tiny(), LelanConfig::tiny_col()] {
        let policy = config.init(&device);
        let path = dir.join(format!("{}.safetensors", config.name));
        save_native(&policy, &config, &path).expect("save");
        let (loaded_config, loaded) = load_native(&path, &device).expect("load");
        assert_eq!(loaded_config, config);
        lelan_tests::assert_bit_identical(
            &native_tensors(&policy),
            &native_tensors(&loaded),
            "native round trip",
        );
        // Same weights, same outputs.
        let s = config.image_size_px;
        let input = || PolicyInput {
            image: burn::tensor::Tensor::ones([1, 3, s, s], &device) * 0.3,
            text: burn::tensor::Tensor::ones([1, config.text_dim], &device) * 0.1,
            history: config.history.as_ref().map(|h| {
                burn::tensor::Tensor::ones(
                    [
                        1,
                        3 * (h.context_frames + 1),
                        h.image_size_px,
                        h.image_size_px,
                    ],
                    &device,
                ) * 0.2
            }),
        };
        assert_eq!(
            values(policy.forward(input()).v_mps),
            values(loaded.forward(input()).v_mps)
        );
    }
}

fn official_weights() -> BTreeMap<String, HostTensor> {
    formula_weights(&parity_dir().join("lelan_weights_manifest.json"))
}

fn write(dir: &Path, name: &str, tensors: &BTreeMap<String, HostTensor>) -> std::path::PathBuf {
    let path = dir.join(name);
    write_atomic(&path, &to_bytes(tensors, &Default::default())).expect("write");
    path
}

fn load_err(path: &Path, config: &LelanConfig) -> WeightError {
    match load_official(config, path, &device()) {
        Ok(_) => panic!("{} loaded although it is bad", path.display()),
        Err(e) => e,
    }
}

#[test]
fn missing_key_is_named_with_its_shape() {
    let dir = scratch_dir("missing");
    let mut w = official_weights();
    w.remove("dist_pred_net.network.2.bias");
    let e = load_err(&write(&dir, "w.safetensors", &w), &LelanConfig::official());
    assert!(
        matches!(&e, WeightError::MissingKey { key, expected, .. } if key == "dist_pred_net.network.2.bias" && expected == &vec![16]),
        "{e}"
    );
    assert!(
        e.to_string().contains("dist_pred_net.network.2.bias"),
        "{e}"
    );
}

#[test]
fn wrong_shape_names_key_and_both_shapes() {
    let dir = scratch_dir("shape");
    let mut w = official_weights();
    w.insert(
        "vision_encoder.compress_goal_enc.weight".into(),
        HostTensor::new(vec![128, 4096], vec![0.0; 128 * 4096]),
    );
    let e = load_err(&write(&dir, "w.safetensors", &w), &LelanConfig::official());
    match &e {
        WeightError::ShapeMismatch {
            key,
            expected,
            found,
            ..
        } => {
            assert_eq!(key, "vision_encoder.compress_goal_enc.weight");
            assert_eq!(expected, &vec![256, 4096]);
            assert_eq!(found, &vec![128, 4096]);
        }
        other => panic!("expected a shape mismatch, got {other}"),
    }
}

#[test]
fn truncated_file_names_the_tensor_and_byte_offsets() {
    let dir = scratch_dir("truncated");
    let path = write(&dir, "w.safetensors", &official_weights());
    let bytes = std::fs::read(&path).expect("read");
    let cut = bytes.len() / 2;
    std::fs::write(&path, &bytes[..cut]).expect("truncate");
    let e = load_err(&path, &LelanConfig::official());
    match &e {
        WeightError::Truncated {
            file_len,
            file_end,
            key,
            ..
        } => {
            assert_eq!(*file_len, cut);
            assert!(*file_end > cut, "{e}");
            assert!(!key.is_empty());
        }
        other => panic!("expected truncation, got {other}"),
    }
    // Cut inside the header: still an error, not a panic.
    std::fs::write(&path, &bytes[..20]).expect("truncate");
    assert!(matches!(
        load_err(&path, &LelanConfig::official()),
        WeightError::NotSafetensors { .. }
    ));
}

#[test]
fn a_file_that_is_not_safetensors_is_rejected() {
    let dir = scratch_dir("garbage");
    let path = dir.join("w.safetensors");
    std::fs::write(&path, b"this is a text file, not a checkpoint at all").expect("write");
    let e = load_err(&path, &LelanConfig::official());
    assert!(matches!(e, WeightError::NotSafetensors { .. }), "{e}");
    // A .pth that is not a zip archive.
    let pth = dir.join("w.pth");
    std::fs::write(&pth, b"\x80\x02}q\x00.").expect("write");
    let e = load_err(&pth, &LelanConfig::official());
    assert!(matches!(e, WeightError::Pth { .. }), "{e}");
    // A missing file names the path.
    let e = load_err(&dir.join("absent.safetensors"), &LelanConfig::official());
    assert!(
        matches!(e, WeightError::Io { .. }) && e.to_string().contains("absent.safetensors"),
        "{e}"
    );
}

#[test]
fn nan_weights_are_reported_with_key_and_index() {
    let dir = scratch_dir("nan");
    let mut w = official_weights();
    let t = w
        .get_mut("vision_encoder.film_model.residual_blocks.3.conv2.weight")
        .expect("key");
    t.data[17] = f32::NAN;
    t.data[99] = f32::INFINITY;
    let e = load_err(&write(&dir, "w.safetensors", &w), &LelanConfig::official());
    match &e {
        WeightError::NonFinite {
            key, index, count, ..
        } => {
            assert_eq!(
                key,
                "vision_encoder.film_model.residual_blocks.3.conv2.weight"
            );
            assert_eq!((*index, *count), (17, 2));
        }
        other => panic!("expected non-finite, got {other}"),
    }
}

#[test]
fn checkpoint_of_the_other_variant_says_so() {
    let dir = scratch_dir("variant");
    let col = formula_weights(&parity_dir().join("lelan_col_weights_manifest.json"));
    let e = load_err(
        &write(&dir, "col.safetensors", &col),
        &LelanConfig::official(),
    );
    assert!(
        matches!(&e, WeightError::UnexpectedKeys { .. }) && e.to_string().contains("official_col"),
        "{e}"
    );
    let e = load_err(
        &write(&dir, "lelan.safetensors", &official_weights()),
        &LelanConfig::official_col(),
    );
    assert!(
        matches!(&e, WeightError::MissingKey { .. }) && e.to_string().contains("lelan"),
        "{e}"
    );
}

#[test]
fn fp16_checkpoints_load_as_f32() {
    // Store the head's weights in fp16: the load converts and reports them.
    let dir = scratch_dir("fp16");
    let w = official_weights();
    let path = dir.join("w.safetensors");
    let mut raw: Vec<(String, Vec<u8>, Vec<usize>, safetensors::Dtype)> = Vec::new();
    for (k, t) in &w {
        if k.starts_with("dist_pred_net.") {
            let bytes = t
                .data
                .iter()
                .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
                .collect();
            raw.push((k.clone(), bytes, t.shape.clone(), safetensors::Dtype::F16));
        } else {
            raw.push((
                k.clone(),
                t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
                t.shape.clone(),
                safetensors::Dtype::F32,
            ));
        }
    }
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = raw
        .iter()
        .map(|(k, b, s, d)| {
            (
                k.clone(),
                safetensors::tensor::TensorView::new(*d, s.clone(), b).expect("view"),
            )
        })
        .collect();
    std::fs::write(
        &path,
        safetensors::serialize(views, None).expect("serialise"),
    )
    .expect("write");
    let (_, report) =
        load_official(&LelanConfig::official(), &path, &device()).expect("fp16 loads");
    assert_eq!(report.from_half, 6);
}

#[test]
fn averaged_files_hold_the_mean_of_every_tensor_and_refuse_other_networks() {
    use lelan_model::weights::{AVERAGED_FROM_KEY, average_native};
    let dir = scratch_dir("average");
    let device = device();
    let config = LelanConfig::tiny();
    // Two independent initialisations: every tensor differs between them.
    let paths: Vec<_> = (0..2)
        .map(|i| {
            let path = dir.join(format!("p{i}.safetensors"));
            save_native(&config.init(&device), &config, &path).expect("save");
            path
        })
        .collect();
    let inputs: Vec<_> = paths
        .iter()
        .map(|p| read_file(p).expect("read").tensors)
        .collect();
    let mean = average_native(&paths).expect("average");
    assert_eq!(
        mean.tensors.keys().collect::<Vec<_>>(),
        inputs[0].keys().collect::<Vec<_>>()
    );
    let mut differing = 0;
    for (key, t) in &mean.tensors {
        let (a, b) = (&inputs[0][key], &inputs[1][key]);
        assert_eq!(t.shape, a.shape, "{key}");
        for ((m, x), y) in t.data.iter().zip(&a.data).zip(&b.data) {
            // The f64 mean rounded once to f32: within half an ulp of the exact value.
            let exact = (*x as f64 + *y as f64) / 2.0;
            assert!(
                (*m as f64 - exact).abs() <= exact.abs() * f32::EPSILON as f64 / 2.0,
                "{key}: {m} is not the mean of {x} and {y}"
            );
        }
        differing += usize::from(a.data != b.data);
    }
    assert!(differing > 50, "only {differing} tensors differ");
    assert!(mean.metadata[AVERAGED_FROM_KEY].contains("p1.safetensors"));
    // The mean is a native file of the same network.
    let path = dir.join("mean.safetensors");
    write_atomic(&path, &to_bytes(&mean.tensors, &mean.metadata)).expect("write");
    let (loaded_config, _) = load_native(&path, &device).expect("load the mean");
    assert_eq!(loaded_config, config);

    // Another network: refused, naming the file.
    let other = dir.join("col.safetensors");
    let col = LelanConfig::tiny_col();
    save_native(&col.init(&device), &col, &other).expect("save");
    let e = average_native(&[paths[0].clone(), other.clone()]).expect_err("other config");
    assert!(
        matches!(&e, WeightError::BadConfig { path, .. } if path == &other),
        "{e}"
    );
    // A NaN: refused, naming the tensor and the index.
    let mut bad = inputs[1].clone();
    let key = bad.keys().next().expect("a tensor").clone();
    bad.get_mut(&key).expect("key").data[3] = f32::NAN;
    let bad_path = dir.join("nan.safetensors");
    let meta = read_file(&paths[1]).expect("read").metadata;
    write_atomic(&bad_path, &to_bytes(&bad, &meta)).expect("write");
    match average_native(&[paths[0].clone(), bad_path]) {
        Err(WeightError::NonFinite { key: k, index, .. }) => {
            assert_eq!((k, index), (key.clone(), 3))
        }
        other => panic!("expected a non-finite error, got {other:?}"),
    }
    // A tensor missing from the second file.
    let mut short = inputs[1].clone();
    short.remove(&key);
    let short_path = dir.join("short.safetensors");
    write_atomic(&short_path, &to_bytes(&short, &meta)).expect("write");
    match average_native(&[paths[0].clone(), short_path]) {
        Err(WeightError::MissingKey { key: k, .. }) => assert_eq!(k, key),
        other => panic!("expected a missing-key error, got {other:?}"),
    }
}
