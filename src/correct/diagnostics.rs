//! Whether a task's correction is informative, told before anyone trains on it.
//!
//! UR-VC is only as good as the retrieval behind it. When generic embeddings put every frame
//! at cosine ≥ 0.98 to almost every other episode (progress living in a small object), the
//! threshold filters nothing, the matched frames are spread over the whole band, and the
//! "corrected" label is an average of time labels — while coverage and correlation with time
//! look excellent. Three measures expose it:
//!
//! - *similarity distributions*: where ρ sits among the per-(frame, episode) best in-band
//!   similarities (ρ below nearly all of them filters nothing);
//! - *retrieval specificity*: the spread in time of a frame's matched frames around it, against
//!   the spread that frames drawn uniformly from its band would have (edges of [0, 1] counted);
//! - *a null test*: the same correction with each match replaced by a random in-band frame of
//!   the same episode (seeded), and how far the real correction is from that null one.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::exact::band_range;
use super::matches::{Match, Slot};

/// Seed of the null test's random in-band frames.
pub const NULL_SEED: u64 = 0x5eed;
/// Spread ratio at or above which retrieval is judged not to locate progress.
pub const MAX_SPREAD_RATIO: f64 = 0.6;
/// Share of frames with a match below which the correction is judged to change nothing.
pub const MIN_MATCHED_SHARE: f64 = 0.1;

/// Quantiles of a distribution of similarities.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quantiles {
    pub p05: f64,
    pub p25: f64,
    pub p50: f64,
    pub p75: f64,
    pub p95: f64,
    pub count: usize,
}

impl Quantiles {
    /// Quantiles of `values` (order does not matter; `values` is reordered).
    pub fn of(values: &mut [f32]) -> Option<Quantiles> {
        if values.is_empty() {
            return None;
        }
        values.sort_unstable_by(f32::total_cmp);
        let at = |q: f64| f64::from(super::metrics::quantile(values, q).unwrap_or(f32::NAN));
        Some(Quantiles {
            p05: at(0.05),
            p25: at(0.25),
            p50: at(0.50),
            p75: at(0.75),
            p95: at(0.95),
            count: values.len(),
        })
    }
}

/// Retrieval specificity: how tightly matches sit in time around their frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Specificity {
    /// Mean over frames with matches of the mean `|g_match − g|`.
    pub matched_spread: f64,
    /// The same for frames drawn uniformly from each frame's band (clipped to [0, 1]).
    pub uniform_spread: f64,
    /// `matched_spread / uniform_spread`: near 0 is specific, near 1 is no better than chance.
    pub ratio: f64,
    /// Frames with at least one match.
    pub frames: usize,
}

/// The null test: matches replaced by random in-band frames of the same episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NullTest {
    pub seed: u64,
    /// Mean `|ĝ_null − g|`: how much averaging random in-band time labels moves a label.
    pub null_mean_abs_correction: f64,
    /// Mean `|ĝ − ĝ_null|`: how far the real correction is from the null one.
    pub mean_abs_difference: f64,
    /// Pearson correlation of the real and null corrections `ĝ − g` (near 1: the same thing).
    pub correction_correlation: Option<f64>,
}

/// A task's diagnostics and verdict.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Diagnostics {
    /// Each frame's best in-band cross-episode similarity.
    pub frame_best_similarity: Option<Quantiles>,
    /// Each (frame, other episode)'s best in-band similarity: what ρ filters.
    pub episode_best_similarity: Option<Quantiles>,
    /// Share of (frame, other episode) pairs whose best in-band similarity reaches ρ.
    pub share_reaching_rho: f64,
    /// The ρ the labels used (differs from the parameter with `rho_quantile`).
    pub rho_effective: f64,
    /// Share of frames with at least one match.
    pub matched_share: f64,
    pub specificity: Specificity,
    pub null_test: NullTest,
    pub informative: bool,
    /// The verdict in words.
    pub reason: String,
    pub warnings: Vec<String>,
}

/// Mean `|U − g|` for `U` uniform on `[g − τ, g + τ] ∩ [0, 1]`.
pub fn uniform_spread(g: f64, tau: f64) -> f64 {
    let (l, r) = ((g - tau).max(0.0), (g + tau).min(1.0));
    if r <= l {
        return 0.0;
    }
    ((g - l).powi(2) + (r - g).powi(2)) / (2.0 * (r - l))
}

/// What [`diagnose`] reads of one episode.
pub struct EpisodeInput<'a> {
    pub slot: Slot,
    pub g: &'a [f64],
    pub corrected: &'a [f64],
    /// The matches each frame used.
    pub used: &'a [Vec<Match>],
}

/// Computes the diagnostics of a task. `g_of(slot)` gives an episode's time labels;
/// `frame_best` and `episode_best` are the similarity samples described on [`Diagnostics`].
pub fn diagnose<'g>(
    episodes: &[EpisodeInput<'_>],
    g_of: &dyn Fn(Slot) -> Option<&'g [f64]>,
    tau: f64,
    rho_effective: f64,
    frame_best: &mut [f32],
    episode_best: &mut [f32],
) -> Diagnostics {
    let reaching = episode_best
        .iter()
        .filter(|&&s| f64::from(s) >= rho_effective)
        .count();
    let share_reaching_rho = if episode_best.is_empty() {
        0.0
    } else {
        reaching as f64 / episode_best.len() as f64
    };
    let frame_q = Quantiles::of(frame_best);
    let episode_q = Quantiles::of(episode_best);

    let mut rng = ChaCha8Rng::seed_from_u64(NULL_SEED);
    let (mut spread_sum, mut uniform_sum, mut matched) = (0.0, 0.0, 0usize);
    let (mut frames, mut null_abs, mut diff_abs) = (0usize, 0.0, 0.0);
    let (mut real_c, mut null_c) = (Vec::new(), Vec::new());
    for e in episodes {
        for (k, used) in e.used.iter().enumerate() {
            let (gk, ck) = (e.g[k], e.corrected[k]);
            frames += 1;
            let mut null_sum = 0.0;
            let mut null_n = 0usize;
            if !used.is_empty() {
                matched += 1;
                let mut s = 0.0;
                for m in used {
                    if let Some(gm) = g_of(m.episode) {
                        s += (gm[m.k as usize] - gk).abs();
                        let (lo, hi) = band_range(gm, gk, tau);
                        if hi > lo {
                            null_sum += gm[rng.random_range(lo..hi)];
                            null_n += 1;
                        }
                    }
                }
                spread_sum += s / used.len() as f64;
                uniform_sum += uniform_spread(gk, tau);
            }
            let null = if null_n == 0 {
                gk
            } else {
                null_sum / null_n as f64
            };
            null_abs += (null - gk).abs();
            diff_abs += (ck - null).abs();
            real_c.push(ck - gk);
            null_c.push(null - gk);
        }
    }
    let nf = frames.max(1) as f64;
    let specificity = Specificity {
        matched_spread: spread_sum / matched.max(1) as f64,
        uniform_spread: uniform_sum / matched.max(1) as f64,
        ratio: if uniform_sum > 0.0 {
            spread_sum / uniform_sum
        } else {
            0.0
        },
        frames: matched,
    };
    let null_test = NullTest {
        seed: NULL_SEED,
        null_mean_abs_correction: null_abs / nf,
        mean_abs_difference: diff_abs / nf,
        correction_correlation: super::metrics::pearson(&real_c, &null_c),
    };
    let matched_share = matched as f64 / nf;

    let mut warnings = Vec::new();
    if let Some(q) = &episode_q {
        if q.p25 >= rho_effective {
            warnings.push(format!(
                "ρ = {rho_effective:.3} is below {:.0}% of the per-episode best similarities (median {:.3}): the threshold filters almost nothing",
                100.0 * share_reaching_rho,
                q.p50
            ));
        }
    }
    let (informative, reason) = if matched_share < MIN_MATCHED_SHARE {
        (
            false,
            format!(
                "only {:.1}% of frames have a match at ρ = {rho_effective:.3}: the labels stay (nearly) time; lower ρ or check the embeddings",
                100.0 * matched_share
            ),
        )
    } else if specificity.ratio >= MAX_SPREAD_RATIO {
        (
            false,
            format!(
                "matched frames are spread over the band about as widely as random in-band frames would be (spread ratio {:.2} ≥ {MAX_SPREAD_RATIO}): similarity does not locate progress, so the correction averages time labels",
                specificity.ratio
            ),
        )
    } else {
        (
            true,
            format!(
                "matched frames sit {:.2}× as far in time as random in-band frames would (spread ratio {:.2} < {MAX_SPREAD_RATIO}), on {:.0}% of frames; the correction differs from the random-match null by {:.3} on average",
                specificity.ratio,
                specificity.ratio,
                100.0 * matched_share,
                null_test.mean_abs_difference
            ),
        )
    };
    Diagnostics {
        frame_best_similarity: frame_q,
        episode_best_similarity: episode_q,
        share_reaching_rho,
        rho_effective,
        matched_share,
        specificity,
        null_test,
        informative,
        reason,
        warnings,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uniform_spread_accounts_for_the_edges() {
        // Interior: U on [g−τ, g+τ] has mean |U − g| = τ/2.
        assert!((uniform_spread(0.5, 0.3) - 0.15).abs() < 1e-12);
        // At g = 1 the band is [0.7, 1]: mean distance τ/2 as well, one-sided.
        assert!((uniform_spread(1.0, 0.3) - 0.15).abs() < 1e-12);
        // g = 0.1: [0, 0.4]; (0.01 + 0.09) / 0.8 = 0.125.
        assert!((uniform_spread(0.1, 0.3) - 0.125).abs() < 1e-12);
    }
}
