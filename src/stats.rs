//! Summary statistics for the benchmark commands.

/// The q-quantile (nearest rank) of sorted samples; NaN when there are none.
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() { f64::NAN } else { sorted[((sorted.len() - 1) as f64 * q).round() as usize] }
}
