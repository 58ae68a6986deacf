//! Training resumes exactly: a run stopped after 2 steps and resumed from its checkpoint ends
//! with the same weights, bit for bit, as a run of 4 uninterrupted steps; so does a run whose
//! batches are drawn ahead on another thread.

use std::path::Path;

use burn::module::Module;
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

/// The frames of the official-dataset fixture (`shared/fixtures/official_dataset`).
fn fixture_frames() -> Vec<lelan_data::format::official::Frame> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/fixtures/official_dataset");
    scan(&root, true).expect("scan").frames
}

/// Held by every test here that builds a trainer: trainers seed and draw from the device's one
/// generator (weights, dropout), so two at once would change each other's numbers.
static DEVICE_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn policy_config() -> LelanConfig {
    // The tiny graph at the fixture's 224-pixel frames.
    LelanConfig {
        image_size_px: 224,
        ..LelanConfig::tiny()
    }
}

#[test]
fn resumed_run_equals_uninterrupted_run() {
    let _rng = DEVICE_RNG.lock().unwrap_or_else(|p| p.into_inner());
    let frames = fixture_frames();
    let sampler = Sampler::new(frames.iter().collect(), SamplerConfig::default());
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

    // The same steps on batches drawn ahead on another thread (as `lelan train` draws them).
    let mut ahead = Trainer::new(
        config(),
        policy_config(),
        ClipTextConfig::tiny(),
        device.clone(),
    );
    let (plan, rng) = (ahead.plan(), ahead.rng.clone());
    let ahead_losses = plan.prefetch(&sampler, rng, |next| {
        (0..4)
            .map(|_| {
                let (batch, rng_after) = next().expect("batch");
                ahead.step_on(batch, rng_after).expect("step")
            })
            .collect::<Vec<_>>()
    });
    assert_eq!(ahead_losses, losses, "batches drawn ahead, same losses");
    assert_eq!(ahead.rng, straight.rng);
    lelan_tests::assert_bit_identical(
        &native_tensors(&straight.model),
        &native_tensors(&ahead.model),
        "batches drawn ahead",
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

/// Checks a trainer given a new part (a head, paths) against the same run without it: every
/// weight of `plain` the same, and the same commands, bit for bit, on one image and two prompts
/// (without dropout). Returns both outputs.
fn same_commands(
    plain: &Trainer,
    extended: &Trainer,
    what: &str,
) -> (lelan_model::PolicyOutput, lelan_model::PolicyOutput) {
    let extended_weights = native_tensors(&extended.model);
    for (k, t) in &native_tensors(&plain.model) {
        assert_eq!(
            t.data, extended_weights[k].data,
            "{k}: the weights besides {what}"
        );
    }
    let s = policy_config().image_size_px;
    let image = burn::tensor::Tensor::<4>::random(
        [2, 3, s, s],
        burn::tensor::Distribution::Normal(0.0, 1.0),
        &Device::flex(),
    );
    let prompts = ["go to the chair".to_string(), "the red table".to_string()];
    let run = |t: &Trainer| {
        t.model.policy.valid().forward(lelan_model::PolicyInput {
            image: image.clone(),
            text: t.text_features(&prompts).expect("text").without_autodiff(),
            history: None,
        })
    };
    let (a, b) = (run(plain), run(extended));
    let bits = |t: &burn::tensor::Tensor<2>| -> Vec<u32> {
        let v = t.clone().into_data().try_to_vec::<f32>().expect("f32");
        v.iter().map(|x| x.to_bits()).collect()
    };
    assert_eq!(bits(&a.v_mps), bits(&b.v_mps), "v with {what}");
    assert_eq!(bits(&a.w_radps), bits(&b.w_radps), "ω with {what}");
    (a, b)
}

/// A run made by `new`, stopped after 2 steps and resumed from its checkpoint in `dir`, takes
/// the last two of `losses` (those of 4 uninterrupted steps ending at `straight`) and ends
/// with `straight`'s weights bit for bit. Returns the resumed trainer.
fn resumes_like(
    new: impl Fn() -> Trainer,
    straight: &Trainer,
    losses: &[lelan_train::StepStats],
    sampler: &Sampler<'_>,
    dir: &Path,
    what: &str,
) -> Trainer {
    let checkpoint = dir.join("checkpoint.safetensors");
    let mut first = new();
    for _ in 0..2 {
        first.step(sampler).expect("step");
    }
    first.save(&checkpoint).expect("save");
    drop(first);
    let mut resumed = Trainer::resume(&checkpoint, Device::flex().autodiff()).expect("resume");
    let resumed_losses: Vec<_> = (0..2)
        .map(|_| resumed.step(sampler).expect("step"))
        .collect();
    assert_eq!(
        resumed_losses,
        losses[2..].to_vec(),
        "{what}: same batches, same losses"
    );
    lelan_tests::assert_bit_identical(
        &native_tensors(&straight.model),
        &native_tensors(&resumed.model),
        &format!("{what}, after resume"),
    );
    resumed
}

/// `t`'s policy bundle written to `dir` and loaded back: its config, and a policy with `t`'s
/// weights bit for bit.
fn bundle_round_trip(t: &Trainer, dir: &Path) -> (LelanConfig, lelan_model::LelanPolicy) {
    let bundle = dir.join("policy.safetensors");
    save_bundle(t, &bundle);
    let (config, loaded) =
        lelan_model::weights::load_native(&bundle, &Device::flex()).expect("load bundle");
    lelan_tests::assert_bit_identical(
        &native_tensors(&t.model.policy),
        &native_tensors(&loaded),
        "the bundle's weights",
    );
    (config, loaded)
}

/// A fused grounding head given to a policy starts at zero: the commands are those of the
/// same policy without it, bit for bit. Trained with J_ground, its run resumes exactly too,
/// and the policy bundle it saves loads back with the head and gives the same commands.
#[test]
fn a_fused_grounding_head_starts_as_the_policy_without_it_and_resumes_exactly() {
    let _rng = DEVICE_RNG.lock().unwrap_or_else(|p| p.into_inner());
    let frames = fixture_frames();
    let sampler = Sampler::new(frames.iter().collect(), SamplerConfig::default());
    let device = Device::flex().autodiff();
    let fused_config = || TrainerConfig {
        grounding_weight: 1.0,
        grounding_fused: true,
        ..config()
    };
    let new =
        |c: TrainerConfig| Trainer::new(c, policy_config(), ClipTextConfig::tiny(), device.clone());
    // Parameters take their random values when first read: the helpers read each trainer's
    // before the next one seeds the generator again.
    let plain = new(config());
    let _ = native_tensors(&plain.model);
    let mut fused = new(fused_config());
    assert!(plain.model.policy.grounding.is_none());
    assert!(fused.model.policy.is_fused());
    assert!(
        fused
            .policy_config
            .grounding
            .as_ref()
            .is_some_and(|g| g.fused)
    );
    let (a, b) = same_commands(&plain, &fused, "a fused head at zero");
    assert!(b.grounding.is_some() && a.grounding.is_none());

    let mut losses = Vec::new();
    for _ in 0..4 {
        losses.push(fused.step(&sampler).expect("step"));
    }
    assert!(
        losses
            .iter()
            .all(|l| l.grounding.is_finite() && l.grounding > 0.0)
    );
    let dir = scratch_dir("resume_fused");
    let resumed = resumes_like(
        || new(fused_config()),
        &fused,
        &losses,
        &sampler,
        &dir,
        "a fused head",
    );
    assert!(resumed.model.policy.is_fused());

    // The policy bundle: its config has the head, its commands are the trained ones.
    let (config, loaded) = bundle_round_trip(&fused, &dir);
    assert_eq!(config.grounding, fused.policy_config.grounding);
    assert!(loaded.is_fused());
}

/// Paths given to a policy with one start as copies of its last layer and a selector at zero:
/// the commands are those of the policy without them, bit for bit, and the selector's first
/// cross-entropy is ln 2. Trained winner-takes-all, the run resumes exactly, and its bundle
/// loads back with the paths.
#[test]
fn paths_given_to_a_policy_start_as_its_one_path_and_resume_exactly() {
    let _rng = DEVICE_RNG.lock().unwrap_or_else(|p| p.into_inner());
    let frames = fixture_frames();
    let sampler = Sampler::new(frames.iter().collect(), SamplerConfig::default());
    let device = Device::flex().autodiff();
    let paths_config = || TrainerConfig {
        path_modes: 2,
        collision_weight: 20.0,
        ..config()
    };
    let new =
        |c: TrainerConfig| Trainer::new(c, policy_config(), ClipTextConfig::tiny(), device.clone());
    let plain = new(config());
    let plain_weights = native_tensors(&plain.model);
    let mut paths = new(paths_config());
    let paths_weights = native_tensors(&paths.model);
    let last = plain.model.policy.head.layers.len() - 1;
    for part in ["weight", "bias"] {
        assert_eq!(
            paths_weights[&format!("policy.head.modes.0.{part}")].data,
            plain_weights[&format!("policy.head.layers.{last}.{part}")].data,
            "the second path's {part} copies the first's"
        );
    }
    assert_eq!(paths.policy_config.path_modes, Some(2));
    let (a, b) = same_commands(&plain, &paths, "copied paths");
    assert!(b.modes.is_some() && a.modes.is_none());

    let mut losses = Vec::new();
    for _ in 0..4 {
        losses.push(paths.step(&sampler).expect("step"));
    }
    assert!(
        (losses[0].path_select - std::f64::consts::LN_2).abs() < 1e-6,
        "a zero selector: {}",
        losses[0].path_select
    );
    let dir = scratch_dir("resume_paths");
    let resumed = resumes_like(
        || new(paths_config()),
        &paths,
        &losses,
        &sampler,
        &dir,
        "paths",
    );
    assert_eq!(resumed.policy_config.path_modes, Some(2));
    let (config, loaded) = bundle_round_trip(&paths, &dir);
    assert_eq!(config.path_modes, Some(2));
    assert_eq!(loaded.head.modes.len(), 1);
}

/// A fresh trainer of `config()` and its policy bundle, saved in a scratch folder `name`.
fn saved_bundle(
    name: &str,
    device: &Device,
) -> (Trainer, lelan_tests::Scratch, std::path::PathBuf) {
    let trained = Trainer::new(
        config(),
        policy_config(),
        ClipTextConfig::tiny(),
        device.clone(),
    );
    let dir = scratch_dir(name);
    let bundle = dir.join("policy.safetensors");
    save_bundle(&trained, &bundle);
    (trained, dir, bundle)
}

/// `t`'s policy and text tower as a native bundle at `path`.
fn save_bundle(t: &Trainer, path: &Path) {
    lelan_model::weights::save_native_bundle(
        &t.model.policy,
        &t.policy_config,
        t.model.text.as_ref().expect("text tower"),
        &t.text_config,
        path,
    )
    .expect("save bundle");
}

/// A history encoder added in a fine-tune (`add_history`) joins a policy without one: the
/// policy's own weights are the bundle's, the encoder's projection starts at zero (so the
/// commands do not depend on the history frames until a step moves it), and the run trains
/// it on the sampler's history stacks at `history_px`.
#[test]
fn a_history_encoder_added_in_a_fine_tune_starts_deaf_and_learns() {
    let _rng = DEVICE_RNG.lock().unwrap_or_else(|p| p.into_inner());
    let frames = fixture_frames();
    let sampler = Sampler::new(frames.iter().collect(), SamplerConfig::default());
    let device = Device::flex().autodiff();
    let (trained, _dir, bundle) = saved_bundle("bundle-add-history", &device);
    let with_history = TrainerConfig {
        add_history: true,
        history_px: Some(32),
        collision_weight: 20.0,
        ..config()
    };
    let mut tuned = Trainer::fine_tune(&bundle, with_history, device).expect("fine-tune");
    let history = tuned
        .policy_config
        .history
        .clone()
        .expect("a history encoder");
    assert_eq!((history.context_frames, history.image_size_px), (1, 32));
    let tuned_weights = native_tensors(&tuned.model);
    for (k, t) in &native_tensors(&trained.model) {
        assert_eq!(t.data, tuned_weights[k].data, "{k}: the bundle's weights");
    }
    let projection = "policy.history.projection.weight";
    let zero = |w: &[f32]| w.iter().all(|&x| x == 0.0);
    assert!(zero(&tuned_weights[projection].data));
    // Two different history stacks, the same commands.
    let s = policy_config().image_size_px;
    let image = burn::tensor::Tensor::<4>::random(
        [2, 3, s, s],
        burn::tensor::Distribution::Normal(0.0, 1.0),
        &Device::flex(),
    );
    let prompts = ["go to the chair".to_string(), "the red table".to_string()];
    let run = |t: &Trainer, seed: f64| {
        let history = burn::tensor::Tensor::<4>::random(
            [2, 6, 32, 32],
            burn::tensor::Distribution::Normal(seed, 1.0),
            &Device::flex(),
        );
        t.model
            .policy
            .valid()
            .forward(lelan_model::PolicyInput {
                image: image.clone(),
                text: t.text_features(&prompts).expect("text").without_autodiff(),
                history: Some(history),
            })
            .v_mps
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32")
    };
    assert_eq!(
        run(&tuned, 0.0),
        run(&tuned, 3.0),
        "deaf to the history at first"
    );
    for _ in 0..2 {
        tuned.step(&sampler).expect("a step with history stacks");
    }
    assert!(!zero(&native_tensors(&tuned.model)[projection].data));
    assert_ne!(
        run(&tuned, 0.0),
        run(&tuned, 3.0),
        "and hears it after two steps"
    );
}

/// A frozen MiniLM encoder (`frozen_text`) in a fine-tune replaces a bundle's trainable tower:
/// the policy's `text_dim` becomes 384, the FiLM generator's weight starts at zero with the
/// bundle's bias, so every prompt first gives the commands the bundle gives for a zero text
/// feature, bit for bit; two steps later two prompts give different commands.
#[test]
fn a_frozen_minilm_replaces_a_bundles_tower_and_starts_from_its_film_bias() {
    let _rng = DEVICE_RNG.lock().unwrap_or_else(|p| p.into_inner());
    let frames = fixture_frames();
    let sampler = Sampler::new(frames.iter().collect(), SamplerConfig::default());
    let device = Device::flex().autodiff();
    let (trained, _dir, bundle) = saved_bundle("bundle-minilm", &device);
    let frozen = TrainerConfig {
        frozen_text: Some(lelan_tests::minilm_weights()),
        ..config()
    };
    let mut tuned = Trainer::fine_tune(&bundle, frozen, device).expect("fine-tune");
    assert_eq!(
        (
            tuned.policy_config.text_dim,
            tuned.policy_config.film.text_dim
        ),
        (384, 384)
    );
    assert!(tuned.model.text.is_none(), "no trainable tower");
    let weights = native_tensors(&tuned.model);
    let generator = &weights["policy.film.generator.weight"];
    assert_eq!(generator.shape[0], 384);
    assert!(generator.data.iter().all(|&w| w == 0.0));
    assert_eq!(
        weights["policy.film.generator.bias"].data,
        native_tensors(&trained.model)["policy.film.generator.bias"].data
    );
    let s = policy_config().image_size_px;
    let image = burn::tensor::Tensor::<4>::random(
        [2, 3, s, s],
        burn::tensor::Distribution::Normal(0.0, 1.0),
        &Device::flex(),
    );
    let commands = |t: &Trainer, text: burn::tensor::Tensor<2>| {
        t.model
            .policy
            .valid()
            .forward(lelan_model::PolicyInput {
                image: image.clone(),
                text,
                history: None,
            })
            .v_mps
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32")
    };
    let per_prompt = |t: &Trainer, prompt: &str| {
        let prompts = [prompt.to_string(), prompt.to_string()];
        commands(
            t,
            t.text_features(&prompts).expect("text").without_autodiff(),
        )
    };
    let zero_text = burn::tensor::Tensor::<2>::zeros([2, 128], &Device::flex());
    let at_zero = commands(&trained, zero_text);
    assert_eq!(per_prompt(&tuned, "go to the chair"), at_zero);
    assert_eq!(per_prompt(&tuned, "the red table on the left"), at_zero);
    for _ in 0..2 {
        tuned.step(&sampler).expect("a step on MiniLM features");
    }
    assert_ne!(
        per_prompt(&tuned, "go to the chair"),
        per_prompt(&tuned, "the red table on the left"),
        "the prompt counts after two steps"
    );
}

/// The text map of a fine-tune onto a frozen encoder, in the one case with a known answer: the
/// "frozen encoder" is the bundle's own tower, so the least-squares map from its features to
/// themselves is the identity on their span (up to the 1e-4 ridge), and the fitted FiLM
/// generator gives every prompt, fitted or held out, the bundle's FiLM parameters.
#[test]
fn a_text_map_onto_the_bundles_own_tower_is_the_identity() {
    let _rng = DEVICE_RNG.lock().unwrap_or_else(|p| p.into_inner());
    let device = Device::flex().autodiff();
    let (trained, dir, bundle) = saved_bundle("bundle-text-map", &device);
    let frozen = TrainerConfig {
        frozen_text: Some(bundle.clone()),
        ..config()
    };
    let mut tuned = Trainer::fine_tune(&bundle, frozen, device).expect("fine-tune");
    let colours = [
        "red", "green", "blue", "white", "black", "grey", "brown", "yellow",
    ];
    let nouns = [
        "chair", "table", "sofa", "monitor", "fridge", "plant", "door", "box",
    ];
    let verbs = [
        "go to the",
        "head to the",
        "find the",
        "take me to the",
        "approach the",
    ];
    let mut prompts = Vec::new();
    for v in verbs {
        for c in colours {
            for n in nouns {
                prompts.push(format!("{v} {c} {n}"));
            }
        }
    }
    let text = tuned
        .text_features(&prompts)
        .expect("text")
        .without_autodiff();
    let film = |t: &Trainer| {
        let generator = t.model.policy.film.generator.valid();
        lelan_tests::values(generator.forward(text.clone()))
    };
    let reference: Vec<f32> = film(&trained).iter().map(|&v| v as f32).collect();
    // From the bundle (bare names) and from the same run's training checkpoint (`policy.…`).
    let checkpoint = dir.join("checkpoint.safetensors");
    trained.save(&checkpoint).expect("checkpoint");
    for source in [&bundle, &checkpoint] {
        let fit = tuned
            .fit_text_map(source, &prompts)
            .expect("fit")
            .expect("a tower to fit to");
        assert_eq!((fit.fit_prompts, fit.held_out_prompts), (256, 64));
        assert!(fit.r2_fit > 0.9999 && fit.r2_held_out > 0.999, "{fit:?}");
        // The FiLM parameters of every prompt, fitted and held out, are the bundle's.
        let err = lelan_tests::relative_error(&film(&tuned), &reference);
        assert!(
            err < 1e-3,
            "{}: FiLM parameters, relative error {err:.2e}",
            source.display()
        );
    }
    // A file without a trainable tower (a policy trained on a frozen encoder) gives nothing.
    let bare = dir.join("policy_without_tower.safetensors");
    lelan_model::weights::save_native(&trained.model.policy, &trained.policy_config, &bare)
        .expect("save");
    assert_eq!(tuned.fit_text_map(&bare, &prompts), Ok(None));
}

mod mixing_and_teachers {
    use super::*;
    use lelan_data::batch::SampleRng;
    use lelan_data::format::official::{Frame, OfficialObject};

    fn frame(sequence: &str, index: usize, teacher: Option<Vec<[f64; 2]>>) -> Frame {
        Frame {
            sequence: sequence.into(),
            index,
            image: std::path::PathBuf::from("unused.jpg"),
            objects: vec![OfficialObject {
                bbox: [10.0, 50.0, 10.0, 60.0],
                obj_detect: true,
                pose_median: [0.5, 0.2, 3.0],
                prompt: vec![Some("go to the box".into())],
                teacher,
                obstacles_m: Vec::new(),
                description: None,
            }],
        }
    }

    #[test]
    fn weighted_sampling_mixes_datasets_in_the_given_ratio() {
        // Dataset A: 10 frames, weight 3; dataset B: 90 frames, weight 1. Expected share of A:
        // 3 / (3 + 1) = 0.75, although it has a tenth of the frames.
        let frames: Vec<Frame> = (0..100)
            .map(|i| frame(if i < 10 { "a" } else { "b" }, i, None))
            .collect();
        let weights: Vec<f64> = (0..100)
            .map(|i| if i < 10 { 3.0 / 10.0 } else { 1.0 / 90.0 })
            .collect();
        let sampler =
            Sampler::weighted(frames.iter().collect(), &weights, SamplerConfig::default())
                .expect("weights fit");
        // A weight per frame, finite and not negative, or an error naming the counts.
        let short = Sampler::weighted(
            frames.iter().collect(),
            &weights[1..],
            SamplerConfig::default(),
        );
        assert!(short.is_err_and(|e| e.to_string().contains("99 sampling weights for 100 frames")));
        let mut negative = weights.clone();
        negative[3] = -1.0;
        assert!(
            Sampler::weighted(frames.iter().collect(), &negative, SamplerConfig::default())
                .is_err()
        );
        let mut rng = SampleRng(5);
        let n = 20_000;
        let a = (0..n)
            .filter(|_| sampler.draw(&mut rng).expect("draw").frame < 10)
            .count();
        let share = a as f64 / n as f64;
        // Binomial standard deviation sqrt(0.75·0.25/20000) = 0.0031; 4σ.
        assert!((share - 0.75).abs() < 0.0125, "share of A {share}");
        // Without weights: uniform over frames, A gets 0.1.
        let uniform = Sampler::new(frames.iter().collect(), SamplerConfig::default());
        let a = (0..n)
            .filter(|_| uniform.draw(&mut rng).expect("draw").frame < 10)
            .count();
        assert!((a as f64 / n as f64 - 0.1).abs() < 0.01);
    }

    #[test]
    fn teachers_and_obstacle_points_reach_the_batch_mirrored_with_the_image() {
        let dir = scratch_dir("teacher_batch");
        let img = dir.join("f.png");
        image::RgbImage::from_pixel(224, 224, image::Rgb([90, 90, 90]))
            .save(&img)
            .expect("png");
        let teacher: Vec<[f64; 2]> = (1..=8).map(|k| [k as f64, 0.5 * k as f64]).collect();
        let mut with = frame("s", 0, Some(teacher.clone()));
        with.image = img.clone();
        with.objects[0].obstacles_m = vec![[1.0, 0.25], [1.5, -0.5]];
        let mut without = frame("s", 1, None);
        without.image = img;
        let frames = [with, without];
        let config = SamplerConfig {
            output_px: Some(32),
            ..SamplerConfig::default()
        };
        let sampler = Sampler::new(frames.iter().collect(), config);
        let mut rng = SampleRng(1);
        let mut draws = Vec::new();
        while draws.len() < 3 {
            let d = sampler.draw(&mut rng).expect("draw");
            let want = match draws.len() {
                0 => d.frame == 0 && !d.flip,
                1 => d.frame == 0 && d.flip,
                _ => d.frame == 1,
            };
            if want {
                draws.push(d);
            }
        }
        let batch = sampler
            .assemble(&draws, None, &Device::flex())
            .expect("batch");
        assert_eq!(batch.image.dims(), [3, 3, 32, 32]);
        let t: Vec<f32> = batch
            .teacher
            .into_data()
            .try_into_vec_as::<f32>()
            .expect("teacher");
        let valid: Vec<f32> = batch
            .teacher_valid
            .into_data()
            .try_into_vec_as::<f32>()
            .expect("valid");
        assert_eq!(valid, [1.0, 1.0, 0.0]);
        for k in 0..8 {
            let (f, l) = ((k + 1) as f32, 0.5 * (k + 1) as f32);
            assert_eq!((t[2 * k], t[2 * k + 1]), (f, l), "unflipped waypoint {k}");
            assert_eq!(
                (t[16 + 2 * k], t[16 + 2 * k + 1]),
                (f, -l),
                "flipped waypoint {k}"
            );
            assert_eq!((t[32 + 2 * k], t[32 + 2 * k + 1]), (0.0, 0.0));
        }
        // The obstacle points, mirrored with the image; the object without any is padding.
        assert_eq!(batch.obstacles_m.dims(), [3, 2, 2]);
        let points: Vec<f32> = batch
            .obstacles_m
            .into_data()
            .try_into_vec_as::<f32>()
            .expect("points");
        assert_eq!(
            points,
            [
                1.0, 0.25, 1.5, -0.5, 1.0, -0.25, 1.5, 0.5, 0.0, 0.0, 0.0, 0.0
            ]
        );
        let present: Vec<f32> = batch
            .obstacles_valid
            .into_data()
            .try_into_vec_as::<f32>()
            .expect("present");
        assert_eq!(present, [1.0, 1.0, 1.0, 1.0, 0.0, 0.0]);
    }
}

#[test]
fn fine_tuning_from_a_policy_bundle_starts_from_its_weights() {
    let _rng = DEVICE_RNG.lock().unwrap_or_else(|p| p.into_inner());
    let device = Device::flex().autodiff();
    let (trained, dir, bundle) = saved_bundle("bundle-fine-tune", &device);
    // Another seed: a fresh trainer with it starts elsewhere, the fine-tuned one from the bundle.
    let other = TrainerConfig {
        seed: 9,
        ..config()
    };
    let fresh = Trainer::new(
        other.clone(),
        policy_config(),
        ClipTextConfig::tiny(),
        device.clone(),
    );
    let key = "policy.head.layers.0.weight";
    assert_ne!(
        native_tensors(&fresh.model)[key].data,
        native_tensors(&trained.model)[key].data,
        "seeds 3 and 9 draw different weights"
    );
    let tuned = Trainer::fine_tune(&bundle, other.clone(), device.clone()).expect("fine-tune");
    lelan_tests::assert_bit_identical(
        &native_tensors(&trained.model),
        &native_tensors(&tuned.model),
        "fine-tuned from the bundle",
    );
    assert_eq!(tuned.step, 0);
    assert_eq!(tuned.config, other);
    assert_eq!(tuned.policy_config, policy_config());

    // At another input side whose FiLM map is as large (224 and 256 px both end at 2×2) the
    // weights are the bundle's; at one that ends larger (288 px: 3×3) it is refused.
    let wider = TrainerConfig {
        image_px: Some(256),
        ..other.clone()
    };
    let tuned = Trainer::fine_tune(&bundle, wider, device.clone()).expect("fine-tune at 256");
    lelan_tests::assert_bit_identical(
        &native_tensors(&trained.model),
        &native_tensors(&tuned.model),
        "fine-tuned at 256 px",
    );
    assert_eq!(tuned.policy_config.image_size_px, 256);
    // So from a training checkpoint.
    let checkpoint = dir.join("checkpoint.safetensors");
    trained.save(&checkpoint).expect("save checkpoint");
    let from_checkpoint = Trainer::fine_tune(
        &checkpoint,
        TrainerConfig {
            image_px: Some(256),
            ..other.clone()
        },
        device.clone(),
    )
    .expect("fine-tune a checkpoint at 256");
    lelan_tests::assert_bit_identical(
        &native_tensors(&trained.model),
        &native_tensors(&from_checkpoint.model),
        "a checkpoint fine-tuned at 256 px",
    );
    assert_eq!(from_checkpoint.policy_config.image_size_px, 256);
    let too_wide = TrainerConfig {
        image_px: Some(288),
        ..other.clone()
    };
    let Err(err) = Trainer::fine_tune(&bundle, too_wide, device.clone()) else {
        panic!("fine-tuned at a side whose map does not fit the weights");
    };
    let err = err.to_string();
    assert!(
        err.contains("224×224")
            && err.contains("2×2")
            && err.contains("288")
            && err.contains("3×3"),
        "{err}"
    );

    // A bundle holding tensors its config builds nothing for (here a grounding head the config
    // does not name) is refused, naming one, instead of losing them.
    let mut with_head = trained.model.policy.clone();
    with_head.grounding =
        Some(lelan_model::GroundingHeadConfig::new(32, Vec::new(), false, 64).init(&device));
    let extra = dir.join("extra.safetensors");
    lelan_model::weights::save_native_bundle(
        &with_head,
        &trained.policy_config,
        trained.model.text.as_ref().expect("text tower"),
        &trained.text_config,
        &extra,
    )
    .expect("save bundle");
    let Err(err) = Trainer::fine_tune(&extra, other.clone(), device.clone()) else {
        panic!("fine-tuned from a bundle with tensors its config does not build");
    };
    let err = err.to_string();
    assert!(
        err.contains("extra.safetensors") && err.contains("`grounding.layers.0."),
        "{err}"
    );

    // A policy file without a text tower has nothing to train the prompts with.
    let bare = dir.join("bare.safetensors");
    lelan_model::weights::save_native(&trained.model.policy, &trained.policy_config, &bare)
        .expect("save");
    let Err(err) = Trainer::fine_tune(&bare, other, device) else {
        panic!("fine-tuned from a policy file without a text tower");
    };
    let err = err.to_string();
    assert!(
        err.contains("text_config") && err.contains("bare.safetensors"),
        "{err}"
    );
}

/// The features `t`'s text tower gives `prompts`, one row each.
fn tower_features(t: &Trainer, prompts: &[String]) -> Vec<Vec<f32>> {
    let f = t.text_features(prompts).expect("features");
    let dim = f.dims()[1];
    let values: Vec<f32> = f.into_data().try_to_vec::<f32>().expect("f32");
    values.chunks(dim).map(<[f32]>::to_vec).collect()
}

/// The mean square gap between the features `t`'s text tower gives each prompt and its
/// target: J_text in closed form.
fn text_gap(t: &Trainer, targets: &[(String, Vec<f32>)]) -> f64 {
    let prompts: Vec<String> = targets.iter().map(|(p, _)| p.clone()).collect();
    let (mut sum, mut n) = (0.0, 0);
    for (f, (_, target)) in tower_features(t, &prompts).iter().zip(targets) {
        for (x, y) in f.iter().zip(target) {
            sum += f64::from(x - y).powi(2);
            n += 1;
        }
    }
    sum / n as f64
}

/// J_text (`text_anchor_weight`): the value a step reports is the mean square gap between the
/// tower's features of the given prompts and their targets (here a relational prompt with the
/// starting tower's feature of its noun alone, and a stored prompt with its own), its gradient
/// reaches the text tower and nothing else (the policy's weights after a step are bit for bit
/// those of the same step without it; the tower's are not), and steps on it pull the
/// relational prompt to its noun.
#[test]
fn j_text_pulls_a_relational_prompt_to_its_noun_through_the_tower_only() {
    let _rng = DEVICE_RNG.lock().unwrap_or_else(|p| p.into_inner());
    let frames = fixture_frames();
    let sampler = Sampler::new(frames.iter().collect(), SamplerConfig::default());
    let device = Device::flex().autodiff();
    let new = |weight: f64| {
        let config = TrainerConfig {
            text_anchor_weight: weight,
            learning_rate: 1e-3,
            ..config()
        };
        Trainer::new(
            config,
            policy_config(),
            ClipTextConfig::tiny(),
            device.clone(),
        )
    };
    // One after the other: each `new` seeds the device's generator again, so both start from
    // the same weights and draw the same dropout.
    let mut without = new(0.0);
    let a = without.step(&sampler).expect("step");
    let mut with = new(1.0);
    let prompts = ["head to the fridge", "go to the red chair"].map(String::from);
    let start = tower_features(&with, &prompts);
    let targets = vec![
        (
            "head to the fridge near the grey monitor".to_string(),
            start[0].clone(),
        ),
        (prompts[1].clone(), start[1].clone()),
    ];
    let wrong = vec![(prompts[1].clone(), vec![0.0; 3])];
    let refused = with.set_text_targets(wrong).expect_err("a 3-wide target");
    assert!(refused.to_string().contains("3 values"), "{refused}");
    with.set_text_targets(targets.clone()).expect("targets");
    let before = text_gap(&with, &targets);
    let relational_before = text_gap(&with, &targets[..1]);
    assert!(before > 0.0 && text_gap(&with, &targets[1..]) == 0.0);
    let b = with.step(&sampler).expect("step");
    assert_eq!(a.text_anchor, 0.0, "weight 0: not computed");
    assert!(
        (b.text_anchor - before).abs() <= 1e-5 * before,
        "J_text {} against the closed form {before}",
        b.text_anchor
    );
    assert_eq!(
        (a.pose, a.collision),
        (b.pose, b.collision),
        "the same batch"
    );
    let (wa, wb) = (native_tensors(&without.model), native_tensors(&with.model));
    let mut tower_moved = false;
    for (name, ta) in &wa {
        let same = ta.data == wb[name].data;
        if name.starts_with("text.") {
            tower_moved |= !same;
        } else {
            assert!(same, "{name} moved with J_text");
        }
    }
    assert!(tower_moved, "J_text left the tower as it was");
    for _ in 0..4 {
        with.step(&sampler).expect("step");
    }
    let after = text_gap(&with, &targets[..1]);
    assert!(
        after < 0.8 * relational_before,
        "relational gap {relational_before} → {after} after 5 steps"
    );
}
