//! The in-band products of an episode pair and, fused with them, each frame's best two f32
//! similarities and the position of the best, in both directions.
//!
//! The pair's similarity matrix `S = F_a F_bᵀ` is needed only on a thin diagonal band. On CPUs
//! with AVX-512 (or, with 8-wide FMAs, AVX2 and FMA) a hand-written kernel walks it in strips of [`NR`] frames of `b` (kept in L1)
//! and, down each strip, tiles of [`MR`] frames of `a` restricted to the rows the strip's band
//! reaches: such small tiles hug the band (about 1.05 products per in-band pair, against 1.20
//! for GEMM row tiles), and because a tile's 24 dot products are finished in registers, the
//! band maxima of its rows and columns are folded in right there instead of in a second pass
//! over the matrix. Both operands are read in their stored row-major layout (dot products
//! run along the embedding dimension), so nothing is packed per pair. Elsewhere a faer GEMM
//! over row tiles fills the matrix and a plain pass reduces it.
//!
//! Every computed similarity is also stored (row-major, `na × nbp`), so that the rare frames
//! whose best two lie within the nomination margin can be re-examined candidate by candidate.
//! Each similarity is computed by the same instruction sequence wherever its tile falls (edge
//! tiles included), so the values do not depend on how the band was cut.
//!
//! One file, though long: the kernels for each instruction set (portable, AVX2 + FMA,
//! AVX-512) and their run-time dispatch are one algorithm written against one tile contract,
//! and the tests hold them equal bit for bit; they change together.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use crate::vectors::EmbRef;

/// Frames of `b` per strip of the AVX-512 kernel.
pub const NR: usize = 8;
/// Frames of `a` per tile of the AVX-512 kernel.
pub const MR: usize = 3;
/// Rows of `a` per GEMM tile of the portable path.
const ROW_TILE: usize = 48;

/// Which implementation computes the products.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// The fused AVX-512 kernel (only where the CPU has AVX-512F).
    Avx512,
    /// The same fused kernel with 8-wide FMAs (CPUs with AVX2 and FMA but no AVX-512).
    Avx2,
    /// faer GEMM tiles, then a reduction pass.
    Gemm,
}

impl Kernel {
    /// The fastest kernel this CPU runs.
    pub fn detect() -> Kernel {
        #[cfg(target_arch = "x86_64")]
        {
            let avx2 =
                std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
            if avx2 && std::is_x86_feature_detected!("avx512f") {
                return Kernel::Avx512;
            }
            if avx2 {
                return Kernel::Avx2;
            }
        }
        Kernel::Gemm
    }

    /// Every kernel this CPU runs, fastest first (the tests hold them to the same answers).
    pub fn available() -> Vec<Kernel> {
        match Kernel::detect() {
            Kernel::Avx512 => vec![Kernel::Avx512, Kernel::Avx2, Kernel::Gemm],
            Kernel::Avx2 => vec![Kernel::Avx2, Kernel::Gemm],
            Kernel::Gemm => vec![Kernel::Gemm],
        }
    }
}

/// Per-frame best two similarities (f32) within the band, and where the best is.
///
/// `m2` is the second largest value (equal to `m1` when the best is tied), `arg` the first
/// position of `m1`; both are meaningful only when `m1 > -inf`.
#[derive(Debug, Clone, Default)]
pub struct BestTwo {
    pub m1: Vec<f32>,
    pub m2: Vec<f32>,
    pub arg: Vec<u32>,
}

impl BestTwo {
    fn reset(&mut self, n: usize) {
        self.m1.clear();
        self.m1.resize(n, f32::NEG_INFINITY);
        self.m2.clear();
        self.m2.resize(n, f32::NEG_INFINITY);
        self.arg.clear();
        self.arg.resize(n, 0);
    }
}

/// Reusable buffers and the outcome of [`band_products`].
#[derive(Debug, Default)]
pub struct Products {
    /// Computed similarities, row-major `na × nbp` (`sims[i * nbp + j]`); only entries of
    /// computed tiles are meaningful (the buffer is reused without clearing).
    pub sims: Vec<f32>,
    /// Row stride of `sims`: `nb` rounded up to a multiple of [`NR`].
    pub nbp: usize,
    /// Frames of `a`: best two over their in-band frames of `b`.
    pub rows: BestTwo,
    /// Frames of `b`: best two over their in-band frames of `a`.
    pub cols: BestTwo,
    /// Similarities the products computed (band plus tile overhang).
    pub computed: u64,
    /// Per-row state of the AVX-512 kernel: best two and position per lane (`na × NR`).
    lane_m1: Vec<f32>,
    lane_m2: Vec<f32>,
    lane_arg: Vec<u32>,
    /// Column bands as i32, padded to `nbp` with empty bands.
    col_lo: Vec<i32>,
    col_hi: Vec<i32>,
    /// The AVX-512 kernel's current strip of `b`, one aligned row of lines per frame.
    strip: Vec<Line>,
    /// `b` widened to f32 for the GEMM path, when it is held in f16.
    wide_b: Vec<f32>,
}

/// Sixteen floats on a cache line of their own.
#[derive(Debug, Clone, Copy)]
#[repr(C, align(64))]
struct Line([f32; 16]);

/// The band of a pair: `[row_lo[i], row_hi[i])` are the frames of `b` within `τ` of frame `i`
/// of `a`, `[col_lo[j], col_hi[j])` the frames of `a` within `τ` of frame `j` of `b`. Both are
/// non-decreasing (time labels are sorted).
#[derive(Debug, Clone, Copy)]
pub struct Band<'s> {
    pub row_lo: &'s [usize],
    pub row_hi: &'s [usize],
    pub col_lo: &'s [usize],
    pub col_hi: &'s [usize],
    /// Which products to compute, when not all in band: `need[s·na + i]` says whether row `i`
    /// is computed against the columns of strip `s` (`s·NR ≤ j < (s+1)·NR`); the others are
    /// stored as `-inf` and take no part in the maxima ([`super::bound::need_mask`]). Every
    /// kernel computes exactly this set, so all give the same answers.
    pub need: Option<&'s [bool]>,
}

/// Computes the in-band products of `a` (`na × dim`, row-major) and `b` (`nb × dim`) with
/// `kernel`, and each frame's best two in band. With `full` every product is computed (the
/// maxima still cover the band only), for the band-free `best_any`.
///
/// `b` may be held in f16: the fused kernels widen each strip of it as they copy the strip
/// to its aligned lines (once per pair, into L1), the GEMM path widens it whole first.
#[allow(clippy::too_many_arguments)]
pub fn band_products(
    kernel: Kernel,
    a: &[f32],
    b: EmbRef<'_>,
    dim: usize,
    band: Band<'_>,
    full: bool,
    out: &mut Products,
) {
    let (na, nb) = (band.row_lo.len(), band.col_lo.len());
    assert!(a.len() == na * dim && b.len() == nb * dim && dim > 0);
    assert!(band.row_hi.len() == na && band.col_hi.len() == nb);
    // The AVX-512 kernel reads the rows of `a` the column bands name: they must exist.
    assert!(band.col_hi.iter().all(|&h| h <= na));
    if let Some(need) = band.need {
        assert!(
            need.len() == nb.div_ceil(NR) * na && !full,
            "one flag per row and strip"
        );
    }
    out.nbp = nb.div_ceil(NR) * NR;
    if out.sims.len() < na * out.nbp {
        out.sims.resize(na * out.nbp, 0.0);
    }
    out.rows.reset(na);
    out.cols.reset(nb);
    out.computed = 0;
    match kernel {
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 if Kernel::detect() == Kernel::Avx512 => {
            prepare_lanes(out, band, na);
            // SAFETY: the CPU has AVX-512F, AVX2 and FMA (checked just above), and the buffer
            // lengths the kernel's pointer arithmetic relies on were asserted or sized above.
            unsafe { avx512::run(a, b, dim, na, nb, full, band.need, out) };
            fold_lanes(out, na);
        }
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 if Kernel::detect() != Kernel::Gemm => {
            prepare_lanes(out, band, na);
            // SAFETY: the CPU has AVX2 and FMA (`detect` found at least them), and the buffer
            // lengths the kernel's pointer arithmetic relies on were asserted or sized above.
            unsafe { avx2::run(a, b, dim, na, nb, full, band.need, out) };
            fold_lanes(out, na);
        }
        _ => {
            let mut wide = std::mem::take(&mut out.wide_b);
            gemm_then_reduce(a, b.f32_in(&mut wide), dim, band, full, out);
            out.wide_b = wide;
        }
    }
}

/// Sizes the fused kernels' per-lane row state and pads the column bands to `nbp`.
fn prepare_lanes(out: &mut Products, band: Band<'_>, na: usize) {
    out.lane_m1.clear();
    out.lane_m1.resize(na * NR, f32::NEG_INFINITY);
    out.lane_m2.clear();
    out.lane_m2.resize(na * NR, f32::NEG_INFINITY);
    out.lane_arg.clear();
    out.lane_arg.resize(na * NR, 0);
    out.col_lo.clear();
    out.col_hi.clear();
    out.col_lo.extend(band.col_lo.iter().map(|&x| x as i32));
    out.col_hi.extend(band.col_hi.iter().map(|&x| x as i32));
    out.col_lo.resize(out.nbp, 0);
    out.col_hi.resize(out.nbp, 0);
}

/// Folds the kernel's per-lane row state (lane `l` saw the columns `≡ l mod NR`) into each
/// row's best two and position.
fn fold_lanes(out: &mut Products, na: usize) {
    for i in 0..na {
        let (mut b1, mut b2, mut ba) = (f32::NEG_INFINITY, f32::NEG_INFINITY, 0u32);
        for l in 0..NR {
            let k = i * NR + l;
            let (x1, x2, xa) = (out.lane_m1[k], out.lane_m2[k], out.lane_arg[k]);
            if x1 > b1 || (x1 == b1 && x1 > f32::NEG_INFINITY && xa < ba) {
                b2 = b2.max(b1).max(x2);
                b1 = x1;
                ba = xa;
            } else {
                b2 = b2.max(x1);
            }
        }
        out.rows.m1[i] = b1;
        out.rows.m2[i] = b2;
        out.rows.arg[i] = ba;
    }
}

/// The portable path: faer GEMM row tiles over the band (or everything), then one pass per
/// direction for the best two.
fn gemm_then_reduce(
    a: &[f32],
    b: &[f32],
    dim: usize,
    band: Band<'_>,
    full: bool,
    out: &mut Products,
) {
    let (na, nb, nbp) = (band.row_lo.len(), band.col_lo.len(), out.nbp);
    if na == 0 || nb == 0 {
        return;
    }
    let at = MatRef::from_column_major_slice(a, dim, na);
    let mut i0 = 0;
    while i0 < na {
        let i1 = (i0 + ROW_TILE).min(na);
        let (c0, c1) = if full {
            (0, nb)
        } else {
            (band.row_lo[i0], band.row_hi[i1 - 1])
        };
        if c1 > c0 {
            // Sᵀ for the tile: `b`'s run times `a`'s tile, written column-major with stride
            // `nbp`, which is `S` row-major.
            let lhs = MatRef::from_row_major_slice(&b[c0 * dim..c1 * dim], c1 - c0, dim);
            let rhs = at.subcols(i0, i1 - i0);
            let dst = MatMut::from_column_major_slice_with_stride_mut(
                &mut out.sims[i0 * nbp + c0..],
                c1 - c0,
                i1 - i0,
                nbp,
            );
            matmul(dst, Accum::Replace, lhs, rhs, 1.0f32, Par::Seq);
            out.computed += ((c1 - c0) * (i1 - i0)) as u64;
        }
        i0 = i1;
    }
    if let Some(need) = band.need {
        for i in 0..na {
            let (lo, hi) = (band.row_lo[i], band.row_hi[i]);
            let mut j = lo;
            while j < hi {
                let end = ((j / NR + 1) * NR).min(hi);
                if !need[(j / NR) * na + i] {
                    out.sims[i * nbp + j..i * nbp + end].fill(f32::NEG_INFINITY);
                }
                j = end;
            }
        }
    }
    // One pass down the rows: each row's best two directly, and the columns' running best two
    // updated branch-free along the row (contiguous, so it vectorises for the CPU found at run
    // time).
    pulp::Arch::new().dispatch(ReduceRows { band, out });
}

/// The reduction pass of [`gemm_then_reduce`], as a `pulp` operation.
struct ReduceRows<'s, 'b> {
    band: Band<'b>,
    out: &'s mut Products,
}

impl pulp::WithSimd for ReduceRows<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        let (band, out) = (self.band, self.out);
        let nbp = out.nbp;
        for i in 0..band.row_lo.len() {
            let (lo, hi) = (band.row_lo[i], band.row_hi[i]);
            let row = &out.sims[i * nbp + lo..i * nbp + hi];
            let (m1, m2, arg) = best_two(row.iter().copied().enumerate());
            out.rows.m1[i] = m1;
            out.rows.m2[i] = m2;
            out.rows.arg[i] = (lo + arg as usize) as u32;
            let (c1, c2, ca) = (
                &mut out.cols.m1[lo..hi],
                &mut out.cols.m2[lo..hi],
                &mut out.cols.arg[lo..hi],
            );
            for t in 0..row.len() {
                let v = row[t];
                let gt = v > c1[t];
                c2[t] = c2[t].max(c1[t].min(v));
                ca[t] = if gt { i as u32 } else { ca[t] };
                c1[t] = c1[t].max(v);
            }
        }
    }
}

/// The best two values of `(position, value)` pairs and the first position of the best.
fn best_two(values: impl Iterator<Item = (usize, f32)>) -> (f32, f32, u32) {
    let (mut m1, mut m2, mut arg) = (f32::NEG_INFINITY, f32::NEG_INFINITY, 0u32);
    for (k, v) in values {
        if v > m1 {
            m2 = m1;
            m1 = v;
            arg = k as u32;
        } else {
            m2 = m2.max(v);
        }
    }
    (m1, m2, arg)
}

/// The fused kernels' walk over the band: strips of [`NR`] frames of `b` (copied to aligned
/// lines), tiles of up to [`MR`] frames of `a` down each strip, each tile's sums folded into the
/// per-lane row state and the strip's column state. Expanded inside each kernel's own
/// `#[target_feature]` function, with that kernel's tile (`$tile`), so each compiles for its
/// instruction set and the walk is written once.
#[cfg(target_arch = "x86_64")]
macro_rules! walk_band {
    ($a:ident, $b:ident, $dim:ident, $na:ident, $nb:ident, $full:ident, $need:ident, $out:ident, $tile:ident) => {{
        use super::lanes::Running;
        let (a, b, dim, na, nb, full, need, out) = ($a, $b, $dim, $na, $nb, $full, $need, $out);
        let nbp = out.nbp;
        let lines = dim.div_ceil(16);
        let stride_b = lines * 16;
        if out.strip.len() < NR * lines {
            out.strip.resize(NR * lines, Line([0.0; 16]));
        }
        let mut j0 = 0;
        while j0 < nb {
            let w = NR.min(nb - j0);
            let (r0, r1) = if full {
                (0, na)
            } else {
                (out.col_lo[j0] as usize, out.col_hi[j0 + w - 1] as usize)
            };
            // The rows of this strip to compute (all, without a mask). A strip none of whose
            // rows is needed is neither copied nor walked.
            let strip_need: Option<&[bool]> = need.map(|n| &n[(j0 / NR) * na..(j0 / NR + 1) * na]);
            let skipped = _mm256_set1_ps(f32::NEG_INFINITY);
            if strip_need.is_some_and(|n| !n[r0..r1].contains(&true)) {
                for row in r0..r1 {
                    _mm256_storeu_ps(out.sims.as_mut_ptr().add(row * nbp + j0), skipped);
                }
                // The strip's column maxima stay as reset: `-inf`.
                j0 += w;
                continue;
            }
            // The strip's frames of `b`, copied to cache-line-aligned rows: they are read by
            // every tile down the strip, and unaligned they would cost two lines a load.
            for c in 0..w {
                // `Line` is `repr(C)` over `[f32; 16]`, so `lines` of them are `16·lines` floats.
                let dst = std::slice::from_raw_parts_mut(
                    out.strip.as_mut_ptr().add(c * lines).cast::<f32>(),
                    stride_b,
                );
                let frame = (j0 + c) * dim..(j0 + c + 1) * dim;
                match b {
                    EmbRef::F32(v) => dst[..dim].copy_from_slice(&v[frame]),
                    EmbRef::F16(h) => crate::vectors::widen(&h[frame], &mut dst[..dim]),
                }
            }
            // The next strip's frames, fetched into L2 a line per step, eight steps per tile,
            // while this strip computes: `b` is usually not in cache (each pair brings a new
            // one). Offsets in bytes.
            let (b_bytes, value_bytes) = match b {
                EmbRef::F32(v) => (v.as_ptr().cast::<u8>(), 4),
                EmbRef::F16(h) => (h.as_ptr().cast::<u8>(), 2),
            };
            let mut fetch = (j0 + w) * dim * value_bytes;
            let fetch_end = (j0 + w + NR).min(nb) * dim * value_bytes;
            let lo = _mm256_loadu_si256(out.col_lo.as_ptr().add(j0).cast());
            let hi = _mm256_loadu_si256(out.col_hi.as_ptr().add(j0).cast());
            let mut col = Running {
                m1: _mm256_set1_ps(f32::NEG_INFINITY),
                m2: _mm256_set1_ps(f32::NEG_INFINITY),
                arg: _mm256_setzero_si256(),
            };
            let jv = _mm256_add_epi32(
                _mm256_set1_epi32(j0 as i32),
                _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
            );
            let mut i = r0;
            while i < r1 {
                for _ in 0..8 {
                    if fetch < fetch_end {
                        _mm_prefetch::<_MM_HINT_T1>(b_bytes.add(fetch).cast());
                        fetch += 64;
                    }
                }
                // A tile starts at a row that is needed, so skipped rows cost a store each.
                if strip_need.is_some_and(|n| !n[i]) {
                    _mm256_storeu_ps(out.sims.as_mut_ptr().add(i * nbp + j0), skipped);
                    i += 1;
                    continue;
                }
                let h = MR.min(r1 - i);
                let pa = a.as_ptr().add(i * dim);
                let pb = out.strip.as_ptr().cast::<f32>();
                let mut sums = [_mm256_setzero_ps(); MR];
                $tile(h, w, pa, pb, stride_b, dim, &mut sums);
                for (r, &s) in sums.iter().enumerate().take(h) {
                    let row = i + r;
                    if strip_need.is_some_and(|n| !n[row]) {
                        _mm256_storeu_ps(out.sims.as_mut_ptr().add(row * nbp + j0), skipped);
                        continue;
                    }
                    let iv = _mm256_set1_epi32(row as i32);
                    // In band: col_lo[j] ≤ row < col_hi[j].
                    let inside =
                        _mm256_andnot_si256(_mm256_cmpgt_epi32(lo, iv), _mm256_cmpgt_epi32(hi, iv));
                    let v = _mm256_blendv_ps(
                        _mm256_set1_ps(f32::NEG_INFINITY),
                        s,
                        _mm256_castsi256_ps(inside),
                    );
                    _mm256_storeu_ps(out.sims.as_mut_ptr().add(row * nbp + j0), s);
                    let k = row * NR;
                    let mut lane = Running {
                        m1: _mm256_loadu_ps(out.lane_m1.as_ptr().add(k)),
                        m2: _mm256_loadu_ps(out.lane_m2.as_ptr().add(k)),
                        arg: _mm256_loadu_si256(out.lane_arg.as_ptr().add(k).cast()),
                    };
                    lane.push(v, jv);
                    _mm256_storeu_ps(out.lane_m1.as_mut_ptr().add(k), lane.m1);
                    _mm256_storeu_ps(out.lane_m2.as_mut_ptr().add(k), lane.m2);
                    _mm256_storeu_si256(out.lane_arg.as_mut_ptr().add(k).cast(), lane.arg);
                    col.push(v, iv);
                }
                out.computed += (h * w) as u64;
                i += h;
            }
            let (mut m1, mut m2, mut arg) = ([0f32; NR], [0f32; NR], [0u32; NR]);
            _mm256_storeu_ps(m1.as_mut_ptr(), col.m1);
            _mm256_storeu_ps(m2.as_mut_ptr(), col.m2);
            _mm256_storeu_si256(arg.as_mut_ptr().cast(), col.arg);
            out.cols.m1[j0..j0 + w].copy_from_slice(&m1[..w]);
            out.cols.m2[j0..j0 + w].copy_from_slice(&m2[..w]);
            out.cols.arg[j0..j0 + w].copy_from_slice(&arg[..w]);
            j0 += w;
        }
    }};
}

/// The per-lane running state both fused kernels fold their tiles into (AVX2 instructions).
#[cfg(target_arch = "x86_64")]
mod lanes {
    use std::arch::x86_64::*;

    /// A running best two and first position of the best, per lane.
    pub(super) struct Running {
        pub(super) m1: __m256,
        pub(super) m2: __m256,
        pub(super) arg: __m256i,
    }

    impl Running {
        /// Takes values `v` seen at positions `at` (later positions than any before).
        ///
        /// # Safety
        /// The CPU must have AVX2.
        #[target_feature(enable = "avx2,fma")]
        #[inline]
        pub(super) unsafe fn push(&mut self, v: __m256, at: __m256i) {
            let gt = _mm256_cmp_ps::<_CMP_GT_OQ>(v, self.m1);
            self.m2 = _mm256_max_ps(self.m2, _mm256_min_ps(self.m1, v));
            self.arg = _mm256_castps_si256(_mm256_blendv_ps(
                _mm256_castsi256_ps(self.arg),
                _mm256_castsi256_ps(at),
                gt,
            ));
            self.m1 = _mm256_max_ps(self.m1, v);
        }
    }
}

// AVX-512 intrinsics are stable since Rust 1.89: the crate's `rust-version`.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    //! The fused kernel. Every function here is `unsafe` only because it needs AVX-512F,
    //! AVX2 and FMA and reads through raw pointers; callers check both (see each SAFETY note).

    use super::{Line, Products, MR, NR};
    use crate::vectors::EmbRef;
    use std::arch::x86_64::*;

    /// Walks the band in strips of `NR` frames of `b` and tiles of up to `MR` frames of `a`.
    ///
    /// # Safety
    /// The CPU must have AVX-512F, AVX2 and FMA; `a.len() == na·dim`, `b.len() == nb·dim`,
    /// `out.sims.len() ≥ na·out.nbp`, `out.nbp` is `nb` rounded up to `NR`, the lane buffers
    /// hold `na·NR` entries and `out.col_lo/col_hi` hold `nbp` entries whose values are
    /// row bounds within `[0, na]`; `need`, when given, holds `(nbp / NR)·na` flags.
    #[target_feature(enable = "avx512f,avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn run(
        a: &[f32],
        b: EmbRef<'_>,
        dim: usize,
        na: usize,
        nb: usize,
        full: bool,
        need: Option<&[bool]>,
        out: &mut Products,
    ) {
        walk_band!(a, b, dim, na, nb, full, need, out, tile_dispatch);
    }

    /// Picks the tile shape's monomorphised kernel.
    ///
    /// # Safety
    /// As [`tile`], with `h ≤ MR`, `1 ≤ w ≤ NR`.
    #[inline(always)]
    unsafe fn tile_dispatch(
        h: usize,
        w: usize,
        pa: *const f32,
        pb: *const f32,
        stride_b: usize,
        dim: usize,
        sums: &mut [__m256; MR],
    ) {
        macro_rules! shapes {
            ($($r:literal),*) => {
                match (h, w) {
                    $(
                        ($r, 8) => tile::<$r, 8>(pa, pb, stride_b, dim, sums),
                        ($r, 7) => tile::<$r, 7>(pa, pb, stride_b, dim, sums),
                        ($r, 6) => tile::<$r, 6>(pa, pb, stride_b, dim, sums),
                        ($r, 5) => tile::<$r, 5>(pa, pb, stride_b, dim, sums),
                        ($r, 4) => tile::<$r, 4>(pa, pb, stride_b, dim, sums),
                        ($r, 3) => tile::<$r, 3>(pa, pb, stride_b, dim, sums),
                        ($r, 2) => tile::<$r, 2>(pa, pb, stride_b, dim, sums),
                        ($r, 1) => tile::<$r, 1>(pa, pb, stride_b, dim, sums),
                    )*
                    _ => unreachable!("tile shape {h}×{w} outside {MR}×{NR}"),
                }
            };
        }
        shapes!(1, 2, 3)
    }

    /// `R × C` dot products of rows `pa[r·dim..]` and `pb[c·dim..]`, along the embedding
    /// dimension in 16-wide lanes, each lane set summed by the fixed tree of [`hsum`]; row `r`
    /// of the result goes to `sums[r]` (lanes `≥ C` zero).
    ///
    /// # Safety
    /// AVX-512F and FMA present; `R` rows of `dim` floats readable at `pa`, `C` at `pb`.
    #[target_feature(enable = "avx512f,avx2,fma")]
    #[allow(clippy::needless_range_loop)] // `acc[r][c]` reads as the tile it is
    unsafe fn tile<const R: usize, const C: usize>(
        pa: *const f32,
        pb: *const f32,
        stride_b: usize,
        dim: usize,
        sums: &mut [__m256; MR],
    ) {
        let mut acc = [[_mm512_setzero_ps(); C]; R];
        let whole = dim / 16;
        let mut done = 0;
        if R == 3 && C == 8 && whole > 0 {
            let z = main_loop_3x8(pa, pb, stride_b, dim, whole);
            // `acc` is `[[__m512; 8]; 3]` in this branch (`R == 3`, `C == 8`).
            for (r, row) in acc.iter_mut().enumerate() {
                row.copy_from_slice(&z[r][..C]);
            }
            done = whole;
        }
        for kk in done..whole {
            let off = kk * 16;
            let mut av = [_mm512_setzero_ps(); R];
            for (r, x) in av.iter_mut().enumerate() {
                *x = _mm512_loadu_ps(pa.add(r * dim + off));
            }
            for c in 0..C {
                let bv = _mm512_loadu_ps(pb.add(c * stride_b + off));
                for r in 0..R {
                    acc[r][c] = _mm512_fmadd_ps(av[r], bv, acc[r][c]);
                }
            }
        }
        let rest = dim % 16;
        if rest > 0 {
            // Masked-off lanes are neither read nor added (they load as zero).
            let mask: __mmask16 = (1u16 << rest) - 1;
            let off = whole * 16;
            for c in 0..C {
                let bv = _mm512_maskz_loadu_ps(mask, pb.add(c * stride_b + off));
                for r in 0..R {
                    let x = _mm512_maskz_loadu_ps(mask, pa.add(r * dim + off));
                    acc[r][c] = _mm512_fmadd_ps(x, bv, acc[r][c]);
                }
            }
        }
        for r in 0..R {
            let mut regs = [_mm512_setzero_ps(); 8];
            regs[..C].copy_from_slice(&acc[r]);
            sums[r] = hsum(regs);
        }
    }

    /// The 3 × 8 tile's main loop over the whole 16-wide chunks, in assembly so that its 24
    /// accumulators stay in registers (compiled from intrinsics, part of them were spilled).
    /// It performs exactly the fused multiply-adds of [`tile`]'s loop, in the same order
    /// (`acc[r][c] = fma(a_r, b_c, acc[r][c])`, chunk by chunk), so its values are the same.
    ///
    /// # Safety
    /// The CPU must have AVX-512F; `chunks ≥ 1`; 3 rows of `dim ≥ 16·chunks` floats readable
    /// at `pa`, 8 at `pb` (rows `stride_b` floats apart). Returns the accumulators by row.
    #[target_feature(enable = "avx512f")]
    unsafe fn main_loop_3x8(
        pa: *const f32,
        pb: *const f32,
        stride_b: usize,
        dim: usize,
        chunks: usize,
    ) -> [[__m512; 8]; 3] {
        let mut z = [_mm512_setzero_ps(); 24];
        std::arch::asm!(
                "vxorps zmm0, zmm0, zmm0",
                "vxorps zmm1, zmm1, zmm1",
                "vxorps zmm2, zmm2, zmm2",
                "vxorps zmm3, zmm3, zmm3",
                "vxorps zmm4, zmm4, zmm4",
                "vxorps zmm5, zmm5, zmm5",
                "vxorps zmm6, zmm6, zmm6",
                "vxorps zmm7, zmm7, zmm7",
                "vxorps zmm8, zmm8, zmm8",
                "vxorps zmm9, zmm9, zmm9",
                "vxorps zmm10, zmm10, zmm10",
                "vxorps zmm11, zmm11, zmm11",
                "vxorps zmm12, zmm12, zmm12",
                "vxorps zmm13, zmm13, zmm13",
                "vxorps zmm14, zmm14, zmm14",
                "vxorps zmm15, zmm15, zmm15",
                "vxorps zmm16, zmm16, zmm16",
                "vxorps zmm17, zmm17, zmm17",
                "vxorps zmm18, zmm18, zmm18",
                "vxorps zmm19, zmm19, zmm19",
                "vxorps zmm20, zmm20, zmm20",
                "vxorps zmm21, zmm21, zmm21",
                "vxorps zmm22, zmm22, zmm22",
                "vxorps zmm23, zmm23, zmm23",
                "2:",
                // `a`'s rows stream from L2 and are rarely line-aligned; loads that split two
                // lines stall badly unless both lines are already in L1.
                "prefetcht0 [{pa} + 512]",
                "prefetcht0 [{pa} + {da} + 512]",
                "prefetcht0 [{pa} + {da}*2 + 512]",
                "vmovups zmm24, [{pa}]",
                "vmovups zmm25, [{pa} + {da}]",
                "vmovups zmm26, [{pa} + {da}*2]",
                "vmovups zmm27, [{pb}]",
                "vfmadd231ps zmm0, zmm24, zmm27",
                "vfmadd231ps zmm1, zmm25, zmm27",
                "vfmadd231ps zmm2, zmm26, zmm27",
                "vmovups zmm27, [{pb} + {db}]",
                "vfmadd231ps zmm3, zmm24, zmm27",
                "vfmadd231ps zmm4, zmm25, zmm27",
                "vfmadd231ps zmm5, zmm26, zmm27",
                "vmovups zmm27, [{pb} + {db}*2]",
                "vfmadd231ps zmm6, zmm24, zmm27",
                "vfmadd231ps zmm7, zmm25, zmm27",
                "vfmadd231ps zmm8, zmm26, zmm27",
                "vmovups zmm27, [{pb} + {db3}]",
                "vfmadd231ps zmm9, zmm24, zmm27",
                "vfmadd231ps zmm10, zmm25, zmm27",
                "vfmadd231ps zmm11, zmm26, zmm27",
                "vmovups zmm27, [{pb4}]",
                "vfmadd231ps zmm12, zmm24, zmm27",
                "vfmadd231ps zmm13, zmm25, zmm27",
                "vfmadd231ps zmm14, zmm26, zmm27",
                "vmovups zmm27, [{pb4} + {db}]",
                "vfmadd231ps zmm15, zmm24, zmm27",
                "vfmadd231ps zmm16, zmm25, zmm27",
                "vfmadd231ps zmm17, zmm26, zmm27",
                "vmovups zmm27, [{pb4} + {db}*2]",
                "vfmadd231ps zmm18, zmm24, zmm27",
                "vfmadd231ps zmm19, zmm25, zmm27",
                "vfmadd231ps zmm20, zmm26, zmm27",
                "vmovups zmm27, [{pb4} + {db3}]",
                "vfmadd231ps zmm21, zmm24, zmm27",
                "vfmadd231ps zmm22, zmm25, zmm27",
                "vfmadd231ps zmm23, zmm26, zmm27",
                "add {pa}, 64",
                "add {pb}, 64",
                "add {pb4}, 64",
                "dec {n}",
                "jnz 2b",
                pa = inout(reg) pa => _,
                pb = inout(reg) pb => _,
                pb4 = inout(reg) pb.add(4 * stride_b) => _,
                n = inout(reg) chunks => _,
                da = in(reg) dim * 4,
                db = in(reg) stride_b * 4,
                db3 = in(reg) stride_b * 12,
                out("zmm0") z[0],
                out("zmm1") z[1],
                out("zmm2") z[2],
                out("zmm3") z[3],
                out("zmm4") z[4],
                out("zmm5") z[5],
                out("zmm6") z[6],
                out("zmm7") z[7],
                out("zmm8") z[8],
                out("zmm9") z[9],
                out("zmm10") z[10],
                out("zmm11") z[11],
                out("zmm12") z[12],
                out("zmm13") z[13],
                out("zmm14") z[14],
                out("zmm15") z[15],
                out("zmm16") z[16],
                out("zmm17") z[17],
                out("zmm18") z[18],
                out("zmm19") z[19],
                out("zmm20") z[20],
                out("zmm21") z[21],
                out("zmm22") z[22],
                out("zmm23") z[23],
                out("zmm24") _,
                out("zmm25") _,
                out("zmm26") _,
                out("zmm27") _,
                options(nostack, readonly),
        );
        // Register `3c + r` accumulated row `r` against column `c`.
        std::array::from_fn(|r| std::array::from_fn(|c| z[3 * c + r]))
    }

    /// The lane sums of eight registers, as one 8-lane vector. Each sum is taken by the same
    /// tree whatever else shares the call: lanes `l + 8`, then `l + 4`, `l + 2`, `l + 1`.
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f,avx2,fma")]
    #[inline]
    unsafe fn hsum(x: [__m512; 8]) -> __m256 {
        let u0 = fold4(fold8(x[0], x[1]), fold8(x[2], x[3]));
        let u1 = fold4(fold8(x[4], x[5]), fold8(x[6], x[7]));
        // Quarter q of u0 holds column q's four partial sums, of u1 column q + 4.
        let v = _mm512_add_ps(
            _mm512_shuffle_ps::<0x44>(u0, u1),
            _mm512_shuffle_ps::<0xEE>(u0, u1),
        );
        let t = _mm512_add_ps(
            _mm512_shuffle_ps::<0x88>(v, v),
            _mm512_shuffle_ps::<0xDD>(v, v),
        );
        // Lane 4q is column q, lane 4q + 1 column q + 4.
        let idx = _mm512_setr_epi32(0, 4, 8, 12, 1, 5, 9, 13, 0, 0, 0, 0, 0, 0, 0, 0);
        _mm512_castps512_ps256(_mm512_permutexvar_ps(idx, t))
    }

    /// Lanes `l` and `l + 8` of `p` added (lanes 0–7), then the same of `q` (lanes 8–15).
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn fold8(p: __m512, q: __m512) -> __m512 {
        _mm512_add_ps(
            _mm512_shuffle_f32x4::<0x44>(p, q),
            _mm512_shuffle_f32x4::<0xEE>(p, q),
        )
    }

    /// Of two [`fold8`] results, each half's lanes `l` and `l + 4` added: quarter by quarter
    /// the four columns `p` and `q` hold.
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn fold4(p: __m512, q: __m512) -> __m512 {
        _mm512_add_ps(
            _mm512_shuffle_f32x4::<0x88>(p, q),
            _mm512_shuffle_f32x4::<0xDD>(p, q),
        )
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    //! The fused kernel for CPUs with AVX2 and FMA but no AVX-512: the same walk, tiles and
    //! fold as [`super::avx512`], with 8-wide FMAs. Sixteen vector registers cannot hold a
    //! 3 × 8 tile's 24 accumulators, so a tile's columns are taken four at a time (12
    //! accumulators); `a`'s three rows stay in L1 between the two halves. Every function here
    //! is `unsafe` only because it needs AVX2 and FMA and reads through raw pointers.

    use super::{Line, Products, MR, NR};
    use crate::vectors::EmbRef;
    use std::arch::x86_64::*;

    /// As [`super::avx512::run`].
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA; the buffers as [`super::avx512::run`] requires.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn run(
        a: &[f32],
        b: EmbRef<'_>,
        dim: usize,
        na: usize,
        nb: usize,
        full: bool,
        need: Option<&[bool]>,
        out: &mut Products,
    ) {
        walk_band!(a, b, dim, na, nb, full, need, out, tile_dispatch);
    }

    /// Picks the tile shape's monomorphised kernel.
    ///
    /// # Safety
    /// As [`tile`], with `h ≤ MR`, `1 ≤ w ≤ NR`.
    #[inline(always)]
    unsafe fn tile_dispatch(
        h: usize,
        w: usize,
        pa: *const f32,
        pb: *const f32,
        stride_b: usize,
        dim: usize,
        sums: &mut [__m256; MR],
    ) {
        let mut acc = [[_mm256_setzero_ps(); NR]; MR];
        macro_rules! half {
            ($c0:literal) => {
                match (h, w.saturating_sub($c0).min(4)) {
                    (_, 0) => {}
                    (1, 1) => tile::<1, 1>(pa, pb, $c0, stride_b, dim, &mut acc),
                    (1, 2) => tile::<1, 2>(pa, pb, $c0, stride_b, dim, &mut acc),
                    (1, 3) => tile::<1, 3>(pa, pb, $c0, stride_b, dim, &mut acc),
                    (1, _) => tile::<1, 4>(pa, pb, $c0, stride_b, dim, &mut acc),
                    (2, 1) => tile::<2, 1>(pa, pb, $c0, stride_b, dim, &mut acc),
                    (2, 2) => tile::<2, 2>(pa, pb, $c0, stride_b, dim, &mut acc),
                    (2, 3) => tile::<2, 3>(pa, pb, $c0, stride_b, dim, &mut acc),
                    (2, _) => tile::<2, 4>(pa, pb, $c0, stride_b, dim, &mut acc),
                    (_, 1) => tile::<3, 1>(pa, pb, $c0, stride_b, dim, &mut acc),
                    (_, 2) => tile::<3, 2>(pa, pb, $c0, stride_b, dim, &mut acc),
                    (_, 3) => tile::<3, 3>(pa, pb, $c0, stride_b, dim, &mut acc),
                    (_, _) => tile::<3, 4>(pa, pb, $c0, stride_b, dim, &mut acc),
                }
            };
        }
        debug_assert!((1..=MR).contains(&h) && (1..=NR).contains(&w));
        half!(0);
        half!(4);
        for r in 0..h {
            sums[r] = hsum(&acc[r]);
        }
    }

    /// Columns `c0..c0 + C` of an `R`-row tile: dot products of rows `pa[r·dim..]` and
    /// `pb[c·stride_b..]` along the embedding dimension in 8-wide lanes, into `acc[r][c]`
    /// (one register of partial sums each).
    ///
    /// # Safety
    /// AVX2 and FMA present; `R` rows of `dim` floats readable at `pa`, `c0 + C` at `pb`.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    #[allow(clippy::needless_range_loop)] // `acc[r][c]` reads as the tile it is
    unsafe fn tile<const R: usize, const C: usize>(
        pa: *const f32,
        pb: *const f32,
        c0: usize,
        stride_b: usize,
        dim: usize,
        out: &mut [[__m256; NR]; MR],
    ) {
        let mut acc = [[_mm256_setzero_ps(); C]; R];
        let whole = dim / 8;
        let mut done = 0;
        if R == 3 && C == 4 && whole > 0 {
            let z = main_loop_3x4(pa, pb.add(c0 * stride_b), stride_b, dim, whole);
            // `acc` is `[[__m256; 4]; 3]` in this branch (`R == 3`, `C == 4`).
            for (r, row) in acc.iter_mut().enumerate() {
                row.copy_from_slice(&z[r][..C]);
            }
            done = whole;
        }
        for kk in done..whole {
            let off = kk * 8;
            let mut av = [_mm256_setzero_ps(); R];
            for (r, x) in av.iter_mut().enumerate() {
                *x = _mm256_loadu_ps(pa.add(r * dim + off));
            }
            for c in 0..C {
                let bv = _mm256_loadu_ps(pb.add((c0 + c) * stride_b + off));
                for r in 0..R {
                    acc[r][c] = _mm256_fmadd_ps(av[r], bv, acc[r][c]);
                }
            }
        }
        let rest = dim % 8;
        if rest > 0 {
            // Masked-off lanes are neither read nor added (they load as zero).
            let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            let mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(rest as i32), lanes);
            let off = whole * 8;
            for c in 0..C {
                let bv = _mm256_maskload_ps(pb.add((c0 + c) * stride_b + off), mask);
                for r in 0..R {
                    let x = _mm256_maskload_ps(pa.add(r * dim + off), mask);
                    acc[r][c] = _mm256_fmadd_ps(x, bv, acc[r][c]);
                }
            }
        }
        for r in 0..R {
            out[r][c0..c0 + C].copy_from_slice(&acc[r]);
        }
    }

    /// The 3 × 4 half-tile's main loop over the whole 8-wide chunks, in assembly so that its 12
    /// accumulators, `a`'s three rows and `b`'s current row fill the 16 registers without a
    /// spill (compiled from intrinsics, accumulators and pointers went through the stack). It
    /// performs exactly the fused multiply-adds of [`tile`]'s loop, in the same order
    /// (`acc[r][c] = fma(a_r, b_c, acc[r][c])`, chunk by chunk), so its values are the same.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA; `chunks ≥ 1`; 3 rows of `dim ≥ 8·chunks` floats
    /// readable at `pa`, 4 at `pb` (rows `stride_b` floats apart). Returns the accumulators
    /// by row.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn main_loop_3x4(
        pa: *const f32,
        pb: *const f32,
        stride_b: usize,
        dim: usize,
        chunks: usize,
    ) -> [[__m256; 4]; 3] {
        let mut z = [_mm256_setzero_ps(); 12];
        std::arch::asm!(
                "vxorps ymm0, ymm0, ymm0",
                "vxorps ymm1, ymm1, ymm1",
                "vxorps ymm2, ymm2, ymm2",
                "vxorps ymm3, ymm3, ymm3",
                "vxorps ymm4, ymm4, ymm4",
                "vxorps ymm5, ymm5, ymm5",
                "vxorps ymm6, ymm6, ymm6",
                "vxorps ymm7, ymm7, ymm7",
                "vxorps ymm8, ymm8, ymm8",
                "vxorps ymm9, ymm9, ymm9",
                "vxorps ymm10, ymm10, ymm10",
                "vxorps ymm11, ymm11, ymm11",
                "2:",
                // `a`'s rows stream from L2 and are rarely line-aligned.
                "prefetcht0 [{pa} + 256]",
                "prefetcht0 [{pa} + {da} + 256]",
                "prefetcht0 [{pa} + {da}*2 + 256]",
                "vmovups ymm12, [{pa}]",
                "vmovups ymm13, [{pa} + {da}]",
                "vmovups ymm14, [{pa} + {da}*2]",
                "vmovups ymm15, [{pb}]",
                "vfmadd231ps ymm0, ymm12, ymm15",
                "vfmadd231ps ymm1, ymm13, ymm15",
                "vfmadd231ps ymm2, ymm14, ymm15",
                "vmovups ymm15, [{pb} + {db}]",
                "vfmadd231ps ymm3, ymm12, ymm15",
                "vfmadd231ps ymm4, ymm13, ymm15",
                "vfmadd231ps ymm5, ymm14, ymm15",
                "vmovups ymm15, [{pb} + {db}*2]",
                "vfmadd231ps ymm6, ymm12, ymm15",
                "vfmadd231ps ymm7, ymm13, ymm15",
                "vfmadd231ps ymm8, ymm14, ymm15",
                "vmovups ymm15, [{pb} + {db3}]",
                "vfmadd231ps ymm9, ymm12, ymm15",
                "vfmadd231ps ymm10, ymm13, ymm15",
                "vfmadd231ps ymm11, ymm14, ymm15",
                "add {pa}, 32",
                "add {pb}, 32",
                "dec {n}",
                "jnz 2b",
                pa = inout(reg) pa => _,
                pb = inout(reg) pb => _,
                n = inout(reg) chunks => _,
                da = in(reg) dim * 4,
                db = in(reg) stride_b * 4,
                db3 = in(reg) stride_b * 12,
                out("ymm0") z[0],
                out("ymm1") z[1],
                out("ymm2") z[2],
                out("ymm3") z[3],
                out("ymm4") z[4],
                out("ymm5") z[5],
                out("ymm6") z[6],
                out("ymm7") z[7],
                out("ymm8") z[8],
                out("ymm9") z[9],
                out("ymm10") z[10],
                out("ymm11") z[11],
                out("ymm12") _,
                out("ymm13") _,
                out("ymm14") _,
                out("ymm15") _,
                options(nostack, readonly),
        );
        // Register `3c + r` accumulated row `r` against column `c`.
        std::array::from_fn(|r| std::array::from_fn(|c| z[3 * c + r]))
    }

    /// The lane sums of eight registers, as one 8-lane vector (lane `c` the sum of `x[c]`).
    /// Each sum is taken by the same tree whatever else shares the call: lanes `l` and
    /// `l + 1`, then pairs two apart, then the two 128-bit halves.
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn hsum(x: &[__m256; NR]) -> __m256 {
        let p0 = _mm256_hadd_ps(x[0], x[1]);
        let p1 = _mm256_hadd_ps(x[2], x[3]);
        let p2 = _mm256_hadd_ps(x[4], x[5]);
        let p3 = _mm256_hadd_ps(x[6], x[7]);
        // Per 128-bit half h: lanes hold the half-sums of x[0], x[1], x[2], x[3] (q0), and of
        // x[4] .. x[7] (q1).
        let q0 = _mm256_hadd_ps(p0, p1);
        let q1 = _mm256_hadd_ps(p2, p3);
        _mm256_add_ps(
            _mm256_permute2f128_ps::<0x20>(q0, q1),
            _mm256_permute2f128_ps::<0x31>(q0, q1),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn best_two_keeps_the_first_of_a_tie_and_reports_the_tie() {
        let v = [0.5f32, 0.9, 0.1, 0.9, 0.3];
        assert_eq!(best_two(v.iter().copied().enumerate()), (0.9, 0.9, 1));
        let v = [0.5f32, 0.9, 0.1, 0.7];
        assert_eq!(best_two(v.iter().copied().enumerate()), (0.9, 0.7, 1));
        assert_eq!(
            best_two(std::iter::empty()),
            (f32::NEG_INFINITY, f32::NEG_INFINITY, 0)
        );
    }
}
