//! The reference engine: every in-band pair of frames, by blocked matrix products.
//!
//! Work is organised by *pairs of episodes*. For episodes `a` and `b` (frames of each sorted by
//! time label, as they are stored), the in-band part of the similarity matrix `S = F_a F_bᵀ` is
//! a diagonal band. It is computed in row tiles of `a`: each tile is multiplied (faer GEMM) only
//! against the contiguous run of `b`'s frames that lies within `τ` of some row of the tile, so
//! blocks further apart in time than `τ` are never multiplied. The finished pair matrix then
//! serves both directions at once: a row maximum is frame `i ∈ a`'s representative in `b`, a
//! column maximum is frame `j ∈ b`'s representative in `a`. Because a pair yields *final*
//! representatives for both its episodes, no per-(frame, episode) accumulator is needed, and
//! the same function is the incremental step: a new episode is matched against each stored one.
//!
//! Exactness: the GEMM runs in f32, whose rounding depends on blocking. To make labels
//! independent of how the work was blocked (batch and incremental must agree), the f32 values
//! only *nominate* candidates: every candidate within [`nomination_margin`] of the row's f32
//! maximum is re-scored with a fixed-order f64 dot product, and the representative and the
//! `ρ` test use that f64 score with SPEC's tie rules.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

/// Rows of `a` per GEMM tile. Measured with `urvc bench exact` (see bench/RESULTS.md).
pub const ROW_TILE: usize = 48;
/// Columns of `b` per GEMM call within a row tile.
pub const COL_CHUNK: usize = 4096;

/// One episode as the engine sees it: unit-norm embeddings and time labels.
#[derive(Debug, Clone, Copy)]
pub struct EpisodeView<'a> {
    /// `n × dim` row-major, unit rows.
    pub embeddings: &'a [f32],
    /// Time labels, non-decreasing (they are when frame indices increase).
    pub g: &'a [f64],
    pub dim: usize,
}

impl<'a> EpisodeView<'a> {
    /// Number of frames.
    pub fn len(&self) -> usize {
        self.g.len()
    }

    /// Whether the view holds no frame.
    pub fn is_empty(&self) -> bool {
        self.g.is_empty()
    }

    fn row(&self, k: usize) -> &'a [f32] {
        &self.embeddings[k * self.dim..(k + 1) * self.dim]
    }
}

/// A kept representative: frame `k` of the other episode, with its (f64-scored) similarity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rep {
    pub k: u32,
    pub sim: f64,
}

/// What matching two episodes gives each of their frames.
#[derive(Debug, Clone, Default)]
pub struct PairMatches {
    /// For each frame of `a`: its representative in `b`, if one reaches `ρ`.
    pub a_in_b: Vec<Option<Rep>>,
    /// For each frame of `b`: its representative in `a`, if one reaches `ρ`.
    pub b_in_a: Vec<Option<Rep>>,
    /// For each frame of `a`: its best in-band similarity to `b` (f32; `-inf` if none in band).
    pub a_best_band: Vec<f32>,
    pub b_best_band: Vec<f32>,
    /// For each frame of `a`: its best similarity to any frame of `b` (empty unless asked).
    pub a_best_any: Vec<f32>,
    pub b_best_any: Vec<f32>,
    /// Number of in-band (i, j) pairs, for throughput accounting.
    pub band_pairs: u64,
    /// Number of similarities the GEMMs computed (in-band plus tile overhang).
    pub computed_pairs: u64,
}

/// Reusable buffers for [`match_pair`].
#[derive(Debug, Default)]
pub struct PairScratch {
    sims: Vec<f32>,
    lo: Vec<usize>,
    hi: Vec<usize>,
    row_m1: Vec<f32>,
    row_m2: Vec<f32>,
    row_arg: Vec<u32>,
}

/// The margin within which an f32 similarity may differ from the exact one: candidates this
/// close to the f32 maximum are re-scored in f64. Twice the worst-case f32 dot-product error
/// bound (`dim · u` for unit vectors) so no true maximum is ever missed.
pub fn nomination_margin(dim: usize) -> f32 {
    (dim as f32 * f32::EPSILON).max(1e-5)
}

/// The dot product in f64, in a fixed order (eight interleaved partial sums), so that the same
/// two vectors always give the same bits wherever they are compared.
#[inline(always)]
pub fn dot_f64(a: &[f32], b: &[f32]) -> f64 {
    let mut acc = [0.0f64; 8];
    let chunks = a.len() / 8;
    for c in 0..chunks {
        let (x, y) = (&a[c * 8..c * 8 + 8], &b[c * 8..c * 8 + 8]);
        for l in 0..8 {
            acc[l] += f64::from(x[l]) * f64::from(y[l]);
        }
    }
    let mut tail = 0.0f64;
    for k in chunks * 8..a.len() {
        tail += f64::from(a[k]) * f64::from(b[k]);
    }
    ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7])) + tail
}

/// Whether two time labels lie within the band. The one comparison every engine path uses.
#[inline]
pub fn in_band(g_a: f64, g_b: f64, tau: f64) -> bool {
    (g_a - g_b).abs() <= tau
}

/// `[lo, hi)`: the frames of sorted labels `g` within the band of `c`.
pub fn band_range(g: &[f64], c: f64, tau: f64) -> (usize, usize) {
    let lo = g.partition_point(|&x| x < c && !in_band(x, c, tau));
    let hi = lo + g[lo..].partition_point(|&x| in_band(x, c, tau));
    (lo, hi)
}

/// Number of in-band frame pairs between two episodes (sorted time labels).
pub fn band_pair_count(a: &[f64], b: &[f64], tau: f64) -> u64 {
    a.iter()
        .map(|&g| {
            let (lo, hi) = band_range(b, g, tau);
            (hi - lo) as u64
        })
        .sum()
}

/// How [`match_pair`] matches.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MatchParams {
    /// Band `τ`.
    pub tau: f64,
    /// Representatives at least this similar are returned. At most `ρ`, so that coverage at
    /// thresholds below `ρ` can be read off the kept matches, and shrinks exactly on deletion.
    pub keep: f64,
    /// The threshold labels use (`ρ`): a score near it is always taken in f64.
    pub rho: f64,
    /// Compute the whole `a × b` product, so that each frame's best similarity regardless of
    /// the band is reported too (the `coverage_any` metric).
    pub coverage_any: bool,
    /// Score every representative in f64 (needed when a cap compares scores across episodes).
    pub exact_scores: bool,
}

impl MatchParams {
    /// The matching that `params` calls for: keep down to `min(ρ, 0.90)`, the lowest
    /// coverage threshold; exact scores when a cap is set.
    pub fn for_params(params: &crate::model::Params, coverage_any: bool) -> Self {
        MatchParams {
            tau: params.tau,
            keep: params.rho.min(super::metrics::COVERAGE_AT[0]),
            rho: params.rho,
            coverage_any,
            exact_scores: params.top_m.is_some(),
        }
    }
}

/// Matches episodes `a` and `b` (which must differ) in both directions. Call it with the
/// earlier-ingested episode as `a`: the f32 products then come out bit for bit the same in
/// the batch and the incremental paths.
pub fn match_pair(
    a: EpisodeView<'_>,
    b: EpisodeView<'_>,
    mp: &MatchParams,
    scratch: &mut PairScratch,
) -> PairMatches {
    let (tau, any) = (mp.tau, mp.coverage_any);
    let (na, nb) = (a.len(), b.len());
    debug_assert_eq!(a.dim, b.dim);
    let mut out = PairMatches {
        a_in_b: vec![None; na],
        b_in_a: vec![None; nb],
        a_best_band: vec![f32::NEG_INFINITY; na],
        b_best_band: vec![f32::NEG_INFINITY; nb],
        ..PairMatches::default()
    };
    if na == 0 || nb == 0 {
        return out;
    }
    let dim = a.dim;
    // Only computed entries are ever read, so the buffer is reused without clearing.
    if scratch.sims.len() < na * nb {
        scratch.sims.resize(na * nb, 0.0);
    }
    scratch.lo.clear();
    scratch.hi.clear();
    for &gi in a.g {
        let (lo, hi) = band_range(b.g, gi, tau);
        scratch.lo.push(lo);
        scratch.hi.push(hi);
        out.band_pairs += (hi - lo) as u64;
    }

    // The GEMMs: row tiles of `a` against the run of `b` their band covers, in column chunks
    // each trimmed to the rows whose band reaches it, so that the corners of a tile that lie
    // outside every row's band (the diagonal's staircase) are not multiplied.
    let bt = MatRef::from_column_major_slice(b.embeddings, dim, nb);
    let mut i0 = 0;
    while i0 < na {
        let i1 = (i0 + ROW_TILE).min(na);
        let (c0, c1) = if any {
            (0, nb)
        } else {
            (scratch.lo[i0], scratch.hi[i1 - 1])
        };
        let mut cc0 = c0;
        while cc0 < c1 {
            let cc1 = (cc0 + COL_CHUNK).min(c1);
            let (r0, r1) = if any {
                (i0, i1)
            } else {
                // Rows i with hi_i > cc0 (a suffix) and lo_i < cc1 (a prefix).
                let r0 = i0 + scratch.hi[i0..i1].partition_point(|&h| h <= cc0);
                let r1 = i0 + scratch.lo[i0..i1].partition_point(|&l| l < cc1);
                (r0, r1.max(r0))
            };
            if r1 > r0 {
                let lhs =
                    MatRef::from_row_major_slice(&a.embeddings[r0 * dim..r1 * dim], r1 - r0, dim);
                let rhs = bt.subcols(cc0, cc1 - cc0);
                // Column-major `na × nb` (`sims[j * na + i]`).
                let dst = MatMut::from_column_major_slice_with_stride_mut(
                    &mut scratch.sims[cc0 * na + r0..],
                    r1 - r0,
                    cc1 - cc0,
                    na,
                );
                matmul(dst, Accum::Replace, lhs, rhs, 1.0f32, Par::Seq);
                out.computed_pairs += ((r1 - r0) * (cc1 - cc0)) as u64;
            }
            cc0 = cc1;
        }
        i0 = i1;
    }
    let sweep = Sweep {
        a,
        b,
        tau,
        keep: mp.keep,
        rho: mp.rho,
        exact_scores: mp.exact_scores,
    };
    // Compiled for the CPU's vector width at run time (AVX2 / AVX-512 where present).
    pulp::Arch::new().dispatch(SweepOp {
        sweep: &sweep,
        scratch,
        out: &mut out,
    });
    if any {
        let sims = &scratch.sims;
        out.a_best_any = (0..na)
            .map(|i| {
                (0..nb)
                    .map(|j| sims[j * na + i])
                    .fold(f32::NEG_INFINITY, f32::max)
            })
            .collect();
        out.b_best_any = (0..nb)
            .map(|j| {
                sims[j * na..(j + 1) * na]
                    .iter()
                    .copied()
                    .fold(f32::NEG_INFINITY, f32::max)
            })
            .collect();
    }
    out
}

/// The pass over a finished pair matrix that picks representatives in both directions.
struct Sweep<'v> {
    a: EpisodeView<'v>,
    b: EpisodeView<'v>,
    tau: f64,
    keep: f64,
    rho: f64,
    exact_scores: bool,
}

/// [`Sweep::run`] as a `pulp` operation, so that it is compiled once per instruction set and
/// the plain loops in it are vectorised for the CPU found at run time.
struct SweepOp<'s, 'v> {
    sweep: &'s Sweep<'v>,
    scratch: &'s mut PairScratch,
    out: &'s mut PairMatches,
}

impl pulp::WithSimd for SweepOp<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        self.sweep.run(self.scratch, self.out);
    }
}

impl Sweep<'_> {
    #[inline(always)]
    fn run(&self, scratch: &mut PairScratch, out: &mut PairMatches) {
        let sims = &scratch.sims;
        let (a, b, tau, keep) = (self.a, self.b, self.tau, self.keep);
        let (na, nb) = (a.len(), b.len());
        let margin = nomination_margin(a.dim);
        let floor = (keep as f32) - margin;

        // One sweep over the band, column by column (contiguous in `sims`): each column's
        // best, and a running best two per row. A representative is scored alone when no other
        // candidate comes within the margin of it; otherwise (near-ties, exact ties) every
        // candidate within the margin is re-scored in f64 and SPEC's tie rules decide.
        let (row_m1, row_m2, row_arg) = (
            &mut scratch.row_m1,
            &mut scratch.row_m2,
            &mut scratch.row_arg,
        );
        row_m1.clear();
        row_m1.resize(na, f32::NEG_INFINITY);
        row_m2.clear();
        row_m2.resize(na, f32::NEG_INFINITY);
        row_arg.clear();
        row_arg.resize(na, 0);
        for j in 0..nb {
            let (lo, hi) = band_range(a.g, b.g[j], tau);
            if hi == lo {
                continue;
            }
            let col = &sims[j * na + lo..j * na + hi];
            // Branch-free reductions (they vectorise): the maximum, then how many come within
            // the margin of it. Only then is the position looked for.
            let m1 = col.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let (r1, r2, ra) = (
                &mut row_m1[lo..hi],
                &mut row_m2[lo..hi],
                &mut row_arg[lo..hi],
            );
            for t in 0..col.len() {
                let v = col[t];
                let gt = v > r1[t];
                r2[t] = r2[t].max(r1[t].min(v));
                ra[t] = if gt { j as u32 } else { ra[t] };
                r1[t] = r1[t].max(v);
            }
            out.b_best_band[j] = m1;
            if m1 >= floor {
                let q = b.row(j);
                let close = col.iter().filter(|&&v| v >= m1 - margin).count();
                out.b_in_a[j] = if close == 1 {
                    let arg = lo + col.iter().position(|&v| v == m1).unwrap_or(0);
                    self.single(q, a.row(arg), arg, m1, margin)
                } else {
                    let nominees = (lo..hi).filter(|&i| sims[j * na + i] >= m1 - margin);
                    choose(nominees, |i| (q, a.row(i), a.g[i] - b.g[j]), keep)
                };
            }
        }
        for i in 0..na {
            let m1 = row_m1[i];
            out.a_best_band[i] = m1;
            if m1 >= floor {
                let q = a.row(i);
                out.a_in_b[i] = if row_m2[i] < m1 - margin {
                    let j = row_arg[i] as usize;
                    self.single(q, b.row(j), j, m1, margin)
                } else {
                    let (lo, hi) = (scratch.lo[i], scratch.hi[i]);
                    let nominees = (lo..hi).filter(|&j| sims[j * na + i] >= m1 - margin);
                    choose(nominees, |j| (q, b.row(j), b.g[j] - a.g[i]), keep)
                };
            }
        }
    }

    /// Scores the unambiguous representative `k` (no other candidate within the margin).
    /// Its f32 score decides the keep and `ρ` thresholds exactly unless it lies within the
    /// margin of one of them; with a cap the f64 score is always taken, because the cap
    /// compares scores across episodes.
    #[inline(always)]
    fn single(&self, q: &[f32], c: &[f32], k: usize, f32_score: f32, margin: f32) -> Option<Rep> {
        let s = f64::from(f32_score);
        let m = f64::from(margin);
        if !self.exact_scores && (s - self.keep).abs() > m && (s - self.rho).abs() > m {
            keep(s, k, self.keep)
        } else {
            keep(dot_f64(q, c), k, self.keep)
        }
    }
}

#[inline(always)]
fn keep(sim: f64, k: usize, rho: f64) -> Option<Rep> {
    (sim >= rho).then_some(Rep { k: k as u32, sim })
}

/// Picks the representative among nominated candidates by exact score, then smaller `|Δg|`,
/// then smaller index (SPEC §2), and keeps it only if its score reaches `rho`.
#[inline(always)]
fn choose<'v>(
    nominees: impl Iterator<Item = usize>,
    vectors: impl Fn(usize) -> (&'v [f32], &'v [f32], f64),
    rho: f64,
) -> Option<Rep> {
    let mut best: Option<(f64, f64, usize)> = None;
    for k in nominees {
        let (q, c, dg) = vectors(k);
        let s = dot_f64(q, c);
        let dg = dg.abs();
        let better = match best {
            None => true,
            Some((bs, bdg, _)) => s > bs || (s == bs && dg < bdg),
        };
        if better {
            best = Some((s, dg, k));
        }
    }
    best.filter(|&(s, _, _)| s >= rho).map(|(s, _, k)| Rep {
        k: k as u32,
        sim: s,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn band_range_is_inclusive_at_tau() {
        let g = [0.125, 0.25, 0.5, 0.75, 1.0];
        assert_eq!(band_range(&g, 0.5, 0.25), (1, 4));
        assert_eq!(band_range(&g, 0.5, 0.0), (2, 3));
        assert_eq!(band_range(&g, 0.0, 0.1), (0, 0));
        assert_eq!(band_range(&g, 1.0, 0.25), (3, 5));
        assert_eq!(band_range(&g, 0.375, 0.125), (1, 3));
    }

    #[test]
    fn dot_f64_matches_plain_sum_on_exact_values() {
        let a: Vec<f32> = (0..21).map(|k| (k as f32) * 0.25).collect();
        let b: Vec<f32> = (0..21).map(|k| 1.0 - (k as f32) * 0.5).collect();
        let plain: f64 = a
            .iter()
            .zip(&b)
            .map(|(x, y)| f64::from(*x) * f64::from(*y))
            .sum();
        assert_eq!(dot_f64(&a, &b), plain);
    }
}
