//! `tgraph targets RIG --repr R --out F`: sample sequences from a rig and write their poses
//! and T-Graph targets as safetensors.
use super::rig_stats::RigOpts;
use anyhow::Context;
use std::collections::HashMap;
use std::path::PathBuf;
use tgraph::geometry::sample::sample_sequences;
use tgraph::geometry::targets::build_targets;
use tgraph::geometry::tensors::{write_targets, PoseBatch};
use tgraph::{BatchLayout, Repr};

#[derive(clap::Args)]
pub struct Args {
    /// Rig file: COLMAP images.txt, NeRF transforms.json, TUM groundtruth.txt or KITTI poses.
    pub rig: PathBuf,
    /// Target representation: pair-t or relative-t.
    #[arg(long, value_parser = parse_repr)]
    pub repr: Repr,
    /// Cameras per sequence (the largest n when --n-min is given).
    #[arg(long, default_value_t = 8)]
    pub n: usize,
    /// Draw n uniformly from n-min..=n for a ragged batch [default: n].
    #[arg(long)]
    pub n_min: Option<usize>,
    /// Number of sequences B.
    #[arg(long, default_value_t = 200)]
    pub sequences: usize,
    /// Seed of the sequence sampling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output safetensors file.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub rig_opts: RigOpts,
}

fn parse_repr(s: &str) -> Result<Repr, String> {
    s.parse::<Repr>().map_err(|e| e.to_string())
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let rig = args.rig_opts.load(&args.rig)?;
    let n_min = args.n_min.unwrap_or(args.n);
    let seqs = sample_sequences(&rig, n_min..=args.n, args.sequences, args.seed, &args.rig_opts.sample())
        .with_context(|| format!("sampling sequences from {}", args.rig.display()))?;
    let frames: Vec<usize> = seqs.iter().flatten().copied().collect();
    let poses = frames.iter().map(|&f| rig.poses[f]).collect::<Vec<_>>();
    let mut offsets = vec![0usize];
    for s in &seqs {
        offsets.push(offsets[offsets.len() - 1] + s.len());
    }
    let layout = BatchLayout::new(&offsets, poses.len())?;
    let targets = build_targets(&poses, &layout, args.repr, &args.rig_opts.targets())?;
    let masked = targets.mask.iter().filter(|&&m| m == 0.0).count();
    let rows = targets.num_rows();
    let metadata = HashMap::from([
        ("rig".to_string(), args.rig.display().to_string()),
        ("format".to_string(), rig.format.to_string()),
        ("seed".to_string(), args.seed.to_string()),
        ("n_min".to_string(), n_min.to_string()),
        ("n_max".to_string(), args.n.to_string()),
        ("theta_min_deg".to_string(), args.rig_opts.theta_min_deg.to_string()),
    ]);
    write_targets(&args.out, &PoseBatch { poses, layout }, &targets, &frames, metadata)?;
    println!(
        "wrote {}: {} sequences, {} cameras, {rows} {} rows ({masked} masked)",
        args.out.display(),
        seqs.len(),
        frames.len(),
        args.repr
    );
    Ok(())
}
