//! `tgraph predict --checkpoint CKPT --input IN --output OUT [--repr pair-t|relative-t]`:
//! pairwise translations of a trained head for the features/offsets of a replay-format file.
//!
//! The representation is stated, never guessed: a tgraph checkpoint records it in its
//! config, an official state_dict does not, so there `--repr` is required. A `--repr` that
//! contradicts the checkpoint's config, or an input whose `repr` metadata names the other
//! representation, is an error.
use super::gpu::GpuOpts;
use anyhow::Context;
use std::path::PathBuf;
use tgraph::checkpoint::stored_config;
use tgraph::io::{TensorFile, TensorWriter};
use tgraph::{BatchLayout, Features, Repr, TGraphHead};

#[derive(clap::Args)]
pub struct Args {
    /// A tgraph checkpoint (or an official state_dict saved with safetensors; then --repr).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// A file with `features` f32 [N, D] and `offsets` i64 [B+1] (and optionally `repr`
    /// metadata, which must agree with the head's).
    #[arg(long)]
    pub input: PathBuf,
    /// Where to write `pred` f32 [R, 3] (pair-t rows include the + e3).
    #[arg(long)]
    pub output: PathBuf,
    /// The head's representation: pair-t or relative-t. Required for an official state_dict,
    /// which does not record it; for a tgraph checkpoint it must match its config.
    #[arg(long, value_parser = parse_repr)]
    pub repr: Option<Repr>,
    #[command(flatten)]
    pub gpu: GpuOpts,
}

fn parse_repr(s: &str) -> Result<Repr, String> {
    s.parse::<Repr>().map_err(|e| e.to_string())
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let ckpt = TensorFile::read(&args.checkpoint)?;
    let stored = stored_config(&ckpt).with_context(|| format!("loading {}", args.checkpoint.display()))?;
    let repr = match (stored.as_ref().map(|c| c.repr), args.repr) {
        (None, None) => anyhow::bail!(
            "{} is an official state_dict, which does not record its representation: pass --repr pair-t or --repr relative-t",
            args.checkpoint.display()
        ),
        (Some(said), Some(stated)) if said != stated => anyhow::bail!(
            "--repr {stated} contradicts {}, whose config says repr = {said}",
            args.checkpoint.display()
        ),
        (Some(r), _) | (None, Some(r)) => r,
    };
    let file = TensorFile::read(&args.input)?;
    if let Some(said) = file.metadata.get("repr") {
        let said: Repr =
            said.parse().with_context(|| format!("the repr metadata of {}", args.input.display()))?;
        anyhow::ensure!(
            said == repr,
            "{} is {said} input (its repr metadata), but the head is {repr} ({})",
            args.input.display(),
            if args.repr.is_some() { "--repr" } else { "the checkpoint's config" }
        );
    }
    let engine = args.gpu.engine()?;
    let mut head = TGraphHead::from_file_as(&engine, &ckpt, Some(repr))
        .with_context(|| format!("loading {}", args.checkpoint.display()))?;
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
