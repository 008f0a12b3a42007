//! The metrics of SPEC §3: coverage, roughness, negative advantage, correlations, and the
//! ground-truth measures when episodes carry `progress_true`.
//!
//! One file, though long: every §3 metric is computed from the same per-episode sums, which
//! the service keeps and recombines as episodes change; the sums and the metrics change
//! together.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::advantage::advantage;
use crate::model::Params;

/// Advantage below this counts as negative (a regression).
pub const NEG_ADV: f64 = -0.02;
/// The fixed coverage thresholds of SPEC §3 (ρ is added to them).
pub const COVERAGE_AT: [f64; 2] = [0.90, 0.955];

/// One episode's results, as the metrics read them.
#[derive(Debug, Clone, Copy)]
pub struct EpisodeView<'a> {
    pub g: &'a [f64],
    pub corrected: &'a [f64],
    pub advantage: &'a [f64],
    pub num_matches: &'a [u32],
    /// Best kept in-band cross-episode similarity per frame (`-inf` where none was kept;
    /// kept means at least `min(ρ, 0.90)`, so every coverage threshold can be read off it).
    pub best_kept: &'a [f64],
    /// Best cross-episode similarity per frame regardless of band, when computed.
    pub best_any: Option<&'a [f32]>,
    pub progress_true: Option<&'a [f64]>,
}

/// Ground-truth measures (only over episodes that carry `progress_true`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundTruth {
    pub episodes: usize,
    /// Spearman of `ĝ` with true progress, over all frames.
    pub spearman_corrected: Option<f64>,
    /// Spearman of `g` with true progress: the baseline `ĝ` must beat.
    pub spearman_time: Option<f64>,
    /// The frames the two Spearmans are over: all of them, except in a service task too
    /// large to rank on every write, where they are over an even sample of its episodes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spearman_frames: Option<usize>,
    /// Mean per-episode Spearman of `ĝ` with true progress (value-order correlation).
    pub voc_corrected: Option<f64>,
    pub voc_time: Option<f64>,
    /// Mean `|ĝ − p|` and `|g − p|`.
    pub mae_corrected: f64,
    pub mae_time: f64,
    /// Precision and recall of `r < −0.02` against true regressions (the same advantage rule
    /// applied to `p`: `p[k+H] − p[k] < −0.02`, end-rescaled near the end).
    pub regression_precision: Option<f64>,
    pub regression_recall: Option<f64>,
}

/// The stats of one task (SPEC §4): every metric of §3 under its name.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskStats {
    pub task: String,
    pub episodes: usize,
    pub frames: usize,
    pub corpus_version: u64,
    /// `coverage_band@x` and `coverage_any@x` (null when not computed).
    #[serde(flatten)]
    pub coverage: BTreeMap<String, Option<f64>>,
    pub roughness: Option<f64>,
    pub neg_adv_frac: f64,
    pub corr_time: Option<f64>,
    pub mean_abs_correction: f64,
    pub mean_matches: f64,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub ground_truth: Option<GroundTruth>,
    pub params: Params,
    /// Whether the correction is informative (computed by batch runs that ask for it).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub diagnostics: Option<super::diagnostics::Diagnostics>,
}

/// The key of a coverage threshold: two decimals at least (`0.90`), three when needed.
pub fn threshold_key(x: f64) -> String {
    let s = format!("{x:.3}");
    match s.strip_suffix('0') {
        Some(t) => t.to_string(),
        None => s,
    }
}

/// The thresholds coverage is reported at: 0.90, 0.955 and ρ, without repeats.
pub fn coverage_thresholds(rho: f64) -> Vec<f64> {
    let mut xs: Vec<f64> = COVERAGE_AT.to_vec();
    if !xs.iter().any(|&x| threshold_key(x) == threshold_key(rho)) {
        xs.push(rho);
    }
    xs
}

/// Computes a task's stats from its episodes' results.
pub fn task_stats(
    task: &str,
    episodes: &[EpisodeView<'_>],
    params: &Params,
    corpus_version: u64,
) -> TaskStats {
    let sums: Vec<EpisodeSums> = episodes.iter().map(|e| episode_sums(e, params)).collect();
    let refs: Vec<&EpisodeSums> = sums.iter().collect();
    let with_truth: Vec<&EpisodeView<'_>> = episodes
        .iter()
        .filter(|e| e.progress_true.is_some())
        .collect();
    aggregate(
        task,
        &refs,
        &global_spearmans(&with_truth),
        params,
        corpus_version,
    )
}

/// What one episode adds to its task's stats. Every §3 metric is a sum over frames or a
/// ratio of such sums, except the two all-frame Spearmans of the ground truth
/// ([`global_spearmans`]); so a task's stats are [`aggregate`] over its episodes' sums, and a
/// corpus that changes recomputes only the sums of the episodes whose labels changed.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EpisodeSums {
    frames: u64,
    /// Frames at or above each of [`coverage_thresholds`]`(ρ)`, in that order.
    coverage_band: Vec<u64>,
    coverage_any: Option<Vec<u64>>,
    rough_sum: f64,
    rough_n: u64,
    neg: u64,
    abs_correction: f64,
    matches: u64,
    /// Of `(ĝ, g)`, for `corr_time`.
    moments: Moments,
    truth: Option<TruthSums>,
}

/// Count, means and centred second moments of pairs `(x, y)`: merged exactly the way a
/// parallel variance is (Chan et al.), so the Pearson of a union needs no second pass.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Moments {
    n: f64,
    mean_x: f64,
    mean_y: f64,
    m2x: f64,
    m2y: f64,
    cxy: f64,
}

impl Moments {
    fn of(x: &[f64], y: &[f64]) -> Self {
        let n = x.len().min(y.len());
        if n == 0 {
            return Moments::default();
        }
        let mean_x = x[..n].iter().sum::<f64>() / n as f64;
        let mean_y = y[..n].iter().sum::<f64>() / n as f64;
        let (mut m2x, mut m2y, mut cxy) = (0.0, 0.0, 0.0);
        for k in 0..n {
            let (dx, dy) = (x[k] - mean_x, y[k] - mean_y);
            m2x += dx * dx;
            m2y += dy * dy;
            cxy += dx * dy;
        }
        Moments {
            n: n as f64,
            mean_x,
            mean_y,
            m2x,
            m2y,
            cxy,
        }
    }

    fn merge(&mut self, o: &Moments) {
        if o.n == 0.0 {
            return;
        }
        if self.n == 0.0 {
            *self = *o;
            return;
        }
        let n = self.n + o.n;
        let (dx, dy) = (o.mean_x - self.mean_x, o.mean_y - self.mean_y);
        let w = self.n * o.n / n;
        self.m2x += o.m2x + dx * dx * w;
        self.m2y += o.m2y + dy * dy * w;
        self.cxy += o.cxy + dx * dy * w;
        self.mean_x += dx * o.n / n;
        self.mean_y += dy * o.n / n;
        self.n = n;
    }

    fn pearson(&self) -> Option<f64> {
        if self.n < 2.0 {
            return None;
        }
        let d = (self.m2x * self.m2y).sqrt();
        (d > 0.0 && d.is_finite()).then(|| self.cxy / d)
    }
}

/// One episode's part of the ground-truth measures.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct TruthSums {
    frames: u64,
    voc_corrected: Option<f64>,
    voc_time: Option<f64>,
    abs_corrected: f64,
    abs_time: f64,
    tp: u64,
    fp: u64,
    fneg: u64,
}

/// An episode's sums (see [`EpisodeSums`]).
pub fn episode_sums(e: &EpisodeView<'_>, params: &Params) -> EpisodeSums {
    let thresholds = coverage_thresholds(params.rho);
    let coverage_band = thresholds
        .iter()
        .map(|&x| e.best_kept.iter().filter(|&&s| s >= x).count() as u64)
        .collect();
    let coverage_any = e.best_any.map(|any| {
        thresholds
            .iter()
            .map(|&x| any.iter().filter(|&&s| s >= x as f32).count() as u64)
            .collect()
    });
    let mut rough_sum = 0.0;
    for w in e.corrected.windows(3) {
        rough_sum += (w[2] - 2.0 * w[1] + w[0]).abs();
    }
    let truth = e.progress_true.map(|p| {
        let true_r = advantage(p, params.horizon);
        let truth_ranks = ranks(p);
        let (mut tp, mut fp, mut fneg) = (0, 0, 0);
        for (r, t) in e.advantage.iter().zip(&true_r) {
            match (*r < NEG_ADV, *t < NEG_ADV) {
                (true, true) => tp += 1,
                (true, false) => fp += 1,
                (false, true) => fneg += 1,
                (false, false) => {}
            }
        }
        TruthSums {
            frames: p.len() as u64,
            voc_corrected: pearson(&ranks(e.corrected), &truth_ranks),
            voc_time: pearson(&ranks(e.g), &truth_ranks),
            abs_corrected: e.corrected.iter().zip(p).map(|(c, p)| (c - p).abs()).sum(),
            abs_time: e.g.iter().zip(p).map(|(g, p)| (g - p).abs()).sum(),
            tp,
            fp,
            fneg,
        }
    });
    EpisodeSums {
        frames: e.g.len() as u64,
        coverage_band,
        coverage_any,
        rough_sum,
        rough_n: e.corrected.len().saturating_sub(2) as u64,
        neg: e.advantage.iter().filter(|&&r| r < NEG_ADV).count() as u64,
        abs_correction: e
            .g
            .iter()
            .zip(e.corrected)
            .map(|(g, c)| (c - g).abs())
            .sum(),
        matches: e.num_matches.iter().map(|&m| u64::from(m)).sum(),
        moments: Moments::of(e.corrected, e.g),
        truth,
    }
}

/// The all-frame Spearmans of the ground truth, over `episodes` (those carrying
/// `progress_true`): of `ĝ` with `p` and of `g` with `p`, and the frames they span.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Spearmans {
    pub corrected: Option<f64>,
    pub time: Option<f64>,
    pub frames: usize,
}

/// [`Spearmans`] over `episodes`' frames (three sorts of all of them).
pub fn global_spearmans(episodes: &[&EpisodeView<'_>]) -> Spearmans {
    global_spearmans_with(episodes, &[], &mut None)
}

/// What [`global_spearmans_with`] keeps between calls: the frames it ranked last, per
/// series, with their (key, position) pairs in ranking order, so that the next call sorts
/// only what changed and merges it in. `p` and `g` never change for an episode; `ĝ`
/// changes in the few frames a write touched; a task that grows adds episodes at the end.
#[derive(Debug, Default)]
pub struct TruthRanks {
    ids: Vec<u64>,
    truth: Ranked,
    time: Ranked,
    corrected: Ranked,
    /// Ranks of the ground truth, and the Spearman of `g` with it.
    truth_ranks: Vec<f64>,
    time_spearman: Option<f64>,
}

/// Values and their [`sorted_keys`].
#[derive(Debug, Default)]
struct Ranked {
    values: Vec<f64>,
    sorted: Vec<(i64, u32)>,
}

impl Ranked {
    /// Re-sorts for `values`, which keep the old ones' positions (and may add some after
    /// them) when `extends`; otherwise ranks them afresh.
    fn update(&mut self, values: Vec<f64>, extends: bool) {
        self.sorted = if extends {
            resorted_keys(&values, &self.values, &self.sorted)
        } else {
            sorted_keys(&values)
        };
        self.values = values;
    }

    fn ranks(&self) -> Vec<f64> {
        ranks_of_sorted(&self.values, &self.sorted)
    }
}

/// [`global_spearmans`], for episodes named by `ids` (one per episode, unique; empty: no
/// reuse). When `ids` are those of the last call, or those followed by more, the frames
/// of the episodes ranked before keep their places in `cache`'s sorted keys: only the
/// frames whose values changed (the `ĝ` a write touched) and those of the added episodes
/// are sorted and merged in. The result is what ranking everything again gives.
pub fn global_spearmans_with(
    episodes: &[&EpisodeView<'_>],
    ids: &[u64],
    cache: &mut Option<TruthRanks>,
) -> Spearmans {
    let with_truth = || episodes.iter().filter(|e| e.progress_true.is_some());
    let c_all: Vec<f64> = with_truth()
        .flat_map(|e| e.corrected.iter().copied())
        .collect();
    if c_all.is_empty() {
        return Spearmans::default();
    }
    let c = cache.get_or_insert_with(TruthRanks::default);
    // The episodes ranked last, in the same order, at the start of these ones: their
    // frames are at the same positions (an episode's length never changes).
    let extends = !ids.is_empty()
        && ids.starts_with(&c.ids)
        && c.corrected.values.len() <= c_all.len()
        && c.truth.values.len() == c.corrected.values.len();
    if !extends || ids.len() > c.ids.len() || c.truth_ranks.len() != c_all.len() {
        let p_all: Vec<f64> = with_truth()
            .flat_map(|e| e.progress_true.into_iter().flatten().copied())
            .collect();
        let g_all: Vec<f64> = with_truth().flat_map(|e| e.g.iter().copied()).collect();
        c.truth.update(p_all, extends);
        c.time.update(g_all, extends);
        c.truth_ranks = c.truth.ranks();
        c.time_spearman = pearson(&c.time.ranks(), &c.truth_ranks);
        c.ids = ids.to_vec();
    }
    c.corrected.update(c_all, extends);
    let out = Spearmans {
        corrected: pearson(&c.corrected.ranks(), &c.truth_ranks),
        time: c.time_spearman,
        frames: c.corrected.values.len(),
    };
    if ids.is_empty() {
        *cache = None;
    }
    out
}

/// A task's stats from its episodes' sums (in ingest order) and the ground truth's
/// all-frame Spearmans.
pub fn aggregate(
    task: &str,
    episodes: &[&EpisodeSums],
    spearmans: &Spearmans,
    params: &Params,
    corpus_version: u64,
) -> TaskStats {
    let thresholds = coverage_thresholds(params.rho);
    let frames: u64 = episodes.iter().map(|e| e.frames).sum();
    let nf = frames.max(1) as f64;
    let have_any = !episodes.is_empty() && episodes.iter().all(|e| e.coverage_any.is_some());
    let mut coverage = BTreeMap::new();
    for (i, &x) in thresholds.iter().enumerate() {
        let band: u64 = episodes.iter().filter_map(|e| e.coverage_band.get(i)).sum();
        coverage.insert(
            format!("coverage_band@{}", threshold_key(x)),
            (frames > 0).then(|| band as f64 / nf),
        );
        let any = have_any.then(|| {
            episodes
                .iter()
                .filter_map(|e| e.coverage_any.as_ref()?.get(i))
                .sum::<u64>() as f64
                / nf
        });
        coverage.insert(format!("coverage_any@{}", threshold_key(x)), any);
    }
    let mut moments = Moments::default();
    let (mut rough_sum, mut rough_n, mut neg, mut abs_corr, mut matches) = (0.0, 0, 0, 0.0, 0);
    for e in episodes {
        moments.merge(&e.moments);
        rough_sum += e.rough_sum;
        rough_n += e.rough_n;
        neg += e.neg;
        abs_corr += e.abs_correction;
        matches += e.matches;
    }
    TaskStats {
        task: task.to_string(),
        episodes: episodes.len(),
        frames: frames as usize,
        corpus_version,
        coverage,
        roughness: (rough_n > 0).then(|| rough_sum / rough_n as f64),
        neg_adv_frac: neg as f64 / nf,
        corr_time: moments.pearson(),
        mean_abs_correction: abs_corr / nf,
        mean_matches: matches as f64 / nf,
        ground_truth: ground_truth(episodes, spearmans),
        params: *params,
        diagnostics: None,
    }
}

fn ground_truth(episodes: &[&EpisodeSums], spearmans: &Spearmans) -> Option<GroundTruth> {
    let with: Vec<&TruthSums> = episodes.iter().filter_map(|e| e.truth.as_ref()).collect();
    if with.is_empty() {
        return None;
    }
    let frames: u64 = with.iter().map(|t| t.frames).sum();
    let n = frames.max(1) as f64;
    let mean = |v: Vec<f64>| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    let (tp, fp, fneg) = with
        .iter()
        .fold((0, 0, 0), |(a, b, c), t| (a + t.tp, b + t.fp, c + t.fneg));
    Some(GroundTruth {
        episodes: with.len(),
        spearman_corrected: spearmans.corrected,
        spearman_time: spearmans.time,
        spearman_frames: Some(spearmans.frames),
        voc_corrected: mean(with.iter().filter_map(|t| t.voc_corrected).collect()),
        voc_time: mean(with.iter().filter_map(|t| t.voc_time).collect()),
        mae_corrected: with.iter().map(|t| t.abs_corrected).sum::<f64>() / n,
        mae_time: with.iter().map(|t| t.abs_time).sum::<f64>() / n,
        regression_precision: (tp + fp > 0).then(|| tp as f64 / (tp + fp) as f64),
        regression_recall: (tp + fneg > 0).then(|| tp as f64 / (tp + fneg) as f64),
    })
}

/// Pearson correlation; `None` when either side has no variance.
pub fn pearson(x: &[f64], y: &[f64]) -> Option<f64> {
    let n = x.len().min(y.len());
    if n < 2 {
        return None;
    }
    let mx = x[..n].iter().sum::<f64>() / n as f64;
    let my = y[..n].iter().sum::<f64>() / n as f64;
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for k in 0..n {
        let (dx, dy) = (x[k] - mx, y[k] - my);
        sxy += dx * dy;
        sxx += dx * dx;
        syy += dy * dy;
    }
    let d = (sxx * syy).sqrt();
    (d > 0.0 && d.is_finite()).then(|| sxy / d)
}

/// Ranks with ties given their average rank (1-based).
pub fn ranks(x: &[f64]) -> Vec<f64> {
    ranks_of_sorted(x, &sorted_keys(x))
}

/// `x`'s (key, position) pairs in ascending order, the order [`ranks`] ranks in.
fn sorted_keys(x: &[f64]) -> Vec<(i64, u32)> {
    // Sorted as (key, position) pairs, contiguous, rather than positions through an indirect
    // comparator: the stats rank up to 10^5 frames on every write. The positions are
    // distinct, so any sort gives the same order; a long one is shared with the threads of
    // rayon's current pool (in the writer, the core that finished the positive selection).
    let mut idx: Vec<(i64, u32)> = x
        .iter()
        .enumerate()
        .map(|(k, &v)| (total_key(v), k as u32))
        .collect();
    if idx.len() >= 1 << 15 {
        rayon::slice::ParallelSliceMut::par_sort_unstable(&mut idx[..]);
    } else {
        idx.sort_unstable();
    }
    idx
}

/// [`sorted_keys`] of `x`, given `prev_sorted`, those of `prev` (no longer than `x`, its
/// values at the same positions): the pairs of the positions whose value is bit for bit the
/// same keep their order, and those of the others (and of the positions past `prev`) are
/// sorted alone and merged in. The pairs are distinct, so the merge is the order a full
/// sort gives. Past half of the positions changed, a full sort is as cheap.
fn resorted_keys(x: &[f64], prev: &[f64], prev_sorted: &[(i64, u32)]) -> Vec<(i64, u32)> {
    if prev.len() > x.len() || prev_sorted.len() != prev.len() {
        return sorted_keys(x);
    }
    let same = |k: usize| k < prev.len() && x[k].to_bits() == prev[k].to_bits();
    let mut changed: Vec<(i64, u32)> = (0..x.len())
        .filter(|&k| !same(k))
        .map(|k| (total_key(x[k]), k as u32))
        .collect();
    if changed.len() * 2 > x.len() {
        return sorted_keys(x);
    }
    changed.sort_unstable();
    let mut out = Vec::with_capacity(x.len());
    let mut new = changed.into_iter().peekable();
    for &old in prev_sorted.iter().filter(|&&(_, k)| same(k as usize)) {
        while let Some(n) = new.next_if(|n| *n < old) {
            out.push(n);
        }
        out.push(old);
    }
    out.extend(new);
    out
}

/// Average ranks of `x` from its [`sorted_keys`].
fn ranks_of_sorted(x: &[f64], idx: &[(i64, u32)]) -> Vec<f64> {
    let mut r = vec![0.0; x.len()];
    let mut i = 0;
    while i < idx.len() {
        let first = x[idx[i].1 as usize];
        let mut j = i;
        while j + 1 < idx.len() && x[idx[j + 1].1 as usize] == first {
            j += 1;
        }
        let avg = (i + j) as f64 / 2.0 + 1.0;
        for &(_, k) in &idx[i..=j] {
            r[k as usize] = avg;
        }
        i = j + 1;
    }
    r
}

/// The rank (0-based, ascending) of the `q`-quantile among `n` values, `round((n − 1) · q)`:
/// the one quantile rule here (the ρ quantile, the diagnostics' distributions, the audit's and
/// the benchmarks' percentiles).
pub fn quantile_rank(n: usize, q: f64) -> usize {
    let last = n.saturating_sub(1);
    ((last as f64 * q.clamp(0.0, 1.0)).round() as usize).min(last)
}

/// The `q`-quantile of `sorted` (ascending) by [`quantile_rank`]; `None` for no values.
pub fn quantile<T: Copy>(sorted: &[T], q: f64) -> Option<T> {
    sorted.get(quantile_rank(sorted.len(), q)).copied()
}

/// An integer that orders as `f64::total_cmp` orders `v`.
pub(crate) fn total_key(v: f64) -> i64 {
    let bits = v.to_bits() as i64;
    bits ^ ((((bits >> 63) as u64) >> 1) as i64)
}

/// Spearman rank correlation (Pearson of average ranks).
pub fn spearman(x: &[f64], y: &[f64]) -> Option<f64> {
    pearson(&ranks(x), &ranks(y))
}

/// Mean and (sample) standard deviation.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    // Identical values have no spread, exactly (a rounded mean would leave 1e-16).
    if v.iter().all(|&x| x == v[0]) {
        return (v[0], 0.0);
    }
    let m = v.iter().sum::<f64>() / v.len() as f64;
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (v.len() - 1) as f64;
    (m, var.sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_take_the_rounded_rank() {
        let v = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert_eq!(quantile(&v, 0.0), Some(1.0));
        assert_eq!(quantile(&v, 0.5), Some(3.0));
        // (5 − 1) · 0.99 = 3.96 rounds to rank 4; 0.6 · 4 = 2.4 to rank 2.
        assert_eq!(quantile(&v, 0.99), Some(5.0));
        assert_eq!(quantile(&v, 0.6), Some(3.0));
        assert_eq!(quantile(&v, 1.0), Some(5.0));
        assert_eq!(quantile::<f64>(&[], 0.5), None);
        assert_eq!(quantile_rank(1, 0.99), 0);
    }

    #[test]
    fn threshold_keys_read_like_the_spec() {
        assert_eq!(threshold_key(0.90), "0.90");
        assert_eq!(threshold_key(0.955), "0.955");
        assert_eq!(threshold_key(0.9), "0.90");
        assert_eq!(coverage_thresholds(0.9).len(), 2);
        assert_eq!(coverage_thresholds(0.85).len(), 3);
    }

    /// Reused ground-truth ranks give what ranking everything again gives, while the same
    /// episodes are ranked with new `ĝ`; a different set of episodes is ranked afresh.
    #[test]
    fn reused_truth_ranks_give_the_fresh_spearmans() {
        let mut bits = crate::testutil::xorshift(0x9E37_79B9_7F4A_7C15);
        let mut next = || (bits() >> 11) as f64 / (1u64 << 53) as f64;
        let lens = [3usize, 9, 1, 14, 6];
        let g: Vec<Vec<f64>> = lens
            .iter()
            .map(|&n| crate::testutil::time_grid(n))
            .collect();
        // Ties in the truth, so that its ranks are averages.
        let p: Vec<Vec<f64>> = g
            .iter()
            .map(|g| g.iter().map(|v| (v * 4.0).round() / 4.0).collect())
            .collect();
        let zeros: Vec<Vec<u32>> = lens.iter().map(|&n| vec![0; n]).collect();
        let nothing: Vec<Vec<f64>> = lens.iter().map(|&n| vec![0.0; n]).collect();
        let mut cache = None;
        let mut c: Vec<Vec<f64>> = Vec::new();
        for round in 0..9 {
            if round % 3 == 0 {
                c = g
                    .iter()
                    .map(|g| g.iter().map(|v| v + 0.3 * next() - 0.15).collect())
                    .collect();
            } else {
                // A write's few changed frames: a new value, a tie with another frame, and
                // a zero whose sign flips (±0 tie, but sort apart).
                c[3][round] = next();
                c[1][4] = c[0][2];
                c[4][5] = if round % 2 == 0 { 0.0 } else { -0.0 };
                c[2][0] = 0.0;
            }
            // Rounds 0–1 rank episodes 0..3 and round 2 all five (the task grew); rounds 3–5
            // the same frames in another order (other ids), rounds 6–8 all but episode 1.
            let chosen: Vec<usize> = match round {
                0 | 1 => (0..3).collect(),
                2 => (0..lens.len()).collect(),
                3..=5 => (0..lens.len()).rev().collect(),
                _ => (0..lens.len()).filter(|&e| e != 1).collect(),
            };
            let views: Vec<EpisodeView<'_>> = chosen
                .iter()
                .map(|&e| EpisodeView {
                    g: &g[e],
                    corrected: &c[e],
                    advantage: &nothing[e],
                    num_matches: &zeros[e],
                    best_kept: &nothing[e],
                    best_any: None,
                    progress_true: Some(&p[e]),
                })
                .collect();
            let refs: Vec<&EpisodeView<'_>> = views.iter().collect();
            let ids: Vec<u64> = chosen.iter().map(|&e| e as u64 + 100).collect();
            let got = global_spearmans_with(&refs, &ids, &mut cache);
            assert_eq!(got, global_spearmans(&refs), "round {round}");
            assert!(got.corrected.is_some() && got.time.is_some());
        }
    }

    proptest::proptest! {
        /// Re-sorting the changed positions alone and merging them in gives the full sort,
        /// ties and ±0 included.
        #[test]
        fn resorted_keys_are_the_sorted_keys(
            prev in proptest::collection::vec(-3i8..4, 1..60),
            changes in proptest::collection::vec((0usize..60, -3i8..4), 0..12),
        ) {
            // Small integers (and −0 for 0) so that ties are common.
            let value = |v: i8| if v == 0 { -0.0 } else { f64::from(v) / 2.0 };
            let prev: Vec<f64> = prev.into_iter().map(value).collect();
            let mut x = prev.clone();
            for (k, v) in changes {
                let k = k % x.len();
                x[k] = if v == 3 { 0.0 } else { value(v) };
            }
            let got = resorted_keys(&x, &prev, &sorted_keys(&prev));
            proptest::prop_assert_eq!(&got, &sorted_keys(&x));
            proptest::prop_assert_eq!(ranks_of_sorted(&x, &got), ranks(&x));
            // And with values added after the old ones.
            let short = &prev[..prev.len() - prev.len() / 4];
            let got = resorted_keys(&x, short, &sorted_keys(short));
            proptest::prop_assert_eq!(&got, &sorted_keys(&x));
        }
    }

    /// Stats summed per episode equal the all-frame formulas of SPEC §3 computed directly.
    #[test]
    fn per_episode_sums_give_the_all_frame_metrics() {
        let mut bits = crate::testutil::xorshift(0x2545_F491_4F6C_DD1D);
        let mut next = || (bits() >> 11) as f64 / (1u64 << 53) as f64;
        let lens = [1usize, 2, 7, 30];
        let data: Vec<[Vec<f64>; 5]> = lens
            .iter()
            .map(|&n| {
                let g = crate::testutil::time_grid(n);
                let c: Vec<f64> = g.iter().map(|v| v + 0.2 * next() - 0.1).collect();
                let r: Vec<f64> = (0..n).map(|_| 0.1 * next() - 0.05).collect();
                let kept: Vec<f64> = (0..n).map(|_| 0.85 + 0.15 * next()).collect();
                let p: Vec<f64> = g.iter().map(|v| v * v).collect();
                [g, c, r, kept, p]
            })
            .collect();
        let matches: Vec<Vec<u32>> = lens.iter().map(|&n| (0..n as u32).collect()).collect();
        let views: Vec<EpisodeView<'_>> = data
            .iter()
            .zip(&matches)
            .map(|(d, m)| EpisodeView {
                g: &d[0],
                corrected: &d[1],
                advantage: &d[2],
                num_matches: m,
                best_kept: &d[3],
                best_any: None,
                progress_true: Some(&d[4]),
            })
            .collect();
        let params = Params::default();
        let st = task_stats("t", &views, &params, 3);
        let flat = |i: usize| -> Vec<f64> { data.iter().flat_map(|d| d[i].clone()).collect() };
        let (g, c, r, kept, p) = (flat(0), flat(1), flat(2), flat(3), flat(4));
        let n = g.len() as f64;
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert_eq!(st.frames, g.len());
        assert!(close(st.corr_time.unwrap(), pearson(&c, &g).unwrap()));
        let rough: Vec<f64> = data
            .iter()
            .flat_map(|d| {
                d[1].windows(3)
                    .map(|w| (w[2] - 2.0 * w[1] + w[0]).abs())
                    .collect::<Vec<_>>()
            })
            .collect();
        assert!(close(
            st.roughness.unwrap(),
            rough.iter().sum::<f64>() / rough.len() as f64
        ));
        assert!(close(
            st.neg_adv_frac,
            r.iter().filter(|&&v| v < NEG_ADV).count() as f64 / n
        ));
        let mac = g.iter().zip(&c).map(|(g, c)| (c - g).abs()).sum::<f64>() / n;
        assert!(close(st.mean_abs_correction, mac));
        let cov = kept.iter().filter(|&&s| s >= 0.955).count() as f64 / n;
        assert!(close(st.coverage["coverage_band@0.955"].unwrap(), cov));
        assert_eq!(st.coverage["coverage_any@0.955"], None);
        let gt = st.ground_truth.unwrap();
        assert!(close(
            gt.spearman_corrected.unwrap(),
            spearman(&c, &p).unwrap()
        ));
        assert_eq!(gt.spearman_frames, Some(g.len()));
        let mae = c.iter().zip(&p).map(|(c, p)| (c - p).abs()).sum::<f64>() / n;
        assert!(close(gt.mae_corrected, mae));
        // Episodes of fewer than two frames have no Spearman of their own.
        let vocs: Vec<f64> = views
            .iter()
            .filter_map(|v| spearman(v.corrected, v.progress_true.unwrap()))
            .collect();
        assert!(close(
            gt.voc_corrected.unwrap(),
            vocs.iter().sum::<f64>() / vocs.len() as f64
        ));
    }

    #[test]
    fn spearman_handles_ties_and_monotone_maps() {
        let x = [1.0, 2.0, 3.0, 4.0];
        let y = [10.0, 20.0, 30.0, 1000.0];
        assert!((spearman(&x, &y).unwrap() - 1.0).abs() < 1e-12);
        assert_eq!(ranks(&[5.0, 1.0, 5.0]), vec![2.5, 1.0, 2.5]);
        assert!(pearson(&[1.0, 1.0], &[1.0, 2.0]).is_none());
    }

    proptest::proptest! {
        /// Average ranks, by their definition: one plus the number of smaller values plus half
        /// the number of other equal ones (±0 are equal).
        #[test]
        fn ranks_are_average_ranks(picks in proptest::collection::vec(0usize..7, 0..40)) {
            let pool = [0.5, -0.0, 0.0, -1.0, 2.0, f64::INFINITY, 0.5];
            let x: Vec<f64> = picks.iter().map(|&p| pool[p]).collect();
            let want: Vec<f64> = x
                .iter()
                .map(|&v| {
                    let below = x.iter().filter(|&&y| y < v).count();
                    let equal = x.iter().filter(|&&y| y == v).count();
                    below as f64 + (equal as f64 + 1.0) / 2.0
                })
                .collect();
            proptest::prop_assert_eq!(ranks(&x), want);
        }
    }
}
