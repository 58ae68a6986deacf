//! burn's multi-device training on two CPU devices: one epoch of two batches, one per device,
//! must end with exactly the weights of one AdamW step on the sum of the two batches'
//! gradients computed on one device (what data-parallel training with the optimiser on the
//! main device is), and not with those of either batch alone.
//! Its own test binary: weight initialisation draws from the device's shared seeded generator.

use std::path::Path;
use std::sync::Arc;

use burn::optim::{AdamWConfig, GradientsAccumulator};
use burn::tensor::Device;
use burn::train::TrainStep;
use lelan_data::batch::SamplerConfig;
use lelan_data::format::official::scan;
use lelan_model::LelanConfig;
use lelan_model::text::ClipTextConfig;
use lelan_model::weights::native_tensors;
use lelan_tests::scratch_dir;
use lelan_train::{LearnerNet, SampledLoader, TrainerConfig, train_multi_device};

/// Largest per-tensor relative difference between two modules' weights.
fn max_relative(a: &LearnerNet, b: &LearnerNet) -> f64 {
    let (a, b) = (native_tensors(a), native_tensors(b));
    assert_eq!(a.len(), b.len());
    a.iter()
        .map(|(k, t)| {
            let u = &b[k].data;
            let (mut d, mut n) = (0.0f64, 0.0f64);
            for (x, y) in t.data.iter().zip(u) {
                d += (*x as f64 - *y as f64).powi(2);
                n += (*y as f64).powi(2);
            }
            if n == 0.0 { d.sqrt() } else { (d / n).sqrt() }
        })
        .fold(0.0, f64::max)
}

#[test]
fn two_cpu_devices_take_the_data_parallel_step() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/fixtures/official_dataset");
    let frames = Arc::new(scan(&root, true).expect("scan").frames);
    let device = Device::flex().autodiff();
    device.seed(5);
    let policy_config = LelanConfig {
        image_size_px: 224,
        ..LelanConfig::tiny()
    };
    let net = LearnerNet {
        policy: policy_config.init(&device),
        text: ClipTextConfig::tiny().init(&device),
        collision_weight: 0.0,
    };
    let config = TrainerConfig {
        batch_size: 2,
        learning_rate: 1e-3,
        ..TrainerConfig::default()
    };
    let loader = |batches: usize, seed: u64| {
        SampledLoader::new(
            frames.clone(),
            None,
            SamplerConfig::default(),
            config.batch_size,
            batches,
            seed,
            None,
            device.clone(),
        )
    };
    let train = loader(2, 9);

    // The reference, on one device: gradients of batch 0 and batch 1, summed, one AdamW step.
    let adamw = || {
        AdamWConfig::new()
            .with_epsilon(1e-8)
            .with_weight_decay(config.weight_decay as f32)
            .init()
    };
    let mut both = GradientsAccumulator::new();
    let mut first_only = GradientsAccumulator::new();
    for i in 0..2 {
        let out = TrainStep::step(&net, train.batch(i).expect("batch"));
        if i == 0 {
            let again = TrainStep::step(&net, train.batch(0).expect("batch"));
            first_only.accumulate(&net, again.grads);
        }
        both.accumulate(&net, out.grads);
    }
    let reference = adamw().step(config.learning_rate, net.clone(), both.grads());
    let batch_0_only = adamw().step(config.learning_rate, net.clone(), first_only.grads());

    // burn's Learner, one worker per device, two devices.
    let dir = scratch_dir("multi-device");
    let result = train_multi_device(
        net.clone(),
        &config,
        train,
        loader(1, 99),
        vec![device.clone(), device.clone()],
        1,
        &dir,
    );
    let trained = result.model;
    let moved = max_relative(&trained, &net);
    let off = max_relative(&trained, &reference);
    let vs_single = max_relative(&trained, &batch_0_only);
    println!(
        "weights moved {moved:.2e}; vs the summed-gradient step {off:.2e}; vs batch 0 alone {vs_single:.2e}"
    );
    assert!(
        moved > 1e-4,
        "the step changed the weights by only {moved:e}"
    );
    assert!(
        off < 1e-6,
        "multi-device step differs from the data-parallel step by {off:e}"
    );
    assert!(
        vs_single > 100.0 * off.max(1e-9),
        "both devices' batches count ({vs_single:e} from batch 0 alone)"
    );
}
