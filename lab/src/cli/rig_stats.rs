//! `tgraph rig-stats RIG`: optical-axis statistics of a rig and the representation it suits,
//! and the spread of its normalised T-Graph targets around a per-n constant (also for the
//! experiment's synthetic families, `orbit` and `facade`).
use anyhow::Context;
use std::path::{Path, PathBuf};
use tgraph::geometry::rig_stats::{
    rig_stats, RigStats, RigStatsOptions, MAX_MASKED_SHARE, MIN_IN_FRONT_SHARE, MIN_MEDIAN_AXIS_ANGLE_DEG,
};
use tgraph::geometry::rigs::{load_rig, load_rig_as, Rig, RigFormat};
use tgraph::geometry::sample::{SampleOptions, DEFAULT_MIN_GAP};
use tgraph::geometry::targets::TargetOptions;
use tgraph::Repr;
use tgraph_lab::experiment::spread::{family_spread, rig_spread, SPREAD_NS, SPREAD_SEQUENCES};
use tgraph_lab::experiment::{Dataset, ExperimentConfig, RigChoice};

#[derive(clap::Args)]
pub struct Args {
    /// Rig file: COLMAP images.txt, NeRF transforms.json, TUM groundtruth.txt or KITTI poses;
    /// or `orbit` / `facade`, the experiment's synthetic families (the spread statistic only).
    pub rig: PathBuf,
    /// Sequences per n of the spread statistic (n = 3, 5, 8).
    #[arg(long, default_value_t = SPREAD_SEQUENCES)]
    pub spread_sequences: usize,
    /// `orbit`: the aim jitter in degrees [default: the experiment's].
    #[arg(long)]
    pub aim_jitter: Option<f64>,
    /// `orbit`: the radius wobble, a share of the base radius [default: the experiment's].
    #[arg(long)]
    pub radius_wobble: Option<f64>,
    /// `orbit` / `facade`: the data seed of the family's realisation.
    #[arg(long, default_value_t = 0)]
    pub data_seed: u64,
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

/// The spread statistic per representation and n: `[(repr, [(n, value)])]`.
type Spread = Vec<(Repr, Vec<(usize, f64)>)>;

fn spread_json(s: &Spread) -> serde_json::Value {
    let mut m = serde_json::Map::new();
    for (repr, per_n) in s {
        let by_n: serde_json::Map<String, serde_json::Value> =
            per_n.iter().map(|(n, v)| (n.to_string(), v.is_finite().then_some(*v).into())).collect();
        m.insert(repr.as_str().into(), serde_json::Value::Object(by_n));
    }
    serde_json::Value::Object(m)
}

fn spread_text(s: &Spread, sequences: usize) -> String {
    use std::fmt::Write;
    let mut o = format!(
        "spread of the normalised targets around their per-n median (mean |t − median| / mean |t|, L1, {sequences} sequences per n):\n{:<12}",
        ""
    );
    for n in SPREAD_NS {
        let _ = write!(o, " {:>6}", format!("n = {n}"));
    }
    o.push('\n');
    for (repr, per_n) in s {
        let _ = write!(o, "{:<12}", repr.as_str());
        for (_, v) in per_n {
            let cell = if v.is_finite() { format!("{v:.3}") } else { "-".into() };
            let _ = write!(o, " {cell:>6}");
        }
        o.push('\n');
    }
    o
}

fn spread_with(f: impl Fn(Repr, usize) -> tgraph::Result<f64>) -> anyhow::Result<Spread> {
    [Repr::PairT, Repr::RelativeT]
        .into_iter()
        .map(|repr| {
            let per_n =
                SPREAD_NS.iter().map(|&n| Ok((n, f(repr, n)?))).collect::<anyhow::Result<Vec<_>>>()?;
            Ok((repr, per_n))
        })
        .collect()
}

/// `rig-stats orbit|facade`: the family's spread statistic (its training part).
fn run_family(args: &Args, choice: RigChoice) -> anyhow::Result<()> {
    let mut cfg = ExperimentConfig::quick();
    if let Some(j) = args.aim_jitter {
        cfg.scene.orbit_jitter_deg = j;
    }
    if let Some(w) = args.radius_wobble {
        cfg.scene.orbit_radius_wobble = w;
    }
    let base = Dataset::new(&choice, &cfg.scene, &cfg.observe, &cfg.data)?;
    let data = base.reseeded(args.data_seed)?;
    anyhow::ensure!(args.spread_sequences >= 1, "--spread-sequences must be at least 1");
    let s = spread_with(|repr, n| family_spread(&data, repr, n, args.spread_sequences, args.seed))?;
    if args.json {
        let v = serde_json::json!({
            "rig": choice.name(),
            "aim_jitter_deg": cfg.scene.orbit_jitter_deg,
            "radius_wobble": cfg.scene.orbit_radius_wobble,
            "data_seed": args.data_seed,
            "sequences": args.spread_sequences,
            "spread": spread_json(&s),
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        let knobs = match choice {
            RigChoice::Orbit => format!(
                ", aim jitter {}°, radius wobble {}",
                cfg.scene.orbit_jitter_deg, cfg.scene.orbit_radius_wobble
            ),
            _ => String::new(),
        };
        println!("family: {} (training part, data seed {}{knobs})", choice.name(), args.data_seed);
        print!("{}", spread_text(&s, args.spread_sequences));
    }
    Ok(())
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if let Some(choice @ (RigChoice::Orbit | RigChoice::Facade)) =
        args.rig.to_str().and_then(|s| s.parse::<RigChoice>().ok())
    {
        return run_family(&args, choice);
    }
    anyhow::ensure!(
        args.aim_jitter.is_none() && args.radius_wobble.is_none(),
        "--aim-jitter and --radius-wobble apply to the orbit family only"
    );
    let rig = args.rig_opts.load(&args.rig)?;
    let opts = RigStatsOptions {
        n: args.n,
        sequences: args.sequences,
        seed: args.seed,
        sample: args.rig_opts.sample(),
        targets: args.rig_opts.targets(),
    };
    let stats = rig_stats(&rig, &opts).with_context(|| format!("rig-stats of {}", args.rig.display()))?;
    anyhow::ensure!(args.spread_sequences >= 1, "--spread-sequences must be at least 1");
    let sample = args.rig_opts.sample();
    // An n the rig cannot hold (too few frames at its gap) is reported as "-" (JSON null).
    let spread = spread_with(|repr, n| {
        Ok(rig_spread(&rig, repr, n, args.spread_sequences, args.seed, &sample).unwrap_or(f64::NAN))
    })?;
    if args.json {
        let mut v = serde_json::to_value(&stats)?;
        if let serde_json::Value::Object(m) = &mut v {
            m.insert("spread".into(), spread_json(&spread));
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        print!("{}", report(&args.rig, &stats, &opts));
        print!("\n{}", spread_text(&spread, args.spread_sequences));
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
