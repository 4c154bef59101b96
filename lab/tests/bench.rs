//! The bench's experiment rows: the experiment's own training step per variant, timed with
//! the experiment's functions, and a peak probe after each round.
mod common;
use common::*;

#[test]
fn experiment_steps_time_every_variant_and_probe_the_peak_each_round() {
    let e = engine();
    let mut peaks = vec![1.0];
    let reps = 2;
    let rows = tgraph_lab::bench::experiment_steps(e, reps, &mut peaks, &mut |_| {}).unwrap();
    let variants: Vec<&str> = rows.iter().map(|r| r.variant.as_str()).collect();
    assert_eq!(variants, ["none", "pair-t", "relative-t"]);
    for r in &rows {
        assert_eq!((r.host.as_str(), r.b, r.n), ("transformer", 16, 8), "{r:?}");
        assert!(r.ms > 0.0 && r.ms.is_finite() && r.ms_median >= r.ms, "{r:?}");
    }
    assert_eq!(peaks.len(), 1 + reps, "one probe per round: {peaks:?}");
    assert!(peaks[1..].iter().all(|p| p.is_finite() && *p > 0.0), "{peaks:?}");
    let json = serde_json::to_value(&rows).unwrap();
    for key in ["variant", "ms", "ms_median"] {
        assert!(json[0].get(key).is_some(), "JSON row without {key}: {json}");
    }
}
