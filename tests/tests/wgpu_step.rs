//! One training step of `tiny()` on wgpu against the same step on flex: same weights, same
//! batch, the loss, every gradient and every updated weight within 1e-4 (relative, per tensor).
//! Built only with `--features wgpu`; `.ci/run` installs Mesa's software Vulkan driver
//! (lavapipe) and runs it, so the GPU backend is exercised on a machine without a GPU.
#![cfg(feature = "wgpu")]

use std::collections::BTreeMap;

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use lelan_model::weights::{load_native, native_tensors, save_native};
use lelan_model::{
    LelanConfig, LelanPolicy, PolicyInput, collision_objective_masked, pose_objective,
    smooth_objective,
};

/// Deterministic values in [-1, 1) (an LCG), identical on every device.
fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn tensor<const D: usize>(shape: [usize; D], seed: u64, scale: f32, device: &Device) -> Tensor<D> {
    let n = shape.iter().product();
    let v: Vec<f32> = values(n, seed).into_iter().map(|x| x * scale).collect();
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// Every parameter's gradient, by native name.
fn gradients(policy: &LelanPolicy, grads: &burn::tensor::Gradients) -> Grads {
    struct Collect<'a> {
        path: Vec<String>,
        grads: &'a burn::tensor::Gradients,
        out: Grads,
    }
    impl ModuleVisitor for Collect<'_> {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.path.push(name.to_owned());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = param.val().grad(self.grads) {
                let v = g
                    .into_data()
                    .try_into_vec_as::<f32>()
                    .expect("f32 gradient");
                self.out.insert(self.path.join("."), v);
            }
        }
    }
    let mut c = Collect {
        path: Vec::new(),
        grads,
        out: BTreeMap::new(),
    };
    policy.visit(&mut c);
    c.out
}

type Grads = BTreeMap<String, Vec<f32>>;

struct Step {
    loss: f32,
    grads: Grads,
    weights: Grads,
}

fn step(policy: LelanPolicy, config: &LelanConfig, device: &Device) -> Step {
    let (batch, s) = (2, config.image_size_px);
    let input = PolicyInput {
        image: tensor([batch, 3, s, s], 1, 1.5, device),
        text: tensor([batch, config.text_dim], 2, 0.5, device),
        history: None,
    };
    let target = tensor([batch, 2], 3, 2.0, device);
    let teacher = tensor([batch, 8, 2], 4, 1.0, device);
    let valid = Tensor::<1>::from_data(TensorData::new(vec![1.0f32, 0.0], [batch]), device);
    let out = policy.forward(input);
    let loss = pose_objective(&out.trajectory, target.clone())
        + smooth_objective(out.v_mps, out.w_radps)
        + collision_objective_masked(&out.trajectory, target, teacher, valid) * 10.0;
    let value = loss.clone().into_scalar::<f32>();
    let raw = loss.backward();
    let grads = gradients(&policy, &raw);
    let params = GradientsParams::from_grads(raw, &policy);
    let mut optim = AdamWConfig::new()
        .with_epsilon(1e-8)
        .with_weight_decay(0.01)
        .init();
    let policy = optim.step(1e-4, policy, params);
    let weights = native_tensors(&policy)
        .into_iter()
        .map(|(k, t)| (k, t.data))
        .collect();
    Step {
        loss: value,
        grads,
        weights,
    }
}

fn relative(a: &[f32], b: &[f32]) -> f64 {
    let (mut d, mut n) = (0.0f64, 0.0f64);
    for (x, y) in a.iter().zip(b) {
        d += (*x as f64 - *y as f64).powi(2);
        n += (*y as f64).powi(2);
    }
    if n == 0.0 { d.sqrt() } else { (d / n).sqrt() }
}

/// The largest per-tensor relative error of `got` against `expected`, and its tensor.
fn worst_of(got: &Grads, expected: &Grads) -> (f64, String) {
    expected
        .iter()
        .map(|(key, e)| (relative(&got[key], e), key.clone()))
        .fold((0.0, String::new()), |a, b| if b.0 > a.0 { b } else { a })
}

#[test]
fn one_training_step_on_wgpu_matches_flex() {
    let config = LelanConfig::tiny();
    let cpu = Device::flex().autodiff();
    cpu.seed(11);
    let dir = lelan_tests::scratch_dir("wgpu-step");
    let path = dir.join("policy.safetensors");
    save_native(&config.init(&cpu), &config, &path).expect("save");
    let gpu = Device::wgpu(Default::default()).autodiff();
    let (_, on_cpu) = load_native(&path, &cpu).expect("load on flex");
    let (_, on_gpu) = load_native(&path, &gpu).expect("load on wgpu");
    drop(dir);

    let flex = step(on_cpu, &config, &cpu);
    let wgpu = step(on_gpu, &config, &gpu);

    let loss = ((wgpu.loss - flex.loss) / flex.loss).abs();
    println!(
        "loss flex {} wgpu {} (relative {loss:.2e})",
        flex.loss, wgpu.loss
    );
    assert!(loss < 1e-4, "loss differs by {loss:e} relative");
    assert_eq!(
        flex.grads.keys().collect::<Vec<_>>(),
        wgpu.grads.keys().collect::<Vec<_>>(),
        "the same parameters get gradients"
    );
    assert!(flex.grads.len() > 20, "only {} gradients", flex.grads.len());
    let worst = worst_of(&wgpu.grads, &flex.grads);
    println!(
        "{} gradients; worst relative error {:.2e} ({})",
        flex.grads.len(),
        worst.0,
        worst.1
    );
    assert!(
        worst.0 < 1e-4,
        "gradient of {} off by {:e}",
        worst.1,
        worst.0
    );
    let worst = worst_of(&wgpu.weights, &flex.weights);
    println!(
        "updated weights: worst relative error {:.2e} ({})",
        worst.0, worst.1
    );
    assert!(worst.0 < 1e-4, "updated {} off by {:e}", worst.1, worst.0);
}

/// The exact GELU derivative Φ(x) + x·φ(x).
fn gelu_derivative(x: f64) -> f64 {
    let phi = (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
    // Φ by the complementary error function's series-free identity through erf:
    // Φ(x) = ½ (1 + erf(x/√2)); erf from its Taylor series, converged for |x| ≤ 5.
    let z = x / std::f64::consts::SQRT_2;
    let (mut term, mut sum, mut k) = (z, z, 0.0);
    while term.abs() > 1e-17 * sum.abs().max(1e-300) {
        k += 1.0;
        term *= -z * z / k;
        sum += term / (2.0 * k + 1.0);
    }
    let erf = 2.0 / std::f64::consts::PI.sqrt() * sum;
    0.5 * (1.0 + erf) + x * phi
}

#[test]
fn gelu_gradient_is_exact_on_wgpu() {
    // burn 0.22's fused gelu backward is off by up to 8.7e-4 on wgpu; ours composes erf.
    let xs: Vec<f32> = (0..2001).map(|i| -5.0 + i as f32 * 0.005).collect();
    let device = Device::wgpu(Default::default()).autodiff();
    let x = Tensor::<1>::from_data(TensorData::new(xs.clone(), [xs.len()]), &device).require_grad();
    let grads = lelan_model::transformer::gelu_erf(x.clone())
        .sum()
        .backward();
    let got = x
        .grad(&grads)
        .expect("gradient")
        .into_data()
        .try_into_vec_as::<f32>()
        .expect("f32");
    let worst = xs
        .iter()
        .zip(&got)
        .map(|(x, g)| (*g as f64 - gelu_derivative(*x as f64)).abs())
        .fold(0.0, f64::max);
    println!("gelu derivative on wgpu: max abs error {worst:.2e}");
    assert!(worst < 2e-6, "gelu derivative off by {worst:e}");
}
