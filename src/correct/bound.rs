//! Upper bounds on a pair's similarities from a low-dimensional view of its frames, so that
//! the pair kernel skips the products that cannot reach the keep floor — exactly: whatever
//! is skipped could not have become a representative or decided one.
//!
//! Why: in the hnsw writer at 10^3 episodes only ~17% of a nominated pair's in-band products
//! reach the keep floor (synthetic corpus, 768-d: the pairs are nominated because *some*
//! of their frames are near, and a band of ±τ spans other progress as well), yet the kernel
//! computes all of them; it is most of a write's time at 10^4 episodes.
//!
//! The bound. With `μ` the task's mean and `B` (`d × D`, orthonormal rows) its leading
//! principal directions, write `u = x − μ`, `y = Bu` and `r = |u − Bᵀy|` (what the view
//! misses). For two frames
//!
//! `x·x' = u·u' + (μ·x − |μ|²/2) + (μ·x' − |μ|²/2) = y·y' + (u − Bᵀy)·(u' − Bᵀy') + c + c'
//!       ≤ y·y' + r r' + c + c'` (Cauchy–Schwarz on the residuals).
//!
//! `y` is held in f16 (`ŷ = y + δ`, `|δ| ≤ 2⁻¹¹|y| ≤ 2⁻¹¹|u|`), so `y·y' ≤ ŷ·ŷ' + 2⁻⁹|u||u'|`, and
//! `r r' + 2⁻⁹|u||u'| ≤ r̃ r̃'` with `r̃ = √(r² + 2⁻⁹|u|²)` (Cauchy–Schwarz on the pairs
//! `(r, 2^-4.5 |u|)`). Hence `x·x' ≤ ŷ·ŷ' + r̃ r̃' + c + c'`, which is one dot product of the
//! augmented rows `[ŷ, r̃, c, 1]` and `[ŷ', r̃', 1, c']`: a `(d + 3)`-long GEMM instead of a
//! `D`-long one. The f32 rounding of the projection and of these sums is far below
//! [`SLACK`], which is taken off the threshold on top of the kernel's own error bound.
//!
//! Any basis gives a valid bound; a good one (the task's principal directions) only makes it
//! tight. So the basis need not be the same across restarts, and the labels do not depend on
//! it: the tests hold the writer's labels with and without bounds to the same bits.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use half::f16;

use super::exact::EpisodeView;
use super::kernel::NR;
use super::projection::{fit_on_sample, Projection};
use crate::vectors::EmbRef;

/// Taken off the threshold for the f32 rounding of the bound's own arithmetic (projection,
/// norms, the augmented products): each is below 1e-5 for unit rows in 768 dimensions.
pub const SLACK: f32 = 1e-3;

/// `2⁻⁹`: what the f16 rounding of `y` can add to `y·y'`, per unit of `|u||u'|`.
const F16_TERM: f64 = 1.0 / 512.0;

/// A task's bound basis: its mean and leading principal directions.
#[derive(Debug, Clone)]
pub struct BoundBasis {
    proj: Projection,
    /// `|μ|² / 2`.
    half_mu_sq: f64,
}

impl BoundBasis {
    /// Fits `d` directions on an even sample of at most `fit_frames` frames of `views`. None
    /// when there is nothing to gain: `d` is 0 or not below the dimension, or too few frames.
    pub fn fit(views: &[EpisodeView<'_>], d: usize, fit_frames: usize) -> Option<BoundBasis> {
        let dim = views.first()?.dim;
        if d == 0 || d >= dim {
            return None;
        }
        let proj = fit_on_sample(views, fit_frames, d);
        if proj.is_identity() {
            return None;
        }
        let half_mu_sq = proj
            .mean
            .iter()
            .map(|&m| f64::from(m) * f64::from(m))
            .sum::<f64>()
            / 2.0;
        Some(BoundBasis { proj, half_mu_sq })
    }

    /// Directions kept.
    pub fn dim(&self) -> usize {
        self.proj.out_dim
    }

    /// The bound rows of an episode's frames (`n × D`, row-major).
    pub fn rows(&self, embeddings: EmbRef<'_>, dim: usize) -> BoundRows {
        let x = embeddings.f32();
        let d = self.proj.out_dim;
        let n = x.len().checked_div(dim).unwrap_or(0);
        let mut y = Vec::new();
        self.proj.project(&x, &mut y);
        let mut out = BoundRows {
            y: Vec::with_capacity(n * d),
            r: Vec::with_capacity(n),
            c: Vec::with_capacity(n),
            d,
        };
        for (k, row) in x.chunks_exact(dim.max(1)).enumerate() {
            let (mut uu, mut mx) = (0.0f64, 0.0f64);
            for (&v, &m) in row.iter().zip(&self.proj.mean) {
                let (v, m) = (f64::from(v), f64::from(m));
                uu += (v - m) * (v - m);
                mx += v * m;
            }
            let yk = &y[k * d..(k + 1) * d];
            let yy: f64 = yk.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
            let r2 = (uu - yy).max(0.0);
            out.r.push((r2 + F16_TERM * uu).sqrt() as f32);
            out.c.push((mx - self.half_mu_sq) as f32);
            out.y.extend(yk.iter().map(|&v| f16::from_f32(v)));
        }
        out
    }
}

/// An episode's frames as the bound sees them (see the module docs).
#[derive(Debug, Clone, Default)]
pub struct BoundRows {
    /// `ŷ`, `n × d` row-major.
    y: Vec<f16>,
    /// `r̃` per frame.
    r: Vec<f32>,
    /// `c = μ·x − |μ|²/2` per frame.
    c: Vec<f32>,
    d: usize,
}

impl BoundRows {
    pub fn view(&self) -> BoundView<'_> {
        BoundView {
            y: &self.y,
            r: &self.r,
            c: &self.c,
            d: self.d,
        }
    }

    /// Heap bytes held.
    pub fn bytes(&self) -> usize {
        self.y.len() * 2 + (self.r.len() + self.c.len()) * 4
    }
}

/// Borrowed [`BoundRows`], possibly a window of them.
#[derive(Debug, Clone, Copy)]
pub struct BoundView<'a> {
    y: &'a [f16],
    r: &'a [f32],
    c: &'a [f32],
    d: usize,
}

impl<'a> BoundView<'a> {
    /// Frames.
    pub fn len(&self) -> usize {
        self.r.len()
    }

    pub fn is_empty(&self) -> bool {
        self.r.is_empty()
    }

    /// Frames `lo..hi` (clamped to those held).
    pub fn window(self, lo: usize, hi: usize) -> BoundView<'a> {
        let hi = hi.min(self.len());
        let lo = lo.min(hi);
        BoundView {
            y: &self.y[lo * self.d..hi * self.d],
            r: &self.r[lo..hi],
            c: &self.c[lo..hi],
            d: self.d,
        }
    }

    /// The bound on the similarity of frame `i` here and frame `j` of `other`, one term at
    /// a time (what the tests check the masks against).
    pub fn bound(&self, i: usize, other: &BoundView<'_>, j: usize) -> f32 {
        let d = self.d;
        let yy: f32 = self.y[i * d..(i + 1) * d]
            .iter()
            .zip(&other.y[j * d..(j + 1) * d])
            .map(|(a, b)| a.to_f32() * b.to_f32())
            .sum();
        yy + self.r[i] * other.r[j] + self.c[i] + other.c[j]
    }

    /// The augmented rows `[ŷ, r̃, c, 1]` (`lead`) or `[ŷ, r̃, 1, c]`, `len × (d + 3)`.
    fn augmented(&self, lead: bool, out: &mut Vec<f32>) {
        let (d, w) = (self.d, self.d + 3);
        out.clear();
        out.resize(self.len() * w, 0.0);
        for (k, row) in out.chunks_exact_mut(w).enumerate() {
            crate::vectors::widen(&self.y[k * d..(k + 1) * d], &mut row[..d]);
            row[d] = self.r[k];
            let (c, one) = if lead { (d + 1, d + 2) } else { (d + 2, d + 1) };
            row[c] = self.c[k];
            row[one] = 1.0;
        }
    }
}

/// Reusable buffers of [`need_mask`].
#[derive(Debug, Default)]
pub struct MaskScratch {
    rows: Vec<f32>,
    cols: Vec<f32>,
    tile: Vec<f32>,
}

/// Rows of the kernel's orientation per GEMM tile of the mask.
const ROW_TILE: usize = 48;

/// Which rows of each strip of [`NR`] columns the kernel must compute: `need[s·na + i]` is
/// true when some column `j` of strip `s` within row `i`'s band (`row_lo[i] ≤ j < row_hi[i]`)
/// has a bound of at least `below`. Rows are the kernel's (`rows`, `na` of them), columns its
/// strips' (`cols`). Everything not needed has a similarity below `below` (up to [`SLACK`],
/// which the caller takes off).
pub fn need_mask(
    rows: BoundView<'_>,
    cols: BoundView<'_>,
    row_lo: &[usize],
    row_hi: &[usize],
    below: f32,
    scratch: &mut MaskScratch,
    need: &mut Vec<bool>,
) {
    let (na, nc) = (rows.len(), cols.len());
    assert!(row_lo.len() == na && row_hi.len() == na && rows.d == cols.d);
    let strips = nc.div_ceil(NR);
    need.clear();
    need.resize(strips * na, false);
    if na == 0 || nc == 0 {
        return;
    }
    let w = rows.d + 3;
    rows.augmented(true, &mut scratch.rows);
    cols.augmented(false, &mut scratch.cols);
    let ra = MatRef::from_row_major_slice(&scratch.rows, na, w);
    let ca = MatRef::from_row_major_slice(&scratch.cols, nc, w);
    let mut i0 = 0;
    while i0 < na {
        let i1 = (i0 + ROW_TILE).min(na);
        let (c0, c1) = (row_lo[i0], row_hi[i1 - 1].max(row_lo[i0]));
        if c1 > c0 {
            let (h, wd) = (i1 - i0, c1 - c0);
            scratch.tile.resize(h * wd, 0.0);
            let dst = MatMut::from_row_major_slice_mut(&mut scratch.tile[..h * wd], h, wd);
            matmul(
                dst,
                Accum::Replace,
                ra.subrows(i0, h),
                ca.subrows(c0, wd).transpose(),
                1.0f32,
                Par::Seq,
            );
            for i in i0..i1 {
                let (lo, hi) = (row_lo[i].max(c0), row_hi[i].min(c1));
                let ub = &scratch.tile[(i - i0) * wd..(i - i0 + 1) * wd];
                let mut j = lo;
                while j < hi {
                    let end = ((j / NR + 1) * NR).min(hi);
                    if ub[j - c0..end - c0].iter().any(|&v| v >= below) {
                        need[(j / NR) * na + i] = true;
                    }
                    j = end;
                }
            }
        }
        i0 = i1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn corpus(episodes: usize, dim: usize) -> (Vec<crate::model::Episode>, Vec<Vec<f64>>) {
        crate::testutil::synth_corpus(episodes, dim, 30)
    }

    fn dot(a: &[f32], b: &[f32]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(&x, &y)| f64::from(x) * f64::from(y))
            .sum()
    }

    #[test]
    fn the_bound_is_never_below_a_similarity() {
        // Full-rank appearance and noise (the synthetic default) leave a large residual; a
        // few directions leave more. Both precisions of the held vectors.
        let (eps, g) = corpus(6, 96);
        for f16_rows in [false, true] {
            let held: Vec<crate::vectors::Embeddings> = eps
                .iter()
                .map(|e| {
                    let p = if f16_rows {
                        crate::vectors::Precision::F16
                    } else {
                        crate::vectors::Precision::F32
                    };
                    e.embeddings.clone().into_precision(p)
                })
                .collect();
            let views: Vec<EpisodeView<'_>> = held
                .iter()
                .zip(&g)
                .map(|(h, g)| EpisodeView {
                    embeddings: h.view(),
                    g,
                    dim: 96,
                })
                .collect();
            for d in [4, 16, 48] {
                let basis = BoundBasis::fit(&views[..3], d, 10_000).expect("a basis");
                let rows: Vec<BoundRows> = views
                    .iter()
                    .map(|v| basis.rows(v.embeddings, v.dim))
                    .collect();
                let (mut worst, mut mean_gap, mut count) = (f64::INFINITY, 0.0, 0usize);
                for (a, va) in views.iter().enumerate() {
                    for (b, vb) in views.iter().enumerate().skip(a + 1) {
                        let (xa, xb) = (va.embeddings.f32(), vb.embeddings.f32());
                        for i in 0..va.len() {
                            for j in 0..vb.len() {
                                let s = dot(&xa[i * 96..(i + 1) * 96], &xb[j * 96..(j + 1) * 96]);
                                let ub = f64::from(rows[a].view().bound(i, &rows[b].view(), j));
                                worst = worst.min(ub - s);
                                mean_gap += ub - s;
                                count += 1;
                            }
                        }
                    }
                }
                assert!(
                    worst >= -1e-5,
                    "d {d}, f16 {f16_rows}: a bound {worst} below its similarity"
                );
                // Not vacuous: the bound is within reach of the similarities it bounds.
                assert!(
                    mean_gap / (count as f64) < 0.5,
                    "d {d}: mean gap {mean_gap}"
                );
            }
        }
    }

    #[test]
    fn the_mask_marks_exactly_the_strip_rows_some_bound_reaches() {
        let (eps, g) = corpus(2, 64);
        let views: Vec<EpisodeView<'_>> = eps
            .iter()
            .zip(&g)
            .map(|(e, g)| EpisodeView::of(e, g))
            .collect();
        let basis = BoundBasis::fit(&views, 8, 10_000).expect("a basis");
        let (ra, rb) = (
            basis.rows(views[0].embeddings, 64),
            basis.rows(views[1].embeddings, 64),
        );
        let (rows, cols) = (ra.view(), rb.view());
        let (mut lo, mut hi) = (Vec::new(), Vec::new());
        super::super::exact::band_ranges(views[1].g, views[0].g, 0.2, &mut lo, &mut hi);
        let mut scratch = MaskScratch::default();
        let mut need = Vec::new();
        let mut marked = 0;
        for below in [-1.0f32, 0.5, 0.8, 0.9, 2.0] {
            need_mask(rows, cols, &lo, &hi, below, &mut scratch, &mut need);
            let na = rows.len();
            for (i, (&l, &h)) in lo.iter().zip(&hi).enumerate() {
                for s in 0..cols.len().div_ceil(NR) {
                    let want = (l.max(s * NR)..h.min((s + 1) * NR))
                        .any(|j| rows.bound(i, &cols, j) >= below);
                    // The GEMM and the term-by-term sums round differently: only values
                    // within a hair of the threshold may disagree.
                    let near = (l.max(s * NR)..h.min((s + 1) * NR))
                        .any(|j| (rows.bound(i, &cols, j) - below).abs() < 1e-5);
                    if !near {
                        assert_eq!(need[s * na + i], want, "below {below}, row {i}, strip {s}");
                    }
                }
            }
            marked += need.iter().filter(|&&x| x).count();
        }
        assert!(marked > 0);
        need_mask(rows, cols, &lo, &hi, 2.0, &mut scratch, &mut need);
        assert!(need.iter().all(|&x| !x), "no bound reaches 2");
    }
}
