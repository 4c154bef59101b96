//! `tgraph replay --input IN --output OUT`: replay a training run exported from PyTorch
//! and write tgraph's losses, step-0 gradients and final parameters.
use super::gpu::{progress, GpuOpts};
use anyhow::Context;
use std::path::PathBuf;
use tgraph::io::TensorFile;
use tgraph_lab::replay::{ReplayInput, ReplayOutput};

#[derive(clap::Args)]
pub struct Args {
    /// Replay input (features, offsets, targets, mask, initial parameters, metadata).
    #[arg(long)]
    pub input: PathBuf,
    /// Where to write loss, grad.* and final.* (safetensors).
    #[arg(long)]
    pub output: PathBuf,
    /// Also write the final state (parameters, AdamW state, config) as a checkpoint.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Compare with PyTorch's expected output (loss and final parameters within 1e-5
    /// relative, gradients within 1e-4 of each tensor's largest magnitude); exit 1 if not.
    #[arg(long)]
    pub expected: Option<PathBuf>,
    /// Build the pair rows explicitly instead of the factorised first layer.
    #[arg(long)]
    pub naive: bool,
    #[command(flatten)]
    pub gpu: GpuOpts,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let input =
        ReplayInput::read(&args.input).with_context(|| format!("reading {}", args.input.display()))?;
    let engine = args.gpu.engine()?;
    let c = &input.config;
    eprintln!(
        "replaying {} steps of {} ({}, D = {}, H1 = {}, H2 = {}, {} sequences) on {}, {} dense layers",
        input.steps,
        c.repr,
        c.reduction,
        c.feature_dim,
        c.hidden1,
        c.hidden2,
        input.layout.num_sequences(),
        engine.adapter().label(),
        engine.linear_path().as_str()
    );
    let bar = progress(input.steps as u64, "replay");
    let options = tgraph::HeadOptions::default().with_vars(|k| std::env::var(k).ok())?;
    let (out, head) = input.run(&engine, !args.naive, options, |k| bar.set_position(k as u64))?;
    bar.finish_and_clear();
    out.write(&args.output).with_context(|| format!("writing {}", args.output.display()))?;
    if let Some(ck) = &args.checkpoint {
        head.save(ck).with_context(|| format!("writing {}", ck.display()))?;
    }
    println!(
        "loss: {:.6} -> {:.6} over {} steps; wrote {}",
        out.loss[0],
        out.loss[out.loss.len() - 1],
        out.loss.len(),
        args.output.display()
    );
    if let Some(exp) = &args.expected {
        compare(&out, &TensorFile::read(exp)?)?;
    }
    Ok(())
}

/// Prints each tensor's largest relative deviation from PyTorch's expected output and its
/// tolerance (the comparison the parity tests make); an error if any is beyond it.
fn compare(out: &ReplayOutput, want: &TensorFile) -> anyhow::Result<()> {
    let worst = out.deviations(&want.path.display().to_string(), want)?;
    let mut failed = 0;
    for d in &worst {
        let ok = d.ok();
        failed += !ok as usize;
        println!(
            "  {:<28} {:>10.3e}  (tolerance {:.0e}) {}",
            d.tensor,
            d.err,
            d.tol,
            if ok { "ok" } else { "FAIL" }
        );
    }
    anyhow::ensure!(failed == 0, "{failed} tensors differ from the expected output beyond tolerance");
    println!("all {} tensors within tolerance", worst.len());
    Ok(())
}
