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
    let changed = vec![true; advantages.len()];
    select_update(advantages, &changed, q, &mut None, 0)
        .0
        .into_iter()
        .map(Option::unwrap_or_default)
        .collect()
}

/// Keys around a selected threshold, for the next selection of a task that changes a little
/// between writes: see [`positive_update`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Bracket {
    lo: i64,
    hi: i64,
}

/// What a selection leaves for the next one of the same task: its threshold (the
/// `count`-th largest key) and the keys around it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Selection {
    kth: i64,
    bracket: Bracket,
}

/// Frames kept on each side of the threshold in a [`Bracket`]. A write moves the threshold
/// by at most as many ranks as it adds or changes frames near it; a write that moves it
/// further costs one full selection. With 4,096 on each side, 3–12% of the writes of a task
/// of 3,000–10^4 episodes did (bench/RESULTS.md, the write path at scale); 16,384 cut them to a third
/// but made the common selection slower by more than that saved.
const BRACKET_SIDE: usize = 4096;

/// [`positive_labels`] of a task selected before, as what changed: for each episode, its
/// new labels, or `None` where they are the ones it has. `last` is what the previous
/// selection left (`None`: select afresh, every episode `Some`), and is left for the next
/// one; `changed[e]` says that episode `e` is new or its advantages changed since then (an
/// episode past the end of `changed` counts as changed).
/// The caller keeps, for every episode not changed, the labels the selections gave it.
///
/// The threshold is the `count`-th largest key. With the last bracket `[lo, hi]`, one pass
/// counts the keys above `hi` (`A`) and gathers those inside; if `A < count ≤ A + inside`,
/// the threshold is among the gathered keys (every key outside is above all of them or
/// below all of them), and is selected there. Otherwise it is selected among all keys. An
/// episode not changed keeps its labels unless it has a key between the last threshold and
/// this one (both inside the bracket, so such keys are among those gathered): its other
/// keys are above both or below both, and none is a tie at either threshold.
pub fn positive_update(
    advantages: &[&[f64]],
    changed: &[bool],
    q: f64,
    last: &mut Option<Selection>,
) -> Vec<Option<Vec<bool>>> {
    select_update(advantages, changed, q, last, BRACKET_SIDE).0
}

/// [`positive_update`] with `side` keys on each side of a bracket; also says whether the
/// threshold was found inside the bracket it was given.
fn select_update(
    advantages: &[&[f64]],
    changed: &[bool],
    q: f64,
    last: &mut Option<Selection>,
    side: usize,
) -> (Vec<Option<Vec<bool>>>, bool) {
    let n: usize = advantages.iter().map(|r| r.len()).sum();
    let count = positive_count(n, q);
    if count == 0 || count >= n {
        *last = None;
        let all = advantages
            .iter()
            .map(|r| Some(vec![count > 0; r.len()]))
            .collect();
        return (all, false);
    }
    let near = last.and_then(|sel| {
        let b = sel.bracket;
        let mut above = 0usize;
        // The keys inside the bracket, with their episodes.
        let mut inside: Vec<(i64, u32)> = Vec::with_capacity(4 * side);
        for (e, r) in advantages.iter().enumerate() {
            for &v in r.iter() {
                let k = key(v);
                if k > b.hi {
                    above += 1;
                } else if k >= b.lo {
                    inside.push((k, e as u32));
                }
            }
        }
        (above < count && count <= above + inside.len()).then(|| {
            let mut keys: Vec<i64> = inside.iter().map(|&(k, _)| k).collect();
            // The (count − above)-th largest of the gathered keys.
            let at = keys.len() - (count - above);
            let kth = *keys.select_nth_unstable(at).1;
            // Every key above the bracket is above `kth`, every one below it below.
            let above = above + greater(&keys[at + 1..], kth);
            let (lo, hi) = (kth.min(sel.kth), kth.max(sel.kth));
            let mut redo = changed.to_vec();
            for &(k, e) in &inside {
                if let Some(r) = redo.get_mut(e as usize).filter(|_| (lo..=hi).contains(&k)) {
                    *r = true;
                }
            }
            (kth, above, bracket_at(&mut keys, at, side), Some(redo))
        })
    });
    let hit = near.is_some();
    // The `count`-th largest advantage (in `f64::total_cmp`'s order), selected in O(N) on
    // plain integer keys: every frame above it is positive, and of the frames equal to it
    // the first ones in (episode, frame) order, up to `count`. At 10^4 episodes selecting
    // on (value, episode, frame) triples took 10–30 ms of every write.
    let (kth, above, next, redo) = near.unwrap_or_else(|| {
        let mut all: Vec<i64> = advantages
            .iter()
            .flat_map(|r| r.iter().map(|&v| key(v)))
            .collect();
        let at = n - count;
        let kth = *all.select_nth_unstable(at).1;
        let above = greater(&all[at + 1..], kth);
        (kth, above, bracket_at(&mut all, at, side), None)
    });
    *last = next.map(|bracket| Selection { kth, bracket });
    // Only the episodes that can hold a tie at `kth` spend the ties, and all of them are
    // relabelled, in order.
    let mut ties = count - above;
    let labels = advantages
        .iter()
        .enumerate()
        .map(|(e, r)| {
            // An episode `changed` does not cover is relabelled, as if it had changed.
            if redo
                .as_ref()
                .is_some_and(|redo| redo.get(e) == Some(&false))
            {
                return None;
            }
            let labels = r
                .iter()
                .map(|&v| {
                    let k = key(v);
                    let tie = k == kth && ties > 0;
                    ties -= usize::from(tie);
                    k > kth || tie
                })
                .collect();
            Some(labels)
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

        /// A task changing write by write (episodes added and deleted, some advantages
        /// moved, ties and ±0 among them), each selection starting from what the previous
        /// one left and relabelling only what it can change: the labels the caller holds
        /// are the sorted definition's, the bracket is used, and episodes are left alone.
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
            let mut held: Vec<Vec<bool>> = Vec::new();
            let (mut last, mut hits, mut left) = (None, 0, 0);
            for _ in 0..40 {
                let mut changed = vec![false; eps.len()];
                let len = draw(9);
                let fresh: Vec<f64> = (0..len)
                    .map(|_| if draw(2) == 0 { pool[draw(8)] } else { draw(1000) as f64 / 997.0 })
                    .collect();
                eps.push(fresh);
                held.push(Vec::new());
                changed.push(true);
                for _ in 0..draw(4) {
                    let e = draw(eps.len() as u64);
                    if let Some(v) = eps[e].iter_mut().next() {
                        *v = pool[draw(8)];
                        changed[e] = true;
                    }
                }
                if draw(5) == 0 {
                    let e = draw(eps.len() as u64);
                    eps.remove(e);
                    held.remove(e);
                    changed.remove(e);
                }
                let refs: Vec<&[f64]> = eps.iter().map(|e| &e[..]).collect();
                let (got, hit) = select_update(&refs, &changed, q, &mut last, side);
                hits += usize::from(hit);
                for (h, g) in held.iter_mut().zip(got) {
                    match g {
                        Some(g) => *h = g,
                        None => left += 1,
                    }
                }
                proptest::prop_assert_eq!(&held, &positive_by_sort(&refs, q));
            }
            proptest::prop_assert!(hits > 0, "the bracket was never used");
            proptest::prop_assert!(left > 0, "every episode was relabelled every time");
        }
    }

    /// Episodes past the end of the caller's flags are relabelled, as changed ones are.
    #[test]
    fn episodes_the_flags_do_not_cover_are_relabelled() {
        let eps: Vec<Vec<f64>> = (0..12)
            .map(|e| (0..5).map(|k| f64::from(e * 5 + k) / 7.0).collect())
            .collect();
        let refs: Vec<&[f64]> = eps.iter().map(|e| &e[..]).collect();
        let mut last = None;
        let mut held: Vec<Vec<bool>> = select_update(&refs, &[], 0.3, &mut last, 4)
            .0
            .into_iter()
            .map(Option::unwrap_or_default)
            .collect();
        assert_eq!(held, positive_by_sort(&refs, 0.3));
        // The last episode moves to the top; the flags cover only the first ten.
        let mut eps = eps;
        eps[11] = vec![9.0; 5];
        let refs: Vec<&[f64]> = eps.iter().map(|e| &e[..]).collect();
        let (got, hit) = select_update(&refs, &[false; 10], 0.3, &mut last, 4);
        assert!(hit);
        assert!(got[11].is_some());
        for (h, g) in held.iter_mut().zip(got) {
            if let Some(g) = g {
                *h = g;
            }
        }
        assert_eq!(held, positive_by_sort(&refs, 0.3));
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
