//! Growing a policy (`lelan_model::grow`): the grown network computes what the old one did, on
//! both training paths, its new units carry signal, and a growth it cannot take is refused by
//! what is wrong.

use burn::tensor::{Device, Distribution, Tensor};
use lelan_cpu::CpuPolicy;
use lelan_model::{Growth, LelanConfig, LelanPolicy, PolicyInput, grow};

fn input(config: &LelanConfig, device: &Device) -> PolicyInput {
    let s = config.image_size_px;
    PolicyInput {
        image: Tensor::<4>::random([3, 3, s, s], Distribution::Normal(0.0, 1.0), device),
        text: Tensor::<2>::random([3, config.text_dim], Distribution::Normal(0.0, 1.0), device),
        history: None,
    }
}

fn host(t: Tensor<2>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("f32")
}

fn worst_gap(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn wider() -> Growth {
    Growth {
        film_channels: Some(64),
        head_hidden: Some(vec![128, 64]),
    }
}

#[test]
fn a_grown_policy_commands_what_the_old_one_did() {
    // An autodiff device, as training grows on, for the host path's tape.
    let device = Device::flex().autodiff();
    device.seed(3);
    let config = LelanConfig::tiny();
    let old = config.init(&device);
    let x = input(&config, &device);
    let before = old.forward(x.clone());
    let (grown, grown_config) = grow(old, &config, &wider(), &device).expect("grow");
    assert_eq!(grown_config.film.channels, 64);
    assert_eq!(grown_config.head_hidden, vec![128, 64]);
    // The new units exist: the weights are those of the grown shape.
    assert_eq!(grown.film.generator.weight.val().dims(), [128, 2 * 2 * 64]);
    assert_eq!(grown.head.layers[1].weight.val().dims(), [128, 64]);
    let after = grown.forward(x.clone());
    for (name, a, b) in [
        ("v", before.v_mps.clone(), after.v_mps.clone()),
        ("ω", before.w_radps.clone(), after.w_radps.clone()),
        (
            "FiLM feature",
            before.film_features.clone(),
            after.film_features.clone(),
        ),
    ] {
        let gap = worst_gap(&host(a), &host(b));
        assert!(gap < 1e-5, "{name} moved by {gap:e}");
    }
    // The new FiLM channels carry signal, read by no old unit yet.
    let (_, map) = grown.film.forward_with_map(x.image.clone(), x.text.clone());
    let new_channels = map.narrow(1, 32, 32).abs().sum().into_scalar::<f32>();
    assert!(new_channels > 1.0, "new channels sum to {new_channels}");
    // The host FiLM path of training takes the grown shapes and agrees.
    let rows = std::sync::Arc::new(lelan_cpu::Scratch::default());
    let taped = grown.forward_taped(x, &rows).expect("host path");
    let gap = worst_gap(&host(before.v_mps), &host(taped.output.v_mps));
    assert!(gap < 1e-5, "host path v moved by {gap:e}");
}

#[test]
fn a_growth_the_policy_cannot_take_is_refused_by_name() {
    let device = Device::flex();
    let config = LelanConfig::tiny();
    let refused = |growth: Growth| {
        let policy: LelanPolicy = config.init(&device);
        match grow(policy, &config, &growth, &device) {
            Ok(_) => panic!("{growth:?} was taken"),
            Err(e) => e,
        }
    };
    let film = |c| Growth {
        film_channels: Some(c),
        head_hidden: None,
    };
    let head = |h: Vec<usize>| Growth {
        film_channels: None,
        head_hidden: Some(h),
    };
    assert_eq!(
        refused(film(16)),
        "film_channels 16 is narrower than the policy's 32 channels"
    );
    assert!(
        refused(film(40)).starts_with("film_channels 40: its norm groups would hold 20 channels"),
        "{}",
        refused(film(40))
    );
    assert_eq!(
        refused(head(vec![128])),
        "head_hidden [128] has 1 layers, the policy's head [64, 16] has 2"
    );
    assert_eq!(
        refused(head(vec![128, 8])),
        "head_hidden [128, 8]: 8 is narrower than the policy's layer of 16"
    );
    // No growth is the policy as it was.
    let policy = config.init(&device);
    let (_, same) = grow(policy, &config, &Growth::default(), &device).expect("no growth");
    assert_eq!(same, config);
}
