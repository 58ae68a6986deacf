//! Training resumes exactly: a run stopped after 2 steps and resumed from its checkpoint ends
//! with the same weights, bit for bit, as a run of 4 uninterrupted steps.

use std::path::Path;

use burn::tensor::Device;
use lelan_data::batch::{Sampler, SamplerConfig};
use lelan_data::format::official::scan;
use lelan_model::LelanConfig;
use lelan_model::text::ClipTextConfig;
use lelan_model::weights::native_tensors;
use lelan_tests::scratch_dir;
use lelan_train::{Trainer, TrainerConfig};

fn config() -> TrainerConfig {
    TrainerConfig {
        batch_size: 2,
        warmup_steps: 2,
        total_steps: 6,
        seed: 3,
        ..TrainerConfig::default()
    }
}

fn policy_config() -> LelanConfig {
    // The tiny graph at the fixture's 224-pixel frames.
    LelanConfig {
        image_size_px: 224,
        ..LelanConfig::tiny()
    }
}

#[test]
fn resumed_run_equals_uninterrupted_run() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/fixtures/official_dataset");
    let report = scan(&root, true).expect("scan");
    let sampler = Sampler::new(report.frames.iter().collect(), SamplerConfig::default());
    let device = Device::flex().autodiff();

    let mut straight = Trainer::new(
        config(),
        policy_config(),
        ClipTextConfig::tiny(),
        device.clone(),
    );
    let mut losses = Vec::new();
    for _ in 0..4 {
        losses.push(straight.step(&sampler).expect("step"));
    }
    assert!(
        losses
            .iter()
            .all(|s| s.pose.is_finite() && s.smooth.is_finite())
    );
    assert!(
        (losses[1].learning_rate - 1e-4).abs() < 1e-15,
        "warm-up reaches the peak at step 1"
    );

    let dir = scratch_dir("resume");
    let checkpoint = dir.join("checkpoint.safetensors");
    let mut first = Trainer::new(
        config(),
        policy_config(),
        ClipTextConfig::tiny(),
        device.clone(),
    );
    for _ in 0..2 {
        first.step(&sampler).expect("step");
    }
    first.save(&checkpoint).expect("save");
    drop(first); // the "killed" run
    let mut resumed = Trainer::resume(&checkpoint, device).expect("resume");
    assert_eq!(resumed.step, 2);
    let mut resumed_losses = Vec::new();
    for _ in 0..2 {
        resumed_losses.push(resumed.step(&sampler).expect("step"));
    }
    assert_eq!(
        resumed_losses,
        losses[2..].to_vec(),
        "same batches, same losses"
    );
    assert_eq!(resumed.rng, straight.rng);
    lelan_tests::assert_bit_identical(
        &native_tensors(&straight.model),
        &native_tensors(&resumed.model),
        "after resume",
    );

    // A failed save (no such directory) leaves the previous checkpoint readable.
    assert!(
        resumed
            .save(&dir.join("missing/dir/checkpoint.safetensors"))
            .is_err()
    );
    assert_eq!(
        Trainer::resume(&checkpoint, Device::flex().autodiff())
            .expect("still there")
            .step,
        2
    );
}
