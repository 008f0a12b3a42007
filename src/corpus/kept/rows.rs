//! The rows of kept representatives: their keys (an f32 similarity, or a 16-bit code in
//! capped rows), the order and the searches over them, inserting and cutting.

use super::*;

/// The key of a similarity, and its id word with the flag where the key is exact.
pub(super) fn entry(sim: f64, id: FrameId) -> (f32, u32) {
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
pub(super) fn code_floor(q: u16) -> f64 {
    if q == 0 {
        f64::NEG_INFINITY
    } else {
        f64::from(q) / 32768.0 - 1.0 - 1e-12
    }
}

impl Default for Keys {
    fn default() -> Self {
        Keys::F32(Vec::new())
    }
}

impl Keys {
    pub(super) fn len(&self) -> usize {
        match self {
            Keys::F32(k) => k.len(),
            Keys::Codes(k) => k.len(),
        }
    }

    /// `n` zero keys of the same kind.
    pub(super) fn zeros(&self, n: usize) -> Keys {
        match self {
            Keys::F32(_) => Keys::F32(vec![0.0; n]),
            Keys::Codes(_) => Keys::Codes(vec![0; n]),
        }
    }

    /// How many of cells `range` (a sorted row) hold keys above `sim`'s: by `total_cmp` on
    /// f32 keys when `total`, else by `partial_cmp` (which ties -0 and +0).
    pub(super) fn above(&self, range: std::ops::Range<usize>, sim: f64, total: bool) -> usize {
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
    pub(super) fn cmp_at(&self, at: usize, sim: f64, total: bool) -> Option<Ordering> {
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
    pub(super) fn put(&mut self, at: usize, sim: f64, id: FrameId) -> u32 {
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
    pub(super) fn shift(&mut self, from: std::ops::Range<usize>) {
        let to = from.start + 1;
        match self {
            Keys::F32(k) => k.copy_within(from, to),
            Keys::Codes(k) => k.copy_within(from, to),
        }
    }

    /// Copies cell `from` to cell `to`.
    pub(super) fn copy_cell(&mut self, from: usize, to: usize) {
        match self {
            Keys::F32(k) => k[to] = k[from],
            Keys::Codes(k) => k[to] = k[from],
        }
    }

    /// Copies `self`'s cells `from` into `out`'s from `to` on (keys of one kind).
    pub(super) fn copy_into(&self, from: std::ops::Range<usize>, out: &mut Keys, to: usize) {
        let n = from.len();
        match (self, out) {
            (Keys::F32(a), Keys::F32(b)) => b[to..to + n].copy_from_slice(&a[from]),
            (Keys::Codes(a), Keys::Codes(b)) => b[to..to + n].copy_from_slice(&a[from]),
            _ => debug_assert!(false, "keys of two kinds"),
        }
    }

    /// A lower bound on cell `at`'s similarity, given its id word.
    pub(super) fn floor(&self, at: usize, word: u32) -> f64 {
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
    pub(super) fn exact(&self, at: usize, word: u32) -> Option<f64> {
        match self {
            Keys::F32(k) if word & EXACT != 0 => Some(f64::from(k[at])),
            _ => None,
        }
    }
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
    pub(super) fn empty(n: usize, stride: usize, like: &Keys) -> Self {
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
    pub(super) fn exact_at(&self, at: usize, exact: &mut dyn FnMut(FrameId) -> f64) -> f64 {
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
    pub(super) fn restride(&mut self, stride: usize) {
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
    pub(super) fn remove_ids(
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
    pub(super) fn well_formed(&self) -> bool {
        let cells = self.frames().checked_mul(self.stride);
        cells == Some(self.keys.len())
            && cells == Some(self.id.len())
            && self.best.len() == self.frames()
            && self.len.iter().all(|&l| l as usize <= self.stride)
    }

    /// Every held representative's id.
    pub(super) fn all_ids(&self) -> impl Iterator<Item = FrameId> + '_ {
        (0..self.frames()).flat_map(|k| self.ids(k))
    }
}
