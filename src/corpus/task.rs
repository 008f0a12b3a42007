//! A task inside the writer: its members (episodes with their derived labels), its match
//! state, its graphs and bounds.

use super::*;

/// Above this many frames carrying `progress_true`, a task's ground-truth Spearmans (which
/// rank every frame) are computed on each write over an even sample of its episodes; the
/// stats say over how many frames (`spearman_frames`). ~20 ms of sorting here.
pub(super) const GROUND_TRUTH_RANK_FRAMES: usize = 100_000;

impl Member {
    /// Its labels as the metrics read them; `best_kept` is its frames' best kept similarities
    /// (its kept rows' [`Rows::bests`]).
    pub(super) fn metrics_view<'a>(&'a self, best_kept: &'a [f64]) -> metrics::EpisodeView<'a> {
        metrics::EpisodeView {
            g: &self.g,
            corrected: &self.corrected,
            advantage: &self.advantage,
            num_matches: &self.num_matches,
            best_kept,
            best_any: None,
            progress_true: self.episode.progress_true.as_deref(),
        }
    }

    /// A member whose labels are not computed yet (its frames are then marked dirty).
    pub(super) fn new(stored: StoredEpisode) -> Self {
        let info = Arc::new(info_of(&stored));
        let StoredEpisode { seq, episode, .. } = stored;
        let n = episode.len();
        let g: Arc<[f64]> = episode.time_labels().into();
        Member {
            frame_index: episode.frame_index.as_slice().into(),
            corrected: Arc::clone(&g),
            num_matches: vec![0; n].into(),
            advantage: vec![0.0; n].into(),
            positive: vec![false; n].into(),
            sums: metrics::EpisodeSums::default(),
            episode,
            g,
            seq,
            info,
        }
    }
}

impl TaskState {
    pub(super) fn view(&self, slot: Slot) -> Option<EpisodeView<'_>> {
        view_of(&self.members, slot)
    }

    /// Marks every live frame dirty: the next publish relabels the whole task.
    pub(super) fn all_dirty(&mut self) {
        for (slot, m) in self.members.iter().enumerate() {
            if let Some(m) = m {
                self.dirty
                    .insert(slot as Slot, (0..m.g.len() as u32).collect());
            }
        }
    }

    /// Drops episode `slot` from the match state: every frame it served loses that
    /// representative (the others keep their order) and is marked dirty; its graph points
    /// become tombstones. Returns its member, if it was still there.
    pub(super) fn forget(&mut self, slot: Slot) -> Option<Member> {
        self.index_pending();
        let members = &self.members;
        let vectors = |s: Slot| vectors_of(members, s);
        for (other, frames) in self.kept.forget(slot, &vectors) {
            self.dirty.entry(other).or_default().extend(frames);
        }
        if let Some(index) = self.index.as_mut() {
            // Tombstoned now; bands with enough dead points are rebuilt from the live ones.
            index.remove_episode(slot);
        }
        if let Some(rows) = self
            .bounds
            .as_mut()
            .and_then(|b| b.rows.get_mut(slot as usize))
        {
            *rows = None;
        }
        let m = self.members.get_mut(slot as usize)?.take()?;
        self.order.remove(&m.seq);
        self.frames -= m.g.len();
        self.dirty.remove(&slot);
        self.dirty_episodes.remove(&slot);
        Some(m)
    }
}

pub(super) fn episode_of(members: &[Option<Member>], slot: Slot) -> Option<Arc<Episode>> {
    Some(Arc::clone(&members.get(slot as usize)?.as_ref()?.episode))
}

impl TaskState {
    /// Fits the bound basis (`d` directions) on the live episodes and computes the bound
    /// rows of each: at the switch to hnsw and after a checkpoint's load. Which basis is
    /// fitted changes only how many products a write skips, never its result.
    pub(super) fn fit_bounds(&mut self, d: usize, fit_frames: usize) {
        let live: Vec<(Slot, EpisodeView<'_>)> = self
            .order
            .values()
            .filter_map(|&s| Some((s, self.view(s)?)))
            .collect();
        let views: Vec<EpisodeView<'_>> = live.iter().map(|(_, v)| *v).collect();
        let bounds = BoundBasis::fit(&views, d, fit_frames).map(|basis| {
            let mut rows: Vec<Option<BoundRows>> = Vec::new();
            rows.resize_with(self.members.len(), || None);
            let made: Vec<(Slot, BoundRows)> = live
                .par_iter()
                .map(|(s, v)| (*s, basis.rows(v.embeddings, v.dim)))
                .collect();
            for (s, r) in made {
                rows[s as usize] = Some(r);
            }
            TaskBounds { basis, rows }
        });
        self.bounds = bounds;
    }

    /// Puts the episodes added since the last write in the graphs.
    pub(super) fn index_pending(&mut self) {
        let pending = std::mem::take(&mut self.unindexed);
        if let Some(index) = self.index.as_mut() {
            for slot in pending {
                if let Some(m) = self.members.get(slot as usize).and_then(Option::as_ref) {
                    index.insert_episode(slot, EpisodeView::of(&m.episode, &m.g), Some(&m.episode));
                }
            }
        }
    }

    /// Swaps in the band graphs rebuilt in the background since the last write.
    pub(super) fn poll_rebuilds(&mut self) {
        if let Some(index) = self.index.as_mut() {
            index.poll_rebuilds();
        }
    }
}

/// A member's vectors as held, and their dimension (for the kept lists' exact rescores).
pub(super) fn vectors_of(members: &[Option<Member>], slot: Slot) -> Option<(EmbRef<'_>, usize)> {
    view_of(members, slot).map(|v| (v.embeddings, v.dim))
}

pub(super) fn view_of(members: &[Option<Member>], slot: Slot) -> Option<EpisodeView<'_>> {
    members
        .get(slot as usize)?
        .as_ref()
        .map(|m| EpisodeView::of(&m.episode, &m.g))
}

/// With the hnsw engine a frame keeps its best `m + ⌈m/4⌉` representatives, not all of
/// them: at 10^4 episodes all of them would be most of the memory. The labels use the first
/// `m`; the rest are there so that deletions rarely leave a frame short of `m` (it takes
/// `⌈m/4⌉ + 1` deleted episodes among one frame's kept ones: 7 of its best 30 at m = 24).
/// Until this version it kept `2m`, a fifth of the raw f16 vectors more at 10^3 episodes
/// (bench/RESULTS.md); lists loaded from such a checkpoint are cut to this.
pub(crate) fn kept_cap(m: usize) -> usize {
    let m = m.max(1);
    m + m.div_ceil(4)
}
