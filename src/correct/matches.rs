//! Per-frame match state that grows and shrinks one episode at a time.
//!
//! Each frame keeps *every* kept representative (one per other episode that reaches `ρ`), not
//! just the top `m`: a frame's representative in episode `e` depends on `e` alone, so adding an
//! episode adds one entry per frame and deleting one removes it, with no recomputation, capped
//! or not. The cap is applied when the corrected label is read.

use super::exact::PairMatches;

/// Slot of an episode within its task's state: stable while the episode is stored.
pub type Slot = u32;

/// A kept representative of a frame in another episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    pub episode: Slot,
    /// Stored frame index within that episode.
    pub k: u32,
    pub sim: f64,
}

/// The matches and best similarities of every frame of one task.
#[derive(Debug, Clone, Default)]
pub struct MatchState {
    /// `frames[slot][k]`: the kept representatives of frame `k` of episode `slot`.
    frames: Vec<Vec<Vec<Match>>>,
    /// Best cross-episode f32 similarity per frame regardless of band (tracked when asked;
    /// a maximum, so it does not shrink on deletion).
    best_any: Vec<Vec<f32>>,
    live: Vec<bool>,
}

impl MatchState {
    /// Makes room for an episode of `n` frames in `slot` (slots may be sparse).
    pub fn insert_episode(&mut self, slot: Slot, n: usize) {
        let s = slot as usize;
        if self.frames.len() <= s {
            self.frames.resize_with(s + 1, Vec::new);
            self.best_any.resize_with(s + 1, Vec::new);
            self.live.resize(s + 1, false);
        }
        self.frames[s] = vec![Vec::new(); n];
        self.best_any[s] = vec![f32::NEG_INFINITY; n];
        self.live[s] = true;
    }

    /// Records the outcome of matching `a` against `b` into both episodes' frames.
    pub fn add_pair(&mut self, a: Slot, b: Slot, pair: &PairMatches) {
        self.add_direction(a, b, &pair.a_in_b, &pair.a_best_any);
        self.add_direction(b, a, &pair.b_in_a, &pair.b_best_any);
    }

    fn add_direction(
        &mut self,
        query: Slot,
        other: Slot,
        reps: &[Option<super::exact::Rep>],
        best_any: &[f32],
    ) {
        let q = query as usize;
        for (k, rep) in reps.iter().enumerate() {
            if let Some(r) = rep {
                self.frames[q][k].push(Match {
                    episode: other,
                    k: r.k,
                    sim: r.sim,
                });
            }
        }
        for (dst, &s) in self.best_any[q].iter_mut().zip(best_any) {
            *dst = dst.max(s);
        }
    }

    /// Removes an episode: its own frames, and its entry from every frame it served.
    /// `best_any` is not shrunk: a caller that reports band-free coverage recomputes it.
    pub fn remove_episode(&mut self, slot: Slot) {
        let s = slot as usize;
        if s >= self.frames.len() {
            return;
        }
        self.frames[s].clear();
        self.best_any[s].clear();
        self.live[s] = false;
        for frames in &mut self.frames {
            for m in frames.iter_mut() {
                m.retain(|x| x.episode != slot);
            }
        }
    }

    /// The kept representatives of frame `k` of episode `slot`.
    pub fn matches(&self, slot: Slot, k: usize) -> &[Match] {
        &self.frames[slot as usize][k]
    }

    /// Each frame's best kept similarity (`-inf` where nothing was kept): its best in-band
    /// cross-episode similarity wherever that reaches the keep threshold.
    pub fn best_kept(&self, slot: Slot) -> Vec<f64> {
        self.frames[slot as usize]
            .iter()
            .map(|m| m.iter().map(|x| x.sim).fold(f64::NEG_INFINITY, f64::max))
            .collect()
    }

    /// Best similarity regardless of band of each frame of `slot`.
    pub fn best_any(&self, slot: Slot) -> &[f32] {
        &self.best_any[slot as usize]
    }

    /// Slots of stored episodes, ascending.
    pub fn slots(&self) -> impl Iterator<Item = Slot> + '_ {
        self.live
            .iter()
            .enumerate()
            .filter(|(_, &l)| l)
            .map(|(s, _)| s as Slot)
    }
}

/// The matches a frame uses: those reaching `ρ`, all of them or with a cap the `m` most
/// similar (ties: the earlier-ingested episode, i.e. smaller `rank`), in a deterministic order.
pub fn used_matches(
    matches: &[Match],
    rho: f64,
    top_m: Option<usize>,
    rank: impl Fn(Slot) -> u64,
) -> Vec<Match> {
    let mut used: Vec<Match> = matches.iter().filter(|m| m.sim >= rho).copied().collect();
    used.sort_by(|x, y| {
        y.sim
            .total_cmp(&x.sim)
            .then_with(|| rank(x.episode).cmp(&rank(y.episode)))
    });
    if let Some(m) = top_m {
        used.truncate(m);
    }
    used
}

/// SPEC §2's corrected progress, the one place it is computed: `labels` are the time labels
/// of a frame's matches, most similar first (ties broken), of which the first `reach` reach
/// ρ; the frame uses the first `min(reach, m)` and its corrected progress is their mean,
/// summed in that order, or its own time label `own_g` when it uses none. Returns it and how
/// many it used. The batch engine, the service's writer and the matches view call this.
pub fn corrected_from_ranked(
    own_g: f64,
    reach: usize,
    top_m: Option<usize>,
    labels: impl Iterator<Item = f64>,
) -> (f64, usize) {
    let n = top_m.map_or(reach, |m| reach.min(m));
    if n == 0 {
        return (own_g, 0);
    }
    (labels.take(n).sum::<f64>() / n as f64, n)
}

/// Corrected progress of a frame from the matches it uses (SPEC §2): see
/// [`corrected_from_ranked`]. `g_of(slot, k)` gives a match's time label.
pub fn corrected(own_g: f64, used: &[Match], g_of: impl Fn(Slot, u32) -> f64) -> f64 {
    corrected_from_ranked(
        own_g,
        used.len(),
        None,
        used.iter().map(|m| g_of(m.episode, m.k)),
    )
    .0
}

/// The matches a frame uses under `params`, options beyond the paper included: those reaching
/// `ρ`, then (with `δ`) those within `δ` of the best of them, then (with a cap) the `m` most
/// similar. With every option off it is [`used_matches`].
pub fn select_matches(
    matches: &[Match],
    params: &crate::model::Params,
    rank: impl Fn(Slot) -> u64,
) -> Vec<Match> {
    let mut used = used_matches(matches, params.rho, None, rank);
    if let (Some(d), Some(best)) = (params.refine.delta, used.first().map(|m| m.sim)) {
        used.retain(|m| m.sim >= best - d);
    }
    if let Some(m) = params.top_m {
        used.truncate(m);
    }
    used
}

/// Corrected progress with an optional temperature: weights `exp((s − s_max) / T)` over the
/// used matches instead of the plain mean. Without one it is [`corrected`].
pub fn corrected_weighted(
    own_g: f64,
    used: &[Match],
    temperature: Option<f64>,
    g_of: impl Fn(Slot, u32) -> f64,
) -> f64 {
    let Some(t) = temperature else {
        return corrected(own_g, used, g_of);
    };
    let Some(s_max) = used.iter().map(|m| m.sim).reduce(f64::max) else {
        return own_g;
    };
    let (mut num, mut den) = (0.0, 0.0);
    for m in used {
        let w = ((m.sim - s_max) / t).exp();
        num += w * g_of(m.episode, m.k);
        den += w;
    }
    num / den
}
