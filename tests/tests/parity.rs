//! Parity with the official PyTorch code: formula weights under the official names are
//! written to a safetensors file, loaded through the real loader, and run on the stored
//! inputs; every stored output must match within relative error 1e-4 (fixtures/README.md),
//! on each of three paths: the modules, the prepared CPU path of inference, and the host FiLM
//! forward that training takes on a CPU (`lelan_cpu::CpuPolicy::forward_taped`).

use lelan_cpu::CpuPolicy;
use lelan_model::weights::{load_official, to_bytes, write_atomic};

use lelan_model::{
    LelanConfig, PolicyInput, collision_objective, pose_objective, smooth_objective,
};
use lelan_tests::{
    device, formula_weights, parity_dir, read_fixture, relative_error, scratch_dir, to_device,
    values,
};

const TOLERANCE: f64 = 1e-4;

fn check_variant(variant: &str, config: LelanConfig) {
    let dir = scratch_dir(&format!("parity-{variant}"));
    let weights = formula_weights(&parity_dir().join(format!("{variant}_weights_manifest.json")));
    let file = dir.join(format!("{variant}.safetensors"));
    write_atomic(&file, &to_bytes(&weights, &Default::default())).expect("write weights");

    let device = device();
    let (policy, report) = load_official(&config, &file, &device).expect("official weights load");
    // Every stored-but-unused key of the manifest is accepted and reported.
    assert!(
        report
            .ignored
            .iter()
            .any(|(k, _)| k.starts_with("vision_encoder.sa_layer."))
    );
    assert!(
        report
            .ignored
            .iter()
            .any(|(k, _)| k.starts_with("vision_encoder.film_model.final_classifier."))
    );
    let unused = weights
        .keys()
        .filter(|k| lelan_model::weights::official::unused_reason(k).is_some())
        .count();
    assert_eq!(
        report.ignored.len(),
        unused,
        "ignored keys: {:?}",
        report.ignored
    );

    let inputs = read_fixture(&format!("{variant}_inputs.safetensors"));
    let expected = read_fixture(&format!("{variant}_expected.safetensors"));
    let image = to_device::<4>(&inputs["current_image"], &device);
    let text = to_device::<2>(&inputs["text_feature"], &device);
    let history = inputs.get("history_images").map(|h| to_device(h, &device));
    let modules = policy.forward(PolicyInput {
        image: image.clone(),
        text: text.clone(),
        history: history.clone(),
    });
    // The runtime's CPU path: the FiLM network and EfficientNet with prepared weights.
    let prepared = policy.prepare().expect("encoders prepare");
    let cpu_path = policy.forward_prepared(
        &prepared,
        PolicyInput {
            image,
            text,
            history,
        },
    );
    // The trainer's host FiLM path (`forward_taped`), on an autodiff device as in training.
    let training = device.clone().autodiff();
    let (trained, _) = load_official(&config, &file, &training).expect("official weights load");
    let rows = std::sync::Arc::new(lelan_cpu::Scratch::default());
    let taped = trained
        .forward_taped(
            PolicyInput {
                image: to_device::<4>(&inputs["current_image"], &training),
                text: to_device::<2>(&inputs["text_feature"], &training),
                history: inputs
                    .get("history_images")
                    .map(|h| to_device(h, &training)),
            },
            &rows,
        )
        .expect("host forward")
        .output;
    for (path, out) in [
        ("modules", modules),
        ("prepared", cpu_path),
        ("host training forward", taped),
    ] {
        let target = to_device::<2>(&inputs["target_pose"], &device);
        let teacher = to_device::<3>(&inputs["teacher_traj"], &device);
        let j_pose = pose_objective(&out.trajectory, target.clone());
        let j_smooth = smooth_objective(out.v_mps.clone(), out.w_radps.clone());
        let j_col = collision_objective(&out.trajectory, target, teacher);

        let checks: Vec<(&str, Vec<f64>)> = vec![
            ("film_features", values(out.film_features)),
            ("policy_embedding", values(out.embedding)),
            ("linear_vel", values(out.v_mps)),
            ("angular_vel", values(out.w_radps)),
            ("px", values(out.trajectory.x_m)),
            ("pz", values(out.trajectory.z_m)),
            ("j_pose", values(j_pose)),
            ("j_smooth", values(j_smooth)),
            ("j_col", values(j_col)),
        ];
        for (name, actual) in checks {
            let reference = &expected[name].data;
            let err = relative_error(&actual, reference);
            eprintln!("{variant} {path} {name}: relative error {err:.2e}");
            assert!(
                err < TOLERANCE,
                "{variant} {path} {name}: relative error {err:e} ≥ {TOLERANCE:e}"
            );
        }
    }
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn lelan_matches_official_outputs() {
    check_variant("lelan", LelanConfig::official());
}

#[test]
fn lelan_col_matches_official_outputs() {
    check_variant("lelan_col", LelanConfig::official_col());
}
