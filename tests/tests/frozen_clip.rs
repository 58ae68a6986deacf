//! The frozen-CLIP training recipe: prompt features come from a CLIP ViT-B/32 file through the
//! per-prompt cache, only the policy trains, and a resumed run reloads CLIP and ends with the
//! same weights as an uninterrupted one. Its own test binary (the device's seeded generator).

use burn::tensor::Device;
use lelan_data::batch::{Sampler, SamplerConfig};
use lelan_data::format::official::scan;
use lelan_model::LelanConfig;
use lelan_model::text::{ClipTextConfig, ClipTokenizer, PromptEncoder, load_clip};
use lelan_model::weights::{formula::formula_weights, native_tensors, to_bytes, write_atomic};
use lelan_tests::{parity_dir, scratch_dir};
use lelan_train::{Trainer, TrainerConfig};

#[test]
fn frozen_clip_features_feed_the_policy_and_resume_exactly() {
    let dir = scratch_dir("frozen_clip");
    let manifest = std::fs::read_to_string(parity_dir().join("clip_text_weights_manifest.json"))
        .expect("manifest");
    let clip = dir.join("clip.safetensors");
    write_atomic(
        &clip,
        &to_bytes(
            &formula_weights(&manifest).expect("weights"),
            &Default::default(),
        ),
    )
    .expect("write");
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/fixtures/official_dataset");
    let report = scan(&root, true).expect("scan");
    let sampler = Sampler::new(
        report.frames.iter().collect(),
        SamplerConfig {
            output_px: Some(96),
            ..SamplerConfig::default()
        },
    );
    // The tiny graph, taking CLIP's 512-wide features.
    let mut policy_config = LelanConfig::tiny();
    policy_config.text_dim = 512;
    policy_config.film.text_dim = 512;
    let config = TrainerConfig {
        batch_size: 2,
        warmup_steps: 1,
        total_steps: 4,
        seed: 4,
        frozen_text: Some(clip.clone()),
        ..TrainerConfig::default()
    };
    let device = Device::flex().autodiff();
    // A preset whose text width is not CLIP's is refused with both widths named.
    let err = Trainer::new_frozen_text(config.clone(), LelanConfig::tiny(), device.clone())
        .expect_err("width");
    assert!(
        err.to_string().contains("128") && err.to_string().contains("512"),
        "{err}"
    );

    let mut straight =
        Trainer::new_frozen_text(config.clone(), policy_config.clone(), device.clone())
            .expect("trainer");
    assert!(straight.model.text.is_none());
    let before = native_tensors(&straight.model);
    assert!(
        before.keys().all(|k| k.starts_with("policy.")),
        "only the policy is trained"
    );
    for _ in 0..4 {
        let s = straight.step(&sampler).expect("step");
        assert!(s.pose.is_finite());
    }
    let after = native_tensors(&straight.model);
    assert!(
        before.iter().any(|(k, t)| after[k].data != t.data),
        "the policy did not change"
    );
    // The features the trainer used are CLIP's: the cache answers what a fresh encoder computes.
    let (tower, _) = load_clip(&ClipTextConfig::vit_b32(), &clip, &Device::flex()).expect("clip");
    let fresh = PromptEncoder::new(ClipTokenizer::openai(), tower, Device::flex());
    let prompt = report
        .frames
        .iter()
        .flat_map(|f| &f.objects)
        .find_map(|o| o.prompt.iter().flatten().next().cloned())
        .expect("a prompt");
    let want: Vec<f32> = fresh
        .encode(&prompt)
        .expect("encode")
        .feature
        .into_data()
        .try_into_vec_as()
        .expect("values");
    let got: Vec<f32> = straight
        .text_features(std::slice::from_ref(&prompt))
        .expect("features")
        .into_data()
        .try_into_vec_as()
        .expect("values");
    assert_eq!(want.len(), 512);
    // Same weights, the plain and the autodiff device: equal up to f32 summation order.
    let worst = got
        .iter()
        .zip(&want)
        .map(|(g, w)| ((g - w).abs() / w.abs().max(1.0)) as f64)
        .fold(0.0, f64::max);
    assert!(
        worst < 1e-5,
        "the trainer's features are not CLIP's: worst relative error {worst:e}"
    );

    let checkpoint = dir.join("checkpoint.safetensors");
    let mut first =
        Trainer::new_frozen_text(config, policy_config, device.clone()).expect("trainer");
    for _ in 0..2 {
        first.step(&sampler).expect("step");
    }
    first.save(&checkpoint).expect("save");
    drop(first);
    let mut resumed = Trainer::resume(&checkpoint, device).expect("resume reloads CLIP");
    for _ in 0..2 {
        resumed.step(&sampler).expect("step");
    }
    let resumed = native_tensors(&resumed.model);
    for (k, t) in &after {
        assert_eq!(resumed[k].data, t.data, "{k} differs after resuming");
    }
}
