//! `lelan fixture`: the official network on the parity fixtures, through the real loader.

use std::path::PathBuf;

use anyhow::Context;
use burn::tensor::{Tensor, TensorData};
use lelan_model::weights::{
    HostTensor, formula::formula_weights, load_official, read_file, to_bytes, write_atomic,
};
use lelan_model::{LelanConfig, PolicyInput};

/// Arguments of `lelan fixture`.
#[derive(clap::Args, Debug)]
pub struct FixtureArgs {
    /// Fixture directory (`LELAN_PARITY_FIXTURES`, else ../shared/fixtures/parity).
    #[arg(
        long,
        env = "LELAN_PARITY_FIXTURES",
        default_value = "../shared/fixtures/parity"
    )]
    dir: PathBuf,
    /// `lelan` (current image only) or `lelan_col` (with history frames).
    #[arg(long, default_value = "lelan")]
    variant: String,
    /// Backend to run on.
    #[arg(long, default_value = "flex")]
    backend: String,
}

fn tensor<const D: usize>(t: &HostTensor, device: &burn::tensor::Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(t.data.clone(), t.shape.clone()), device)
}

fn host(t: Tensor<2>) -> anyhow::Result<Vec<f32>> {
    t.into_data()
        .try_into_vec_as::<f32>()
        .map_err(|e| anyhow::anyhow!("tensor read-back: {e:?}"))
}

/// Runs the command.
pub fn run(args: FixtureArgs) -> anyhow::Result<()> {
    let config = match args.variant.as_str() {
        "lelan" => LelanConfig::official(),
        "lelan_col" => LelanConfig::official_col(),
        other => anyhow::bail!("unknown variant `{other}` (lelan or lelan_col)"),
    };
    let device = crate::backend::device(&args.backend)?;
    let manifest = args
        .dir
        .join(format!("{}_weights_manifest.json", args.variant));
    let text = std::fs::read_to_string(&manifest)
        .with_context(|| format!("reading {}", manifest.display()))?;
    let weights =
        formula_weights(&text).map_err(|e| anyhow::anyhow!("{}: {e}", manifest.display()))?;
    let checkpoint = std::env::temp_dir().join(format!(
        "lelan-fixture-{}-{}.safetensors",
        args.variant,
        std::process::id()
    ));
    write_atomic(&checkpoint, &to_bytes(&weights, &Default::default()))?;
    let loaded = load_official(&config, &checkpoint, &device);
    let _ = std::fs::remove_file(&checkpoint);
    let (policy, report) = loaded?;
    println!(
        "{}: loaded {} parameters through the official loader ({} stored-but-unused tensors ignored)",
        args.variant,
        report.loaded,
        report.ignored.len()
    );
    let inputs = read_file(
        &args
            .dir
            .join(format!("{}_inputs.safetensors", args.variant)),
    )?
    .tensors;
    let expected = read_file(
        &args
            .dir
            .join(format!("{}_expected.safetensors", args.variant)),
    )?
    .tensors;
    let get = |k: &str| {
        inputs
            .get(k)
            .with_context(|| format!("fixture inputs have no `{k}`"))
    };
    let out = policy.forward(PolicyInput {
        image: tensor(get("current_image")?, &device),
        text: tensor(get("text_feature")?, &device),
        history: inputs.get("history_images").map(|h| tensor(h, &device)),
    });
    let (v, w) = (host(out.v_mps)?, host(out.w_radps)?);
    let (x, z) = (host(out.trajectory.x_m)?, host(out.trajectory.z_m)?);
    let n = config.horizon;
    println!("sample 0, {n} commands of {} s:", config.dt_s);
    println!("  step   v (m/s)   ω (rad/s)   x (m)    z (m)");
    for k in 0..n {
        println!(
            "  {k:>4}  {:>8.4}  {:>9.4}  {:>7.3}  {:>7.3}",
            v[k], w[k], x[k], z[k]
        );
    }
    for (name, ours) in [
        ("linear_vel", &v),
        ("angular_vel", &w),
        ("px", &x),
        ("pz", &z),
    ] {
        let reference = &expected
            .get(name)
            .with_context(|| format!("expected outputs have no `{name}`"))?
            .data;
        let (mut diff, mut norm) = (0.0f64, 0.0f64);
        for (a, b) in ours.iter().zip(reference) {
            diff += ((a - b) as f64).powi(2);
            norm += (*b as f64).powi(2);
        }
        println!(
            "{name}: relative error vs official PyTorch {:.2e}",
            (diff / norm).sqrt()
        );
    }
    Ok(())
}
