//! The kept representatives of a task's frames, as the service's writer holds them.
//!
//! Why not a `Vec` per frame: at 10^4 episodes a task has 1.5·10^6 frames with up to 30
//! representatives each, and a `Vec` of 16-byte entries per frame (its allocation rounded up
//! to the allocator's size class, plus its header) took 536 bytes a frame, a third of the
//! raw f16 vectors (bench/RESULTS.md, session 10). Here an episode's lists share one
//! allocation per field, as rows of a fixed stride, and a representative is 12 bytes: its
//! exact f64 similarity and a 4-byte [`FrameId`], whose time label is read from a table by
//! id. No similarity is rounded: the labels are the same bits as before.

use serde::{Deserialize, Serialize};

use crate::correct::matches::Slot;

/// A frame's number within its task: frame `k` of the episode in slot `s` is
/// `base[s] + k`. Ids are dense over the live frames, in slot order (which is ingest order),
/// so that comparing two ids compares the ingest order of their episodes; a deletion
/// renumbers the frames after the deleted ones ([`KeptLists::forget`]).
pub(crate) type FrameId = u32;

/// The most frames one task can hold (ids are 32-bit).
pub(crate) const MAX_TASK_FRAMES: usize = u32::MAX as usize;

/// Whether a task holding `held` frames can take `adding` more.
pub(crate) fn frames_fit(held: usize, adding: usize) -> bool {
    held.checked_add(adding)
        .is_some_and(|t| t <= MAX_TASK_FRAMES)
}

/// The kept lists of one episode's frames: row `k` holds frame `k`'s representatives,
/// sorted by similarity descending, ties by ingest order (smaller id first).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub(crate) struct Rows {
    /// Room per row.
    stride: usize,
    /// Entries per row.
    len: Vec<u32>,
    /// `sim[k * stride + i]`: the similarity of frame `k`'s `i`-th representative.
    sim: Vec<f64>,
    /// `id[k * stride + i]`: where that representative is.
    id: Vec<FrameId>,
}

impl Rows {
    /// `n` empty rows of room `stride`.
    pub(crate) fn empty(n: usize, stride: usize) -> Self {
        Rows {
            stride,
            len: vec![0; n],
            sim: vec![0.0; n * stride],
            id: vec![0; n * stride],
        }
    }

    /// Rows from one list per frame, each in ingest order of its representatives' episodes:
    /// sorted stably by similarity (so ties keep that order) and, with a cap, cut to it.
    /// Capped rows get room for exactly the cap.
    pub(crate) fn from_lists(mut lists: Vec<Vec<(f64, FrameId)>>, cap: Option<usize>) -> Self {
        for l in &mut lists {
            l.sort_by(|x, y| y.0.total_cmp(&x.0));
            if let Some(c) = cap {
                l.truncate(c);
            }
        }
        let stride = cap.unwrap_or_else(|| lists.iter().map(Vec::len).max().unwrap_or(0));
        let mut rows = Rows::empty(lists.len(), stride);
        for (k, l) in lists.iter().enumerate() {
            let s = k * stride;
            for (i, &(sim, id)) in l.iter().enumerate() {
                rows.sim[s + i] = sim;
                rows.id[s + i] = id;
            }
            rows.len[k] = l.len() as u32;
        }
        rows
    }

    /// Frames (rows).
    pub(crate) fn frames(&self) -> usize {
        self.len.len()
    }

    /// Frame `k`'s representatives: their similarities and ids, best first.
    pub(crate) fn row(&self, k: usize) -> (&[f64], &[FrameId]) {
        let (s, l) = (k * self.stride, self.len[k] as usize);
        (&self.sim[s..s + l], &self.id[s..s + l])
    }

    /// The similarity a new representative must beat to enter frame `k`'s list once it
    /// holds `cap` entries (`-inf` while it holds fewer).
    pub(crate) fn floor(&self, k: usize, cap: usize) -> f64 {
        let l = self.len[k] as usize;
        if l >= cap && l > 0 {
            self.sim[k * self.stride + l - 1]
        } else {
            f64::NEG_INFINITY
        }
    }

    /// Puts a representative of frame `k` at its place: after every entry at least as
    /// similar (its episode is the newest in the list, as episodes are added in ingest
    /// order). With a cap the list is then cut to it. Returns whether the list changed
    /// (not when a full list's entries are all at least as similar).
    pub(crate) fn insert(&mut self, k: usize, sim: f64, id: FrameId, cap: Option<usize>) -> bool {
        let l = self.len[k] as usize;
        if cap.is_some_and(|c| l >= c && l > 0 && self.sim[k * self.stride + l - 1] >= sim) {
            // At most as similar as the last of a full list (by `>=`, as the pairs' floors
            // compare: +0 does not displace -0).
            return false;
        }
        let at = self.sim[k * self.stride..k * self.stride + l]
            .partition_point(|x| x.total_cmp(&sim) != std::cmp::Ordering::Less);
        let new_len = match cap {
            Some(c) if at >= c => return false,
            Some(c) => (l + 1).min(c),
            None => l + 1,
        };
        if new_len > self.stride {
            self.restride(new_len.max(self.stride * 2).max(4));
        }
        let s = k * self.stride;
        // Entries from `at` move one place on; the last falls off a full capped list.
        self.sim.copy_within(s + at..s + new_len - 1, s + at + 1);
        self.id.copy_within(s + at..s + new_len - 1, s + at + 1);
        self.sim[s + at] = sim;
        self.id[s + at] = id;
        self.len[k] = new_len as u32;
        true
    }

    /// Lays the rows out again with room `stride` (at least their longest row).
    fn restride(&mut self, stride: usize) {
        let mut out = Rows::empty(self.frames(), stride);
        for k in 0..self.frames() {
            let (sim, id) = self.row(k);
            out.sim[k * stride..k * stride + sim.len()].copy_from_slice(sim);
            out.id[k * stride..k * stride + id.len()].copy_from_slice(id);
            out.len[k] = self.len[k];
        }
        *self = out;
    }

    /// Cuts every row to `cap` entries and, if there is more room, the room to `cap`.
    pub(crate) fn cap_to(&mut self, cap: usize) {
        for l in &mut self.len {
            *l = (*l).min(cap as u32);
        }
        if self.stride > cap {
            self.restride(cap);
        }
    }

    /// Drops the representatives with ids in `lo..hi` (a deleted episode's frames) and
    /// renumbers those above `hi` down by `hi - lo`, keeping each row's order. Returns the
    /// frames whose lists lost an entry.
    fn remove_ids(&mut self, lo: FrameId, hi: FrameId) -> Vec<u32> {
        let shift = hi - lo;
        let mut changed = Vec::new();
        for k in 0..self.frames() {
            let (s, l) = (k * self.stride, self.len[k] as usize);
            let mut w = 0;
            for r in 0..l {
                let id = self.id[s + r];
                if (lo..hi).contains(&id) {
                    continue;
                }
                self.id[s + w] = if id >= hi { id - shift } else { id };
                self.sim[s + w] = self.sim[s + r];
                w += 1;
            }
            if w != l {
                self.len[k] = w as u32;
                changed.push(k as u32);
            }
        }
        changed
    }

    /// Whether the layout is consistent (for rows read back from a checkpoint).
    fn well_formed(&self) -> bool {
        let cells = self.frames().checked_mul(self.stride);
        cells == Some(self.sim.len())
            && cells == Some(self.id.len())
            && self.len.iter().all(|&l| l as usize <= self.stride)
    }

    /// Every held representative's id.
    fn ids(&self) -> impl Iterator<Item = FrameId> + '_ {
        (0..self.frames()).flat_map(|k| self.row(k).1.iter().copied())
    }
}

/// The kept lists of every frame of a task, by slot, and the frame ids' table.
#[derive(Debug, Default)]
pub(crate) struct KeptLists {
    /// By slot; a deleted episode's are empty (no rows).
    rows: Vec<Rows>,
    /// By slot: the id of its frame 0.
    base: Vec<FrameId>,
    /// By id: the frame's time label.
    g: Vec<f64>,
}

impl KeptLists {
    /// Slots held (live or deleted).
    pub(crate) fn slots(&self) -> usize {
        self.rows.len()
    }

    /// Frames numbered (the live ones).
    pub(crate) fn frames(&self) -> usize {
        self.g.len()
    }

    /// Adds the next slot's rows, for an episode with time labels `g` (one row per frame).
    /// The caller has checked [`frames_fit`].
    pub(crate) fn push(&mut self, rows: Rows, g: &[f64]) {
        debug_assert_eq!(rows.frames(), g.len());
        self.base.push(self.g.len() as FrameId);
        self.g.extend_from_slice(g);
        self.rows.push(rows);
    }

    /// The id the next pushed episode's frame `k` will get.
    pub(crate) fn next_id(&self, k: usize) -> FrameId {
        (self.g.len() + k) as FrameId
    }

    /// The id of frame `k` of `slot`.
    pub(crate) fn id(&self, slot: Slot, k: usize) -> FrameId {
        self.base[slot as usize] + k as FrameId
    }

    /// The time label of frame `id`.
    #[inline]
    pub(crate) fn time_label(&self, id: FrameId) -> f64 {
        self.g.get(id as usize).copied().unwrap_or(f64::NAN)
    }

    /// The rows of `slot`'s frames.
    pub(crate) fn rows(&self, slot: Slot) -> Option<&Rows> {
        self.rows.get(slot as usize)
    }

    /// Every slot's rows, by slot.
    pub(crate) fn all_rows(&self) -> &[Rows] {
        &self.rows
    }

    /// Every slot's rows, mutably, by slot.
    pub(crate) fn rows_mut(&mut self) -> impl Iterator<Item = (Slot, &mut Rows)> {
        self.rows
            .iter_mut()
            .enumerate()
            .map(|(s, r)| (s as Slot, r))
    }

    /// Drops episode `slot`: its rows, its frames' ids (the frames after it are renumbered)
    /// and its entries in every other frame's list. Returns, per slot, the frames whose
    /// lists lost an entry.
    pub(crate) fn forget(&mut self, slot: Slot) -> Vec<(Slot, Vec<u32>)> {
        let s = slot as usize;
        let Some(n) = self.rows.get(s).map(Rows::frames) else {
            return Vec::new();
        };
        let (lo, hi) = (self.base[s], self.base[s] + n as FrameId);
        let mut changed = Vec::new();
        for (other, rows) in self.rows.iter_mut().enumerate() {
            if other != s {
                let c = rows.remove_ids(lo, hi);
                if !c.is_empty() {
                    changed.push((other as Slot, c));
                }
            }
        }
        self.rows[s] = Rows::default();
        for b in &mut self.base[s + 1..] {
            *b -= n as FrameId;
        }
        self.g.drain(lo as usize..hi as usize);
        changed
    }

    /// Cuts every list to `cap`.
    pub(crate) fn cap_all(&mut self, cap: usize) {
        for r in &mut self.rows {
            r.cap_to(cap);
        }
    }

    /// Checks rows read back from a checkpoint, by slot, against themselves: each well
    /// formed, and each representative in a frame of another slot. (The caller checks each
    /// slot's row count against its episode.) Names what is wrong.
    pub(crate) fn check(rows: &[Rows]) -> Result<(), String> {
        let mut base = Vec::with_capacity(rows.len());
        let mut total = 0usize;
        for (s, r) in rows.iter().enumerate() {
            if !r.well_formed() {
                return Err(format!("the kept lists of slot {s} are malformed"));
            }
            if !frames_fit(total, r.frames()) {
                return Err("more frames than a task can hold".into());
            }
            base.push(total);
            total += r.frames();
        }
        for (s, r) in rows.iter().enumerate() {
            let (lo, hi) = (base[s], base[s] + r.frames());
            if r.ids()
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

    /// What the lists were before: a `Vec` per frame, sorted, inserted into with
    /// `partition_point` and cut to the cap.
    fn reference_insert(
        list: &mut Vec<(f64, FrameId)>,
        e: (f64, FrameId),
        cap: Option<usize>,
    ) -> bool {
        if cap.is_some_and(|c| list.len() >= c && list.last().is_some_and(|l| l.0 >= e.0)) {
            return false;
        }
        let at = list.partition_point(|x| x.0.total_cmp(&e.0) != std::cmp::Ordering::Less);
        list.insert(at, e);
        if let Some(c) = cap {
            list.truncate(c);
        }
        true
    }

    fn row_vec(r: &Rows, k: usize) -> Vec<(f64, FrameId)> {
        let (s, i) = r.row(k);
        s.iter().copied().zip(i.iter().copied()).collect()
    }

    #[test]
    fn insert_keeps_order_ties_after_and_the_cap() {
        let mut r = Rows::from_lists(vec![vec![(0.5, 1), (0.9, 0), (0.5, 2)]], Some(3));
        assert_eq!(row_vec(&r, 0), vec![(0.9, 0), (0.5, 1), (0.5, 2)]);
        // Equal to the last of a full list: not kept.
        assert!(!r.insert(0, 0.5, 3, Some(3)));
        // Between: the last falls off.
        assert!(r.insert(0, 0.7, 4, Some(3)));
        assert_eq!(row_vec(&r, 0), vec![(0.9, 0), (0.7, 4), (0.5, 1)]);
        // Uncapped rows grow.
        let mut u = Rows::from_lists(vec![vec![], vec![(0.1, 7)]], None);
        assert_eq!(u.stride, 1);
        for (i, s) in [0.3, 0.2, 0.3, 0.9, 0.0].into_iter().enumerate() {
            assert!(u.insert(1, s, 10 + i as FrameId, None));
        }
        assert_eq!(
            row_vec(&u, 1),
            vec![
                (0.9, 13),
                (0.3, 10),
                (0.3, 12),
                (0.2, 11),
                (0.1, 7),
                (0.0, 14)
            ]
        );
        assert!(row_vec(&u, 0).is_empty());
    }

    #[test]
    fn forget_renumbers_the_frames_after_and_reports_what_changed() {
        let mut kl = KeptLists::default();
        // Three episodes of 2, 3 and 2 frames: ids 0-1, 2-4, 5-6.
        kl.push(
            Rows::from_lists(vec![vec![(0.9, 2), (0.8, 5)], vec![(0.7, 6)]], Some(4)),
            &[0.5, 1.0],
        );
        kl.push(
            Rows::from_lists(vec![vec![(0.9, 0)], vec![], vec![(0.6, 6)]], Some(4)),
            &[0.2, 0.6, 1.0],
        );
        kl.push(
            Rows::from_lists(vec![vec![(0.9, 3), (0.8, 1)], vec![(0.5, 0)]], Some(4)),
            &[0.4, 1.0],
        );
        assert_eq!(kl.id(1, 2), 4);
        assert_eq!(kl.time_label(kl.id(2, 1)), 1.0);
        let changed = kl.forget(1);
        assert_eq!(changed, vec![(0, vec![0]), (2, vec![0])]);
        assert_eq!(kl.frames(), 4);
        // Episode 2's frames are now 2-3.
        assert_eq!(kl.id(2, 0), 2);
        assert_eq!(kl.id(2, 1), 3);
        assert_eq!(kl.id(0, 1), 1);
        assert_eq!(row_vec(kl.rows(0).unwrap(), 0), vec![(0.8, 2)]);
        assert_eq!(row_vec(kl.rows(0).unwrap(), 1), vec![(0.7, 3)]);
        assert_eq!(row_vec(kl.rows(2).unwrap(), 0), vec![(0.8, 1)]);
        assert_eq!(kl.time_label(3), 1.0);
        assert_eq!(kl.time_label(2), 0.4);
        assert_eq!(kl.rows(1).unwrap().frames(), 0);
        // The next episode is numbered after the live frames.
        assert_eq!(kl.next_id(0), 4);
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
        assert_eq!(ok.time_label(ok.rows(0).unwrap().row(0).1[0]), 1.0);
        assert_eq!(ok.time_label(1), 1.0);
        // Episode 1 is not in the store any more: its frames are numbered, labels unknown.
        let gone = KeptLists::from_rows(rows.clone(), |s| (s == 0).then(|| &g[0][..]));
        assert!(gone.time_label(2).is_nan());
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
        bent[0].sim.pop();
        let err = KeptLists::check(&bent).unwrap_err();
        assert!(err.contains("malformed"), "{err}");
    }

    #[test]
    fn frames_fit_stops_at_32_bits() {
        assert!(frames_fit(MAX_TASK_FRAMES - 10, 10));
        assert!(!frames_fit(MAX_TASK_FRAMES - 10, 11));
        assert!(!frames_fit(usize::MAX, 1));
    }

    proptest! {
        /// The rows hold what the old per-frame lists held, insertion by insertion, capped
        /// or not, ties and ±0 included, and after capping.
        #[test]
        fn rows_match_the_vec_lists(
            ops in prop::collection::vec((0usize..3, prop::sample::select(vec![-0.0, 0.0, 0.25, 0.5, 0.5, 0.75, 1.0, -1.0])), 0..80),
            cap in prop::option::of(1usize..6),
            recap in 1usize..6,
        ) {
            let mut rows = Rows::from_lists(vec![Vec::new(); 3], cap);
            let mut lists: Vec<Vec<(f64, FrameId)>> = vec![Vec::new(); 3];
            for (i, (k, s)) in ops.into_iter().enumerate() {
                let a = rows.insert(k, s, i as FrameId, cap);
                let b = reference_insert(&mut lists[k], (s, i as FrameId), cap);
                prop_assert_eq!(a, b);
            }
            let bits = |l: &[(f64, FrameId)]| l.iter().map(|x| (x.0.to_bits(), x.1)).collect::<Vec<_>>();
            for (k, l) in lists.iter_mut().enumerate() {
                prop_assert_eq!(bits(&row_vec(&rows, k)), bits(l));
                l.truncate(recap);
            }
            rows.cap_to(recap);
            prop_assert!(rows.well_formed());
            for (k, l) in lists.iter().enumerate() {
                prop_assert_eq!(bits(&row_vec(&rows, k)), bits(l));
            }
        }
    }
}
