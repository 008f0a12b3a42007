//! The metrics of SPEC §3: coverage, roughness, negative advantage, correlations, and the
//! ground-truth measures when episodes carry `progress_true`.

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
    /// The engine that matched this task (`exact` or `hnsw`; the service reports it).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub engine: Option<String>,
    /// With the hnsw engine: the task's graphs (the service reports them).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub index: Option<crate::index::IndexStats>,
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
    let frames: usize = episodes.iter().map(|e| e.g.len()).sum();
    let nf = frames.max(1) as f64;
    let mut coverage = BTreeMap::new();
    let have_any = !episodes.is_empty() && episodes.iter().all(|e| e.best_any.is_some());
    for x in coverage_thresholds(params.rho) {
        let xf = x as f32;
        let band = episodes
            .iter()
            .flat_map(|e| e.best_kept.iter())
            .filter(|&&s| s >= x)
            .count();
        coverage.insert(
            format!("coverage_band@{}", threshold_key(x)),
            (frames > 0).then(|| band as f64 / nf),
        );
        let any = have_any.then(|| {
            episodes
                .iter()
                .flat_map(|e| e.best_any.unwrap_or_default().iter())
                .filter(|&&s| s >= xf)
                .count() as f64
                / nf
        });
        coverage.insert(format!("coverage_any@{}", threshold_key(x)), any);
    }

    let mut rough_sum = 0.0;
    let mut rough_n = 0usize;
    for e in episodes {
        for w in e.corrected.windows(3) {
            rough_sum += (w[2] - 2.0 * w[1] + w[0]).abs();
            rough_n += 1;
        }
    }
    let all_g: Vec<f64> = episodes.iter().flat_map(|e| e.g.iter().copied()).collect();
    let all_c: Vec<f64> = episodes
        .iter()
        .flat_map(|e| e.corrected.iter().copied())
        .collect();
    let neg = episodes
        .iter()
        .flat_map(|e| e.advantage.iter())
        .filter(|&&r| r < NEG_ADV)
        .count();
    let abs_corr: f64 = all_g.iter().zip(&all_c).map(|(g, c)| (c - g).abs()).sum();
    let matches: u64 = episodes
        .iter()
        .flat_map(|e| e.num_matches.iter())
        .map(|&m| u64::from(m))
        .sum();

    TaskStats {
        task: task.to_string(),
        episodes: episodes.len(),
        frames,
        corpus_version,
        coverage,
        roughness: (rough_n > 0).then(|| rough_sum / rough_n as f64),
        neg_adv_frac: neg as f64 / nf,
        corr_time: pearson(&all_c, &all_g),
        mean_abs_correction: abs_corr / nf,
        mean_matches: matches as f64 / nf,
        ground_truth: ground_truth(episodes, params.horizon),
        params: *params,
        diagnostics: None,
        engine: None,
        index: None,
    }
}

fn ground_truth(episodes: &[EpisodeView<'_>], h: f64) -> Option<GroundTruth> {
    let with: Vec<(&EpisodeView<'_>, &[f64])> = episodes
        .iter()
        .filter_map(|e| e.progress_true.map(|p| (e, p)))
        .collect();
    if with.is_empty() {
        return None;
    }
    let (mut p_all, mut c_all, mut g_all) = (Vec::new(), Vec::new(), Vec::new());
    let (mut voc_c, mut voc_g) = (Vec::new(), Vec::new());
    let (mut tp, mut fp, mut fneg) = (0usize, 0usize, 0usize);
    for (e, p) in &with {
        p_all.extend_from_slice(p);
        c_all.extend_from_slice(e.corrected);
        g_all.extend_from_slice(e.g);
        if let Some(s) = spearman(e.corrected, p) {
            voc_c.push(s);
        }
        if let Some(s) = spearman(e.g, p) {
            voc_g.push(s);
        }
        let true_r = advantage(p, h);
        for (r, t) in e.advantage.iter().zip(&true_r) {
            match (*r < NEG_ADV, *t < NEG_ADV) {
                (true, true) => tp += 1,
                (true, false) => fp += 1,
                (false, true) => fneg += 1,
                (false, false) => {}
            }
        }
    }
    let n = p_all.len().max(1) as f64;
    let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    Some(GroundTruth {
        episodes: with.len(),
        spearman_corrected: spearman(&c_all, &p_all),
        spearman_time: spearman(&g_all, &p_all),
        voc_corrected: mean(&voc_c),
        voc_time: mean(&voc_g),
        mae_corrected: c_all
            .iter()
            .zip(&p_all)
            .map(|(c, p)| (c - p).abs())
            .sum::<f64>()
            / n,
        mae_time: g_all
            .iter()
            .zip(&p_all)
            .map(|(g, p)| (g - p).abs())
            .sum::<f64>()
            / n,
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
    let mut idx: Vec<usize> = (0..x.len()).collect();
    idx.sort_by(|&a, &b| x[a].total_cmp(&x[b]));
    let mut r = vec![0.0; x.len()];
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && x[idx[j + 1]] == x[idx[i]] {
            j += 1;
        }
        let avg = (i + j) as f64 / 2.0 + 1.0;
        for &k in &idx[i..=j] {
            r[k] = avg;
        }
        i = j + 1;
    }
    r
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
    fn threshold_keys_read_like_the_spec() {
        assert_eq!(threshold_key(0.90), "0.90");
        assert_eq!(threshold_key(0.955), "0.955");
        assert_eq!(threshold_key(0.9), "0.90");
        assert_eq!(coverage_thresholds(0.9).len(), 2);
        assert_eq!(coverage_thresholds(0.85).len(), 3);
    }

    #[test]
    fn spearman_handles_ties_and_monotone_maps() {
        let x = [1.0, 2.0, 3.0, 4.0];
        let y = [10.0, 20.0, 30.0, 1000.0];
        assert!((spearman(&x, &y).unwrap() - 1.0).abs() < 1e-12);
        assert_eq!(ranks(&[5.0, 1.0, 5.0]), vec![2.5, 1.0, 2.5]);
        assert!(pearson(&[1.0, 1.0], &[1.0, 2.0]).is_none());
    }
}
