//! `tgraph rig-stats RIG`: optical-axis statistics of a rig and the representation it suits.
use anyhow::Context;
use std::path::{Path, PathBuf};
use tgraph::geometry::rig_stats::{
    rig_stats, RigStats, RigStatsOptions, MAX_MASKED_SHARE, MIN_IN_FRONT_SHARE, MIN_MEDIAN_AXIS_ANGLE_DEG,
};
use tgraph::geometry::rigs::{load_rig, load_rig_as, Rig, RigFormat};
use tgraph::geometry::sample::{SampleOptions, DEFAULT_MIN_GAP};
use tgraph::geometry::targets::TargetOptions;

#[derive(clap::Args)]
pub struct Args {
    /// Rig file: COLMAP images.txt, NeRF transforms.json, TUM groundtruth.txt or KITTI poses.
    pub rig: PathBuf,
    /// Cameras per sampled sequence.
    #[arg(long, default_value_t = 8)]
    pub n: usize,
    /// Number of sampled sequences.
    #[arg(long, default_value_t = 200)]
    pub sequences: usize,
    /// Seed of the sequence sampling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one JSON object instead of the report.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub rig_opts: RigOpts,
}

/// Options shared by the commands that read and sample a rig.
#[derive(clap::Args)]
pub struct RigOpts {
    /// Minimum frame gap inside a sequence of a trajectory rig (TUM, KITTI) [default: 100].
    #[arg(long)]
    pub min_gap: Option<usize>,
    /// Axes within this angle of parallel use the midpoint fallback (degrees).
    #[arg(long, default_value_t = 1.0)]
    pub theta_min_deg: f64,
    /// Rig format, instead of detecting it: colmap, nerf, tum or kitti.
    #[arg(long)]
    pub format: Option<String>,
}

impl RigOpts {
    pub fn load(&self, path: &Path) -> anyhow::Result<Rig> {
        let rig = match &self.format {
            Some(f) => load_rig_as(path, f.parse::<RigFormat>()?)?,
            None => load_rig(path)?,
        };
        Ok(rig)
    }
    pub fn sample(&self) -> SampleOptions {
        SampleOptions { min_gap: self.min_gap, ..SampleOptions::default() }
    }
    pub fn targets(&self) -> TargetOptions {
        TargetOptions { theta_min_deg: self.theta_min_deg }
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let rig = args.rig_opts.load(&args.rig)?;
    let opts = RigStatsOptions {
        n: args.n,
        sequences: args.sequences,
        seed: args.seed,
        sample: args.rig_opts.sample(),
        targets: args.rig_opts.targets(),
    };
    let stats = rig_stats(&rig, &opts).with_context(|| format!("rig-stats of {}", args.rig.display()))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&stats)?);
    } else {
        print!("{}", report(&args.rig, &stats, &opts));
    }
    Ok(())
}

fn pct(x: f64) -> String {
    format!("{:.1}%", 100.0 * x)
}

/// The human-readable report.
fn report(path: &Path, s: &RigStats, opts: &RigStatsOptions) -> String {
    use std::fmt::Write;
    let mut o = String::new();
    let _ = writeln!(o, "rig: {} ({}, {}, {} frames)", path.display(), s.format, s.kind, s.frames);
    let gap = if s.min_gap > 1 { format!(", frames ≥ {} apart", s.min_gap) } else { String::new() };
    let _ = writeln!(
        o,
        "sampled {} sequences of n = {} (seed {}{gap}): {} camera pairs",
        s.sequences, s.n, opts.seed, s.pairs
    );
    let q = s.axis_angle_deg;
    let _ = writeln!(
        o,
        "\npairwise optical-axis angle (deg): min {:.1}  q1 {:.1}  median {:.1}  q3 {:.1}  max {:.1}",
        q.min, q.q1, q.median, q.q3, q.max
    );
    let last = s.axis_angle_histogram.iter().rposition(|b| b.count > 0).unwrap_or(0);
    let peak = s.axis_angle_histogram.iter().map(|b| b.count).max().unwrap_or(1).max(1);
    for b in &s.axis_angle_histogram[..=last] {
        let bar = "#".repeat((40 * b.count).div_ceil(peak));
        let _ = writeln!(o, "  {:>3}-{:>3}° |{bar:<40}| {}", b.lo, b.hi, b.count);
    }
    let _ = writeln!(
        o,
        "\ndegenerate pairs (axes within {}° of parallel): {}",
        opts.targets.theta_min_deg,
        pct(s.degenerate_share)
    );
    let _ = writeln!(o, "masked pair-t rows (meeting point behind a camera): {}", pct(s.masked_share));
    if let Some(r) = s.pair_t_norm_over_baseline {
        let _ = writeln!(
            o,
            "pair-t |t_k| / baseline (valid rows): q1 {:.2}  median {:.2}  q3 {:.2}  max {:.3e}",
            r.q1, r.median, r.q3, r.max
        );
    }
    if let Some(cv) = s.pair_t_norm_cv {
        let _ = writeln!(o, "pair-t norm spread within a sequence (median CV): {cv:.2}");
    }
    let miss = s.sequence_median_miss_deg.map_or("-".to_string(), |m| format!("{m:.1}°"));
    let _ = writeln!(
        o,
        "least-squares meeting point of each sequence's axes: in front of {} of cameras (mean), axes miss it by {miss} (median); none for {} of sequences",
        pct(s.sequence_in_front_share),
        pct(s.sequences_without_meeting_point)
    );
    let rm = &s.rig_meeting_point;
    match rm.point {
        Some(p) => {
            let _ = writeln!(
                o,
                "meeting point of all {} frames: ({:.3}, {:.3}, {:.3}), in front of {} of cameras, median miss {}",
                s.frames,
                p[0],
                p[1],
                p[2],
                pct(rm.in_front_share),
                rm.median_miss_deg
                    .map_or("-".to_string(), |m| format!("{m:.1}°"))
            );
        }
        None => {
            let _ = writeln!(o, "meeting point of all {} frames: none (axes parallel)", s.frames);
        }
    }
    let _ = writeln!(
        o,
        "\ncriterion: pair-t iff median angle ≥ {MIN_MEDIAN_AXIS_ANGLE_DEG}°, meeting point in front of ≥ {:.0}% of cameras, masked rows ≤ {:.0}%",
        100.0 * MIN_IN_FRONT_SHARE,
        100.0 * MAX_MASKED_SHARE
    );
    let _ = writeln!(o, "recommendation: {}", s.recommendation);
    let _ = writeln!(o, "reason: {}", s.reason);
    if s.min_gap > 1 && opts.sample.min_gap.is_none() {
        let _ = writeln!(o, "(trajectory: default --min-gap {DEFAULT_MIN_GAP} frames)");
    }
    o
}
