//! The reference engine: every in-band pair of frames, by blocked matrix products.
//!
//! Work is organised by *pairs of episodes*. For episodes `a` and `b` (frames of each sorted by
//! time label, as they are stored), the in-band part of the similarity matrix `S = F_a F_bᵀ` is
//! a diagonal band; [`super::kernel`] computes it in small tiles that follow the band, so
//! blocks further apart in time than `τ` are never multiplied, and folds each frame's best two
//! in-band similarities as the tiles finish. One pass over the band serves both directions: a
//! row's best is frame `i ∈ a`'s representative in `b`, a column's best is frame `j ∈ b`'s
//! representative in `a`. Because a pair yields *final* representatives for both its episodes,
//! no per-(frame, episode) accumulator is needed, and the same function is the incremental
//! step: a new episode is matched against each stored one.
//!
//! Exactness: the products run in f32, whose rounding depends on the kernel. To make labels
//! independent of it, the f32 values only *nominate* candidates: every candidate within
//! [`nomination_margin`] of the row's f32 maximum is re-scored with a fixed-order f64 dot
//! product, and the representative and the `ρ` test use that f64 score with SPEC's tie rules.
//!
//! One file, though long: the pair engine's blocking, its f32 nomination with the error bound
//! that decides what is rescored in f64, and the band arithmetic are one argument, proved and
//! tested together; apart, each part would have to be read with the others open.

use super::bound::{need_mask, BoundView, MaskScratch, SLACK};
use super::kernel::{band_products, Band, Kernel, Products};
use crate::vectors::EmbRef;

/// One episode as the engine sees it: unit-norm embeddings and time labels.
#[derive(Debug, Clone, Copy)]
pub struct EpisodeView<'a> {
    /// `n × dim` row-major, unit rows (f32, or f16 widened per pair).
    pub embeddings: EmbRef<'a>,
    /// Time labels, non-decreasing (they are when frame indices increase).
    pub g: &'a [f64],
    pub dim: usize,
}

impl<'a> EpisodeView<'a> {
    /// The view of episode `e` with its time labels `g`.
    pub fn of(e: &'a crate::model::Episode, g: &'a [f64]) -> Self {
        EpisodeView {
            embeddings: e.embeddings.view(),
            g,
            dim: e.dim,
        }
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.g.len()
    }

    /// Whether the view holds no frame.
    pub fn is_empty(&self) -> bool {
        self.g.is_empty()
    }

    /// Row `k` of a view held in f32 (the tests' views are).
    #[cfg(test)]
    fn row(&self, k: usize) -> &'a [f32] {
        match self.embeddings {
            EmbRef::F32(v) => &v[k * self.dim..(k + 1) * self.dim],
            EmbRef::F16(_) => unreachable!("test views are f32"),
        }
    }
}

/// Row `k` of `n × dim` values.
fn row(values: &[f32], dim: usize, k: usize) -> &[f32] {
    &values[k * dim..(k + 1) * dim]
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
    /// With [`Wanted::defer_b`]: for each frame of `b`, the frame of `a` that is its
    /// unambiguous representative, left unscored ([`NOT_DEFERRED`] if none); empty otherwise.
    pub b_deferred: Vec<u32>,
    /// Number of in-band (i, j) pairs, for throughput accounting.
    pub band_pairs: u64,
    /// Number of similarities the GEMMs computed (in-band plus tile overhang).
    pub computed_pairs: u64,
}

/// Reusable buffers for [`match_pair`].
#[derive(Debug, Default)]
pub struct PairScratch {
    products: Products,
    lo: Vec<usize>,
    hi: Vec<usize>,
    col_lo: Vec<usize>,
    col_hi: Vec<usize>,
    /// `a`'s values widened to f32 when they are held in f16 and streamed; `b`'s row and
    /// `a`'s for [`score_deferred`].
    wide_a: Vec<f32>,
    wide_b: Vec<f32>,
    /// Single rows widened from f16 for f64 scores.
    row_q: Vec<f32>,
    row_c: Vec<f32>,
    /// With [`Wanted::bounds`]: the kernel's mask and what computes it.
    need: Vec<bool>,
    mask: MaskScratch,
    /// The products' implementation; detected on first use unless set.
    kernel: Option<Kernel>,
}

impl PairScratch {
    /// Scratch that computes the products with `kernel` (the portable one where the CPU lacks
    /// what it needs), for comparing implementations.
    pub fn with_kernel(kernel: Kernel) -> Self {
        PairScratch {
            kernel: Some(kernel),
            ..PairScratch::default()
        }
    }
}

/// The margin within which an f32 similarity may differ from the exact one: candidates this
/// close to the f32 maximum are re-scored in f64. Twice the worst-case f32 dot-product error
/// bound (`dim · u` for unit vectors) so no true maximum is ever missed.
pub fn nomination_margin(dim: usize) -> f32 {
    (dim as f32 * f32::EPSILON).max(1e-5)
}

/// The dot product in f64, in a fixed order (eight interleaved partial sums), so that the same
/// two vectors always give the same bits wherever they are compared.
///
/// On CPUs with AVX-512 (or AVX2) the same loop is compiled for 512-bit (256-bit)
/// registers: each of the eight partial sums is one lane, multiplied then added exactly as
/// the portable loop does (Rust never fuses them), so all give the same bits. The portable
/// build targets SSE2, where this loop is two lanes wide: it was ~18% of the hnsw write
/// path's time on AVX-512 machines (perf, 800 episodes) and ~16% on AVX2 ones (1,500).
#[inline]
pub fn dot_f64(a: &[f32], b: &[f32]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        static WIDTH: std::sync::OnceLock<u8> = std::sync::OnceLock::new();
        let width = *WIDTH.get_or_init(|| {
            if std::is_x86_feature_detected!("avx512f") {
                2
            } else if std::is_x86_feature_detected!("avx2") {
                1
            } else {
                0
            }
        });
        if width == 2 {
            // SAFETY: the CPU supports AVX-512F (detected above), which is all
            // `dot_f64_avx512` is compiled for; it is otherwise safe code over two slices.
            return unsafe { dot_f64_avx512(a, b) };
        }
        if width == 1 {
            // SAFETY: the CPU supports AVX2 (detected above), which is all `dot_f64_avx2`
            // is compiled for; it is otherwise safe code over two slices.
            return unsafe { dot_f64_avx2(a, b) };
        }
    }
    dot_f64_portable(a, b)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn dot_f64_avx512(a: &[f32], b: &[f32]) -> f64 {
    dot_f64_portable(a, b)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn dot_f64_avx2(a: &[f32], b: &[f32]) -> f64 {
    dot_f64_portable(a, b)
}

#[inline(always)]
fn dot_f64_portable(a: &[f32], b: &[f32]) -> f64 {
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

/// [`band_range`] in `g` of every label of `centres` (both sorted), into `lo` and `hi`: one
/// merge-like walk instead of two binary searches per label. Both ends only move forward as
/// the centre grows, and every label between the previous `hi` and the new `lo` is in band.
pub fn band_ranges(g: &[f64], centres: &[f64], tau: f64, lo: &mut Vec<usize>, hi: &mut Vec<usize>) {
    lo.clear();
    hi.clear();
    let (mut l, mut h) = (0, 0);
    for &c in centres {
        while l < g.len() && g[l] < c && !in_band(g[l], c, tau) {
            l += 1;
        }
        h = h.max(l);
        while h < g.len() && in_band(g[h], c, tau) {
            h += 1;
        }
        lo.push(l);
        hi.push(h);
    }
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
    match_pair_wanted(a, b, mp, Wanted::default(), scratch)
}

/// Which of a pair's representatives its caller can use, so that the others are not scored
/// in f64. The hnsw writer's kept lists are capped: a representative below the last entry of
/// a full list changes nothing, and a new frame keeps only its best `cap` across all the
/// pairs of a write. At 800 episodes scoring every representative in f64 was 15% of the
/// write path (perf); with these, only those that can still matter are scored.
///
/// Whatever is skipped is skipped only when its f32 score, with the f32 error bound (half the
/// [`nomination_margin`]), proves it cannot be wanted: what is returned is what
/// [`match_pair`] returns wherever it is wanted.
#[derive(Debug, Clone, Copy, Default)]
pub struct Wanted<'w> {
    /// Per frame of `a`: its representative is wanted only if its exact score exceeds this
    /// (`-inf`: always). Frames whose f32 best is below it by more than the margin get none.
    pub a_above: Option<&'w [f64]>,
    /// Leave `b`'s unambiguous representatives unscored: [`PairMatches::b_deferred`] names
    /// each one's frame of `a`, for [`score_deferred`] once the caller knows which can matter.
    /// (Near-ties are still decided here, among their candidates.)
    pub defer_b: bool,
    /// Bound rows of the whole `a` and `b` ([`super::bound`]): the products whose bound
    /// cannot reach the keep floor are not computed. Nothing returned changes but the band
    /// maxima below the floor (`a_best_band`, `b_best_band`, `-inf` where all is skipped)
    /// and `computed_pairs`; not used with `coverage_any`.
    pub bounds: Option<(BoundView<'w>, BoundView<'w>)>,
}

/// No deferred representative, in [`PairMatches::b_deferred`].
pub const NOT_DEFERRED: u32 = u32::MAX;

/// [`match_pair`], scoring only the representatives `wanted` can use.
pub fn match_pair_wanted(
    a: EpisodeView<'_>,
    b: EpisodeView<'_>,
    mp: &MatchParams,
    wanted: Wanted<'_>,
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
        b_deferred: if wanted.defer_b {
            vec![NOT_DEFERRED; nb]
        } else {
            Vec::new()
        },
        ..PairMatches::default()
    };
    if let Some(f) = wanted.a_above {
        assert_eq!(f.len(), na, "one floor per frame of a");
    }
    if na == 0 || nb == 0 {
        return out;
    }
    let s = scratch;
    band_ranges(b.g, a.g, tau, &mut s.lo, &mut s.hi);
    band_ranges(a.g, b.g, tau, &mut s.col_lo, &mut s.col_hi);
    out.band_pairs = s.lo.iter().zip(&s.hi).map(|(l, h)| (h - l) as u64).sum();
    let kernel = *s.kernel.get_or_insert_with(Kernel::detect);
    let dim = a.dim;
    // The products stream one operand's rows and copy the other's in strips. The strip
    // operand may stay in f16 (each strip is widened as it is copied, into L1); the streamed
    // one must be f32. Stream `b` when only it is held in f32 (the writer's new episode,
    // which meets every candidate, while each earlier one is read once), else `a`, widened
    // if need be. Each similarity comes out with the same bits either way (the fused kernels'
    // lane sums do not depend on which operand is which) and the f64 scores decide anyway.
    let streamed_b = match (a.embeddings, b.embeddings) {
        (EmbRef::F16(_), EmbRef::F32(eb)) => Some(eb),
        _ => None,
    };
    let swap = streamed_b.is_some();
    // The kernel's rows are the streamed side's frames, its strips' columns the other's.
    let (row_lo, row_hi, col_lo, col_hi) = if swap {
        (&s.col_lo, &s.col_hi, &s.lo, &s.hi)
    } else {
        (&s.lo, &s.hi, &s.col_lo, &s.col_hi)
    };
    let masked = match wanted.bounds {
        Some((ba, bb)) if !any && ba.len() == na && bb.len() == nb => {
            let (rows, cols) = if swap { (bb, ba) } else { (ba, bb) };
            // Skipped products must lie below the floor by a margin, so that no near-tie
            // of a representative is among them: a kernel value exceeds the exact one by at
            // most half a margin, the exact one its bound by at most `SLACK`.
            let margin = nomination_margin(dim);
            let below = mp.keep as f32 - 2.5 * margin - SLACK;
            need_mask(rows, cols, row_lo, row_hi, below, &mut s.mask, &mut s.need);
            true
        }
        _ => false,
    };
    let band = Band {
        row_lo,
        row_hi,
        col_lo,
        col_hi,
        need: masked.then_some(&s.need[..]),
    };
    let p = &mut s.products;
    let (wide_a, wide_b): (Option<&[f32]>, Option<&[f32]>) = if let Some(eb) = streamed_b {
        band_products(kernel, eb, a.embeddings, dim, band, any, p);
        (None, Some(eb))
    } else {
        let ea = a.embeddings.f32_in(&mut s.wide_a);
        band_products(kernel, ea, b.embeddings, dim, band, any, p);
        let eb = match b.embeddings {
            EmbRef::F32(v) => Some(v),
            EmbRef::F16(_) => None,
        };
        (Some(ea), eb)
    };
    out.computed_pairs = p.computed;
    let (a_best, b_best) = if swap {
        (&p.cols, &p.rows)
    } else {
        (&p.rows, &p.cols)
    };
    let (sims, nbp) = (&p.sims, p.nbp);
    let sim = |i: usize, j: usize| {
        if swap {
            sims[j * nbp + i]
        } else {
            sims[i * nbp + j]
        }
    };

    let decide = Decide::new(mp, a.dim);
    let floor = (mp.keep as f32) - decide.margin;
    let (row_q, row_c) = (&mut s.row_q, &mut s.row_c);
    // A representative is scored alone when no other candidate comes within the margin of
    // it; otherwise (near-ties, exact ties) every candidate within the margin is re-scored in
    // f64 and SPEC's tie rules decide.
    for j in 0..nb {
        let m1 = b_best.m1[j];
        out.b_best_band[j] = m1;
        if m1 >= floor {
            out.b_in_a[j] = if b_best.m2[j] < m1 - decide.margin {
                let i = b_best.arg[j] as usize;
                if wanted.defer_b {
                    out.b_deferred[j] = i as u32;
                    None
                } else {
                    let q = side_row(wide_b, b.embeddings, dim, j, row_q);
                    let c = side_row(wide_a, a.embeddings, dim, i, row_c);
                    decide.single(q, c, i, m1)
                }
            } else {
                let q = side_row(wide_b, b.embeddings, dim, j, row_q);
                let cut = m1 - decide.margin;
                let nominees = (s.col_lo[j]..s.col_hi[j]).filter(|&i| sim(i, j) >= cut);
                choose(
                    nominees,
                    |i| {
                        let c = side_row(wide_a, a.embeddings, dim, i, row_c);
                        (dot_f64(q, c), a.g[i] - b.g[j])
                    },
                    mp.keep,
                )
            };
        }
    }
    for i in 0..na {
        let m1 = a_best.m1[i];
        out.a_best_band[i] = m1;
        // Exact scores lie within half the margin of f32 ones.
        let unwanted = wanted
            .a_above
            .is_some_and(|f| f64::from(m1) + f64::from(decide.margin) < f[i]);
        if m1 >= floor && !unwanted {
            let q = side_row(wide_a, a.embeddings, dim, i, row_q);
            out.a_in_b[i] = if a_best.m2[i] < m1 - decide.margin {
                let j = a_best.arg[i] as usize;
                let c = side_row(wide_b, b.embeddings, dim, j, row_c);
                decide.single(q, c, j, m1)
            } else {
                let cut = m1 - decide.margin;
                let nominees = (s.lo[i]..s.hi[i]).filter(|&j| sim(i, j) >= cut);
                choose(
                    nominees,
                    |j| {
                        let c = side_row(wide_b, b.embeddings, dim, j, row_c);
                        (dot_f64(q, c), b.g[j] - a.g[i])
                    },
                    mp.keep,
                )
            };
        }
    }
    if any {
        out.a_best_any = (0..na)
            .map(|i| (0..nb).map(|j| sim(i, j)).fold(f32::NEG_INFINITY, f32::max))
            .collect();
        out.b_best_any = (0..nb)
            .map(|j| (0..na).map(|i| sim(i, j)).fold(f32::NEG_INFINITY, f32::max))
            .collect();
    }
    out
}

/// Row `k` of one side of a pair: borrowed where the side is in f32 (`wide`), else widened
/// from `held` into `buf`.
fn side_row<'r>(
    wide: Option<&'r [f32]>,
    held: EmbRef<'r>,
    dim: usize,
    k: usize,
    buf: &'r mut Vec<f32>,
) -> &'r [f32] {
    match wide {
        Some(v) => row(v, dim, k),
        None => held.slice(k * dim..(k + 1) * dim).f32_in(buf),
    }
}

/// [`match_pair`] with `b` cut to its frames `rows`: the window of `b` whose frames nominated
/// `a` (the hnsw engine). `b`'s frames outside it get no representative in `a`, and `a`'s
/// frames are matched against the window only; indices in the result are `b`'s own. The
/// whole range is exactly [`match_pair`].
pub fn match_pair_rows(
    a: EpisodeView<'_>,
    b: EpisodeView<'_>,
    rows: std::ops::Range<usize>,
    mp: &MatchParams,
    scratch: &mut PairScratch,
) -> PairMatches {
    match_pair_rows_wanted(a, b, rows, mp, Wanted::default(), scratch)
}

/// [`match_pair_rows`], scoring only the representatives `wanted` can use
/// ([`match_pair_wanted`]; `wanted.a_above` has one floor per frame of the whole `a`).
pub fn match_pair_rows_wanted(
    a: EpisodeView<'_>,
    b: EpisodeView<'_>,
    rows: std::ops::Range<usize>,
    mp: &MatchParams,
    wanted: Wanted<'_>,
    scratch: &mut PairScratch,
) -> PairMatches {
    let nb = b.len();
    let (lo, hi) = (rows.start.min(nb), rows.end.min(nb));
    if lo == 0 && hi == nb {
        return match_pair_wanted(a, b, mp, wanted, scratch);
    }
    let window = EpisodeView {
        embeddings: b.embeddings.slice(lo * b.dim..hi * b.dim),
        g: &b.g[lo..hi],
        dim: b.dim,
    };
    let wanted = Wanted {
        bounds: wanted.bounds.map(|(ba, bb)| (ba, bb.window(lo, hi))),
        ..wanted
    };
    let mut part = match_pair_wanted(a, window, mp, wanted, scratch);
    for r in part.a_in_b.iter_mut().flatten() {
        r.k += lo as u32;
    }
    fn widen<T: Copy>(v: Vec<T>, nb: usize, lo: usize, fill: T) -> Vec<T> {
        let mut w = vec![fill; nb];
        if let Some(dst) = w.get_mut(lo..lo + v.len()) {
            dst.copy_from_slice(&v);
        }
        w
    }
    let b_deferred = if wanted.defer_b {
        widen(std::mem::take(&mut part.b_deferred), nb, lo, NOT_DEFERRED)
    } else {
        Vec::new()
    };
    PairMatches {
        b_in_a: widen(std::mem::take(&mut part.b_in_a), nb, lo, None),
        b_best_band: widen(
            std::mem::take(&mut part.b_best_band),
            nb,
            lo,
            f32::NEG_INFINITY,
        ),
        b_best_any: if mp.coverage_any {
            widen(
                std::mem::take(&mut part.b_best_any),
                nb,
                lo,
                f32::NEG_INFINITY,
            )
        } else {
            Vec::new()
        },
        b_deferred,
        ..part
    }
}

/// Scores a representative [`match_pair_wanted`] deferred: frame `i` of `a` for frame `j` of
/// `b`, whose f32 band best was `m1` (`b_best_band[j]`). Gives what [`match_pair`] would have
/// given frame `j`. Rows held in f16 are widened into `scratch`.
pub fn score_deferred(
    a: EpisodeView<'_>,
    b: EpisodeView<'_>,
    (i, j): (usize, usize),
    m1: f32,
    mp: &MatchParams,
    scratch: &mut PairScratch,
) -> Option<Rep> {
    let dim = a.dim;
    let decide = Decide::new(mp, dim);
    let q = b
        .embeddings
        .slice(j * dim..(j + 1) * dim)
        .f32_in(&mut scratch.wide_b);
    let c = a
        .embeddings
        .slice(i * dim..(i + 1) * dim)
        .f32_in(&mut scratch.wide_a);
    decide.single(q, c, i, m1)
}

/// How a frame's representative is scored once its candidates are known.
struct Decide {
    keep: f64,
    rho: f64,
    exact_scores: bool,
    margin: f32,
}

impl Decide {
    /// The decisions `mp` calls for, on `dim`-dimensional rows.
    fn new(mp: &MatchParams, dim: usize) -> Self {
        Decide {
            keep: mp.keep,
            rho: mp.rho,
            exact_scores: mp.exact_scores,
            margin: nomination_margin(dim),
        }
    }

    /// Scores the unambiguous representative `k` (no other candidate within the margin).
    /// Its f32 score decides the keep and `ρ` thresholds exactly unless it lies within the
    /// margin of one of them; with a cap the f64 score is always taken, because the cap
    /// compares scores across episodes.
    #[inline(always)]
    fn single(&self, q: &[f32], c: &[f32], k: usize, f32_score: f32) -> Option<Rep> {
        let s = f64::from(f32_score);
        let m = f64::from(self.margin);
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
fn choose(
    nominees: impl Iterator<Item = usize>,
    mut score: impl FnMut(usize) -> (f64, f64),
    rho: f64,
) -> Option<Rep> {
    let mut best: Option<(f64, f64, usize)> = None;
    for k in nominees {
        let (s, dg) = score(k);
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
    fn band_ranges_equal_band_range_per_centre() {
        let g = [0.125, 0.25, 0.25, 0.5, 0.75, 0.875, 1.0];
        let centres = [0.0, 0.125, 0.25, 0.375, 0.375, 0.625, 1.0, 1.5];
        for tau in [0.0, 0.125, 0.25, 0.3, 2.0] {
            let (mut lo, mut hi) = (Vec::new(), Vec::new());
            band_ranges(&g, &centres, tau, &mut lo, &mut hi);
            for (k, &c) in centres.iter().enumerate() {
                assert_eq!(
                    (lo[k], hi[k]),
                    band_range(&g, c, tau),
                    "τ {tau}, centre {c}"
                );
            }
        }
    }

    /// Random unit vectors from a seed (xorshift), with some rows copied onto others so that
    /// exact ties occur.
    fn episode(seed: u64, n: usize, dim: usize, copies: &[(usize, usize)]) -> Vec<f32> {
        let mut next = crate::testutil::uniform_f32(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
        // A shared direction makes similarities high and close, as real frames' are.
        let shared: Vec<f32> = (0..dim).map(|_| next()).collect();
        let mut e: Vec<f32> = (0..n * dim)
            .map(|k| 3.0 * shared[k % dim] + next())
            .collect();
        for row in e.chunks_mut(dim) {
            let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            row.iter_mut().for_each(|v| *v /= norm);
        }
        for &(from, to) in copies {
            if from < n && to < n {
                e.copy_within(from * dim..(from + 1) * dim, to * dim);
            }
        }
        e
    }

    /// SPEC §2 by brute force: the in-band frame of `other` with the highest f64 score, ties
    /// to the smaller `|Δg|`, then the smaller index; kept when it reaches `keep`.
    fn naive_rep(q: &[f32], g: f64, other: &EpisodeView<'_>, tau: f64, keep: f64) -> Option<Rep> {
        let mut best: Option<(f64, f64, usize)> = None;
        for j in 0..other.len() {
            let dg = (other.g[j] - g).abs();
            if !in_band(g, other.g[j], tau) {
                continue;
            }
            let s = dot_f64(q, other.row(j));
            if best.is_none_or(|(bs, bdg, _)| s > bs || (s == bs && dg < bdg)) {
                best = Some((s, dg, j));
            }
        }
        best.filter(|b| b.0 >= keep)
            .map(|(sim, _, k)| Rep { k: k as u32, sim })
    }

    fn check_direction(
        q: &EpisodeView<'_>,
        other: &EpisodeView<'_>,
        reps: &[Option<Rep>],
        best_band: &[f32],
        mp: &MatchParams,
        what: &str,
    ) {
        let margin = f64::from(nomination_margin(q.dim));
        for i in 0..q.len() {
            let want = naive_rep(q.row(i), q.g[i], other, mp.tau, mp.keep);
            let got = reps[i];
            assert_eq!(got.map(|r| r.k), want.map(|r| r.k), "{what}: frame {i}");
            if let (Some(g), Some(w)) = (got, want) {
                if mp.exact_scores {
                    assert_eq!(g.sim, w.sim, "{what}: frame {i} exact score");
                } else {
                    assert!((g.sim - w.sim).abs() <= margin, "{what}: frame {i} score");
                }
            }
            let band_best = (0..other.len())
                .filter(|&j| in_band(q.g[i], other.g[j], mp.tau))
                .map(|j| dot_f64(q.row(i), other.row(j)))
                .fold(f64::NEG_INFINITY, f64::max);
            if band_best == f64::NEG_INFINITY {
                assert_eq!(
                    best_band[i],
                    f32::NEG_INFINITY,
                    "{what}: frame {i} empty band"
                );
            } else {
                let d = (f64::from(best_band[i]) - band_best).abs();
                assert!(d <= margin, "{what}: frame {i} best in band off by {d}");
            }
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(96))]

        /// Both product kernels pick exactly SPEC's representatives, on frames laid out on a
        /// grid of time labels so that some pairs sit exactly at `|Δg| = τ`, with copied frames
        /// (exact ties), odd dimensions (a vector tail) and sizes that leave partial tiles.
        #[test]
        fn kernels_pick_the_naive_representatives(
            seed in 0u64..1 << 40,
            na in 1usize..27,
            nb in 1usize..27,
            dim in proptest::sample::select(vec![1usize, 5, 16, 37, 64]),
            tau_eighths in 0u32..9,
            keep in proptest::sample::select(vec![-1.0f64, 0.5, 0.9]),
            exact_scores: bool,
            coverage_any: bool,
            copies in proptest::collection::vec((0usize..27, 0usize..27), 0..6),
        ) {
            // Labels k/8 (repeats allowed): exact in binary, so band edges are exact too.
            let labels = |n: usize, salt: u64| -> Vec<f64> {
                let mut g: Vec<f64> = (0..n)
                    .map(|k| ((k as u64 * 7 + salt) % 9) as f64 / 8.0)
                    .collect();
                g.sort_by(f64::total_cmp);
                g
            };
            let (ga, gb) = (labels(na, seed % 5), labels(nb, seed % 3));
            let ea = episode(seed, na, dim, &copies);
            let eb = episode(seed ^ 0xABCD, nb, dim, &copies);
            // Some frames of b are copies of frames of a: ties across the pair as well.
            let mut eb = eb;
            for &(from, to) in &copies {
                if from < na && to < nb {
                    eb[to * dim..(to + 1) * dim].copy_from_slice(&ea[from * dim..(from + 1) * dim]);
                }
            }
            let a = EpisodeView { embeddings: (&ea).into(), g: &ga, dim };
            let b = EpisodeView { embeddings: (&eb).into(), g: &gb, dim };
            let mp = MatchParams {
                tau: f64::from(tau_eighths) / 8.0,
                keep,
                rho: keep.max(0.0),
                coverage_any,
                exact_scores,
            };
            let mut reps = Vec::new();
            for kernel in Kernel::available() {
                let mut scratch = PairScratch::with_kernel(kernel);
                let pair = match_pair(a, b, &mp, &mut scratch);
                check_direction(&a, &b, &pair.a_in_b, &pair.a_best_band, &mp, "a in b");
                check_direction(&b, &a, &pair.b_in_a, &pair.b_best_band, &mp, "b in a");
                proptest::prop_assert_eq!(pair.band_pairs, band_pair_count(&ga, &gb, mp.tau));
                proptest::prop_assert!(pair.computed_pairs >= pair.band_pairs);
                if coverage_any {
                    let margin = nomination_margin(dim);
                    for i in 0..na {
                        let best = (0..nb).map(|j| dot_f64(a.row(i), b.row(j))).fold(f64::MIN, f64::max);
                        proptest::prop_assert!((f64::from(pair.a_best_any[i]) - best).abs() <= f64::from(margin));
                    }
                    for j in 0..nb {
                        let best = (0..na).map(|i| dot_f64(a.row(i), b.row(j))).fold(f64::MIN, f64::max);
                        proptest::prop_assert!((f64::from(pair.b_best_any[j]) - best).abs() <= f64::from(margin));
                    }
                }
                reps.push((pair.a_in_b, pair.b_in_a));
                // A reused scratch (bigger buffers, stale entries) gives the same answer.
                let again = match_pair(a, b, &mp, &mut scratch);
                proptest::prop_assert_eq!(&again.a_in_b, &reps.last().unwrap().0);
            }
        }
    }

    /// Views held in f16 match exactly as f32 views of the same (widened) values: the
    /// products see the same numbers, so every representative, score and maximum is equal.
    #[test]
    fn f16_views_match_as_their_widened_f32_values() {
        use crate::vectors::{Embeddings, Precision};
        let (na, nb, dim) = (23, 31, 37);
        let ga = crate::testutil::time_grid(na);
        let gb = crate::testutil::time_grid(nb);
        let half = |v: Vec<f32>| Embeddings::F32(v).into_precision(Precision::F16);
        let (ha, hb) = (
            half(episode(7, na, dim, &[])),
            half(episode(8, nb, dim, &[])),
        );
        let (wa, wb) = (ha.view().to_f32_vec(), hb.view().to_f32_vec());
        let mp = MatchParams {
            tau: 0.3,
            keep: 0.2,
            rho: 0.2,
            coverage_any: true,
            exact_scores: false,
        };
        let view = |e, g| EpisodeView {
            embeddings: e,
            g,
            dim,
        };
        let (wide_a, wide_b) = (view((&wa).into(), &ga[..]), view((&wb).into(), &gb[..]));
        let (held_a, held_b) = (view(ha.view(), &ga[..]), view(hb.view(), &gb[..]));
        for kernel in Kernel::available() {
            let mut s = PairScratch::with_kernel(kernel);
            let wide = match_pair(wide_a, wide_b, &mp, &mut s);
            let held = match_pair(held_a, held_b, &mp, &mut s);
            assert!(
                wide.a_in_b.iter().flatten().count() > 0,
                "some representatives"
            );
            assert_eq!(held.a_in_b, wide.a_in_b, "{kernel:?}");
            assert_eq!(held.b_in_a, wide.b_in_a, "{kernel:?}");
            assert_eq!(held.a_best_band, wide.a_best_band);
            assert_eq!(held.b_best_any, wide.b_best_any);
            let window = match_pair_rows(held_a, held_b, 5..20, &mp, &mut s);
            let wide_window = match_pair_rows(wide_a, wide_b, 5..20, &mp, &mut s);
            assert_eq!(window.a_in_b, wide_window.a_in_b);
            assert_eq!(window.b_in_a, wide_window.b_in_a);
            // `a` in f16 and `b` in f32 (the writer's case): `b` is streamed and `a` copied
            // in strips, which gives the same representatives and scores, and with the fused
            // kernels the same f32 maxima bit for bit.
            let mixed = match_pair(held_a, wide_b, &mp, &mut s);
            assert_eq!(mixed.a_in_b, wide.a_in_b, "{kernel:?}");
            assert_eq!(mixed.b_in_a, wide.b_in_a, "{kernel:?}");
            let margin = nomination_margin(dim);
            for (got, want) in [
                (&mixed.a_best_band, &wide.a_best_band),
                (&mixed.b_best_band, &wide.b_best_band),
                (&mixed.a_best_any, &wide.a_best_any),
                (&mixed.b_best_any, &wide.b_best_any),
            ] {
                assert_eq!(got.len(), want.len());
                if kernel == Kernel::Gemm {
                    for (g, w) in got.iter().zip(want.iter()) {
                        assert!((g - w).abs() <= margin, "{g} vs {w}");
                    }
                } else {
                    assert_eq!(got, want, "{kernel:?}");
                }
            }
            let mixed_window = match_pair_rows(held_a, wide_b, 5..20, &mp, &mut s);
            assert_eq!(mixed_window.a_in_b, wide_window.a_in_b);
            assert_eq!(mixed_window.b_in_a, wide_window.b_in_a);
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]

        /// A row window of `b`: its frames get SPEC's representative in `a` (what the whole
        /// pair gives them), frames outside get none, and `a`'s frames get SPEC's
        /// representative among the window's frames, indexed in `b`.
        #[test]
        fn a_row_window_matches_as_if_b_were_cut_to_it(
            seed in 0u64..1 << 40,
            na in 1usize..20,
            nb in 1usize..20,
            from in 0usize..22,
            len in 0usize..22,
            exact_scores: bool,
        ) {
            let dim = 16;
            let ga = crate::testutil::time_grid(na);
            let gb = crate::testutil::time_grid(nb);
            let (ea, eb) = (episode(seed, na, dim, &[]), episode(seed ^ 0x5A5A, nb, dim, &[]));
            let a = EpisodeView { embeddings: (&ea).into(), g: &ga, dim };
            let b = EpisodeView { embeddings: (&eb).into(), g: &gb, dim };
            let mp = MatchParams { tau: 0.3, keep: 0.5, rho: 0.5, coverage_any: false, exact_scores };
            let mut scratch = PairScratch::default();
            let whole = match_pair(a, b, &mp, &mut scratch);
            let rows = from..from + len;
            let part = match_pair_rows(a, b, rows.clone(), &mp, &mut scratch);
            proptest::prop_assert_eq!(part.b_in_a.len(), nb);
            proptest::prop_assert_eq!(part.b_best_band.len(), nb);
            for j in 0..nb {
                if rows.contains(&j) {
                    proptest::prop_assert_eq!(part.b_in_a[j].map(|r| r.k), whole.b_in_a[j].map(|r| r.k));
                } else {
                    proptest::prop_assert_eq!(part.b_in_a[j], None);
                    proptest::prop_assert_eq!(part.b_best_band[j], f32::NEG_INFINITY);
                }
            }
            let (lo, hi) = (from.min(nb), (from + len).min(nb));
            let cut_e = &eb[lo * dim..hi * dim];
            let cut = EpisodeView { embeddings: cut_e.into(), g: &gb[lo..hi], dim };
            for (i, &g) in ga.iter().enumerate() {
                let want = naive_rep(a.row(i), g, &cut, mp.tau, mp.keep).map(|r| r.k as usize + lo);
                proptest::prop_assert_eq!(part.a_in_b[i].map(|r| r.k as usize), want, "a frame {}", i);
            }
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]

        /// Scoring only what is wanted changes nothing that is wanted: `a`'s frames get
        /// [`match_pair`]'s representative whenever its score exceeds their floor (and never
        /// another one), and each of `b`'s deferred representatives, once scored, is the one
        /// [`match_pair`] gives. Copied frames make near-ties, which are decided at once.
        #[test]
        fn wanted_representatives_are_what_match_pair_gives(
            seed in 0u64..1 << 40,
            na in 1usize..24,
            nb in 1usize..24,
            from in 0usize..26,
            len in 0usize..26,
            floor_seed in 0u64..1 << 20,
            exact_scores: bool,
            half_a: bool,
        ) {
            use crate::vectors::{Embeddings, Precision};
            let dim = 24;
            let ga = crate::testutil::time_grid(na);
            let gb = crate::testutil::time_grid(nb);
            // `a`'s frames 3 and 4 are equal, and `b`'s 0 and 5 copy `a`'s 0 and 4: `b`'s frame
            // 0 has an unambiguous representative, its frame 5 a tie.
            let ea = episode(seed, na, dim, &[(3, 4)]);
            let mut eb = episode(seed ^ 0x5A5A, nb, dim, &[]);
            for (from, to) in [(0, 0), (4, 5)] {
                if from < na && to < nb {
                    eb[to * dim..(to + 1) * dim].copy_from_slice(&ea[from * dim..(from + 1) * dim]);
                }
            }
            // With `half_a`, `a` is held in f16 (and `b` in f32: the writer's case, where `b` is
            // streamed); `whole` is computed on the widened values.
            let held = Embeddings::F32(ea.clone()).into_precision(Precision::F16);
            let ea = if half_a { held.view().to_f32_vec() } else { ea };
            let a = EpisodeView { embeddings: (&ea).into(), g: &ga, dim };
            let a_held = if half_a { EpisodeView { embeddings: held.view(), ..a } } else { a };
            let b = EpisodeView { embeddings: (&eb).into(), g: &gb, dim };
            let mp = MatchParams { tau: 0.4, keep: 0.3, rho: 0.3, coverage_any: false, exact_scores };
            let rows = from..from + len;
            // Floors spread over the scores seen, some at exactly a representative's score.
            let mut scratch = PairScratch::default();
            let whole = match_pair_rows(a, b, rows.clone(), &mp, &mut scratch);
            let floors: Vec<f64> = (0..na)
                .map(|i| match (floor_seed >> (i % 20)) & 3 {
                    0 => f64::NEG_INFINITY,
                    1 => whole.a_in_b[i].map_or(0.5, |r| r.sim),
                    2 => 0.2 + 0.1 * (i % 7) as f64,
                    _ => 2.0,
                })
                .collect();
            let wanted = Wanted { a_above: Some(&floors), defer_b: true, bounds: None };
            let part = match_pair_rows_wanted(a_held, b, rows.clone(), &mp, wanted, &mut scratch);
            proptest::prop_assert_eq!(&part.a_best_band, &whole.a_best_band);
            proptest::prop_assert_eq!(&part.b_best_band, &whole.b_best_band);
            for ((&w, &got), &floor) in whole.a_in_b.iter().zip(&part.a_in_b).zip(&floors) {
                match (w, got) {
                    (Some(w), got) if w.sim > floor => proptest::prop_assert_eq!(got, Some(w)),
                    (w, Some(got)) => proptest::prop_assert_eq!(Some(got), w),
                    _ => {}
                }
            }
            let mut deferred = 0;
            for j in 0..nb {
                let got = match part.b_deferred[j] {
                    NOT_DEFERRED => part.b_in_a[j],
                    i => {
                        deferred += 1;
                        proptest::prop_assert_eq!(part.b_in_a[j], None);
                        let m1 = part.b_best_band[j];
                        score_deferred(a_held, b, (i as usize, j), m1, &mp, &mut scratch)
                    }
                };
                proptest::prop_assert_eq!(got, whole.b_in_a[j], "b frame {}", j);
            }
            if rows.contains(&0) && na >= 3 && nb >= 3 {
                proptest::prop_assert!(deferred > 0, "b's frame 0 is deferred");
            }
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(48))]

        /// Skipping the products whose bound is below the keep floor changes no
        /// representative (deferred or scored), and no band maximum that reaches the floor;
        /// every kernel skips the same products, so with bounds they agree with each other
        /// as they do without. Both orientations (`a` held in f16 streams `b`), row windows,
        /// floors on `a` and copied frames (near-ties) included.
        #[test]
        fn bounds_skip_only_what_cannot_be_kept(
            seed in 0u64..1 << 40,
            na in 1usize..40,
            nb in 1usize..40,
            from in 0usize..10,
            len in 0usize..42,
            keep in proptest::sample::select(vec![0.5f64, 0.85, 0.9, 0.95]),
            d in proptest::sample::select(vec![2usize, 6, 12]),
            half_a: bool,
            floor_seed in 0u64..1 << 20,
        ) {
            use crate::correct::bound::BoundBasis;
            use crate::vectors::{Embeddings, Precision};
            let dim = 24;
            let ga = crate::testutil::time_grid(na);
            let gb = crate::testutil::time_grid(nb);
            let ea = episode(seed, na, dim, &[(3, 4)]);
            let mut eb = episode(seed ^ 0x5A5A, nb, dim, &[]);
            for (from, to) in [(0, 0), (4, 5), (7, 2)] {
                if from < na && to < nb {
                    eb[to * dim..(to + 1) * dim].copy_from_slice(&ea[from * dim..(from + 1) * dim]);
                }
            }
            let held = Embeddings::F32(ea.clone()).into_precision(Precision::F16);
            let ea = if half_a { held.view().to_f32_vec() } else { ea };
            let a = EpisodeView { embeddings: (&ea).into(), g: &ga, dim };
            let a_held = if half_a { EpisodeView { embeddings: held.view(), ..a } } else { a };
            let b = EpisodeView { embeddings: (&eb).into(), g: &gb, dim };
            let Some(basis) = BoundBasis::fit(&[a, b], d, 1000) else {
                return Ok(());
            };
            let (ra, rb) = (basis.rows(a_held.embeddings, dim), basis.rows(b.embeddings, dim));
            let mp = MatchParams { tau: 0.3, keep, rho: keep, coverage_any: false, exact_scores: false };
            let floors: Vec<f64> = (0..na)
                .map(|i| match (floor_seed >> (i % 20)) & 3 {
                    0 => f64::NEG_INFINITY,
                    1 => keep + 0.02,
                    _ => keep,
                })
                .collect();
            let rows = from..from + len;
            let floor = keep as f32 - nomination_margin(dim);
            let mut bounded_all = Vec::new();
            for kernel in Kernel::available() {
                let mut scratch = PairScratch::with_kernel(kernel);
                for defer_b in [false, true] {
                    let plain = Wanted { a_above: Some(&floors), defer_b, bounds: None };
                    let bounded = Wanted { bounds: Some((ra.view(), rb.view())), ..plain };
                    let want = match_pair_rows_wanted(a_held, b, rows.clone(), &mp, plain, &mut scratch);
                    let got = match_pair_rows_wanted(a_held, b, rows.clone(), &mp, bounded, &mut scratch);
                    proptest::prop_assert_eq!(&got.a_in_b, &want.a_in_b, "{:?}", kernel);
                    proptest::prop_assert_eq!(&got.b_in_a, &want.b_in_a, "{:?}", kernel);
                    proptest::prop_assert_eq!(&got.b_deferred, &want.b_deferred, "{:?}", kernel);
                    proptest::prop_assert!(got.computed_pairs <= want.computed_pairs);
                    for (g, w) in got.a_best_band.iter().zip(&want.a_best_band).chain(got.b_best_band.iter().zip(&want.b_best_band)) {
                        if *w >= floor {
                            proptest::prop_assert_eq!(g, w, "a band maximum that reaches the floor");
                        } else {
                            proptest::prop_assert!(g <= w || *g < floor);
                        }
                    }
                    if defer_b {
                        bounded_all.push((kernel, got));
                    }
                }
            }
            // The fused kernels agree bit for bit on what they computed (GEMM sums in another
            // order, within the margin, as without bounds).
            let fused: Vec<&PairMatches> = bounded_all
                .iter()
                .filter(|(k, _)| *k != Kernel::Gemm)
                .map(|(_, p)| p)
                .collect();
            for p in fused.windows(2) {
                proptest::prop_assert_eq!(&p[0].a_best_band, &p[1].a_best_band);
                proptest::prop_assert_eq!(&p[0].b_best_band, &p[1].b_best_band);
            }
        }
    }

    /// On frames like real ones (similar across episodes at the same progress, less so
    /// across the band), the bounds skip most products at a high floor and none at a low one.
    #[test]
    fn bounds_skip_most_products_at_a_high_floor() {
        use crate::correct::bound::BoundBasis;
        let (eps, gs) = crate::testutil::synth_corpus(8, 128, 60);
        let views: Vec<EpisodeView<'_>> = eps
            .iter()
            .zip(&gs)
            .map(|(e, g)| EpisodeView::of(e, g))
            .collect();
        let basis = BoundBasis::fit(&views, 16, 10_000).expect("a basis");
        let rows: Vec<_> = views
            .iter()
            .map(|v| basis.rows(v.embeddings, v.dim))
            .collect();
        for (keep, most) in [(0.9, true), (-1.0, false)] {
            let mp = MatchParams {
                tau: 0.2,
                keep,
                rho: keep,
                coverage_any: false,
                exact_scores: false,
            };
            let (mut plain, mut bounded) = (0u64, 0u64);
            let mut s = PairScratch::default();
            for a in 0..views.len() {
                for b in a + 1..views.len() {
                    let w = Wanted {
                        a_above: None,
                        defer_b: false,
                        bounds: None,
                    };
                    let bw = Wanted {
                        bounds: Some((rows[a].view(), rows[b].view())),
                        ..w
                    };
                    let want = match_pair_wanted(views[a], views[b], &mp, w, &mut s);
                    let got = match_pair_wanted(views[a], views[b], &mp, bw, &mut s);
                    assert_eq!(got.a_in_b, want.a_in_b);
                    assert_eq!(got.b_in_a, want.b_in_a);
                    plain += want.computed_pairs;
                    bounded += got.computed_pairs;
                }
            }
            let share = bounded as f64 / plain as f64;
            if most {
                assert!(
                    share < 0.5,
                    "keep {keep}: {share:.3} of the products computed"
                );
            } else {
                assert_eq!(bounded, plain, "keep {keep}: nothing can be skipped");
            }
        }
    }

    /// The AVX-512 and AVX2 builds of the loop give the portable loop's bits (odd lengths
    /// included), where the CPU runs them.
    #[test]
    fn dot_f64_gives_the_portable_bits() {
        let mut next = crate::testutil::uniform_f32(0x9E37_79B9_7F4A_7C15);
        for len in [0, 1, 7, 8, 9, 63, 64, 65, 767, 768, 1031] {
            let a: Vec<f32> = (0..len).map(|_| next()).collect();
            let b: Vec<f32> = (0..len).map(|_| next()).collect();
            let want = dot_f64_portable(&a, &b).to_bits();
            assert_eq!(dot_f64(&a, &b).to_bits(), want, "len {len}");
            #[cfg(target_arch = "x86_64")]
            {
                if std::is_x86_feature_detected!("avx512f") {
                    // SAFETY: AVX-512F detected just above.
                    let got = unsafe { dot_f64_avx512(&a, &b) };
                    assert_eq!(got.to_bits(), want, "avx512, len {len}");
                }
                if std::is_x86_feature_detected!("avx2") {
                    // SAFETY: AVX2 detected just above.
                    let got = unsafe { dot_f64_avx2(&a, &b) };
                    assert_eq!(got.to_bits(), want, "avx2, len {len}");
                }
            }
        }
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
