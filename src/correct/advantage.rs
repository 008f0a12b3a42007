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
    positive_labels_near(advantages, q, &mut None)
}

/// Keys around the last selected threshold, for the next selection of a task that changes a
/// little between writes: see [`positive_labels_near`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bracket {
    lo: i64,
    hi: i64,
}

/// Frames kept on each side of the threshold in a [`Bracket`]. A write moves the threshold
/// by at most as many ranks as it adds or changes frames near it; 4,096 on each side cover
/// the writes of a 10^4-episode task (bench/RESULTS.md), and a write that moves it further
/// costs one full selection.
const BRACKET_SIDE: usize = 4096;

/// [`positive_labels`], starting from `bracket`, the keys around the previous selection's
/// threshold, and leaving there the bracket of this one.
///
/// The threshold is the `count`-th largest key. With a bracket `[lo, hi]`, one pass counts
/// the keys above `hi` (`A`) and gathers those inside; if `A < count ≤ A + inside`, the
/// threshold is among the gathered keys (every key outside is above all of them or below
/// all of them), and is selected there. Otherwise, or with no bracket, it is selected among
/// all keys. The labels are the same either way: the bracket only says where to look.
pub fn positive_labels_near(
    advantages: &[&[f64]],
    q: f64,
    bracket: &mut Option<Bracket>,
) -> Vec<Vec<bool>> {
    select_near(advantages, q, bracket, BRACKET_SIDE).0
}

/// [`positive_labels_near`] with `side` keys on each side of a bracket; also says whether
/// the threshold was found inside the bracket it was given.
fn select_near(
    advantages: &[&[f64]],
    q: f64,
    bracket: &mut Option<Bracket>,
    side: usize,
) -> (Vec<Vec<bool>>, bool) {
    let n: usize = advantages.iter().map(|r| r.len()).sum();
    let count = positive_count(n, q);
    if count == 0 || count >= n {
        *bracket = None;
        let all = advantages
            .iter()
            .map(|r| vec![count > 0; r.len()])
            .collect();
        return (all, false);
    }
    let keys = || advantages.iter().flat_map(|r| r.iter().map(|&v| key(v)));
    let near = bracket.and_then(|b| {
        let mut above = 0usize;
        let mut inside: Vec<i64> = Vec::with_capacity(4 * side);
        for k in keys() {
            if k > b.hi {
                above += 1;
            } else if k >= b.lo {
                inside.push(k);
            }
        }
        (above < count && count <= above + inside.len()).then(|| {
            // The (count − above)-th largest of the gathered keys.
            let at = inside.len() - (count - above);
            let kth = *inside.select_nth_unstable(at).1;
            // Every key above the bracket is above `kth`, every one below it below.
            let above = above + greater(&inside[at + 1..], kth);
            (kth, above, bracket_at(&mut inside, at, side))
        })
    });
    let hit = near.is_some();
    // The `count`-th largest advantage (in `f64::total_cmp`'s order), selected in O(N) on
    // plain integer keys: every frame above it is positive, and of the frames equal to it
    // the first ones in (episode, frame) order, up to `count`. At 10^4 episodes selecting
    // on (value, episode, frame) triples took 10–30 ms of every write.
    let (kth, above, next) = near.unwrap_or_else(|| {
        let mut all: Vec<i64> = keys().collect();
        let at = n - count;
        let kth = *all.select_nth_unstable(at).1;
        let above = greater(&all[at + 1..], kth);
        (kth, above, bracket_at(&mut all, at, side))
    });
    *bracket = next;
    let mut ties = count - above;
    let labels = advantages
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
        .collect();
    (labels, hit)
}

/// How many of `keys` are above `kth`: applied to the keys `select_nth_unstable` left after
/// `kth`'s place (every key above `kth` is there), it counts the frames strictly above the
/// threshold without another pass over all of them.
fn greater(keys: &[i64], kth: i64) -> usize {
    keys.iter().filter(|&&k| k > kth).count()
}

/// The bracket of `side` keys on each side of `keys[at]`, once `keys` is partitioned around
/// `at` (as `select_nth_unstable` leaves it); none where a side is shorter, for the next
/// selection then starts from all keys.
fn bracket_at(keys: &mut [i64], at: usize, side: usize) -> Option<Bracket> {
    if side == 0 || at < side || keys.len() - at <= side {
        return None;
    }
    let (below, rest) = keys.split_at_mut(at);
    let lo = *below.select_nth_unstable(at - side).1;
    let hi = *rest.select_nth_unstable(side).1;
    Some(Bracket { lo, hi })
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

        /// A task changing write by write (episodes added, some advantages moved, ties and
        /// ±0 among them), selected each time from the previous write's bracket: the labels
        /// are the sorted definition's, and the bracket is used.
        #[test]
        fn positives_near_the_last_threshold_are_the_same(
            seed in 1u64..u64::MAX,
            side in 1usize..6,
            q in 0.05f64..0.95,
        ) {
            let mut rng = crate::testutil::xorshift(seed);
            let mut draw = |scale: u64| (rng() % scale) as usize;
            let pool = [0.25, -0.0, 0.0, 0.5, -0.125, 0.125, 1.0, -1.0];
            let mut eps: Vec<Vec<f64>> = Vec::new();
            let (mut bracket, mut hits) = (None, 0);
            for _ in 0..40 {
                let len = draw(9);
                let fresh: Vec<f64> = (0..len)
                    .map(|_| if draw(2) == 0 { pool[draw(8)] } else { draw(1000) as f64 / 997.0 })
                    .collect();
                eps.push(fresh);
                for _ in 0..draw(4) {
                    let e = draw(eps.len() as u64);
                    if let Some(v) = eps[e].iter_mut().next() {
                        *v = pool[draw(8)];
                    }
                }
                let refs: Vec<&[f64]> = eps.iter().map(|e| &e[..]).collect();
                let (got, hit) = select_near(&refs, q, &mut bracket, side);
                hits += usize::from(hit);
                proptest::prop_assert_eq!(got, positive_by_sort(&refs, q));
            }
            proptest::prop_assert!(hits > 0, "the bracket was never used");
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
