//! The robot runtime: `Policy::load` of native bundles and official checkpoints, `act` equal
//! to the network run by hand, explicit channel order, and the errors of missing parts.

use burn::tensor::Tensor;
use image::{ImageBuffer, Rgb};
use lelan_cpu::CpuPolicy;
use lelan_infer::image::{normalised_tensor, resize_square};
use lelan_infer::{
    HISTORY_TICKS, HistoryCacheStats, ImageRef, InferError, LoadOptions, Observation, PixelLayout,
    Policy, PrepareOptions, is_host_device,
};
use lelan_model::text::{ClipTextConfig, ClipTokenizer, PromptEncoder};
use lelan_model::weights::{
    HostTensor, formula::formula_weights, save_native, save_native_bundle, to_bytes, write_atomic,
};
use lelan_model::{LelanConfig, PolicyInput};
use lelan_tests::{device, parity_dir, scratch_dir, values};

/// ‖a − b‖ / ‖b‖.
fn relative(a: &[f32], b: &[f32]) -> f64 {
    let d: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).powi(2))
        .sum();
    let t: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
    (d / t).sqrt()
}

/// A 160×120 test picture with structure in every channel.
fn picture() -> ImageBuffer<Rgb<u8>, Vec<u8>> {
    ImageBuffer::from_fn(160, 120, |x, y| {
        Rgb([
            (x * 3 % 256) as u8,
            (y * 5 % 256) as u8,
            ((x + y) % 256) as u8,
        ])
    })
}

#[test]
fn native_bundle_acts_like_the_network_and_bgr_is_bgr() {
    let dir = scratch_dir("runtime-native");
    let device = device();
    // Fixed weights, so a failure can be rerun bit for bit with `--test runtime native_bundle`
    // (run beside this file's other tests, which draw from the same generator, they vary).
    device.seed(7);
    let (config, text_config) = (LelanConfig::tiny(), ClipTextConfig::tiny());
    let network = config.init(&device);
    let tower = text_config.init(&device);
    let path = dir.join("tiny.safetensors");
    save_native_bundle(&network, &config, &tower, &text_config, &path).expect("save");
    let policy = Policy::load(&path, &LoadOptions::modules(), &device).expect("load");

    let rgb = picture();
    let prompt = "go to the blue sofa";
    let action = policy
        .act(
            &Observation {
                current: ImageRef::new(rgb.as_raw(), 160, 120, PixelLayout::Rgb8).expect("rgb"),
                history: None,
            },
            prompt,
        )
        .expect("act");
    // By hand: resize to 96, normalise, CLIP feature, forward.
    let encoder = PromptEncoder::new(ClipTokenizer::openai(), tower, device.clone());
    let out = network.forward(PolicyInput {
        image: normalised_tensor(&resize_square(&rgb, 96), &device),
        text: encoder.encode(prompt).expect("encode").feature,
        history: None,
    });
    let as_f32 = |t: Tensor<2>| values(t).iter().map(|v| *v as f32).collect::<Vec<_>>();
    assert_eq!(action.v_mps, as_f32(out.v_mps));
    assert_eq!(action.w_radps, as_f32(out.w_radps));
    assert_eq!(action.z_m, as_f32(out.trajectory.z_m));
    assert_eq!(action.v_mps.len(), 24);

    // The CPU path (prepared FiLM network): the same action within 1e-5. The velocities are
    // compared each against its own size. The path's points are compared against the size of
    // the whole path: x is the lateral offset, which for a random network driving nearly
    // straight can be a hundredth of z (measured over 15 random inits: max |x| 0.03–0.4 m
    // against max |z| ≈ 2 m). Its own norm is then no scale for rounding: its absolute error
    // stayed at 2e-8–4e-7 m, while ‖Δx‖/‖x‖ reached 1.6e-5 once in CI.
    // The same for the opt-in Winograd residual convolutions.
    for options in [PrepareOptions::default(), PrepareOptions { winograd: true }] {
        let prepared = Policy::load(&path, &LoadOptions::modules(), &device)
            .expect("load")
            .prepare_for_cpu_with(options)
            .expect("prepares");
        assert!(prepared.is_prepared_for_cpu() && !policy.is_prepared_for_cpu());
        let fast = prepared.act_rgb(&rgb, None, prompt).expect("act");
        let points = |a: &lelan_infer::Action| [a.x_m.clone(), a.z_m.clone()].concat();
        for (name, a, b) in [
            ("v", fast.v_mps.clone(), action.v_mps.clone()),
            ("ω", fast.w_radps.clone(), action.w_radps.clone()),
            ("(x, z)", points(&fast), points(&action)),
        ] {
            let e = relative(&a, &b);
            assert!(
                e < 1e-5,
                "prepared path {options:?} {name}: relative error {e:e}"
            );
        }
    }

    // The same picture as BGR bytes, declared as BGR: the same action.
    let bgr: Vec<u8> = rgb
        .as_raw()
        .chunks(3)
        .flat_map(|p| [p[2], p[1], p[0]])
        .collect();
    let from_bgr = policy
        .act(
            &Observation {
                current: ImageRef::new(&bgr, 160, 120, PixelLayout::Bgr8).expect("bgr"),
                history: None,
            },
            prompt,
        )
        .expect("act");
    assert_eq!(from_bgr, action);
    // Declared as RGB by mistake (the official node's bug): a different action.
    let swapped = policy
        .act(
            &Observation {
                current: ImageRef::new(&bgr, 160, 120, PixelLayout::Rgb8).expect("rgb"),
                history: None,
            },
            prompt,
        )
        .expect("act");
    assert_ne!(swapped.v_mps, action.v_mps);

    assert!(matches!(
        policy.act(
            &Observation {
                current: ImageRef::new(rgb.as_raw(), 160, 120, PixelLayout::Rgb8).expect("rgb"),
                history: None
            },
            "  "
        ),
        Err(InferError::Prompt(_))
    ));
}

/// Frame `t` of a drive: the test picture panned `7·t` pixels (all frames distinct).
fn drive_frame(t: u32) -> ImageBuffer<Rgb<u8>, Vec<u8>> {
    let base = picture();
    ImageBuffer::from_fn(160, 120, |x, y| *base.get_pixel((x + 7 * t) % 160, y))
}

#[test]
fn history_tokens_are_kept_for_the_tick_that_uses_them() {
    let dir = scratch_dir("runtime-history");
    let device = device();
    device.seed(9);
    let (config, text_config) = (LelanConfig::tiny_col(), ClipTextConfig::tiny());
    let network = config.init(&device);
    let tower = text_config.init(&device);
    let path = dir.join("tiny_col.safetensors");
    save_native_bundle(&network, &config, &tower, &text_config, &path).expect("save");
    let prompt = "go to the blue sofa";
    let text = PromptEncoder::new(ClipTokenizer::openai(), tower, device.clone())
        .encode(prompt)
        .expect("encode")
        .feature;
    let side = config
        .history
        .as_ref()
        .expect("tiny_col has history")
        .image_size_px;
    let as_f32 = |t: Tensor<2>| values(t).iter().map(|v| *v as f32).collect::<Vec<_>>();
    // Eight ticks of a drive whose history frame is the frame 3 ticks before (the first frame
    // until then, as the official node's buffer starts full of it).
    const TICKS: u32 = 8;
    const LAG: u32 = 3;
    let frames: Vec<_> = (0..TICKS).map(drive_frame).collect();
    let past = |t: u32| &frames[t.saturating_sub(LAG) as usize];
    for prepare in [false, true] {
        let policy = Policy::load(&path, &LoadOptions::modules(), &device).expect("load");
        let (policy, prepared) = if prepare {
            let p = network.prepare().expect("prepares");
            (policy.prepare_for_cpu().expect("prepares"), Some(p))
        } else {
            (policy, None)
        };
        for t in 0..TICKS {
            let frame = &frames[t as usize];
            let action = policy.act_rgb(frame, Some(past(t)), prompt).expect("act");
            // By hand: the whole stack [past, current] through the network.
            let stack = Tensor::cat(
                vec![
                    normalised_tensor(&resize_square(past(t), side), &device),
                    normalised_tensor(&resize_square(frame, side), &device),
                ],
                1,
            );
            let input = PolicyInput {
                image: normalised_tensor(&resize_square(frame, 96), &device),
                text: text.clone(),
                history: Some(stack),
            };
            let out = match &prepared {
                Some(p) => network.forward_prepared(p, input),
                None => network.forward(input),
            };
            // Bit for bit: a kept token is the one the encoder gave the same pixels, and a
            // frame's token does not depend on the other frames in the encoder's batch.
            assert_eq!(
                action.v_mps,
                as_f32(out.v_mps),
                "prepared {prepare}, tick {t}"
            );
            assert_eq!(
                action.w_radps,
                as_f32(out.w_radps),
                "prepared {prepare}, tick {t}"
            );
        }
        // Tick 0 encodes its one frame once (history = current); every later tick encodes
        // only its current frame and finds its history frame kept.
        assert_eq!(
            policy.history_cache_stats(),
            HistoryCacheStats {
                hits: u64::from(TICKS - 1),
                encoded: u64::from(TICKS)
            }
        );
    }
    // Without the cache every tick after the first encodes both frames.
    let uncached = Policy::load(&path, &LoadOptions::modules(), &device)
        .expect("load")
        .with_history_cache(0);
    for t in 0..TICKS {
        uncached
            .act_rgb(&frames[t as usize], Some(past(t)), prompt)
            .expect("act");
    }
    assert_eq!(
        uncached.history_cache_stats(),
        HistoryCacheStats {
            hits: 0,
            encoded: u64::from(1 + 2 * (TICKS - 1))
        }
    );
    // A cache of LAG frames is enough for a history LAG ticks back (each frame is dropped
    // the tick after it served as history); one of LAG − 1 frames drops every frame before
    // it comes back, and finds only the first frame at ticks 1 and 2.
    for (frames_kept, hits) in [(LAG, TICKS - 1), (LAG - 1, 2)] {
        let small = Policy::load(&path, &LoadOptions::modules(), &device)
            .expect("load")
            .with_history_cache(frames_kept as usize);
        for t in 0..TICKS {
            small
                .act_rgb(&frames[t as usize], Some(past(t)), prompt)
                .expect("act");
        }
        assert_eq!(
            small.history_cache_stats().hits,
            u64::from(hits),
            "{frames_kept} frames kept"
        );
    }
}

#[test]
fn official_checkpoint_brings_its_own_clip() {
    let dir = scratch_dir("runtime-official");
    let device = device();
    let mut tensors = formula_weights(
        &std::fs::read_to_string(parity_dir().join("lelan_weights_manifest.json"))
            .expect("manifest"),
    )
    .expect("weights");
    let clip = formula_weights(
        &std::fs::read_to_string(parity_dir().join("clip_text_weights_manifest.json"))
            .expect("manifest"),
    )
    .expect("weights");
    tensors.extend(
        clip.into_iter()
            .map(|(k, t)| (format!("text_encoder.{k}"), t)),
    );
    tensors.insert(
        "text_encoder.logit_scale".into(),
        HostTensor::new(vec![], vec![4.6]),
    );
    let path = dir.join("lelan_official.safetensors");
    write_atomic(&path, &to_bytes(&tensors, &Default::default())).expect("write");
    let policy = Policy::load(&path, &LoadOptions::modules(), &device)
        .expect("official checkpoint loads with its CLIP");
    assert_eq!(policy.config().name, "official");
    let action = policy
        .act_rgb(&picture(), None, "go to the white and grey chair")
        .expect("act");
    assert_eq!(action.v_mps.len(), 24);
    assert!(
        action.v_mps.iter().all(|v| (0.0..=0.5).contains(v)),
        "v within [0, 0.5]: {:?}",
        action.v_mps
    );
    assert!(action.w_radps.iter().all(|w| (-1.0..=1.0).contains(w)));

    // Without its text encoder and without --clip: a clear error.
    tensors.retain(|k, _| !k.starts_with("text_encoder."));
    let bare = dir.join("bare.safetensors");
    write_atomic(&bare, &to_bytes(&tensors, &Default::default())).expect("write");
    assert!(matches!(
        Policy::load(&bare, &LoadOptions::modules(), &device),
        Err(InferError::NoTextEncoder { .. })
    ));
}

#[test]
fn missing_parts_are_errors() {
    let dir = scratch_dir("runtime-errors");
    let device = device();
    let config = LelanConfig::tiny_col();
    let path = dir.join("tiny_col.safetensors");
    save_native(&config.init(&device), &config, &path).expect("save");
    assert!(matches!(
        Policy::load(&path, &LoadOptions::modules(), &device),
        Err(InferError::NoTextEncoder { .. })
    ));
    let text_config = ClipTextConfig::tiny();
    save_native_bundle(
        &config.init(&device),
        &config,
        &text_config.init(&device),
        &text_config,
        &path,
    )
    .expect("save");
    let policy = Policy::load(&path, &LoadOptions::modules(), &device).expect("load");
    let e = policy
        .act_rgb(&picture(), None, "go to the door")
        .expect_err("needs history");
    assert!(matches!(e, InferError::NoHistory { .. }), "{e}");
    let past = image::imageops::flip_horizontal(&picture());
    let action = policy
        .act_rgb(&picture(), Some(&past), "go to the door")
        .expect("with history");
    assert_eq!(action.v_mps.len(), 24);
    // The CPU path prepares the EfficientNet history encoder too: the same action within
    // 1e-5, and the same error without a history frame.
    let prepared = Policy::load(&path, &LoadOptions::modules(), &device)
        .expect("load")
        .prepare_for_cpu()
        .expect("prepares");
    let fast = prepared
        .act_rgb(&picture(), Some(&past), "go to the door")
        .expect("with history");
    for (name, a, b) in [
        ("v", &fast.v_mps, &action.v_mps),
        ("ω", &fast.w_radps, &action.w_radps),
        ("z", &fast.z_m, &action.z_m),
    ] {
        let e = relative(a, b);
        assert!(e < 1e-5, "prepared tiny_col {name}: relative error {e:e}");
    }
    assert!(matches!(
        prepared.act_rgb(&picture(), None, "go to the door"),
        Err(InferError::NoHistory { .. })
    ));
    // A text tower of the wrong width for the policy.
    let wide = ClipTextConfig {
        embed_dim: 64,
        ..ClipTextConfig::tiny()
    };
    save_native_bundle(
        &config.init(&device),
        &config,
        &wide.init(&device),
        &wide,
        &path,
    )
    .expect("save");
    assert!(matches!(
        Policy::load(&path, &LoadOptions::modules(), &device),
        Err(InferError::TextWidth {
            expected: 128,
            found: 64
        })
    ));
}

#[test]
fn the_runtime_crate_example_names_a_file_that_loads_and_acts() {
    // The example in lelan-infer's crate docs, run from the repository root as a user would:
    // the file it names exists and gives a finite first command for its black frame.
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let docs = std::fs::read_to_string(root.join("crates/infer/src/lib.rs")).expect("lib.rs");
    let named = docs
        .split("Policy::load(\"")
        .nth(1)
        .and_then(|rest| rest.split('"').next())
        .expect("the example loads a file by name");
    let policy = Policy::load(&root.join(named), &LoadOptions::default(), &device())
        .unwrap_or_else(|e| panic!("the example's {named}: {e}"));
    // On flex the default is the prepared path.
    assert!(policy.is_prepared_for_cpu());
    let frame = vec![0u8; 640 * 480 * 3];
    let image = ImageRef::new(&frame, 640, 480, PixelLayout::Bgr8).expect("640×480 BGR");
    let action = policy
        .act_stream(image, "go to the red chair")
        .expect("acts");
    assert_eq!(action.v_mps.len(), 24);
    assert!(
        action
            .v_mps
            .iter()
            .chain(&action.w_radps)
            .all(|v| v.is_finite())
    );
}

/// A native bundle of `config` with random weights and the tiny text tower, in `dir`.
fn random_bundle(dir: &std::path::Path, config: &LelanConfig) -> std::path::PathBuf {
    let device = device();
    let text_config = ClipTextConfig::tiny();
    let path = dir.join(format!("{}.safetensors", config.name));
    let (network, tower) = (config.init(&device), text_config.init(&device));
    save_native_bundle(&network, config, &tower, &text_config, &path).expect("save");
    path
}

#[test]
fn load_prepares_on_a_host_device_unless_told_not_to() {
    let device = device();
    assert!(is_host_device(&device) && is_host_device(&device.clone().autodiff()));
    let dir = scratch_dir("runtime-load-options");
    let path = random_bundle(&dir, &LelanConfig::tiny());
    let auto = Policy::load(&path, &LoadOptions::default(), &device).expect("load");
    let modules = Policy::load(&path, &LoadOptions::modules(), &device).expect("load");
    assert!(auto.is_prepared_for_cpu() && !modules.is_prepared_for_cpu());
    // The two paths agree (within the prepared path's 1e-5).
    let prompt = "go to the red chair";
    let (a, b) = (
        auto.act_rgb(&picture(), None, prompt).expect("act"),
        modules.act_rgb(&picture(), None, prompt).expect("act"),
    );
    assert!(relative(&a.v_mps, &b.v_mps) < 1e-5);
    assert!(relative(&a.w_radps, &b.w_radps) < 1e-5);
}

#[test]
fn a_stream_gives_a_history_policy_the_frame_of_history_ticks_before() {
    let dir = scratch_dir("runtime-stream");
    let device = device();
    device.seed(4);
    let path = random_bundle(&dir, &LelanConfig::tiny_col());
    let mut policy = Policy::load(&path, &LoadOptions::modules(), &device).expect("load");
    let prompt = "go to the blue sofa";
    let ticks = HISTORY_TICKS as u32 + 4;
    let frames: Vec<_> = (0..ticks).map(drive_frame).collect();
    // By hand: the frame HISTORY_TICKS calls back, the first frame until there is one.
    let by_hand = |t: u32| {
        let past = &frames[t.saturating_sub(HISTORY_TICKS as u32) as usize];
        policy
            .act_rgb(&frames[t as usize], Some(past), prompt)
            .expect("act")
            .v_mps
    };
    let expected: Vec<_> = (0..ticks).map(by_hand).collect();
    for round in 0..2 {
        // A second stream after reset_stream starts again from its own first frame.
        policy.reset_stream();
        for t in 0..ticks {
            let got = policy
                .act_stream_rgb(&frames[t as usize], prompt)
                .expect("act")
                .v_mps;
            assert_eq!(got, expected[t as usize], "round {round}, tick {t}");
        }
    }
    // The history matters: tick 12 with the frame of tick 11 as history acts otherwise.
    let t = ticks - 1;
    let other = policy
        .act_rgb(&frames[t as usize], Some(&frames[t as usize - 1]), prompt)
        .expect("act")
        .v_mps;
    assert_ne!(other, expected[t as usize]);
    // Set to 3 ticks, the frame of tick 10 acts with that of tick 7 (as trained on frames
    // 0.3 s apart).
    policy.set_history_ticks(3);
    let three: Vec<_> = (0..ticks)
        .map(|t| {
            policy
                .act_stream_rgb(&frames[t as usize], prompt)
                .expect("act")
                .v_mps
        })
        .collect();
    for t in [0u32, 2, 3, 10] {
        let past = &frames[t.saturating_sub(3) as usize];
        let want = policy
            .act_rgb(&frames[t as usize], Some(past), prompt)
            .expect("act")
            .v_mps;
        assert_eq!(three[t as usize], want, "three ticks back, tick {t}");
    }
}

/// A policy trained on MiniLM features (`text_dim` 384, no tower in its file) finds the
/// encoder at `minilm/model.safetensors` beside it, and then acts as with the encoder given
/// by hand (bit for bit) and as its network on MiniLM's feature; without it, loading fails
/// naming what to pass.
#[test]
fn a_minilm_policy_finds_its_encoder_beside_it() {
    let device = device();
    let dir = scratch_dir("runtime-minilm-beside");
    let mut config = LelanConfig::tiny();
    config.text_dim = 384;
    config.film.text_dim = 384;
    let path = dir.join("policy.safetensors");
    let network = config.init(&device);
    save_native(&network, &config, &path).expect("save");
    let err = Policy::load(&path, &LoadOptions::modules(), &device).expect_err("no encoder");
    assert!(
        matches!(err, InferError::NoTextEncoder { .. }) && err.to_string().contains("fetch_minilm"),
        "{err}"
    );
    let minilm = lelan_tests::minilm_weights();
    std::fs::create_dir_all(dir.join("minilm")).expect("folder");
    std::os::unix::fs::symlink(&minilm, dir.join("minilm/model.safetensors")).expect("link");
    let beside = Policy::load(&path, &LoadOptions::modules(), &device).expect("load");
    let given = LoadOptions {
        clip: Some(minilm.clone()),
        ..LoadOptions::modules()
    };
    let by_hand = Policy::load(&path, &given, &device).expect("load");
    let prompt = "go to the chair on the left";
    let a = beside.act_rgb(&picture(), None, prompt).expect("act");
    let b = by_hand.act_rgb(&picture(), None, prompt).expect("act");
    assert_eq!((&a.v_mps, &a.w_radps), (&b.v_mps, &b.w_radps));
    let encoder = lelan_model::text::load_prompt_encoder(&minilm, &device).expect("MiniLM");
    let text = encoder.encode(prompt).expect("encode").feature;
    let s = config.image_size_px;
    let image = normalised_tensor(&resize_square(&picture(), s), &device);
    let out = network.forward(PolicyInput {
        image,
        text,
        history: None,
    });
    let v: Vec<f32> = values(out.v_mps).iter().map(|&v| v as f32).collect();
    assert!(relative(&a.v_mps, &v) < 1e-5, "{:?} against {v:?}", a.v_mps);
    // The prepared CPU path (the default on a host device) gives the same, within its 1e-5.
    let prepared = Policy::load(&path, &LoadOptions::default(), &device).expect("load");
    assert!(prepared.is_prepared_for_cpu());
    let c = prepared.act_rgb(&picture(), None, prompt).expect("act");
    assert!(
        relative(&c.v_mps, &a.v_mps) < 1e-5,
        "{:?} against {:?}",
        c.v_mps,
        a.v_mps
    );
    assert!(relative(&c.w_radps, &a.w_radps) < 1e-5);
}
