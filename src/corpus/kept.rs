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

use serde::{Deserialize, Serialize};
use std::cmp::Ordering;

use crate::correct::exact::dot_f64;
use crate::correct::matches::Slot;
use crate::vectors::EmbRef;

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

/// The key of a similarity, and its id word with the flag where the key is exact.
fn entry(sim: f64, id: FrameId) -> (f32, u32) {
    let key = sim as f32;
    let exact = f64::from(key).to_bits() == sim.to_bits();
    (key, if exact { id | EXACT } else { id })
}

/// The 16-bit key of a similarity in capped rows: `⌊(sim + 1)·2¹⁵⌋`, held to `0..=65535`
/// (NaN to 0). Monotone: a larger similarity never gets a smaller code (the sum, the exact
/// product by a power of two and the floor each preserve order), so codes that differ order
/// their similarities. Unit rows' similarities lie in `[-1, 1]`: the codes' step is 2⁻¹⁵
/// there, and everything from `1 - 2⁻¹⁵` up shares the top code.
pub(crate) fn code(sim: f64) -> u16 {
    let x = ((sim + 1.0) * 32768.0).floor();
    if x >= 65535.0 {
        u16::MAX
    } else if x > 0.0 {
        x as u16
    } else {
        0
    }
}

/// A lower bound on every similarity whose [`code`] is `q` (`-inf` for 0, which holds all
/// below). For `q ≥ 1`, `code(s) = q` means the rounded `s + 1` is at least `q·2⁻¹⁵`, so `s`
/// is at least that minus 1 minus the sum's rounding (≤ 2⁻⁵²); `q·2⁻¹⁵ − 1` is exact in f64
/// and 10⁻¹² is far more than that rounding.
fn code_floor(q: u16) -> f64 {
    if q == 0 {
        f64::NEG_INFINITY
    } else {
        f64::from(q) / 32768.0 - 1.0 - 1e-12
    }
}

/// The rows' keys, cell by cell.
#[derive(Debug, Clone, Serialize, Deserialize)]
enum Keys {
    /// The similarity rounded to f32, its exactness flagged in the id word ([`EXACT`]).
    F32(Vec<f32>),
    /// [`code`] of the similarity (capped rows; the flag is never set).
    Codes(Vec<u16>),
}

impl Default for Keys {
    fn default() -> Self {
        Keys::F32(Vec::new())
    }
}

impl Keys {
    fn len(&self) -> usize {
        match self {
            Keys::F32(k) => k.len(),
            Keys::Codes(k) => k.len(),
        }
    }

    /// `n` zero keys of the same kind.
    fn zeros(&self, n: usize) -> Keys {
        match self {
            Keys::F32(_) => Keys::F32(vec![0.0; n]),
            Keys::Codes(_) => Keys::Codes(vec![0; n]),
        }
    }

    /// How many of cells `range` (a sorted row) hold keys above `sim`'s: by `total_cmp` on
    /// f32 keys when `total`, else by `partial_cmp` (which ties -0 and +0).
    fn above(&self, range: std::ops::Range<usize>, sim: f64, total: bool) -> usize {
        match self {
            Keys::F32(k) => {
                let key = sim as f32;
                k[range].partition_point(|x| {
                    if total {
                        x.total_cmp(&key) == Ordering::Greater
                    } else {
                        x.partial_cmp(&key) == Some(Ordering::Greater)
                    }
                })
            }
            Keys::Codes(k) => {
                let c = code(sim);
                k[range].partition_point(|&x| x > c)
            }
        }
    }

    /// How cell `at`'s key orders against `sim`'s, as [`Keys::above`] compares them: `None`
    /// (f32 NaN) or `Equal` where only the exact similarities can say.
    fn cmp_at(&self, at: usize, sim: f64, total: bool) -> Option<Ordering> {
        match self {
            Keys::F32(k) => {
                let key = sim as f32;
                if total {
                    Some(k[at].total_cmp(&key))
                } else {
                    k[at].partial_cmp(&key)
                }
            }
            Keys::Codes(k) => Some(k[at].cmp(&code(sim))),
        }
    }

    /// Cell `at`'s key for `sim` (and `id`), and the id word to go with it.
    fn put(&mut self, at: usize, sim: f64, id: FrameId) -> u32 {
        match self {
            Keys::F32(k) => {
                let (key, word) = entry(sim, id);
                k[at] = key;
                word
            }
            Keys::Codes(k) => {
                k[at] = code(sim);
                id
            }
        }
    }

    /// Moves cells `from` one place on (the cell after them is overwritten).
    fn shift(&mut self, from: std::ops::Range<usize>) {
        let to = from.start + 1;
        match self {
            Keys::F32(k) => k.copy_within(from, to),
            Keys::Codes(k) => k.copy_within(from, to),
        }
    }

    /// Copies cell `from` to cell `to`.
    fn copy_cell(&mut self, from: usize, to: usize) {
        match self {
            Keys::F32(k) => k[to] = k[from],
            Keys::Codes(k) => k[to] = k[from],
        }
    }

    /// Copies `self`'s cells `from` into `out`'s from `to` on (keys of one kind).
    fn copy_into(&self, from: std::ops::Range<usize>, out: &mut Keys, to: usize) {
        let n = from.len();
        match (self, out) {
            (Keys::F32(a), Keys::F32(b)) => b[to..to + n].copy_from_slice(&a[from]),
            (Keys::Codes(a), Keys::Codes(b)) => b[to..to + n].copy_from_slice(&a[from]),
            _ => debug_assert!(false, "keys of two kinds"),
        }
    }

    /// A lower bound on cell `at`'s similarity, given its id word.
    fn floor(&self, at: usize, word: u32) -> f64 {
        match self {
            Keys::F32(k) => f64::from(if word & EXACT != 0 {
                k[at]
            } else {
                k[at].next_down()
            }),
            Keys::Codes(k) => code_floor(k[at]),
        }
    }

    /// Cell `at`'s similarity, where its key is it (an f32 key flagged exact).
    fn exact(&self, at: usize, word: u32) -> Option<f64> {
        match self {
            Keys::F32(k) if word & EXACT != 0 => Some(f64::from(k[at])),
            _ => None,
        }
    }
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

impl From<RowsF32> for Rows {
    /// The same rows, f32 keys kept (they cannot become codes without every similarity).
    fn from(r: RowsF32) -> Rows {
        Rows {
            stride: r.stride,
            len: r.len,
            keys: Keys::F32(r.key),
            id: r.id,
            best: r.best,
        }
    }
}

impl Rows {
    /// `n` empty rows of room `stride`, keyed like `like`.
    fn empty(n: usize, stride: usize, like: &Keys) -> Self {
        Rows {
            stride,
            len: vec![0; n],
            keys: like.zeros(n * stride),
            id: vec![0; n * stride],
            best: vec![f64::NEG_INFINITY; n],
        }
    }

    /// Rows from one list per frame of exact similarities, each in ingest order of its
    /// representatives' episodes: sorted stably by similarity (so ties keep that order) and,
    /// with a cap, cut to it. Capped rows get room for exactly the cap, and 16-bit keys
    /// ([`code`]): their similarities must be ones [`exact_sim`] recomputes (module docs).
    pub(crate) fn from_lists(mut lists: Vec<Vec<(f64, FrameId)>>, cap: Option<usize>) -> Self {
        for l in &mut lists {
            l.sort_by(|x, y| y.0.total_cmp(&x.0));
            if let Some(c) = cap {
                l.truncate(c);
            }
        }
        let stride = cap.unwrap_or_else(|| lists.iter().map(Vec::len).max().unwrap_or(0));
        let like = match cap {
            Some(_) => Keys::Codes(Vec::new()),
            None => Keys::F32(Vec::new()),
        };
        let mut rows = Rows::empty(lists.len(), stride, &like);
        for (k, l) in lists.iter().enumerate() {
            let s = k * stride;
            for (i, &(sim, id)) in l.iter().enumerate() {
                rows.id[s + i] = rows.keys.put(s + i, sim, id);
            }
            rows.len[k] = l.len() as u32;
            rows.best[k] = l.first().map_or(f64::NEG_INFINITY, |e| e.0);
        }
        rows
    }

    /// Frames (rows).
    pub(crate) fn frames(&self) -> usize {
        self.len.len()
    }

    /// Frame `k`'s representatives' ids, best first.
    pub(crate) fn ids(&self, k: usize) -> impl Iterator<Item = FrameId> + '_ {
        let s = k * self.stride;
        self.id[s..s + self.len[k] as usize]
            .iter()
            .map(|w| w & !EXACT)
    }

    /// Whether frame `k`'s best similarity is its first entry's, recomputed by `exact`
    /// where the key is rounded (a check for debug builds: it proves the rescores give the
    /// bits the pairs gave).
    pub(crate) fn best_is_exact(&self, k: usize, exact: &mut dyn FnMut(FrameId) -> f64) -> bool {
        let s = k * self.stride;
        if self.len[k] == 0 {
            return self.best[k] == f64::NEG_INFINITY;
        }
        self.exact_at(s, exact).to_bits() == self.best[k].to_bits()
    }

    /// Frame `k`'s best kept similarity (`-inf` if none).
    #[cfg(test)]
    pub(crate) fn best(&self, k: usize) -> f64 {
        self.best[k]
    }

    /// Every frame's best similarity (`-inf`: none), by frame: what the stats' coverage is
    /// read off.
    pub(crate) fn bests(&self) -> &[f64] {
        &self.best
    }

    /// The exact similarity of entry `at` (a cell), from its key when that is exact, else
    /// from `exact` (given the entry's id).
    fn exact_at(&self, at: usize, exact: &mut dyn FnMut(FrameId) -> f64) -> f64 {
        let w = self.id[at];
        self.keys.exact(at, w).unwrap_or_else(|| exact(w & !EXACT))
    }

    /// How many of frame `k`'s representatives reach `rho` (a prefix, the row being
    /// sorted). `exact` gives the exact similarity of frame `k` and an id.
    pub(crate) fn reach(&self, k: usize, rho: f64, exact: &mut dyn FnMut(FrameId) -> f64) -> usize {
        let (s, l) = (k * self.stride, self.len[k] as usize);
        let mut at = self.keys.above(s..s + l, rho, false);
        while at < l
            && self.keys.cmp_at(s + at, rho, false) == Some(Ordering::Equal)
            && self.exact_at(s + at, exact) >= rho
        {
            at += 1;
        }
        at
    }

    /// A lower bound on the similarity a new representative must beat to enter frame `k`'s
    /// list once it holds `cap` entries (`-inf` while it holds fewer): the last key, the f32
    /// below it where the key is rounded, or the least similarity of the last code.
    pub(crate) fn floor(&self, k: usize, cap: usize) -> f64 {
        let l = self.len[k] as usize;
        if l >= cap && l > 0 {
            let at = k * self.stride + l - 1;
            self.keys.floor(at, self.id[at])
        } else {
            f64::NEG_INFINITY
        }
    }

    /// Puts a representative of frame `k` with exact similarity `sim` at its place: after
    /// every entry at least as similar (its episode is the newest in the list, as episodes
    /// are added in ingest order). With a cap the list is then cut to it. Returns whether
    /// the list changed (not when a full list's entries are all at least as similar, by
    /// `>=`: +0 does not displace -0, as the pairs' floors compare). `exact` gives the exact
    /// similarity of frame `k` and an id, for entries whose key ties `sim`'s.
    pub(crate) fn insert(
        &mut self,
        k: usize,
        sim: f64,
        id: FrameId,
        cap: Option<usize>,
        exact: &mut dyn FnMut(FrameId) -> f64,
    ) -> bool {
        let l = self.len[k] as usize;
        let s = k * self.stride;
        if cap.is_some_and(|c| l >= c && l > 0) {
            let last = s + l - 1;
            let full_of_better = match self.keys.cmp_at(last, sim, false) {
                Some(Ordering::Greater) => true,
                Some(Ordering::Less) => false,
                _ => self.exact_at(last, exact) >= sim,
            };
            if full_of_better {
                return false;
            }
        }
        let mut at = self.keys.above(s..s + l, sim, true);
        while at < l
            && self.keys.cmp_at(s + at, sim, true) == Some(Ordering::Equal)
            && self.exact_at(s + at, exact).total_cmp(&sim) != Ordering::Less
        {
            at += 1;
        }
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
        self.keys.shift(s + at..s + new_len - 1);
        self.id.copy_within(s + at..s + new_len - 1, s + at + 1);
        self.id[s + at] = self.keys.put(s + at, sim, id);
        self.len[k] = new_len as u32;
        if at == 0 {
            self.best[k] = sim;
        }
        true
    }

    /// Lays the rows out again with room `stride` (at least their longest row).
    fn restride(&mut self, stride: usize) {
        let mut out = Rows::empty(self.frames(), stride, &self.keys);
        for k in 0..self.frames() {
            let (from, l) = (k * self.stride, self.len[k] as usize);
            self.keys
                .copy_into(from..from + l, &mut out.keys, k * stride);
            out.id[k * stride..k * stride + l].copy_from_slice(&self.id[from..from + l]);
            out.len[k] = self.len[k];
        }
        out.best = std::mem::take(&mut self.best);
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
    /// frames whose lists lost an entry. `exact` gives the exact similarity of a frame and
    /// a (renumbered) id, for a row that lost its first entry.
    fn remove_ids(
        &mut self,
        lo: FrameId,
        hi: FrameId,
        exact: &mut dyn FnMut(usize, FrameId) -> f64,
    ) -> Vec<u32> {
        let shift = hi - lo;
        let mut changed = Vec::new();
        for k in 0..self.frames() {
            let (s, l) = (k * self.stride, self.len[k] as usize);
            let first_gone = l > 0 && (lo..hi).contains(&(self.id[s] & !EXACT));
            let mut w = 0;
            for r in 0..l {
                let (word, id) = (self.id[s + r], self.id[s + r] & !EXACT);
                if (lo..hi).contains(&id) {
                    continue;
                }
                let id = if id >= hi { id - shift } else { id };
                self.id[s + w] = id | (word & EXACT);
                self.keys.copy_cell(s + r, s + w);
                w += 1;
            }
            if w != l {
                self.len[k] = w as u32;
                if w == 0 {
                    self.best[k] = f64::NEG_INFINITY;
                } else if first_gone {
                    self.best[k] = self.exact_at(s, &mut |id| exact(k, id));
                }
                changed.push(k as u32);
            }
        }
        changed
    }

    /// Whether the layout is consistent (for rows read back from a checkpoint).
    fn well_formed(&self) -> bool {
        let cells = self.frames().checked_mul(self.stride);
        cells == Some(self.keys.len())
            && cells == Some(self.id.len())
            && self.best.len() == self.frames()
            && self.len.iter().all(|&l| l as usize <= self.stride)
    }

    /// Every held representative's id.
    fn all_ids(&self) -> impl Iterator<Item = FrameId> + '_ {
        (0..self.frames()).flat_map(|k| self.ids(k))
    }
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
