//! The one definition of a percentile in hilo: the nearest rank. The q-quantile of n samples is
//! the sample of rank ⌈q·n⌉ (1-based, at least 1) in ascending order: always a value that was
//! measured, and the maximum at q = 1. Every latency figure (the bridge's summary, hilod's
//! status, the benchmarks) is computed here.
//!
//! ```
//! use hilo_wire::quantile;
//! let v: Vec<f64> = (1..=100).map(f64::from).collect();
//! assert_eq!(quantile::nearest_rank(&v, 0.99), Some(99.0));
//! let mut u = vec![5u32, 1, 4, 2, 3];
//! assert_eq!(quantile::select(&mut u, [0.5, 1.0]), Some([3, 5]));
//! ```

/// The 1-based rank of the q-quantile among `n` (> 0) samples.
pub fn rank(n: usize, q: f64) -> usize {
    ((q * n as f64).ceil() as usize).clamp(1, n)
}

/// The q-quantile of samples sorted ascending; `None` without samples.
pub fn nearest_rank<T: Copy>(sorted: &[T], q: f64) -> Option<T> {
    (!sorted.is_empty()).then(|| sorted[rank(sorted.len(), q) - 1])
}

/// Sorts `samples` ascending (NaN last) for [`nearest_rank`].
pub fn sort(samples: &mut [f64]) {
    samples.sort_by(f64::total_cmp);
}

/// The quantiles `qs` (ascending) of unsorted `samples`, which are reordered: a selection per
/// quantile, each within what the previous one left above it (linear time, no full sort, so
/// that a window of samples can be summed up on a serving thread). `None` without samples.
pub fn select<T: Copy + Ord, const N: usize>(samples: &mut [T], qs: [f64; N]) -> Option<[T; N]> {
    if samples.is_empty() {
        return None;
    }
    assert!(
        qs.windows(2).all(|w| w[0] <= w[1]),
        "quantiles must be ascending: {qs:?}"
    );
    let n = samples.len();
    let mut below = 0;
    Some(qs.map(|q| {
        let k = rank(n, q) - 1;
        let (_, v, _) = samples[below..].select_nth_unstable(k - below);
        let v = *v;
        below = k;
        v
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_nearest_rank_is_a_measured_sample() {
        let v: Vec<f64> = (1..=1000).map(f64::from).collect();
        assert_eq!(nearest_rank(&v, 0.5), Some(500.0));
        assert_eq!(nearest_rank(&v, 0.99), Some(990.0));
        assert_eq!(nearest_rank(&v, 0.999), Some(999.0));
        assert_eq!(nearest_rank(&v, 1.0), Some(1000.0));
        assert_eq!(nearest_rank(&v, 0.0), Some(1.0));
        assert_eq!(nearest_rank(&[3.0], 0.5), Some(3.0));
        assert_eq!(nearest_rank::<f64>(&[], 0.5), None);
    }

    #[test]
    fn selection_agrees_with_sorting() {
        let mut rng = crate::rng::SplitMix64::new(3);
        for n in [1usize, 2, 7, 100, 1001] {
            let v: Vec<u32> = (0..n).map(|_| rng.below(50) as u32).collect();
            let mut sorted = v.clone();
            sorted.sort_unstable();
            let qs = [0.0, 0.5, 0.5, 0.99, 1.0];
            let want = qs.map(|q| nearest_rank(&sorted, q).unwrap());
            let mut scratch = v.clone();
            assert_eq!(select(&mut scratch, qs), Some(want), "n = {n}");
        }
        assert_eq!(select::<u32, 1>(&mut [], [0.5]), None);
    }

    #[test]
    fn sorting_puts_nan_last() {
        let mut v = [2.0, f64::NAN, 1.0];
        sort(&mut v);
        assert_eq!(&v[..2], &[1.0, 2.0]);
        assert!(v[2].is_nan());
    }
}
