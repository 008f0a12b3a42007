//! The kept representatives of a task's frames, as the service's writer holds them.
//!
//! Why not a `Vec` per frame: at 10^4 episodes a task has 1.5·10^6 frames with up to 30
//! representatives each, and a `Vec` of 16-byte `(f64 sim, slot, k)` entries per frame (its
//! allocation rounded up to the allocator's size class, plus its header) took 536 bytes a
//! frame, a third of the raw f16 vectors (bench/RESULTS.md, the hnsw engine: memory). Here an episode's
//! lists share one allocation per field, as rows of a fixed stride, and a representative is
//! 8 bytes: its similarity rounded to f32 and a 4-byte [`FrameId`], whose time label is read
//! from a table by id.
//!
//! The rounding changes no label. `as f32` is monotone, so two keys that differ order their
//! similarities, and a key that differs from `ρ`'s says which side of `ρ` its similarity is
//! on; only where two keys are equal (or a key equals `ρ`'s) is the exact similarity needed,
//! and it is recomputed then from the two frames' vectors, as the pairs scored it (`dot_f64`
//! of the rows as held; [`exact_sim`]). Where the f32 key is the similarity itself (an f32
//! score the exact engine kept unrounded) a flag in the id says so and nothing is
//! recomputed. Each frame's best similarity, which the stats read, is held exactly.
//!
//! Capped rows (the hnsw engine's) key a representative by a 16-bit [`code`] of its
//! similarity instead, 6 bytes an entry: at 10^4 episodes the f32 keys were 0.04× of the
//! raw f16 vectors more. The same argument holds for any monotone key, so this rounding
//! changes no label either; it only makes ties, and so recomputations, likelier (a code's
//! step is 2⁻¹⁵ of similarity). It needs every kept similarity to be recomputable, which
//! capped rows' are: a cap makes the pairs score every representative with `dot_f64`
//! (`MatchParams::exact_scores`), never keep an f32 score. Rows that were made uncapped and
//! capped later (at the switch from the exact engine, or read from a format-3 checkpoint)
//! keep their f32 keys: turning those into codes would need every similarity recomputed.
//!
//! The row storage is in [`rows`]; this file is long only for its tests, which check the
//! lists against a plain sorted `Vec` per frame.

use serde::{Deserialize, Serialize};
use std::cmp::Ordering;

use crate::correct::exact::dot_f64;
use crate::correct::matches::Slot;
use crate::vectors::EmbRef;

mod rows;

/// A frame's number within its task: frame `k` of the episode in slot `s` is
/// `base[s] + k`. Ids are dense over the live frames, in slot order (which is ingest order),
/// so that comparing two ids compares the ingest order of their episodes; a deletion
/// renumbers the frames after the deleted ones ([`KeptLists::forget`]).
pub(crate) type FrameId = u32;

/// The flag in an entry's id word: its key is its similarity exactly.
const EXACT: u32 = 1 << 31;

/// The most frames one task can hold (ids are 31-bit, beside the flag).
pub(crate) const MAX_TASK_FRAMES: usize = (EXACT - 1) as usize;

/// Whether a task holding `held` frames can take `adding` more.
pub(crate) fn frames_fit(held: usize, adding: usize) -> bool {
    held.checked_add(adding)
        .is_some_and(|t| t <= MAX_TASK_FRAMES)
}

/// Each slot's first frame id, from each slot's frame count in slot order, and the frames in
/// all; `None` if together they are more than a task can hold.
pub(crate) fn bases(frames: impl IntoIterator<Item = usize>) -> Option<(Vec<usize>, usize)> {
    let mut base = Vec::new();
    let mut total = 0usize;
    for n in frames {
        if !frames_fit(total, n) {
            return None;
        }
        base.push(total);
        total += n;
    }
    Some((base, total))
}

/// Slot → that episode's vectors as held (`n × dim`, row-major) and `dim`.
pub(crate) type VectorsOf<'v> = dyn Fn(Slot) -> Option<(EmbRef<'v>, usize)> + Sync + 'v;

/// The rows' keys, cell by cell.
#[derive(Debug, Clone, Serialize, Deserialize)]
enum Keys {
    /// The similarity rounded to f32, its exactness flagged in the id word ([`EXACT`]).
    F32(Vec<f32>),
    /// [`code`] of the similarity (capped rows; the flag is never set).
    Codes(Vec<u16>),
}

/// The kept lists of one episode's frames: row `k` holds frame `k`'s representatives,
/// sorted by similarity descending, ties by ingest order (smaller id first).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub(crate) struct Rows {
    /// Room per row.
    stride: usize,
    /// Entries per row.
    len: Vec<u32>,
    /// `keys[k * stride + i]`: the key of frame `k`'s `i`-th representative's similarity.
    keys: Keys,
    /// `id[k * stride + i]`: where that representative is, and [`EXACT`].
    id: Vec<u32>,
    /// Per frame: the exact similarity of its first representative (`-inf`: none).
    best: Vec<f64>,
}

/// [`Rows`] as checkpoint format 3 wrote them: f32 keys only.
#[derive(Debug, Deserialize)]
pub(crate) struct RowsF32 {
    stride: usize,
    len: Vec<u32>,
    key: Vec<f32>,
    id: Vec<u32>,
    best: Vec<f64>,
}

/// Which frame each id is, and its time label.
#[derive(Debug, Default)]
pub(crate) struct FrameIds {
    /// By slot: the id of its frame 0 (a deleted slot's is the next slot's).
    base: Vec<FrameId>,
    /// By id: the frame's time label.
    g: Vec<f64>,
}

impl FrameIds {
    /// Where frame `id` is: its slot and index there.
    pub(crate) fn locate(&self, id: FrameId) -> Option<(Slot, usize)> {
        if id as usize >= self.g.len() {
            return None;
        }
        // The last slot starting at or before `id`: a deleted slot starts where the next
        // one does, so that is a live one.
        let s = self.base.partition_point(|&b| b <= id).checked_sub(1)?;
        Some((s as Slot, (id - self.base[s]) as usize))
    }

    /// The time label of frame `id`.
    #[inline]
    pub(crate) fn time_label(&self, id: FrameId) -> f64 {
        self.g.get(id as usize).copied().unwrap_or(f64::NAN)
    }
}

/// The exact similarity of frame `k` of `slot` and frame `id`, as the pairs score it:
/// `dot_f64` of the two rows as held, widened to f32 (exactly; symmetric, so either may be
/// the query). NaN if either is not there (which the writer's invariants rule out).
pub(crate) fn exact_sim(
    ids: &FrameIds,
    vectors: &VectorsOf<'_>,
    (slot, k): (Slot, usize),
    id: FrameId,
) -> f64 {
    let (Some((ea, dim)), Some((other, j))) = (vectors(slot), ids.locate(id)) else {
        return f64::NAN;
    };
    let Some((eb, _)) = vectors(other) else {
        return f64::NAN;
    };
    let (mut wa, mut wb) = (Vec::new(), Vec::new());
    let (Some(a), Some(b)) = (
        ea.get(k * dim..(k + 1) * dim),
        eb.get(j * dim..(j + 1) * dim),
    ) else {
        return f64::NAN;
    };
    dot_f64(a.f32_in(&mut wa), b.f32_in(&mut wb))
}

/// The kept lists of every frame of a task, by slot, and the frame ids' table.
#[derive(Debug, Default)]
pub(crate) struct KeptLists {
    /// By slot; a deleted episode's are empty (no rows).
    rows: Vec<Rows>,
    ids: FrameIds,
}

impl KeptLists {
    /// Slots held (live or deleted).
    pub(crate) fn slots(&self) -> usize {
        self.rows.len()
    }

    /// Frames numbered (the live ones).
    pub(crate) fn frames(&self) -> usize {
        self.ids.g.len()
    }

    /// Adds the next slot's rows, for an episode with time labels `g` (one row per frame).
    /// The caller has checked [`frames_fit`].
    pub(crate) fn push(&mut self, rows: Rows, g: &[f64]) {
        debug_assert_eq!(rows.frames(), g.len());
        self.ids.base.push(self.ids.g.len() as FrameId);
        self.ids.g.extend_from_slice(g);
        self.rows.push(rows);
    }

    /// The id the next pushed episode's frame `k` will get.
    pub(crate) fn next_id(&self, k: usize) -> FrameId {
        (self.ids.g.len() + k) as FrameId
    }

    /// The id of frame `k` of `slot`.
    pub(crate) fn id(&self, slot: Slot, k: usize) -> FrameId {
        self.ids.base[slot as usize] + k as FrameId
    }

    /// The frame ids' table.
    pub(crate) fn frame_ids(&self) -> &FrameIds {
        &self.ids
    }

    /// The rows of `slot`'s frames.
    pub(crate) fn rows(&self, slot: Slot) -> Option<&Rows> {
        self.rows.get(slot as usize)
    }

    /// The best kept similarity of each of `slot`'s frames (`-inf`: none), or nothing for a
    /// slot without rows.
    pub(crate) fn bests(&self, slot: Slot) -> &[f64] {
        self.rows(slot).map_or(&[][..], Rows::bests)
    }

    /// Every slot's rows, by slot.
    pub(crate) fn all_rows(&self) -> &[Rows] {
        &self.rows
    }

    /// Every slot's rows, mutably, by slot, and the ids' table beside them.
    pub(crate) fn rows_mut(&mut self) -> (impl Iterator<Item = (Slot, &mut Rows)>, &FrameIds) {
        let rows = self
            .rows
            .iter_mut()
            .enumerate()
            .map(|(s, r)| (s as Slot, r));
        (rows, &self.ids)
    }

    /// Drops episode `slot`: its rows, its frames' ids (the frames after it are renumbered)
    /// and its entries in every other frame's list. Returns, per slot, the frames whose
    /// lists lost an entry. `vectors` are the episodes' (the deleted one's may be gone).
    pub(crate) fn forget(&mut self, slot: Slot, vectors: &VectorsOf<'_>) -> Vec<(Slot, Vec<u32>)> {
        let s = slot as usize;
        let Some(n) = self.rows.get(s).map(Rows::frames) else {
            return Vec::new();
        };
        let (lo, hi) = (self.ids.base[s], self.ids.base[s] + n as FrameId);
        // Renumbered first, so that the exact scores a list's new first entry needs look
        // its id up in the new numbering.
        self.rows[s] = Rows::default();
        for b in &mut self.ids.base[s + 1..] {
            *b -= n as FrameId;
        }
        self.ids.g.drain(lo as usize..hi as usize);
        let ids = &self.ids;
        let mut changed = Vec::new();
        for (other, rows) in self.rows.iter_mut().enumerate() {
            if other != s {
                let o = other as Slot;
                let c = rows.remove_ids(lo, hi, &mut |k, id| exact_sim(ids, vectors, (o, k), id));
                if !c.is_empty() {
                    changed.push((o, c));
                }
            }
        }
        changed
    }

    /// Cuts every frame's list (and its room) to `cap`: at the switch to hnsw, and for lists
    /// a checkpoint wrote with a larger cap.
    pub(crate) fn cap_all(&mut self, cap: usize) {
        for r in &mut self.rows {
            r.cap_to(cap);
        }
    }

    /// Checks rows read back from a checkpoint, by slot, against themselves: each well
    /// formed, and each representative in a frame of another slot. (The caller checks each
    /// slot's row count against its episode.) Names what is wrong.
    pub(crate) fn check(rows: &[Rows]) -> Result<(), String> {
        if let Some(s) = rows.iter().position(|r| !r.well_formed()) {
            return Err(format!("the kept lists of slot {s} are malformed"));
        }
        let Some((base, total)) = bases(rows.iter().map(Rows::frames)) else {
            return Err("more frames than a task can hold".into());
        };
        for (s, r) in rows.iter().enumerate() {
            let (lo, hi) = (base[s], base[s] + r.frames());
            if r.all_ids()
                .any(|id| id as usize >= total || (lo..hi).contains(&(id as usize)))
            {
                return Err(format!("slot {s}: a representative in an unknown frame"));
            }
        }
        Ok(())
    }

    /// Lists from rows that passed [`KeptLists::check`], by slot, and each slot's time
    /// labels: `None` for an episode the store no longer holds, which the caller forgets
    /// next (its frames are still numbered, so the ids after them mean what they meant).
    pub(crate) fn from_rows<'g>(rows: Vec<Rows>, g_of: impl Fn(Slot) -> Option<&'g [f64]>) -> Self {
        let mut out = KeptLists::default();
        for (s, r) in rows.into_iter().enumerate() {
            let n = r.frames();
            match g_of(s as Slot) {
                Some(g) if g.len() == n => out.push(r, g),
                _ => out.push(r, &vec![f64::NAN; n]),
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rows::{code, code_floor};
    use std::collections::HashMap;

    /// What the lists were before: a `Vec` of exact `(sim, id)` per frame, sorted, inserted
    /// into with `partition_point` and cut to the cap.
    fn reference_insert(
        list: &mut Vec<(f64, FrameId)>,
        e: (f64, FrameId),
        cap: Option<usize>,
    ) -> bool {
        if cap.is_some_and(|c| list.len() >= c && list.last().is_some_and(|l| l.0 >= e.0)) {
            return false;
        }
        let at = list.partition_point(|x| x.0.total_cmp(&e.0) != Ordering::Less);
        list.insert(at, e);
        if let Some(c) = cap {
            list.truncate(c);
        }
        true
    }

    /// Rows against the reference lists: the same ids in the same order, the best
    /// similarity to the bit, and the same reach of every `rho` in `rhos`.
    fn same(
        rows: &Rows,
        lists: &[Vec<(f64, FrameId)>],
        sims: &HashMap<(usize, FrameId), f64>,
        rhos: &[f64],
    ) -> Result<(), TestCaseError> {
        for (k, l) in lists.iter().enumerate() {
            let ids: Vec<FrameId> = rows.ids(k).collect();
            prop_assert_eq!(
                ids,
                l.iter().map(|e| e.1).collect::<Vec<_>>(),
                "frame {}",
                k
            );
            let best = l.first().map_or(f64::NEG_INFINITY, |e| e.0);
            prop_assert_eq!(rows.best(k).to_bits(), best.to_bits(), "frame {}", k);
            for &rho in rhos {
                let want = l.partition_point(|e| e.0 >= rho);
                let got = rows.reach(k, rho, &mut |id| sims[&(k, id)]);
                prop_assert_eq!(got, want, "frame {} rho {}", k, rho);
            }
        }
        Ok(())
    }

    /// Similarities that tie in f32 but not in f64, ±0, and ones f32 holds exactly.
    fn close_values() -> Vec<f64> {
        vec![
            0.5,
            0.5 + 1e-12,
            0.5 - 1e-12,
            0.5 + 3e-12,
            f64::from(0.7f32),
            f64::from(0.7f32) + 1e-13,
            0.7,
            -0.0,
            0.0,
            1e-40,
            -1e-40,
            0.9,
            0.9 + 1e-15,
            1.0,
        ]
    }

    #[test]
    fn insert_keeps_order_ties_after_and_the_cap() {
        let sims: HashMap<(usize, FrameId), f64> = [((0, 0), 0.9), ((0, 1), 0.5), ((0, 2), 0.5)]
            .into_iter()
            .collect();
        let mut exact = |id| sims[&(0, id)];
        let mut r = Rows::from_lists(vec![vec![(0.5, 1), (0.9, 0), (0.5, 2)]], Some(3));
        assert_eq!(r.ids(0).collect::<Vec<_>>(), vec![0, 1, 2]);
        // Equal to the last of a full list: not kept.
        assert!(!r.insert(0, 0.5, 3, Some(3), &mut exact));
        // Between: the last falls off.
        assert!(r.insert(0, 0.7, 4, Some(3), &mut exact));
        assert_eq!(r.ids(0).collect::<Vec<_>>(), vec![0, 4, 1]);
        assert_eq!(r.best(0), 0.9);
        // A new best.
        assert!(r.insert(0, 0.95, 5, Some(3), &mut exact));
        assert_eq!(
            (r.ids(0).collect::<Vec<_>>(), r.best(0)),
            (vec![5, 0, 4], 0.95)
        );
        // Uncapped rows grow.
        let mut u = Rows::from_lists(vec![vec![], vec![(0.1, 7)]], None);
        assert_eq!(u.stride, 1);
        let vals = [0.3, 0.2, 0.3, 0.9, 0.0];
        let mut exact = |id: FrameId| {
            if id == 7 {
                0.1
            } else {
                vals[(id - 10) as usize]
            }
        };
        for (i, s) in vals.into_iter().enumerate() {
            assert!(u.insert(1, s, 10 + i as FrameId, None, &mut exact));
        }
        assert_eq!(u.ids(1).collect::<Vec<_>>(), vec![13, 10, 12, 11, 7, 14]);
        assert_eq!(u.ids(0).count(), 0);
        assert_eq!(u.best(0), f64::NEG_INFINITY);
    }

    #[test]
    fn keys_that_tie_in_f32_are_ordered_by_their_exact_similarity() {
        let (lo, hi) = (0.5 - 1e-12, 0.5 + 1e-12);
        assert_eq!(lo as f32, hi as f32);
        let sims: HashMap<(usize, FrameId), f64> =
            [((0, 1), lo), ((0, 2), hi)].into_iter().collect();
        let mut asked = Vec::new();
        let mut exact = |id| {
            asked.push(id);
            sims[&(0, id)]
        };
        // Uncapped rows keep f32 keys (capped ones codes: the next test).
        let mut r = Rows::from_lists(vec![vec![(lo, 1)]], None);
        assert!(matches!(r.keys, Keys::F32(_)));
        assert!(r.insert(0, hi, 2, Some(2), &mut exact));
        assert_eq!(r.ids(0).collect::<Vec<_>>(), vec![2, 1]);
        assert_eq!(asked, vec![1], "the tie is resolved by the exact score");
        assert_eq!(r.best(0), hi);
        // ρ between the two: only the first reaches it, though both keys equal ρ's.
        assert_eq!(r.reach(0, 0.5, &mut |id| sims[&(0, id)]), 1);
        assert_eq!(r.reach(0, lo, &mut |id| sims[&(0, id)]), 2);
        // The floor of the full list is below its last similarity.
        assert!(r.floor(0, 2) <= lo);
        assert_eq!(r.floor(0, 3), f64::NEG_INFINITY);
    }

    #[test]
    fn codes_are_monotone_and_their_floors_are_below_every_similarity_of_the_code() {
        assert_eq!((code(-1.0), code(0.0), code(1.0)), (0, 32768, u16::MAX));
        assert_eq!((code(-3.0), code(f64::NAN), code(7.0)), (0, 0, u16::MAX));
        assert_eq!(code(-0.0), code(0.0));
        let mut next = crate::testutil::uniform_f32(11);
        let mut sims: Vec<f64> = (0..20_000)
            .map(|_| f64::from(next()) * 2.2 - 1.1)
            .chain(close_values())
            .collect();
        // Similarities on and just around codes' edges.
        for q in [1u16, 2, 29_491, 62_259, 65_534, 65_535] {
            let edge = f64::from(q) / 32768.0 - 1.0;
            sims.extend([edge, edge.next_up(), edge.next_down()]);
        }
        sims.sort_by(f64::total_cmp);
        for w in sims.windows(2) {
            assert!(code(w[0]) <= code(w[1]), "{} {}", w[0], w[1]);
        }
        for &s in &sims {
            assert!(code_floor(code(s)) <= s, "{s}");
            // and the floor is within a step of the similarity below the top code
            if code(s) < u16::MAX && code(s) > 0 {
                assert!(s - code_floor(code(s)) <= 1.0 / 32768.0 + 1e-11, "{s}");
            }
        }
    }

    #[test]
    fn capped_rows_keep_codes_and_order_ties_by_the_exact_similarity() {
        // Two similarities one code apart and two within a code.
        let (a, b) = (0.95, 0.95 + 1e-9);
        assert_eq!(code(a), code(b));
        let c = 0.95 + 1.0 / 32768.0;
        assert!(code(c) > code(b));
        let sims: HashMap<FrameId, f64> = [(1, a), (2, b), (3, c)].into_iter().collect();
        let asked = std::cell::RefCell::new(Vec::new());
        let mut exact = |id| {
            asked.borrow_mut().push(id);
            sims[&id]
        };
        let mut r = Rows::from_lists(vec![vec![(a, 1)]], Some(2));
        assert!(matches!(r.keys, Keys::Codes(_)));
        assert_eq!(r.id[0] & EXACT, 0, "codes are never exact");
        assert!(r.insert(0, b, 2, Some(2), &mut exact));
        assert_eq!(r.ids(0).collect::<Vec<_>>(), vec![2, 1]);
        assert_eq!(
            *asked.borrow(),
            vec![1],
            "the tie is resolved by the exact score"
        );
        assert!(r.insert(0, c, 3, Some(2), &mut exact));
        assert_eq!(r.ids(0).collect::<Vec<_>>(), vec![3, 2]);
        assert_eq!(
            *asked.borrow(),
            vec![1],
            "a code above the others needs no exact score"
        );
        assert_eq!(r.best(0), c);
        assert!(r.floor(0, 2) <= b && b - r.floor(0, 2) < 1.0 / 32768.0);
        // ρ inside the shared code: only the exact scores tell.
        assert_eq!(r.reach(0, 0.95 + 5e-10, &mut |id| sims[&id]), 2);
        assert_eq!(r.reach(0, b.next_up(), &mut |id| sims[&id]), 1);
        // A checkpoint of them reads back as codes.
        let bytes = bincode::serialize(&r).expect("encodes");
        let back: Rows = bincode::deserialize(&bytes).expect("reads");
        assert!(matches!(back.keys, Keys::Codes(_)) && back.well_formed());
        assert_eq!(back.ids(0).collect::<Vec<_>>(), vec![3, 2]);
    }

    #[test]
    fn forget_renumbers_the_frames_after_and_rescores_a_lost_best() {
        // Three episodes of 2, 3 and 2 frames in 5 dimensions: ids 0-1, 2-4, 5-6.
        let mut next = crate::testutil::uniform_f32(7);
        let eps: Vec<Vec<f32>> = [2, 3, 2]
            .iter()
            .map(|&n| (0..n * 5).map(|_| next()).collect())
            .collect();
        let vectors = |s: Slot| eps.get(s as usize).map(|e| (EmbRef::F32(e), 5));
        let row = |s: usize, k: usize| &eps[s][k * 5..(k + 1) * 5];
        let frames = [(0, 0), (0, 1), (1, 0), (1, 1), (1, 2), (2, 0), (2, 1)];
        let sim = |a: (usize, usize), b: (usize, usize)| dot_f64(row(a.0, a.1), row(b.0, b.1));
        // Every frame keeps every frame of the other episodes.
        let lists_of = |s: usize, alive: &[usize]| -> Vec<Vec<(f64, FrameId)>> {
            let ids: Vec<(FrameId, (usize, usize))> = frames
                .iter()
                .filter(|f| alive.contains(&f.0))
                .enumerate()
                .map(|(i, &f)| (i as FrameId, f))
                .collect();
            (0..eps[s].len() / 5)
                .map(|k| {
                    let mut l: Vec<(f64, FrameId)> = ids
                        .iter()
                        .filter(|(_, f)| f.0 != s)
                        .map(|&(id, f)| (sim((s, k), f), id))
                        .collect();
                    l.sort_by(|x, y| y.0.total_cmp(&x.0));
                    l
                })
                .collect()
        };
        let mut kl = KeptLists::default();
        for (s, e) in eps.iter().enumerate() {
            let g: Vec<f64> = (1..=e.len() / 5).map(|k| k as f64).collect();
            kl.push(Rows::from_lists(lists_of(s, &[0, 1, 2]), None), &g);
        }
        assert_eq!(kl.frame_ids().locate(4), Some((1, 2)));
        let changed = kl.forget(1, &vectors);
        assert_eq!(changed, vec![(0, vec![0, 1]), (2, vec![0, 1])]);
        assert_eq!(kl.frames(), 4);
        assert_eq!((kl.id(2, 0), kl.id(2, 1)), (2, 3));
        assert_eq!(kl.frame_ids().locate(3), Some((2, 1)));
        assert_eq!(kl.frame_ids().locate(2), Some((2, 0)));
        assert_eq!(kl.frame_ids().locate(4), None);
        assert_eq!(kl.frame_ids().time_label(3), 2.0);
        assert_eq!(kl.next_id(0), 4);
        for s in [0usize, 2] {
            let want = lists_of(s, &[0, 2]);
            let rows = kl.rows(s as Slot).unwrap();
            for (k, l) in want.iter().enumerate() {
                assert_eq!(
                    rows.ids(k).collect::<Vec<_>>(),
                    l.iter().map(|e| e.1).collect::<Vec<_>>()
                );
                assert_eq!(
                    rows.best(k).to_bits(),
                    l[0].0.to_bits(),
                    "slot {s} frame {k}"
                );
            }
        }
        assert_eq!(kl.rows(1).unwrap().frames(), 0);
        // The recomputed score is the one the lists were made from.
        let ids = kl.frame_ids();
        assert_eq!(
            exact_sim(ids, &vectors, (0, 1), 3).to_bits(),
            sim((0, 1), (2, 1)).to_bits()
        );
        assert!(exact_sim(ids, &vectors, (0, 1), 9).is_nan());
    }

    #[test]
    fn checkpoint_rows_are_checked_and_renumbered() {
        let rows = vec![
            Rows::from_lists(vec![vec![(0.9, 2)], vec![]], Some(2)),
            Rows::from_lists(vec![vec![(0.9, 0)]], Some(2)),
        ];
        KeptLists::check(&rows).unwrap();
        let g = [vec![0.5, 1.0], vec![1.0]];
        let ok = KeptLists::from_rows(rows.clone(), |s| Some(&g[s as usize][..]));
        let first = ok.rows(0).unwrap().ids(0).next().unwrap();
        assert_eq!(ok.frame_ids().time_label(first), 1.0);
        assert_eq!(ok.frame_ids().time_label(1), 1.0);
        // Episode 1 is not in the store any more: its frames are numbered, labels unknown.
        let gone = KeptLists::from_rows(rows.clone(), |s| (s == 0).then(|| &g[0][..]));
        assert!(gone.frame_ids().time_label(2).is_nan());
        assert_eq!(gone.frames(), 3);
        let mut outside = rows.clone();
        outside[1] = Rows::from_lists(vec![vec![(0.9, 3)]], Some(2));
        let err = KeptLists::check(&outside).unwrap_err();
        assert!(
            err.contains("slot 1: a representative in an unknown frame"),
            "{err}"
        );
        let mut own = rows.clone();
        own[1] = Rows::from_lists(vec![vec![(0.9, 2)]], Some(2));
        assert!(KeptLists::check(&own).is_err());
        let mut bent = rows;
        bent[0].id.pop();
        let err = KeptLists::check(&bent).unwrap_err();
        assert!(err.contains("malformed"), "{err}");
    }

    #[test]
    fn bases_number_each_slots_frames_after_the_slots_before() {
        assert_eq!(bases([3, 0, 2]), Some((vec![0, 3, 3], 5)));
        assert_eq!(bases([]), Some((vec![], 0)));
        assert_eq!(
            bases([MAX_TASK_FRAMES, 0]),
            Some((vec![0, MAX_TASK_FRAMES], MAX_TASK_FRAMES))
        );
        assert_eq!(bases([MAX_TASK_FRAMES, 1]), None);
    }

    #[test]
    fn frames_fit_stops_at_31_bits() {
        assert!(frames_fit(MAX_TASK_FRAMES - 10, 10));
        assert!(!frames_fit(MAX_TASK_FRAMES - 10, 11));
        assert!(!frames_fit(usize::MAX, 1));
    }

    proptest! {
        /// The rows hold what the old per-frame lists of exact similarities held, insertion
        /// by insertion, capped or not, with similarities that tie in f32, ±0 and ρ on a
        /// tie, and after capping.
        #[test]
        fn rows_match_the_exact_lists(
            ops in prop::collection::vec((0usize..3, prop::sample::select(close_values())), 0..80),
            cap in prop::option::of(1usize..6),
            recap in 1usize..6,
        ) {
            let mut rows = Rows::from_lists(vec![Vec::new(); 3], cap);
            let mut lists: Vec<Vec<(f64, FrameId)>> = vec![Vec::new(); 3];
            let mut sims = HashMap::new();
            for (i, (k, s)) in ops.into_iter().enumerate() {
                let id = i as FrameId;
                let a = rows.insert(k, s, id, cap, &mut |id| sims[&(k, id)]);
                sims.insert((k, id), s);
                let b = reference_insert(&mut lists[k], (s, id), cap);
                prop_assert_eq!(a, b);
                if let Some(c) = cap {
                    let floor = rows.floor(k, c);
                    let last = if lists[k].len() >= c { lists[k][c - 1].0 } else { f64::NEG_INFINITY };
                    prop_assert!(floor <= last);
                }
            }
            let rhos = close_values();
            same(&rows, &lists, &sims, &rhos)?;
            for l in &mut lists {
                l.truncate(recap);
            }
            rows.cap_to(recap);
            prop_assert!(rows.well_formed());
            same(&rows, &lists, &sims, &rhos)?;
            // Rows made from the lists at once hold the same.
            let made = Rows::from_lists(lists.clone(), None);
            same(&made, &lists, &sims, &rhos)?;
        }
    }
}
