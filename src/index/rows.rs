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
fn l2(x: EmbRef<'_>, y: EmbRef<'_>) -> f32 {
    match (x, y) {
        (EmbRef::F32(x), EmbRef::F32(y)) => DistL2 {}.eval(x, y),
        _ => WIDE.with(|w| {
            let (wx, wy) = &mut *w.borrow_mut();
            DistL2 {}.eval(x.f32_in(wx), y.f32_in(wy))
        }),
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
