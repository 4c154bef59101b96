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
        linear_path_name(engine.linear_path())
    );
    let bar = progress(input.steps as u64, "replay");
    let (out, head) = input.run(&engine, !args.naive, |k| bar.set_position(k as u64))?;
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

/// Max |a − b| over max |b| of a tensor.
fn rel_to_max(a: &[f32], b: &[f64]) -> f64 {
    let scale = b.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-30);
    a.iter().zip(b).fold(0.0f64, |m, (x, y)| m.max((*x as f64 - y).abs())) / scale
}

/// One replayed tensor's largest relative deviation from the expected one, and its tolerance.
struct Deviation {
    name: String,
    err: f64,
    tol: f64,
}

fn compare(out: &ReplayOutput, want: &TensorFile) -> anyhow::Result<()> {
    let mut worst: Vec<Deviation> = Vec::new();
    let (_, loss) = want.f64("loss")?;
    anyhow::ensure!(
        loss.len() == out.loss.len(),
        "expected {} losses, replayed {}",
        loss.len(),
        out.loss.len()
    );
    let lrel = out
        .loss
        .iter()
        .zip(&loss)
        .fold(0.0f64, |m, (a, b)| m.max((*a as f64 - b).abs() / b.abs().max(1e-30)));
    worst.push(Deviation { name: "loss".into(), err: lrel, tol: 1e-5 });
    let err = rel_to_max(&out.grad_features, &want.f64("grad.features")?.1);
    worst.push(Deviation { name: "grad.features".into(), err, tol: 1e-4 });
    for (n, _, g) in &out.grads {
        let err = rel_to_max(g, &want.f64(&format!("grad.{n}"))?.1);
        worst.push(Deviation { name: format!("grad.{n}"), err, tol: 1e-4 });
    }
    for (n, _, p) in &out.final_params {
        let err = rel_to_max(p, &want.f64(&format!("final.{n}"))?.1);
        worst.push(Deviation { name: format!("final.{n}"), err, tol: 1e-5 });
    }
    let mut failed = 0;
    for Deviation { name, err, tol } in &worst {
        let ok = err <= tol;
        failed += !ok as usize;
        println!("  {:<28} {:>10.3e}  (tolerance {:.0e}) {}", name, err, tol, if ok { "ok" } else { "FAIL" });
    }
    anyhow::ensure!(failed == 0, "{failed} tensors differ from the expected output beyond tolerance");
    println!("all {} tensors within tolerance", worst.len());
    Ok(())
}

/// The dense-layer path as `TGRAPH_LINEAR` names it.
fn linear_path_name(p: tgraph::gpu::LinearPath) -> &'static str {
    match p {
        tgraph::gpu::LinearPath::Portable => "portable",
        tgraph::gpu::LinearPath::CpuSubgroup => "cpu",
        tgraph::gpu::LinearPath::CpuNoSubgroup => "cpu-nosg",
    }
}
