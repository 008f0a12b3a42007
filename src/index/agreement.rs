//! How far an approximate engine's labels are from the exact engine's on the same corpus
//! (SPEC §6: the hnsw engine's agreement is measured, not assumed): `urvc-bench agreement`
//! tabulates it over index settings, and the tests hold the defaults to it.

use crate::correct::metrics::quantile;
use crate::correct::TaskResult;

/// Agreement of a candidate engine's results with the reference's.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Agreement {
    /// Share of the reference's matches (episode, frame) the candidate used too.
    pub recall: f64,
    /// Mean |ĝ_candidate − ĝ_reference| over frames.
    pub mae: f64,
    /// Its 99th percentile and maximum.
    pub p99_abs_error: f64,
    pub max_abs_error: f64,
    /// Share of frames whose positive label differs.
    pub positive_differs: f64,
}

/// Compares `candidate` with `reference` (the same corpus in the same order, both run with
/// `keep_used`).
pub fn agreement(reference: &TaskResult, candidate: &TaskResult) -> Agreement {
    let (mut hit, mut total) = (0u64, 0u64);
    for (re, ce) in reference.used.iter().zip(&candidate.used) {
        for (rf, cf) in re.iter().zip(ce) {
            total += rf.len() as u64;
            hit += rf
                .iter()
                .filter(|m| cf.iter().any(|c| c.episode == m.episode && c.k == m.k))
                .count() as u64;
        }
    }
    let mut err: Vec<f64> = Vec::new();
    let (mut differs, mut frames) = (0u64, 0u64);
    for (rl, cl) in reference.labels.iter().zip(&candidate.labels) {
        for (a, b) in rl.corrected.iter().zip(cl.corrected.iter()) {
            err.push((a - b).abs());
        }
        for (a, b) in rl.positive.iter().zip(cl.positive.iter()) {
            frames += 1;
            differs += u64::from(a != b);
        }
    }
    err.sort_by(f64::total_cmp);
    Agreement {
        recall: if total == 0 {
            1.0
        } else {
            hit as f64 / total as f64
        },
        mae: err.iter().sum::<f64>() / err.len().max(1) as f64,
        p99_abs_error: quantile(&err, 0.99).unwrap_or(0.0),
        max_abs_error: err.last().copied().unwrap_or(0.0),
        positive_differs: differs as f64 / frames.max(1) as f64,
    }
}
