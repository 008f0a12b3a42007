//! Horizon advantage with end rescaling, and the top-`q` positive labels (SPEC §2).

use std::cmp::Ordering;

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
    let mut flat: Vec<(f64, u32, u32)> = Vec::new();
    for (e, r) in advantages.iter().enumerate() {
        flat.extend(r.iter().enumerate().map(|(k, &v)| (v, e as u32, k as u32)));
    }
    let mut out: Vec<Vec<bool>> = advantages.iter().map(|r| vec![false; r.len()]).collect();
    let count = positive_count(flat.len(), q);
    if count == 0 {
        return out;
    }
    let order = |x: &(f64, u32, u32), y: &(f64, u32, u32)| -> Ordering {
        y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)).then(x.2.cmp(&y.2))
    };
    // The order is total, so the selected set is exact; selection is O(N), not a sort.
    if count < flat.len() {
        flat.select_nth_unstable_by(count - 1, order);
    }
    for &(_, e, k) in &flat[..count] {
        out[e as usize][k as usize] = true;
    }
    out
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

    #[test]
    fn positive_count_guards_float_products() {
        assert_eq!(positive_count(15, 0.2), 3);
        assert_eq!(positive_count(10, 0.2), 2);
        assert_eq!(positive_count(11, 0.2), 3);
        assert_eq!(positive_count(0, 0.2), 0);
        assert_eq!(positive_count(7, 1.0), 7);
    }
}
