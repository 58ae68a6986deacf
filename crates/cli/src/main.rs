//! `lelan`: run, convert and benchmark LeLaN policies. A thin layer over the library crates:
//! parse arguments, build the objects, report; exit codes are decided in `main` alone.

mod backend;
mod bench;
mod fixture;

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
    /// Forward latency of a preset at 224×224 (or its own size), with achieved GFLOP/s.
    Bench(bench::BenchArgs),
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Fixture(args) => fixture::run(args),
        Command::Convert { input, output } => {
            let n = lelan_model::weights::convert_pth(&input, &output)?;
            println!("wrote {n} tensors to {}", output.display());
            Ok(())
        }
        Command::Bench(args) => bench::run(args),
    }
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
