//! Horizon advantage with end rescaling, and the top-`q` positive labels (SPEC §2).

use super::metrics::total_key as key;

/// Horizon `H = max(1, round(h · n))` stored frames. `round` is half away from zero.
pub fn horizon(n: usize, h: f64) -> usize {
    ((h * n as f64).round() as usize).max(1)
}

/// Advantage of each frame: `ĝ[k+H] − ĝ[k]` where `k + H` exists; nearer the end, the
/// remaining gain rescaled to `H` frames, `H / (n−1−k) · (ĝ[n−1] − ĝ[k])`; the last frame
/// copies its predecessor (and is 0 in a one-frame episode).
pub fn advantage(values: &[f64], h: f64) -> Vec<f64> {
    let n = values.len();
    if n <= 1 {
        return vec![0.0; n];
    }
    let hz = horizon(n, h);
    let last = values[n - 1];
    let mut r: Vec<f64> = (0..n - 1)
        .map(|k| {
            if k + hz < n {
                values[k + hz] - values[k]
            } else {
                hz as f64 / (n - 1 - k) as f64 * (last - values[k])
            }
        })
        .collect();
    r.push(r[n - 2]);
    r
}

/// Number of positives among `n` frames: `ceil(q · n)`, guarded against the float product
/// landing a hair above an integer (0.2 · 15 = 3.0000000000000004 in f64).
pub fn positive_count(n: usize, q: f64) -> usize {
    let x = q * n as f64;
    let nearest = x.round();
    let c = if (x - nearest).abs() <= 1e-9 * x.max(1.0) {
        nearest
    } else {
        x.ceil()
    };
    (c.max(0.0) as usize).min(n)
}

/// Positive labels of one task. `advantages[e]` are episode `e`'s advantages, episodes in
/// ingest order. All frames are ordered by advantage descending (ties: earlier episode, then
/// smaller frame), and the first `ceil(q · N)` are positive.
pub fn positive_labels(advantages: &[&[f64]], q: f64) -> Vec<Vec<bool>> {
    let n: usize = advantages.iter().map(|r| r.len()).sum();
    let count = positive_count(n, q);
    if count == 0 || count >= n {
        return advantages
            .iter()
            .map(|r| vec![count > 0; r.len()])
            .collect();
    }
    // The `count`-th largest advantage (in `f64::total_cmp`'s order), selected in O(N) on
    // plain integer keys: every frame above it is positive, and of the frames equal to it
    // the first ones in (episode, frame) order, up to `count`. At 10^4 episodes selecting
    // on (value, episode, frame) triples took 10–30 ms of every write.
    let mut keys: Vec<i64> = advantages
        .iter()
        .flat_map(|r| r.iter().map(|&v| key(v)))
        .collect();
    let kth = *keys.select_nth_unstable(n - count).1;
    drop(keys);
    let above = advantages
        .iter()
        .flat_map(|r| r.iter())
        .filter(|&&v| key(v) > kth)
        .count();
    let mut ties = count - above;
    advantages
        .iter()
        .map(|r| {
            r.iter()
                .map(|&v| {
                    let k = key(v);
                    let tie = k == kth && ties > 0;
                    ties -= usize::from(tie);
                    k > kth || tie
                })
                .collect()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn horizon_is_at_least_one() {
        assert_eq!(horizon(10, 0.05), 1);
        assert_eq!(horizon(100, 0.05), 5);
        assert_eq!(horizon(30, 0.05), 2); // 1.5 rounds away from zero
    }

    /// SPEC's definition as written: every frame ordered by advantage descending, then
    /// earlier episode, then smaller frame; the first `ceil(q · N)` are positive.
    fn positive_by_sort(advantages: &[&[f64]], q: f64) -> Vec<Vec<bool>> {
        let mut flat: Vec<(f64, usize, usize)> = Vec::new();
        for (e, r) in advantages.iter().enumerate() {
            flat.extend(r.iter().enumerate().map(|(k, &v)| (v, e, k)));
        }
        flat.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)).then(x.2.cmp(&y.2)));
        let mut out: Vec<Vec<bool>> = advantages.iter().map(|r| vec![false; r.len()]).collect();
        for &(_, e, k) in &flat[..positive_count(flat.len(), q)] {
            out[e][k] = true;
        }
        out
    }

    proptest::proptest! {
        /// The selection gives the sorted definition's labels, ties (many, and ±0) included.
        #[test]
        fn positives_are_the_first_in_spec_order(
            lens in proptest::collection::vec(0usize..12, 0..8),
            values in proptest::collection::vec(0usize..6, 96),
            q in 0.0f64..1.0,
        ) {
            let pool = [0.25, -0.0, 0.0, 0.5, -0.125, f64::INFINITY];
            let mut at = 0;
            let eps: Vec<Vec<f64>> = lens
                .iter()
                .map(|&n| {
                    (0..n)
                        .map(|_| {
                            at += 1;
                            pool[values[at % values.len()]]
                        })
                        .collect()
                })
                .collect();
            let refs: Vec<&[f64]> = eps.iter().map(|e| &e[..]).collect();
            proptest::prop_assert_eq!(positive_labels(&refs, q), positive_by_sort(&refs, q));
        }
    }

    #[test]
    fn positive_count_guards_float_products() {
        assert_eq!(positive_count(15, 0.2), 3);
        assert_eq!(positive_count(10, 0.2), 2);
        assert_eq!(positive_count(11, 0.2), 3);
        assert_eq!(positive_count(0, 0.2), 0);
        assert_eq!(positive_count(7, 1.0), 7);
    }
}
