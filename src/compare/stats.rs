//! Order statistics of per-pixel errors.

/// Nearest-rank percentile `q` (0..=1) of `sorted` (ascending); 0 when empty.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = (q.clamp(0.0, 1.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// Mean, median, 90th and 99th percentile and maximum of a set of values.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Summary {
    pub count: u64,
    pub mean: f64,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
}

impl Summary {
    /// Summarise `values` (sorted in place; NaNs sort last).
    pub fn of(values: &mut [f64]) -> Summary {
        values.sort_unstable_by(|a, b| a.total_cmp(b));
        if values.is_empty() {
            return Summary::default();
        }
        Summary {
            count: values.len() as u64,
            mean: values.iter().sum::<f64>() / values.len() as f64,
            p50: percentile(values, 0.5),
            p90: percentile(values, 0.9),
            p99: percentile(values, 0.99),
            max: values[values.len() - 1],
        }
    }
}
