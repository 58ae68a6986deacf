//! The host FiLM path of training (`lelan_cpu::CpuPolicy::forward_taped`, the trainer's default on a CPU
//! device) gives the gradients burn's autodiff gives through the modules: every parameter of
//! the policy *and* of the text tower feeding it (reached through the FiLM parameters'
//! gradient, a second backward), within 1e-4 relative per tensor.

use burn::module::{Module, ModuleVisitor, Param, list_param_ids};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Distribution, Tensor};
use lelan_cpu::CpuPolicy;
use lelan_model::text::{ClipTextConfig, ClipTokenizer, Padding};
use lelan_model::{
    LelanConfig, PolicyInput, PolicyOutput, collision_objective_masked, pose_objective,
    smooth_objective,
};
use lelan_train::{TrainModel, gradients_params};

/// The worst difference between two sets of gradients of `model`, relative to the tensor's
/// norm in `b` — or, for a gradient that is zero in exact arithmetic and only rounding here
/// (an attention key bias: softmax ignores a shift shared by all keys), to 1e-3 of the largest
/// gradient norm, whichever is larger — with its parameter, and how many parameters both hold.
fn compare(model: &TrainModel, a: &GradientsParams, b: &GradientsParams) -> (f32, String, usize) {
    struct Visit<'a> {
        a: &'a GradientsParams,
        b: &'a GradientsParams,
        path: Vec<String>,
        norms: Vec<(String, f32, f32)>,
    }
    impl ModuleVisitor for Visit<'_> {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.path.push(name.to_owned());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let name = self.path.join(".");
            let (Some(a), Some(b)) = (self.a.get::<D>(param.id), self.b.get::<D>(param.id)) else {
                panic!("{name}: a gradient on one path only");
            };
            let d = (a - b.clone()).square().sum().into_scalar::<f32>().sqrt();
            let n = b.square().sum().into_scalar::<f32>().sqrt();
            self.norms.push((name, d, n));
        }
    }
    let mut v = Visit {
        a,
        b,
        path: Vec::new(),
        norms: Vec::new(),
    };
    model.visit(&mut v);
    let largest = v.norms.iter().map(|n| n.2).fold(0.0f32, f32::max);
    let worst = v
        .norms
        .iter()
        .map(|(name, d, n)| (d / n.max(1e-3 * largest), name.clone()))
        .fold(
            (0.0f32, String::new()),
            |w, x| if x.0 > w.0 { x } else { w },
        );
    (worst.0, worst.1, v.norms.len())
}

/// `image` and the trained tower's features of `tokens`, without history frames.
fn tower_input(
    model: &TrainModel,
    image: &Tensor<4>,
    tokens: &[lelan_model::text::Tokens],
) -> PolicyInput {
    PolicyInput {
        image: image.clone(),
        text: model.text.as_ref().expect("trained tower").forward(
            tokens,
            Padding::RealLength,
            &image.device(),
        ),
        history: None,
    }
}

/// `loss_of` on `input()` through the modules and through the host FiLM path: the losses
/// agree within 1e-5 relative and every parameter's gradient within 1e-4 ([`compare`]).
/// Returns both outputs (modules, host) for further checks.
fn both_paths(
    model: &TrainModel,
    input: impl Fn() -> PolicyInput,
    loss_of: impl Fn(&PolicyOutput) -> Tensor<1>,
) -> (PolicyOutput, PolicyOutput) {
    let out = model.policy.forward(input());
    let modules_loss = loss_of(&out);
    let modules = GradientsParams::from_grads(modules_loss.clone().backward(), model);
    let rows = std::sync::Arc::new(lelan_cpu::Scratch::default());
    let taped = model
        .policy
        .forward_taped(input(), &rows)
        .expect("host forward");
    let host_out = taped.output.clone();
    let host_loss = loss_of(&taped.output);
    let e = ((host_loss.clone().into_scalar::<f64>() - modules_loss.into_scalar::<f64>())
        / host_loss.clone().into_scalar::<f64>())
    .abs();
    assert!(e < 1e-5, "loss differs by {e:e} relative");
    let host = gradients_params(
        taped
            .backward(&model.policy, host_loss)
            .expect("host backward"),
        model,
    );
    let (worst, name, both) = compare(model, &host, &modules);
    println!("{both} gradients; worst relative difference {worst:.2e} ({name})");
    assert_eq!(
        both,
        list_param_ids(model).len(),
        "every parameter on both paths"
    );
    assert!(worst < 1e-4, "gradient of {name} off by {worst:e}");
    (out, host_out)
}

#[test]
fn host_film_gradients_equal_autodiff_through_the_modules() {
    let device = Device::flex().autodiff();
    device.seed(5);
    let config = LelanConfig::tiny();
    let model = TrainModel {
        policy: config.init(&device),
        text: Some(ClipTextConfig::tiny().init(&device)),
    };
    let tokenizer = ClipTokenizer::openai();
    let tokens: Vec<_> = ["go to the red chair", "find the white table", "the plant"]
        .iter()
        .map(|p| tokenizer.tokenize(p))
        .collect();
    let s = config.image_size_px;
    let image = Tensor::<4>::random([3, 3, s, s], Distribution::Normal(0.0, 1.0), &device);
    let target = Tensor::<2>::from_floats([[2.0, 0.5], [1.0, -1.0], [3.0, 0.2]], &device);
    let teacher = Tensor::<3>::random(
        [3, config.horizon, 2],
        Distribution::Normal(0.0, 1.0),
        &device,
    );
    let valid = Tensor::<1>::ones([3], &device);
    // J_pose + J_smooth + 10·J_col, as a fine-tuning step.
    let loss_of = |out: &PolicyOutput| {
        pose_objective(&out.trajectory, target.clone())
            + smooth_objective(out.v_mps.clone(), out.w_radps.clone())
            + collision_objective_masked(
                &out.trajectory,
                target.clone(),
                teacher.clone(),
                valid.clone(),
            ) * 10.0
    };
    let input = || tower_input(&model, &image, &tokens);

    both_paths(&model, input, loss_of);
    let rows = std::sync::Arc::new(lelan_cpu::Scratch::default());

    // Bad input is an error naming what is wrong, not a panic.
    let wrong = PolicyInput {
        image: Tensor::<4>::zeros([3, 3, s + 1, s], &device),
        ..input()
    };
    let Err(e) = model.policy.forward_taped(wrong, &rows) else {
        panic!("a {}×{s} image was accepted", s + 1);
    };
    assert_eq!(
        e,
        lelan_cpu::CpuError::Layer(format!(
            "current image is {}×{s}, the policy expects {s}×{s}",
            s + 1
        ))
    );
}

/// With a fused grounding head and J_ground in the loss, the map's gradient (from the head's
/// logits and from the token it adds) joins the deep layers' on the host path
/// (`FilmTape::backward_with_map`): every gradient, the head's included, equals the modules'
/// within 1e-4 relative, and the logits and commands are the same.
#[test]
fn host_film_gradients_with_a_grounding_head_equal_autodiff_through_the_modules() {
    let device = Device::flex().autodiff();
    device.seed(11);
    let config = LelanConfig {
        grounding: Some(lelan_model::GroundingHeadConfig::new(32, vec![8], true, 64)),
        ..LelanConfig::tiny()
    };
    let mut policy = config.init(&device);
    // The fused projection starts at zero; random weights let the map's gradient flow
    // through it too.
    policy.grounding.as_mut().expect("built with a head").fusion =
        Some(burn::nn::LinearConfig::new(32 + 2, 64).init(&device));
    assert!(policy.is_fused());
    let model = TrainModel {
        policy,
        text: Some(ClipTextConfig::tiny().init(&device)),
    };
    let tokenizer = ClipTokenizer::openai();
    let tokens: Vec<_> = ["go to the red chair", "the chair on the left"]
        .iter()
        .map(|p| tokenizer.tokenize(p))
        .collect();
    let s = config.image_size_px;
    let image = Tensor::<4>::random([2, 3, s, s], Distribution::Normal(0.0, 1.0), &device);
    let target = Tensor::<2>::from_floats([[2.0, 0.5], [1.0, -1.0]], &device);
    let boxes = Tensor::<2>::from_floats([[0.2, 0.6, 0.1, 0.3], [0.5, 0.9, 0.6, 0.95]], &device);
    let loss_of = |out: &PolicyOutput| {
        let logits = out
            .grounding
            .clone()
            .expect("a policy with a head gives logits");
        let [_, positions] = logits.dims();
        let side = lelan_model::grounding::grid_side(positions);
        assert_eq!(side * side, positions);
        pose_objective(&out.trajectory, target.clone())
            + lelan_model::grounding_objective(logits, lelan_model::box_target(boxes.clone(), side))
                * 3.0
    };
    let input = || tower_input(&model, &image, &tokens);
    let (modules, host) = both_paths(&model, input, loss_of);
    let gap = |a: Tensor<2>, b: Tensor<2>| (a - b).abs().max().into_scalar::<f32>();
    let logits_gap = gap(
        host.grounding.expect("logits"),
        modules.grounding.expect("logits"),
    );
    assert!(logits_gap < 1e-4, "logits differ by {logits_gap}");
    let v_gap = gap(host.v_mps, modules.v_mps);
    assert!(v_gap < 1e-5, "commands differ by {v_gap}");
}
