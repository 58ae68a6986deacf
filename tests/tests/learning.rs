//! Learning on data made the LeLaN way: a small simulator dataset filmed, labeled and trained
//! on; the loss must fall. Its own test binary: weight initialisation draws from the device's
//! seeded generator, which tests running in parallel in one process would share.

use std::path::Path;

use burn::tensor::Device;
use lelan_data::batch::SampleRng;
use lelan_data::batch::{Sampler, SamplerConfig};
use lelan_data::format::ours::{ImageFormat, Shard, ShardWriter, read_dataset};
use lelan_data::format::walk::Walk;
use lelan_data::label::depth::{DepthFiles, DepthFormat};
use lelan_data::label::describe::AttributeDescriber;
use lelan_data::label::instruct::TemplateInstructor;
use lelan_data::label::segment::InstanceMasks;
use lelan_data::label::{FrameInput, LabelConfig, Stages, label_frame};
use lelan_model::LelanConfig;
use lelan_model::text::ClipTextConfig;
use lelan_sim::walk::{Carrier, film, write_walk};
use lelan_sim::world::{SceneKind, Split, World};
use lelan_tests::scratch_dir;
use lelan_train::{Trainer, TrainerConfig};

/// Films and labels a small dataset the LeLaN way (walk → lelan label's stages).
fn tiny_dataset(root: &Path) {
    let mut writer =
        ShardWriter::open(&root.join("data"), Shard::ALL, ImageFormat::Jpeg).expect("dataset");
    for (k, carrier) in [Carrier::Robot, Carrier::Human].into_iter().enumerate() {
        let world = World::generate(k as u64, Split::Train, SceneKind::ALL[k]);
        let mut rng = SampleRng(k as u64);
        let rig = carrier.random_rig_with(&mut rng, 224, 224, Some(false));
        let walk_dir = root.join(format!("walk{k}"));
        write_walk(
            &walk_dir,
            &world,
            &rig,
            carrier,
            0.5,
            &film(&world, &rig, carrier, 16, 0.5, &mut rng),
        )
        .expect("walk");
        let walk = Walk::open(&walk_dir).expect("open");
        let truth = walk.truth().expect("truth").expect("present");
        let mut stages = Stages {
            segment: Box::new(InstanceMasks {
                dir: walk_dir.join("truth/instance"),
                min_pixels: 1,
            }),
            describe: Box::new(AttributeDescriber::new(&truth.objects)),
            instruct: Box::new(TemplateInstructor),
            depth: Box::new(DepthFiles {
                dir: walk_dir.join("truth/depth"),
                format: DepthFormat::PngMillimetres,
                kind: walk.record.camera.depth_kind().expect("kind"),
            }),
        };
        for (i, path) in walk.frames.iter().enumerate() {
            let image = image::open(path).expect("frame").to_rgb8();
            let stem = format!("{i:06}");
            let seq = format!("walk{k}");
            let frame = FrameInput {
                sequence: &seq,
                index: i,
                stem: &stem,
                image: &image,
                camera: &walk.record.camera,
            };
            let labels = label_frame(&frame, &mut stages, &LabelConfig::default()).expect("labels");
            writer
                .append(
                    &image,
                    &seq,
                    i,
                    &walk.record.camera,
                    labels.objects,
                    labels.sources,
                )
                .expect("append");
        }
    }
}

#[test]
fn the_loss_falls_on_a_small_labeled_simulator_dataset() {
    let root = scratch_dir("learning");
    tiny_dataset(&root);
    let report = read_dataset(&root.join("data"), true, true).expect("dataset");
    assert_eq!(report.frames.len(), 32);
    let sampler = Sampler::new(
        report.frames.iter().collect(),
        SamplerConfig {
            output_px: Some(96),
            ..SamplerConfig::default()
        },
    );
    let config = TrainerConfig {
        batch_size: 8,
        learning_rate: 1e-3,
        warmup_steps: 5,
        total_steps: 150,
        seed: 2,
        collision_weight: 10.0,
        ..TrainerConfig::default()
    };
    let mut trainer = Trainer::new(
        config,
        LelanConfig::tiny(),
        ClipTextConfig::tiny(),
        Device::flex().autodiff(),
    );
    // Loss on fixed draws, before and after 150 steps on the same frames.
    let before = trainer.validate(&sampler, 3, 7).expect("validate");
    let mut collision = Vec::new();
    for _ in 0..150 {
        collision.push(trainer.step(&sampler).expect("step").collision);
    }
    let after = trainer.validate(&sampler, 3, 7).expect("validate");
    eprintln!(
        "J_pose {:.3} → {:.3}, J_col {:.4} → {:.4}, end error {:.3} → {:.3} m (straight ahead {:.3} m)",
        before.pose,
        after.pose,
        before.collision,
        after.collision,
        before.final_error_m,
        after.final_error_m,
        after.straight_final_error_m
    );
    // Measured: J_pose 4.90 → 3.63 (targets up to 10 m away, beyond the 4 m the 24 steps
    // reach, keep it high), J_col 0.091 → 0.074.
    assert!(
        after.pose < 0.9 * before.pose,
        "J_pose {} → {}",
        before.pose,
        after.pose
    );
    assert!(
        after.collision < before.collision,
        "J_col {} → {}",
        before.collision,
        after.collision
    );
    // Measured: end error 2.38 m against 2.59 m for the straight full-speed path on the same
    // draws: the policy steers by what it sees (a policy blind to its input cannot beat it).
    assert!(
        after.final_error_m < after.straight_final_error_m,
        "end error {} m, straight ahead {} m",
        after.final_error_m,
        after.straight_final_error_m
    );
    assert!(
        collision.iter().any(|&c| c > 0.0),
        "no sample had a teacher"
    );
}
