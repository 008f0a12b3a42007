//! Where the graphs' vectors live.
//!
//! hnsw_rs keeps its own copy of every point's vector. At 10^4 episodes that copy (every 2nd
//! frame, in f32) was as large as the whole corpus in f16, on top of the writer's vectors. So
//! a graph point here holds only its frame's key (slot and frame index, 8 bytes), and the
//! distance looks the vector up in the task's [`VectorTable`]: the writer's own
//! `Arc<Episode>` when the graphs run on the vectors as they are, a copy only when they run
//! on a projection or on vectors the index does not own (the batch engine's views).
//!
//! A query is not a stored frame: its vector is lent to the distance through a thread-local
//! for the length of one hnsw_rs search ([`with_query`]), which runs on the calling thread.
//! The distance is hnsw_rs's own `DistL2` on the looked-up rows, so the graphs are the ones a
//! copy of the vectors would have built.

use std::cell::RefCell;
use std::sync::Arc;

use arc_swap::ArcSwap;
use hnsw_rs::anndists::dist::{DistL2, Distance};

use crate::correct::matches::Slot;
use crate::model::Episode;
use crate::vectors::{EmbRef, Embeddings};

/// A frame's key as a graph point holds it: slot in the high 32 bits, frame index in the low.
pub(crate) fn key(slot: Slot, k: u32) -> u64 {
    (u64::from(slot) << 32) | u64::from(k)
}

fn unkey(key: u64) -> (usize, usize) {
    ((key >> 32) as usize, (key & 0xffff_ffff) as usize)
}

/// The key that stands for the query of the search running on this thread.
pub(crate) const QUERY: u64 = u64::MAX;

/// An episode's frames, by stored frame index.
pub trait Rows: Send + Sync {
    fn row(&self, k: usize) -> Option<EmbRef<'_>>;
}

impl Rows for Episode {
    fn row(&self, k: usize) -> Option<EmbRef<'_>> {
        self.embeddings.view().get(k * self.dim..(k + 1) * self.dim)
    }
}

/// Some frames' rows, copied (at the precision they were held in): frame `ks[i]`'s row is
/// the `i`-th.
pub(crate) struct OwnedRows {
    dim: usize,
    ks: Vec<u32>,
    data: Embeddings,
}

impl OwnedRows {
    /// Frames `ks` (increasing) of `rows` (`n × dim`, row-major).
    pub(crate) fn pick(rows: EmbRef<'_>, dim: usize, ks: Vec<u32>) -> OwnedRows {
        let picked = ks
            .iter()
            .filter_map(|&k| rows.get(k as usize * dim..(k as usize + 1) * dim));
        let data = match rows {
            EmbRef::F32(_) => {
                let mut v = Vec::with_capacity(ks.len() * dim);
                for r in picked {
                    r.extend_f32(&mut v);
                }
                Embeddings::F32(v)
            }
            EmbRef::F16(_) => {
                let mut v = Vec::with_capacity(ks.len() * dim);
                for r in picked {
                    if let EmbRef::F16(h) = r {
                        v.extend_from_slice(h);
                    }
                }
                Embeddings::F16(v)
            }
        };
        OwnedRows { dim, ks, data }
    }

    /// The same frames through `proj` (in f32).
    pub(crate) fn projected(self, proj: &super::Projection) -> OwnedRows {
        let mut data = Vec::new();
        proj.project(&self.data.view().f32(), &mut data);
        OwnedRows {
            dim: proj.out_dim,
            ks: self.ks,
            data: Embeddings::F32(data),
        }
    }
}

impl Rows for OwnedRows {
    fn row(&self, k: usize) -> Option<EmbRef<'_>> {
        let i = self.ks.binary_search(&u32::try_from(k).ok()?).ok()?;
        self.data.view().get(i * self.dim..(i + 1) * self.dim)
    }
}

type Entries = Vec<Option<Arc<dyn Rows>>>;

/// Per slot, the rows its graph points are measured on. Read by every distance evaluation
/// (the band graphs, their background rebuilds); written only by the index's owner, which
/// publishes a new table (slots × one pointer) rather than locking readers out.
#[derive(Clone, Default)]
pub(crate) struct VectorTable(Arc<ArcSwap<Entries>>);

impl VectorTable {
    pub(crate) fn set(&self, slot: Slot, rows: Option<Arc<dyn Rows>>) {
        let s = slot as usize;
        let mut next: Entries = (**self.0.load()).clone();
        if next.len() <= s {
            next.resize_with(s + 1, || None);
        }
        next[s] = rows;
        self.0.store(Arc::new(next));
    }

    pub(crate) fn has(&self, slot: Slot) -> bool {
        self.0
            .load()
            .get(slot as usize)
            .is_some_and(Option::is_some)
    }

    /// Slots holding rows.
    pub(crate) fn slots(&self) -> Vec<Slot> {
        let t = self.0.load();
        (0..t.len())
            .filter(|&s| t[s].is_some())
            .map(|s| s as Slot)
            .collect()
    }
}

thread_local! {
    static QUERY_ROW: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    /// Rows held in f16, widened for one distance evaluation.
    static WIDE: RefCell<(Vec<f32>, Vec<f32>)> = const { RefCell::new((Vec::new(), Vec::new())) };
}

/// `DistL2` between two rows, f16 ones widened (exactly) first.
///
/// Where hnsw_rs's `DistL2` runs its AVX2 engine, rows held in f16 are widened in registers
/// by [`fused::l2`], which performs that engine's arithmetic in its order and so gives its
/// bits (a test holds it to them). Widening both rows into buffers first was 8% of the f16
/// write path at 800 episodes (perf). Elsewhere they are widened into buffers.
fn l2(x: EmbRef<'_>, y: EmbRef<'_>) -> f32 {
    match (x, y) {
        (EmbRef::F32(x), EmbRef::F32(y)) => DistL2 {}.eval(x, y),
        _ => {
            #[cfg(target_arch = "x86_64")]
            if fused::runs() && x.len() == y.len() {
                // SAFETY: `runs` found AVX2, FMA and F16C; the rows have equal lengths.
                return unsafe {
                    match (x, y) {
                        (EmbRef::F16(x), EmbRef::F16(y)) => fused::l2(x, y),
                        (EmbRef::F32(x), EmbRef::F16(y)) => fused::l2(x, y),
                        (EmbRef::F16(x), EmbRef::F32(y)) => fused::l2(x, y),
                        (EmbRef::F32(x), EmbRef::F32(y)) => fused::l2(x, y),
                    }
                };
            }
            WIDE.with(|w| {
                let (wx, wy) = &mut *w.borrow_mut();
                DistL2 {}.eval(x.f32_in(wx), y.f32_in(wy))
            })
        }
    }
}

/// `DistL2`'s AVX2 engine (simdeez 3, anndists 0.1) on rows that may be held in f16.
#[cfg(target_arch = "x86_64")]
mod fused {
    use half::f16;
    use std::arch::x86_64::*;

    /// Whether `DistL2` runs its AVX2 engine here (simdeez picks AVX-512 where it finds
    /// AVX-512F, BW and DQ, AVX2 where it finds AVX2 and FMA) and F16C is there to widen.
    pub(super) fn runs() -> bool {
        static RUNS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *RUNS.get_or_init(|| {
            let avx512 = is_x86_feature_detected!("avx512f")
                && is_x86_feature_detected!("avx512bw")
                && is_x86_feature_detected!("avx512dq");
            !avx512
                && is_x86_feature_detected!("avx2")
                && is_x86_feature_detected!("fma")
                && is_x86_feature_detected!("f16c")
        })
    }

    /// A row's values, eight at a time as f32.
    pub(super) trait Lanes: Copy {
        fn len(self) -> usize;
        /// Values `i..i + 8`.
        ///
        /// # Safety
        /// `i + 8 ≤ len`; the CPU has AVX and F16C (the caller is compiled for them).
        unsafe fn load8(self, i: usize) -> __m256;
        fn at(self, i: usize) -> f32;
    }

    impl Lanes for &[f32] {
        fn len(self) -> usize {
            <[f32]>::len(self)
        }
        #[inline(always)]
        unsafe fn load8(self, i: usize) -> __m256 {
            // SAFETY: the caller keeps `i + 8 ≤ len`; the load takes unaligned addresses.
            unsafe { _mm256_loadu_ps(self.as_ptr().add(i)) }
        }
        #[inline(always)]
        fn at(self, i: usize) -> f32 {
            self[i]
        }
    }

    impl Lanes for &[f16] {
        fn len(self) -> usize {
            <[f16]>::len(self)
        }
        #[inline(always)]
        unsafe fn load8(self, i: usize) -> __m256 {
            // SAFETY: the caller keeps `i + 8 ≤ len`, so the 16-byte load stays inside the
            // row (`f16` is a `u16`); it takes unaligned addresses.
            unsafe { _mm256_cvtph_ps(_mm_loadu_si128(self.as_ptr().add(i).cast())) }
        }
        #[inline(always)]
        fn at(self, i: usize) -> f32 {
            self[i].to_f32()
        }
    }

    /// `distance_l2_f32_simdeez` on the Avx2 engine: per lane `acc += (x − y)²` (a multiply
    /// then an add, never fused), simdeez's `horizontal_add` (two `hadd`s, then the two
    /// halves' first lanes added), the tail added in scalar order, then the square root.
    ///
    /// # Safety
    /// The CPU has AVX2, FMA and F16C ([`runs`]); `x` and `y` have the same length.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub(super) unsafe fn l2<X: Lanes, Y: Lanes>(x: X, y: Y) -> f32 {
        let n = x.len().min(y.len());
        let mut acc = _mm256_setzero_ps();
        let mut i = 0;
        while i + 8 <= n {
            // SAFETY: `i + 8 ≤ n` and both rows hold at least `n` values.
            let d = unsafe { _mm256_sub_ps(x.load8(i), y.load8(i)) };
            acc = _mm256_add_ps(acc, _mm256_mul_ps(d, d));
            i += 8;
        }
        let a = _mm256_hadd_ps(acc, acc);
        let b = _mm256_hadd_ps(a, a);
        let mut dist = _mm_cvtss_f32(_mm256_extractf128_ps::<0>(b))
            + _mm_cvtss_f32(_mm256_extractf128_ps::<1>(b));
        while i < n {
            dist += (x.at(i) - y.at(i)) * (x.at(i) - y.at(i));
            i += 1;
        }
        dist.sqrt()
    }
}

/// Runs `search` with `row` as the vector of [`QUERY`] on this thread.
pub(crate) fn with_query<R>(row: &[f32], search: impl FnOnce() -> R) -> R {
    QUERY_ROW.with(|q| {
        let mut q = q.borrow_mut();
        q.clear();
        q.extend_from_slice(row);
    });
    search()
}

/// hnsw_rs `DistL2` between the rows two keys name. A key without rows (never expected: a
/// slot's rows are set before its points are inserted and kept while a graph holds them) is
/// infinitely far, so a search routes around it.
#[derive(Clone, Default)]
pub struct SharedL2 {
    pub(crate) table: VectorTable,
}

impl Distance<u64> for SharedL2 {
    fn eval(&self, va: &[u64], vb: &[u64]) -> f32 {
        let (Some(&a), Some(&b)) = (va.first(), vb.first()) else {
            return f32::MAX;
        };
        let table = self.table.0.load();
        let row = |key: u64| -> Option<EmbRef<'_>> {
            let (s, k) = unkey(key);
            table.get(s)?.as_ref()?.row(k)
        };
        if a == QUERY || b == QUERY {
            let other = if a == QUERY { b } else { a };
            let Some(r) = row(other) else {
                return f32::MAX;
            };
            return QUERY_ROW.with(|q| l2(EmbRef::F32(&q.borrow()), r));
        }
        match (row(a), row(b)) {
            (Some(x), Some(y)) => l2(x, y),
            _ => f32::MAX,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_round_trip_and_never_meet_the_query_key() {
        for (s, k) in [
            (0, 0),
            (7, 149),
            (u32::MAX - 1, u32::MAX),
            (u32::MAX, u32::MAX - 1),
        ] {
            let key = key(s, k);
            assert_eq!(unkey(key), (s as usize, k as usize));
            assert_ne!(key, QUERY);
        }
    }

    /// The shared distance is DistL2 on the rows the table holds, the query's included, and
    /// a slot without rows is unreachable.
    #[test]
    fn distance_reads_the_table_and_the_query() {
        let table = VectorTable::default();
        let a = OwnedRows::pick(EmbRef::F32(&[1.0, 0.0, 0.0, 1.0, 0.6, 0.8]), 2, vec![0, 2]);
        table.set(3, Some(Arc::new(a)));
        let d = SharedL2 {
            table: table.clone(),
        };
        let want = DistL2 {}.eval(&[1.0, 0.0], &[0.6, 0.8]);
        assert_eq!(d.eval(&[key(3, 0)], &[key(3, 2)]), want);
        assert_eq!(
            d.eval(&[key(3, 1)], &[key(3, 2)]),
            f32::MAX,
            "frame 1 not held"
        );
        assert_eq!(
            d.eval(&[key(4, 0)], &[key(3, 2)]),
            f32::MAX,
            "slot 4 not set"
        );
        let q = with_query(&[0.0, 1.0], || d.eval(&[QUERY], &[key(3, 2)]));
        assert_eq!(q, DistL2 {}.eval(&[0.0, 1.0], &[0.6, 0.8]));
        table.set(3, None);
        assert!(!table.has(3));
        assert_eq!(d.eval(&[key(3, 0)], &[key(3, 2)]), f32::MAX);
    }

    /// The distance on rows held in f16 (whichever way it widens them) gives the bits of
    /// `DistL2` on their widened values, with f32 rows and the query too.
    #[test]
    fn f16_rows_are_measured_with_dist_l2s_bits() {
        use crate::vectors::Precision;
        let mut next = crate::testutil::uniform_f32(0x2545_F491_4F6C_DD1D);
        for (trial, dim) in [1, 7, 8, 9, 16, 31, 768, 771]
            .repeat(40)
            .into_iter()
            .enumerate()
        {
            // Magnitudes that vary along the row, so products round at every scale.
            let v: Vec<f32> = (0..2 * dim)
                .map(|i| next() * (1 << ((i + trial) % 9)) as f32)
                .collect();
            let half = Embeddings::F32(v.clone()).into_precision(Precision::F16);
            let wide = half.view().to_f32_vec();
            let (hx, hy) = (half.view().slice(0..dim), half.view().slice(dim..2 * dim));
            let want = DistL2 {}.eval(&wide[..dim], &wide[dim..]);
            assert_eq!(l2(hx, hy).to_bits(), want.to_bits(), "dim {dim}");
            assert_eq!(l2(EmbRef::F32(&wide[..dim]), hy).to_bits(), want.to_bits());
            assert_eq!(l2(hx, EmbRef::F32(&wide[dim..])).to_bits(), want.to_bits());
            // The query in f32 against a row rounded from other values.
            let want = DistL2 {}.eval(&v[..dim], &wide[dim..]);
            assert_eq!(l2(EmbRef::F32(&v[..dim]), hy).to_bits(), want.to_bits());
        }
    }

    /// Rows held in f16 are measured as their widened f32 values, against each other, f32
    /// rows and the query.
    #[test]
    fn f16_rows_are_measured_as_their_widened_values() {
        use crate::vectors::Precision;
        let v: Vec<f32> = (0..5 * 7)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) / 9.0)
            .collect();
        let half = Embeddings::F32(v.clone()).into_precision(Precision::F16);
        let wide = half.view().to_f32_vec();
        let table = VectorTable::default();
        table.set(
            0,
            Some(Arc::new(OwnedRows::pick(half.view(), 7, vec![0, 1, 4]))),
        );
        table.set(
            1,
            Some(Arc::new(OwnedRows::pick(EmbRef::F32(&v), 7, vec![2, 3]))),
        );
        let d = SharedL2 {
            table: table.clone(),
        };
        let r = |k: usize, x: &[f32]| x[k * 7..(k + 1) * 7].to_vec();
        let l2 = |x: &[f32], y: &[f32]| DistL2 {}.eval(x, y);
        assert_eq!(
            d.eval(&[key(0, 0)], &[key(0, 4)]),
            l2(&r(0, &wide), &r(4, &wide))
        );
        assert_eq!(
            d.eval(&[key(0, 1)], &[key(1, 3)]),
            l2(&r(1, &wide), &r(3, &v))
        );
        let q = r(2, &v);
        let got = with_query(&q, || d.eval(&[QUERY], &[key(0, 4)]));
        assert_eq!(got, l2(&q, &r(4, &wide)));
        assert_ne!(
            r(4, &wide),
            r(4, &v),
            "the rounding is visible in these values"
        );
    }
}
