//! The scaling study (the paper's Fig. 3): how coverage and roughness change with corpus size.
//! For each size, several seeded random subsets of a task's episodes are corrected on their
//! own; the study reports mean ± std over the subsets.

use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::metrics::{mean_std, threshold_key};
use super::{correct_task, RunOptions};
use crate::model::{Episode, Params};

/// One row of the study: a subset size and the spread of its metrics.
#[derive(Debug, Clone, Serialize)]
pub struct ScalingRow {
    pub task: String,
    pub size: usize,
    pub repeats: usize,
    pub coverage_band_mean: f64,
    pub coverage_band_std: f64,
    pub coverage_any_mean: f64,
    pub coverage_any_std: f64,
    pub roughness_mean: f64,
    pub roughness_std: f64,
    pub mean_abs_correction_mean: f64,
    pub mean_abs_correction_std: f64,
    /// The threshold coverage is read at (ρ).
    pub coverage_at: String,
}

/// Runs the study on one task's episodes (in ingest order). Sizes above the task's episode
/// count are skipped. Subset `r` of size `s` is drawn from a generator seeded by
/// `(seed, s, r)`, so a row can be reproduced alone; a subset keeps ingest order.
pub fn scaling_study(
    task: &str,
    episodes: &[&Episode],
    sizes: &[usize],
    repeats: usize,
    seed: u64,
    params: &Params,
    threads: usize,
) -> Vec<ScalingRow> {
    let key = threshold_key(params.rho);
    let mut rows = Vec::new();
    for &size in sizes.iter().filter(|&&s| s >= 1 && s <= episodes.len()) {
        let (mut band, mut any, mut rough, mut mac) = (vec![], vec![], vec![], vec![]);
        for r in 0..repeats.max(1) {
            let mut rng = ChaCha8Rng::seed_from_u64(
                seed ^ (size as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (r as u64) << 48,
            );
            let mut idx = sample(&mut rng, episodes.len(), size).into_vec();
            idx.sort_unstable();
            let subset: Vec<&Episode> = idx.iter().map(|&i| episodes[i]).collect();
            let opts = RunOptions {
                coverage_any: true,
                corpus_version: 0,
                threads,
                ..RunOptions::default()
            };
            let res = correct_task(task, &subset, params, opts, &super::AllPairs, &mut |_| {});
            let st = &res.stats;
            band.push(st.coverage[&format!("coverage_band@{key}")].unwrap_or(0.0));
            any.push(st.coverage[&format!("coverage_any@{key}")].unwrap_or(0.0));
            rough.push(st.roughness.unwrap_or(0.0));
            mac.push(st.mean_abs_correction);
        }
        let (bm, bs) = mean_std(&band);
        let (am, as_) = mean_std(&any);
        let (rm, rs) = mean_std(&rough);
        let (mm, ms) = mean_std(&mac);
        rows.push(ScalingRow {
            task: task.to_string(),
            size,
            repeats: repeats.max(1),
            coverage_band_mean: bm,
            coverage_band_std: bs,
            coverage_any_mean: am,
            coverage_any_std: as_,
            roughness_mean: rm,
            roughness_std: rs,
            mean_abs_correction_mean: mm,
            mean_abs_correction_std: ms,
            coverage_at: key.clone(),
        });
    }
    rows
}
