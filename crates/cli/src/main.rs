//! `lelan`: run, convert and benchmark LeLaN policies. A thin layer over the library crates:
//! parse arguments, build the objects, report; exit codes are decided in `main` alone.

use lelan::{act, backend, bench, eval, fixture, label, ros2, sim, train};

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// LeLaN language-conditioned navigation in pure Rust.
#[derive(Parser, Debug)]
#[command(name = "lelan", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run the official network, rebuilt from the parity fixtures' formula weights and loaded
    /// through the official-checkpoint loader, on the fixtures' stored inputs; print its
    /// velocities and how far they are from the official PyTorch outputs.
    Fixture(fixture::FixtureArgs),
    /// Convert a PyTorch `.pth` checkpoint to safetensors (same names, contiguous f32).
    Convert {
        /// The `.pth` file written by `torch.save(state_dict)`.
        input: PathBuf,
        /// The safetensors file to write (replaced atomically).
        output: PathBuf,
    },
    /// Average native weight files of one network, tensor by tensor (a uniform "model soup" of
    /// fine-tunes from one start), into one file that loads like any of them.
    Average {
        /// The file to write (replaced atomically; a failed run keeps an old one).
        #[arg(long)]
        out: PathBuf,
        /// Native weight files (`lelan train`'s `policy.safetensors`) of one config.
        #[arg(required = true, num_args = 2..)]
        inputs: Vec<PathBuf>,
    },
    /// Forward latency of a preset at 224×224 (or its own size), with achieved GFLOP/s.
    Bench(bench::BenchArgs),
    /// Run a policy on one image and prompt: print the command and the predicted path, and
    /// write the image with the path drawn on it.
    Act(act::ActArgs),
    /// The default policy in held-out simulator worlds: drives to a simple, a noisy and a
    /// two-similar-objects prompt, prints whether it arrived, writes pictures.
    Demo(eval::DemoArgs),
    /// The closed-loop benchmark: policy files and the classical baselines on held-out
    /// episodes, in the paper's table layout (Markdown + JSON).
    Eval(eval::EvalArgs),
    /// Label simulator walks or folders of frames into our dataset format (segment, describe,
    /// instruct, depth, pose, teacher).
    Label(label::LabelArgs),
    /// Inspect datasets in our format.
    #[command(subcommand)]
    Data(DataCommand),
    /// The simulator: view worlds, film walks, evaluate the classical baselines, time the
    /// renderer.
    #[command(subcommand)]
    Sim(sim::SimCommand),
    /// Train a policy on datasets in the official LeLaN layout (TOML run file).
    Train(train::TrainArgs),
    /// Run a policy as a ROS 2 node: camera and prompt topics in, `cmd_vel`, the predicted
    /// path and a status out (pure-Rust DDS; no ROS installation needed). `--help` lists the
    /// topics, types and QoS.
    Ros2(Box<ros2::Ros2Args>),
    /// Encode prompts with a text tower from a weight file (CLIP with OpenAI, LeLaN or Hugging
    /// Face names, safetensors or .pth; a native policy bundle's own tower; or the MiniLM
    /// sentence encoder) and print each
    /// feature; with several prompts, also their cosine similarities, to see which words the
    /// tower tells apart.
    Encode {
        /// CLIP weights, a LeLaN checkpoint that holds them under `text_encoder.`, a native
        /// policy bundle with a text tower (`lelan train`'s `policy.safetensors`), or the
        /// MiniLM sentence encoder (all-MiniLM-L6-v2's `model.safetensors`).
        #[arg(long, alias = "text-encoder")]
        clip: PathBuf,
        /// The prompts, e.g. "go to the white and grey chair".
        #[arg(required = true)]
        prompt: Vec<String>,
        /// Backend to run on.
        #[arg(long, default_value = "flex")]
        backend: String,
    },
}

/// `lelan data` subcommands.
#[derive(Subcommand, Debug)]
enum DataCommand {
    /// Counts of frames, objects and prompts, and the top nouns as a bar chart (PNG).
    Stats(label::StatsArgs),
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Fixture(args) => fixture::run(args),
        Command::Convert { input, output } => {
            let n = lelan_model::weights::convert_pth(&input, &output)?;
            println!("wrote {n} tensors to {}", output.display());
            Ok(())
        }
        Command::Average { out, inputs } => average(&out, &inputs),
        Command::Bench(args) => bench::run(args),
        Command::Act(args) => act::run(args),
        Command::Train(args) => train::run(args),
        Command::Ros2(args) => ros2::run(*args),
        Command::Sim(command) => sim::run(command),
        Command::Label(args) => label::run(args),
        Command::Demo(args) => eval::demo(args),
        Command::Eval(args) => eval::eval(args),
        Command::Data(DataCommand::Stats(args)) => label::stats(args),
        Command::Encode {
            clip,
            prompt,
            backend,
        } => encode(&clip, &prompt, &backend),
    }
}

fn average(out: &std::path::Path, inputs: &[PathBuf]) -> anyhow::Result<()> {
    let file = lelan_model::weights::average_native(inputs)?;
    // Loading the mean before writing it: a file `lelan` could not load is never written.
    let bytes = lelan_model::weights::to_bytes(&file.tensors, &file.metadata);
    let check = lelan_model::weights::read_bytes(&bytes, out)?;
    let device = backend::device("flex")?;
    let config = lelan_model::weights::required_native_config(&check, out)?;
    lelan_model::weights::apply(
        &config,
        &check.tensors,
        lelan_model::weights::Naming::Native,
        out,
        &device,
    )?;
    lelan_model::weights::native_text(&check, out, &device)?;
    lelan_model::weights::write_atomic(out, &bytes)?;
    println!(
        "wrote the mean of {} files ({} tensors) to {}",
        inputs.len(),
        file.tensors.len(),
        out.display()
    );
    Ok(())
}

fn encode(clip: &std::path::Path, prompts: &[String], backend: &str) -> anyhow::Result<()> {
    let device = backend::device(backend)?;
    let encoder = lelan_model::text::load_prompt_encoder(clip, &device)?;
    eprintln!("{}", encoder.describe());
    let mut features = Vec::with_capacity(prompts.len());
    for prompt in prompts {
        let (ids, _) = encoder.token_ids(prompt)?;
        let out = encoder.encode(prompt)?;
        if out.dropped_tokens > 0 {
            eprintln!(
                "warning: {prompt:?} is {} tokens over the encoder's context; they were dropped",
                out.dropped_tokens
            );
        }
        let values = out
            .feature
            .into_data()
            .try_into_vec_as::<f32>()
            .map_err(|e| anyhow::anyhow!("read-back: {e:?}"))?;
        let norm = values.iter().map(|v| v * v).sum::<f32>().sqrt();
        if prompts.len() > 1 {
            println!("{prompt:?}");
        }
        println!("tokens {ids:?}");
        println!(
            "feature [{}], L2 norm {norm:.4}, first 8: {:?}",
            values.len(),
            &values[..8.min(values.len())]
        );
        features.push(values);
    }
    if prompts.len() > 1 {
        println!("\ncosine similarity (rows and columns in the order given)");
        for (i, a) in features.iter().enumerate() {
            let row = features
                .iter()
                .map(|b| format!("{:6.3}", cosine(a, b)))
                .collect::<Vec<_>>()
                .join(" ");
            println!("{row}   {}", prompts[i]);
        }
    }
    Ok(())
}

/// Cosine similarity of two features (0 where one is all zeros).
fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let dot = |x: &[f32], y: &[f32]| {
        x.iter()
            .zip(y)
            .map(|(p, q)| *p as f64 * *q as f64)
            .sum::<f64>()
    };
    let norms = (dot(a, a) * dot(b, b)).sqrt();
    if norms > 0.0 { dot(a, b) / norms } else { 0.0 }
}

/// The mimalloc setting that keeps freed memory instead of returning it to the kernel.
const KEEP_FREED_MEMORY: (&str, &str) = ("MIMALLOC_PURGE_DELAY", "-1");

/// Training frees and touches again hundreds of megabytes per step; mimalloc returns freed
/// pages to the kernel after a delay, and the kernel zero-fills them when they come back
/// (~1.6 ms per MB on the 2-core VMs). With [`KEEP_FREED_MEMORY`] an `official()` step at batch
/// 16 went from 6.4 and 6.9 to 8.0 and 8.6 samples/s on the host FiLM path (two back-to-back
/// pairs of `bench --train`). mimalloc reads its options before `main`, and setting them from
/// here would need `unsafe`, so `train` and `bench --train` run this binary again with the
/// variable set (in place of this process on Unix), unless the user has set it. `None`: go on
/// in this process.
fn rerun_keeping_freed_memory(command: &Command) -> Option<ExitCode> {
    let trains = match command {
        Command::Train(_) => true,
        Command::Bench(args) => args.times_training(),
        _ => false,
    };
    let (key, value) = KEEP_FREED_MEMORY;
    if !trains || std::env::var_os(key).is_some() {
        return None;
    }
    let exe = std::env::current_exe().ok()?;
    eprintln!(
        "lelan: training with {key}={value} (mimalloc keeps freed memory; set {key} to choose otherwise)"
    );
    let mut again = std::process::Command::new(exe);
    again.args(std::env::args_os().skip(1)).env(key, value);
    // On Unix the process becomes its second run (the same pid): a signal to it, SIGKILL
    // included, reaches the training itself, not a parent that would leave it running.
    #[cfg(unix)]
    {
        use std::os::unix::process::CommandExt;
        let e = again.exec();
        eprintln!("lelan: could not run itself again ({e}); training with mimalloc's defaults");
        None
    }
    #[cfg(not(unix))]
    match again.status() {
        Ok(status) => Some(match status.code() {
            Some(0) => ExitCode::SUCCESS,
            Some(code) => ExitCode::from(u8::try_from(code).unwrap_or(1)),
            None => ExitCode::FAILURE,
        }),
        Err(e) => {
            eprintln!("lelan: could not run itself again ({e}); training with mimalloc's defaults");
            None
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Some(code) = rerun_keeping_freed_memory(&cli.command) {
        return code;
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// mimalloc instead of the system allocator: flex allocates fresh buffers of megabytes on every
/// convolution, which glibc maps and the kernel zero-fills each time (`lelan bench`: official()
/// at batch 1 went from 78–82 to 57–67 ms per frame).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[cfg(test)]
mod tests {
    use super::cosine;

    #[test]
    fn cosine_is_the_angle_between_features() {
        assert_eq!(cosine(&[1.0, 0.0], &[0.0, 2.0]), 0.0);
        assert_eq!(cosine(&[3.0, 4.0], &[6.0, 8.0]), 1.0);
        assert_eq!(cosine(&[3.0, 4.0], &[-3.0, -4.0]), -1.0);
        // 60°: (1, 0) against (1, √3).
        assert!((cosine(&[1.0, 0.0], &[1.0, 3f32.sqrt()]) - 0.5).abs() < 1e-7);
        assert_eq!(cosine(&[0.0, 0.0], &[1.0, 2.0]), 0.0);
    }
}
