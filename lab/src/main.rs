//! The `tgraph` command line. Each subcommand lives in `src/cli/<name>.rs`.
use clap::{Parser, Subcommand};

mod cli;

#[derive(Parser)]
#[command(name = "tgraph", version, about = "Train and check the T-Graph head on any wgpu adapter")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

// Parsed once per process: the size of its largest variant (the experiment's options) does
// not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Command {
    /// List every GPU adapter with its backend, driver and limits.
    Adapters(cli::adapters::Args),
    /// Replay a training run exported from PyTorch and write tgraph's results.
    Replay(cli::replay::Args),
    /// Pairwise translations of a trained head for a batch of features.
    Predict(cli::predict::Args),
    /// Peak, kernel and step benchmarks on every adapter.
    Bench(cli::bench::Args),
    /// Pairwise optical-axis statistics of a camera rig and the representation it suits.
    RigStats(cli::rig_stats::Args),
    /// Sample sparse-view sequences from a rig and write T-Graph targets (safetensors).
    Targets(cli::targets::Args),
    /// RelPose++ metrics of predicted vs ground-truth poses, per number of views.
    Metrics(cli::metrics::Args),
    /// Train a baseline pose estimator with and without T-Graph on seeded rigs; print tables.
    Experiment(cli::experiment::Args),
}

fn main() {
    // SAFETY: the first thing the program does, before any thread exists.
    unsafe { tgraph::gpu::quiet_device_select_without_display() };
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Adapters(a) => cli::adapters::run(a),
        Command::Bench(a) => cli::bench::run(a),
        Command::Replay(a) => cli::replay::run(a),
        Command::Predict(a) => cli::predict::run(a),
        Command::RigStats(a) => cli::rig_stats::run(a),
        Command::Targets(a) => cli::targets::run(a),
        Command::Metrics(a) => cli::metrics::run(a),
        Command::Experiment(a) => cli::experiment::run(a),
    };
    // A kernel still compiling in the background when the process exits can crash the driver.
    tgraph::gpu::finish_background_compiles();
    if let Err(e) = result {
        // One clear line, the cause chain joined; no backtrace.
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
