//! Axis ticks: round values covering a range, on linear and log axes, and their labels.

/// Round tick values covering [lo, hi] (about `target` of them).
pub fn nice_ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite()) || hi <= lo {
        return vec![lo];
    }
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0].iter().map(|m| m * mag).find(|s| *s >= raw).unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() * step;
    let mut out = Vec::new();
    let mut k = 0;
    while first + k as f64 * step <= hi + step * 1e-9 {
        out.push(first + k as f64 * step);
        k += 1;
    }
    out
}

/// Ticks of a log axis spanning 10^lo..10^hi, as log10 values: decades, else 1-2-5 steps,
/// else every integer multiple, else round linear values (a range inside one decade).
pub(super) fn log_ticks(lo: f64, hi: f64) -> Vec<f64> {
    let within = |mults: &[f64]| -> Vec<f64> {
        let mut out = Vec::new();
        for e in (lo.floor() as i64)..=(hi.ceil() as i64) {
            for m in mults {
                let t = (m * 10f64.powi(e as i32)).log10();
                if t >= lo - 1e-9 && t <= hi + 1e-9 {
                    out.push(t);
                }
            }
        }
        out
    };
    for mults in [&[1.0][..], &[1.0, 2.0, 5.0], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]] {
        let t = within(mults);
        if t.len() >= 3 {
            return t;
        }
    }
    nice_ticks(10f64.powf(lo), 10f64.powf(hi), 4).into_iter().filter(|v| *v > 0.0).map(f64::log10).collect()
}

/// A tick label with as few decimals as the tick step needs (0.25 keeps two).
pub(super) fn tick_label(v: f64, step: f64) -> String {
    if v.abs() >= 1e4 || (v != 0.0 && v.abs() < 1e-3) {
        return format!("{v:.0e}");
    }
    let decimals = (0..=4)
        .find(|&d| {
            let x = step * 10f64.powi(d);
            (x - x.round()).abs() < 1e-6 * x.abs().max(1.0)
        })
        .unwrap_or(4) as usize;
    format!("{v:.decimals$}")
}

/// Tick labels of the y axis (the left margin is sized to the widest).
pub(super) fn y_tick_labels(ticks: &[f64], log: bool) -> Vec<String> {
    let step = if ticks.len() > 1 { ticks[1] - ticks[0] } else { 1.0 };
    ticks
        .iter()
        .map(|&t| {
            if log {
                // As many decimals as the value itself needs (0.15, 0.2, 3).
                let v = 10f64.powf(t);
                tick_label(v, v)
            } else {
                tick_label(t, step)
            }
        })
        .collect()
}
