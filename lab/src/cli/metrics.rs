//! `tgraph metrics --pred P --gt G`: RelPose++ accuracies of predicted vs ground-truth poses,
//! per number of views.
use anyhow::Context;
use std::path::PathBuf;
use tgraph::geometry::metrics::{aggregate_by_n, batch_metrics, Thresholds};
use tgraph::geometry::tensors::read_pose_batch;

#[derive(clap::Args)]
pub struct Args {
    /// Predicted poses: safetensors with R [N,3,3], t [N,3] (f32 or f64), offsets [B+1] (i64).
    #[arg(long)]
    pub pred: PathBuf,
    /// Ground-truth poses, same layout and offsets as --pred.
    #[arg(long)]
    pub gt: PathBuf,
    /// Print {"n": {"rotation_acc", "camera_center_acc", "translation_acc", "sequences"}}.
    #[arg(long)]
    pub json: bool,
    /// Rotation accuracy threshold (degrees).
    #[arg(long, default_value_t = 15.0)]
    pub rotation_deg: f64,
    /// Camera-centre accuracy threshold (fraction of the scene scale).
    #[arg(long, default_value_t = 0.2)]
    pub center: f64,
    /// Translation accuracy threshold (fraction of the scene scale).
    #[arg(long, default_value_t = 0.2)]
    pub translation: f64,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let pred = read_pose_batch(&args.pred).context("reading predictions")?;
    let gt = read_pose_batch(&args.gt).context("reading ground truth")?;
    if pred.layout != gt.layout {
        anyhow::bail!(
            "predictions and ground truth have different sequence layouts (offsets {:?}… vs {:?}…)",
            &pred.layout.offsets()[..pred.layout.offsets().len().min(5)],
            &gt.layout.offsets()[..gt.layout.offsets().len().min(5)]
        );
    }
    let th =
        Thresholds { rotation_deg: args.rotation_deg, center: args.center, translation: args.translation };
    let seqs = batch_metrics(&pred.poses, &gt.poses, &gt.layout, &th)?;
    let by_n = aggregate_by_n(&seqs);
    if args.json {
        // Built by hand to keep the keys in numeric order.
        let entries = by_n
            .iter()
            .map(|(n, m)| Ok(format!("\"{n}\": {}", serde_json::to_string(m)?)))
            .collect::<Result<Vec<_>, serde_json::Error>>()?;
        println!("{{{}}}", entries.join(", "));
    } else {
        println!(
            "{:>4}  {:>9}  {:>14}  {:>12}  {:>16}",
            "n",
            "sequences",
            format!("rotation@{}°", th.rotation_deg),
            format!("centre@{}", th.center),
            format!("translation@{}", th.translation)
        );
        for (n, m) in &by_n {
            println!(
                "{n:>4}  {:>9}  {:>14.3}  {:>12.3}  {:>16.3}",
                m.sequences, m.rotation_acc, m.camera_center_acc, m.translation_acc
            );
        }
    }
    Ok(())
}
