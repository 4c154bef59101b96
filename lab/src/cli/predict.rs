//! `tgraph predict --checkpoint CKPT --input IN --output OUT`: pairwise translations of a
//! trained head for the features/offsets of a replay-format file.
use super::gpu::GpuOpts;
use anyhow::Context;
use std::path::PathBuf;
use tgraph::io::{TensorFile, TensorWriter};
use tgraph::{BatchLayout, Features, TGraphHead};

#[derive(clap::Args)]
pub struct Args {
    /// A tgraph checkpoint (or an official state_dict saved with safetensors).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// A file with `features` f32 [N, D] and `offsets` i64 [B+1].
    #[arg(long)]
    pub input: PathBuf,
    /// Where to write `pred` f32 [R, 3] (pair-t rows include the + e3).
    #[arg(long)]
    pub output: PathBuf,
    #[command(flatten)]
    pub gpu: GpuOpts,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let engine = args.gpu.engine()?;
    let mut head = TGraphHead::load(&engine, &args.checkpoint, None)
        .with_context(|| format!("loading {}", args.checkpoint.display()))?;
    let file = TensorFile::read(&args.input)?;
    let (shape, features) = file.f32("features")?;
    anyhow::ensure!(shape.len() == 2, "features must be [N, D], got {shape:?}");
    let (_, offsets) = file.i64("offsets")?;
    let layout = BatchLayout::from_i64(&offsets, shape[0])?;
    let pred = head.predict(&layout, Features::Host(&features))?;
    let rows = pred.len() / 3;
    TensorWriter::new()
        .f32("pred", &[rows, 3], &pred)
        .meta("repr", head.config().repr)
        .write(&args.output)
        .with_context(|| format!("writing {}", args.output.display()))?;
    println!("wrote {rows} {} rows to {}", head.config().repr, args.output.display());
    Ok(())
}
