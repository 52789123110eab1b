//! Figures the services report about themselves (latencies, durations): one definition of a
//! percentile for all of them.

/// The `q`-quantile (0 < q ≤ 1) of `sorted` (ascending) by nearest rank: the smallest value
/// with at least a `q` share of them at or below it (`q = 1`: the maximum). `None` if empty.
pub fn nearest_rank<T: Copy>(sorted: &[T], q: f64) -> Option<T> {
    if sorted.is_empty() {
        return None;
    }
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    Some(sorted[rank - 1])
}

/// p50, p99 and the maximum of `values` (sorted here), or `None` if empty.
pub fn p50_p99_max<T: Copy + Ord>(values: &mut [T]) -> Option<(T, T, T)> {
    values.sort_unstable();
    Some((
        nearest_rank(values, 0.5)?,
        nearest_rank(values, 0.99)?,
        nearest_rank(values, 1.0)?,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_on_hand_checked_cases() {
        let v: Vec<u32> = (1..=100).collect();
        assert_eq!(nearest_rank(&v, 0.5), Some(50));
        assert_eq!(nearest_rank(&v, 0.99), Some(99));
        assert_eq!(nearest_rank(&v, 1.0), Some(100));
        assert_eq!(nearest_rank(&[7u32], 0.5), Some(7));
        assert_eq!(nearest_rank::<u32>(&[], 0.5), None);
        // Three values: the median is the second, p99 the third.
        let mut w = [30u32, 10, 20];
        assert_eq!(p50_p99_max(&mut w), Some((20, 30, 30)));
    }
}
