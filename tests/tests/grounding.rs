//! `Trainer::grounding` end to end, against a policy whose path is known in closed form.
//!
//! In its own test binary: `Trainer::new` seeds the backend's global generator and then draws
//! the initial weights from it, so a trainer built on another thread of the same process at
//! the same time would change the weights of `training.rs`'s bit-exact resume test.

use burn::module::Param;
use burn::tensor::Device;
use lelan_data::batch::{Sampler, SamplerConfig};
use lelan_data::format::official::{Frame, OfficialObject};
use lelan_model::LelanConfig;
use lelan_model::text::ClipTextConfig;
use lelan_tests::scratch_dir;
use lelan_train::GroundingConfig;
use lelan_train::{Trainer, TrainerConfig};

fn object(x: f64, z: f64, prompt: &str) -> OfficialObject {
    OfficialObject {
        bbox: [10.0, 50.0, 10.0, 60.0],
        obj_detect: true,
        pose_median: [x, 0.3, z],
        prompt: vec![Some(prompt.into())],
        teacher: None,
        obstacles_m: Vec::new(),
        description: None,
    }
}

#[test]
fn a_policy_that_drives_one_path_follows_the_prompts_whose_object_that_path_ends_nearest() {
    let dir = scratch_dir("grounding");
    let img = dir.join("f.png");
    image::RgbImage::from_fn(224, 224, |x, y| image::Rgb([x as u8, y as u8, 90]))
        .save(&img)
        .expect("png");
    // The head's last layer at zero: sigmoid(0) = 0.5 for every output, so v = 0.25 m/s
    // and ω = 0 at every step whatever the image and prompt, and the path ends straight
    // ahead at z = 24 · 0.333 s · 0.25 m/s = 1.998 m.
    let frames = [
        // (−1, 2) is 1.00 m from the end, (1.5, 2.5) 1.58 m: the first prompt is followed.
        vec![object(-1.0, 2.0, "go to a"), object(1.5, 2.5, "go to b")],
        // 1.00 m from both: a tie follows neither.
        vec![object(1.0, 2.0, "go to a"), object(-1.0, 2.0, "go to b")],
        // (0, 3) is 1.00 m away, the side ones 2.00 m and 2.06 m: one followed.
        vec![
            object(0.0, 3.0, "go to a"),
            object(-2.0, 2.0, "go to b"),
            object(2.0, 2.5, "go to c"),
        ],
        // Too close in bearing: not used.
        vec![object(0.05, 2.0, "go to a"), object(-0.05, 2.0, "go to b")],
    ]
    .into_iter()
    .enumerate()
    .map(|(i, objects)| Frame {
        sequence: "s".into(),
        index: i,
        image: img.clone(),
        objects,
    })
    .collect::<Vec<_>>();
    let sampler = Sampler::new(
        frames.iter().collect(),
        SamplerConfig {
            output_px: Some(96),
            ..SamplerConfig::default()
        },
    );
    let mut trainer = Trainer::new(
        TrainerConfig {
            batch_size: 2, // 7 prompts: four batches, the last of one sample
            seed: 3,
            ..TrainerConfig::default()
        },
        LelanConfig::tiny(),
        ClipTextConfig::tiny(),
        Device::flex().autodiff(),
    );
    let last = trainer.model.policy.head.layers.last_mut().expect("layers");
    last.weight = Param::from_tensor(last.weight.val().zeros_like());
    let bias = last.bias.as_ref().expect("bias").val().zeros_like();
    last.bias = Some(Param::from_tensor(bias));
    let g = trainer
        .grounding(&sampler, &GroundingConfig::default())
        .expect("grounding");
    assert_eq!((g.frames, g.prompts, g.followed), (3, 7, 2));
    assert!((g.chance() - 3.0 / 7.0).abs() < 1e-15);
    // Two frames at most, spread over the three: indices 0 · 3 / 2 = 0 and 1 · 3 / 2 = 1
    // (the third frame would make it (2, 5, 2)).
    let two = GroundingConfig {
        max_frames: 2,
        ..GroundingConfig::default()
    };
    let g = trainer.grounding(&sampler, &two).expect("grounding");
    assert_eq!((g.frames, g.prompts, g.followed), (2, 4, 1));
}
