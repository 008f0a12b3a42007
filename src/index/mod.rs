//! Approximate nearest neighbours for the `hnsw` engine: one hnsw_rs graph per time band of a
//! task, over a low-dimensional projection of the embeddings.
//!
//! What the graphs are for: nominating, for a new episode, the earlier episodes that can hold
//! representatives of its frames (and, by the symmetry of similarity, the earlier frames for
//! which the new episode is now a representative). The nominated pairs are then matched by the
//! exact pair engine ([`crate::correct::exact::match_pair`]) on the full vectors, in both
//! directions. So a representative, once its episode is nominated, is exactly SPEC's —
//! argmax, ties, ρ — and the only error of this engine is an episode that should have been
//! among a frame's top `m` and was not nominated. That error is measured (`urvc bench
//! agreement`), not assumed.
//!
//! Why bands: a frame's candidates lie within `τ` of its time label. Each frame is inserted
//! into the graph of its own band (bands are narrower than `τ`), and a query searches only the
//! bands that overlap `[g − τ, g + τ]`, keeping hits inside the exact band. A filter inside one
//! task-wide graph would disable hnsw_rs's early exit (see RECIPES), per-band graphs do not.
//!
//! Why the breadth adapts: neighbours of a frame are mostly neighbouring frames of a few very
//! similar episodes. A query asks each overlapping band for `c` neighbours (`c` = episodes
//! wanted per query frame) and doubles that until it has seen `c` distinct live episodes, the
//! bands are exhausted, or the farthest neighbours can no longer reach the keep threshold (a
//! projected distance bounds the similarity from above, see [`crate::correct::projection`]).
//!
//! Deletion: hnsw_rs cannot delete. A deleted episode's points stay in the graphs as
//! tombstones, filtered out of every result; a band whose dead share passes
//! [`IndexParams::rebuild_dead_share`] is rebuilt from the live episodes on a background
//! thread (at 10^4 episodes a band holds ~10^5 points: a minute of inserts the writer must
//! not wait for). Meanwhile the old graph keeps serving, tombstones filtered, and frames
//! inserted into it are also queued for the new one; the writer swaps the new graph in at
//! its next write once it is ready ([`TaskIndex::poll_rebuilds`]), and a checkpoint waits
//! for every rebuild in flight ([`TaskIndex::finish_rebuilds`]).
//!
//! One file, though long: the graph settings, the band graphs and the nomination share the
//! band layout and the task's vector table; the parts that stand alone have their own files
//! (persist, rows, engine, agreement).

pub mod agreement;
pub mod engine;
pub mod persist;
pub mod rows;

use std::collections::{HashMap, HashSet};
use std::sync::mpsc;
use std::sync::Arc;

use hnsw_rs::hnsw::Hnsw;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::correct::exact::{in_band, EpisodeView};
use crate::correct::matches::Slot;
pub use crate::correct::projection::{fit_on_sample, Projection};
use crate::model::Episode;
use crate::vectors::EmbRef;
pub use engine::{correct_corpus, correct_task, Engine, EngineKind, DEFAULT_HNSW_TOP_M};
use rows::{key, with_query, OwnedRows, Rows, SharedL2, VectorTable, QUERY};

/// How the graphs are built and searched. Defaults measured with `urvc-bench agreement`
/// (bench/RESULTS.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IndexParams {
    /// Width of a time band in normalised time (bands narrower than `τ`).
    pub band_width: f64,
    /// Principal components the graphs are built on; 0 (the default) or at least the
    /// dimension: none, the graphs get the vectors as they are. Measured on synthetic
    /// corpora whose per-episode appearance is full-rank, a projection to 64–256 components
    /// loses a quarter of the representatives (bench/RESULTS.md); embeddings whose variance
    /// lies in few directions can afford one.
    pub proj_dim: usize,
    /// hnsw_rs `max_nb_connection` (M).
    pub links: usize,
    /// hnsw_rs `ef_construction`.
    pub ef_construction: usize,
    /// hnsw_rs `ef` at search (at least the number of neighbours asked for).
    pub ef_search: usize,
    /// Candidate episodes each query frame nominates (`c`; at least the cap `m`).
    pub episodes_per_query: usize,
    /// Neighbours asked of a far band: one whose every frame lies more than `near_radius`
    /// from the query frame (in the outer part of its `[g − τ, g + τ]` window). Such bands
    /// hold few of a query's nearest episodes, as similar frames lie close in time, but cost
    /// a full search each; 0 skips them. `episodes_per_query` or more asks them as much as
    /// the near bands.
    pub far_neighbours: usize,
    /// How close (normalised time) to a query frame a band must reach to be asked for the
    /// full `episodes_per_query`; see `far_neighbours`.
    pub near_radius: f64,
    /// Every `query_stride`-th frame of a new episode is a query (and its last frame):
    /// neighbouring frames nominate the same episodes.
    pub query_stride: usize,
    /// How far (normalised time) from a query frame that nominated an earlier episode the
    /// new episode's frames are matched against it. A nominated pair is matched on the new
    /// episode's window `[min g_q − r, max g_q + r]` over its nominating query frames `q`,
    /// not on all its frames: the frames far from every nominating query rarely have that
    /// episode among their top m. 1 matches whole episodes.
    pub match_radius: f64,
    /// An earlier episode is matched only when at least this many query frames nominated
    /// it, or one query ranked it among its `sure_rank` nearest: an episode nominated once,
    /// at the edge of a single query's `c` nearest, seldom has a frame in the top m of
    /// either episode. 1 matches every nominated episode.
    pub min_nominations: usize,
    /// With `min_nominations` above 1: an episode that some query ranks among its first
    /// `sure_rank` nominations is matched however few queries nominated it (0: none is).
    pub sure_rank: usize,
    /// Every `insert_stride`-th frame of an episode is put in the graphs (and its last one):
    /// the graphs nominate episodes, and an episode's neighbouring frames are near-duplicates,
    /// so indexing fewer of them costs little recall and saves insert and search time.
    pub insert_stride: usize,
    /// Frames sampled (evenly) to fit the projection.
    pub fit_frames: usize,
    /// A band is rebuilt once this share of its points belongs to deleted episodes.
    pub rebuild_dead_share: f64,
}

impl Default for IndexParams {
    fn default() -> Self {
        IndexParams {
            band_width: 0.2,
            proj_dim: 0,
            // 8 rather than 12: a third fewer links (hnsw_rs holds an `Arc` per link), recall
            // 0.9739 against 0.9751 at 1,000 episodes (bench/RESULTS.md, hnsw agreement).
            links: 8,
            // 32 rather than 48: the same recall at 1,000 episodes (0.9742 against 0.9744 in
            // f16), 3% less time (bench/RESULTS.md, hnsw agreement).
            ef_construction: 32,
            ef_search: 64,
            // At 1,000 episodes 32 nominations per query frame reached a recall of 0.932
            // and 64 reached 0.975 (target 0.95; bench/RESULTS.md). 56 with every 8th frame
            // indexed: see `insert_stride`.
            episodes_per_query: 56,
            // 0: at 1,000 episodes skipping the far bands left the pairs matched, the recall
            // and the label error as they were (0.802 / 0.9879 / 0.00061 against 0.800 /
            // 0.9878 / 0.00061), and at ~1,500 episodes a fifth of the searches held 0.8% of
            // the nominations; a tenth less search time (bench/RESULTS.md, hnsw agreement).
            far_neighbours: 0,
            near_radius: 0.2,
            query_stride: 3,
            // Whole episodes: at 300 episodes a radius of 0.2 / 0.1 / 0.05 cost 0.03 / 0.05 /
            // 0.06 of recall (bench/RESULTS.md), which the recall target cannot spare.
            // Checkpoint manifests and recorded stats from before the key read as 1.
            match_radius: 1.0,
            // 1: 2 matched 35% fewer pairs at 2,000 episodes, but doubled the label error
            // there (0.0011 -> 0.0025, `urvc audit`) and left 0.0066 at 10^4, above the 0.005
            // target (bench/RESULTS.md, the write path at scale).
            min_nominations: 1,
            sure_rank: 0,
            // 6 rather than 2 or 3: half the points, and a query's nearest frames then span
            // more distinct episodes, so recall rose (at 1,000 episodes, f16: 0.9744 at 3,
            // 0.9839 at 6; at 2,000 the label error fell from 0.0015 to 0.0011;
            // bench/RESULTS.md, hnsw agreement). 8 with 56 nominations rather than 6 with
            // 64: a fourth fewer graph points for the same pairs matched and recall at 1,000
            // episodes (0.800 of exact's pairs against 0.796, recall 0.9878 against 0.9888),
            // 0.027x the raw vectors less memory and 0.97x the time at 2,000.
            insert_stride: 8,
            fit_frames: 8192,
            rebuild_dead_share: 0.25,
        }
    }
}

impl IndexParams {
    /// Checks the values a user can set; the message names the key.
    pub fn validate(&self, tau: f64) -> Result<(), String> {
        if !(self.band_width > 0.0 && self.band_width <= 1.0) {
            return Err(format!(
                "index.band_width must be in (0, 1], got {}",
                self.band_width
            ));
        }
        if self.band_width > tau && tau > 0.0 {
            tracing::debug!(
                band_width = self.band_width,
                tau,
                "bands wider than tau: queries search more than they need"
            );
        }
        for (name, v) in [
            ("index.links", self.links),
            ("index.ef_construction", self.ef_construction),
            ("index.ef_search", self.ef_search),
            ("index.episodes_per_query", self.episodes_per_query),
            ("index.query_stride", self.query_stride),
            ("index.insert_stride", self.insert_stride),
            ("index.min_nominations", self.min_nominations),
            ("index.fit_frames", self.fit_frames),
        ] {
            if v == 0 {
                return Err(format!("{name} must be at least 1"));
            }
        }
        if self.links > 256 {
            return Err(format!(
                "index.links must be at most 256 (hnsw_rs), got {}",
                self.links
            ));
        }
        if self.match_radius.is_nan() || self.match_radius <= 0.0 {
            return Err(format!(
                "index.match_radius must be positive (1 = whole episodes), got {}",
                self.match_radius
            ));
        }
        if !(self.near_radius.is_finite() && self.near_radius >= 0.0) {
            return Err(format!(
                "index.near_radius must be a finite number ≥ 0, got {}",
                self.near_radius
            ));
        }
        if !(self.rebuild_dead_share > 0.0 && self.rebuild_dead_share <= 1.0) {
            return Err(format!(
                "index.rebuild_dead_share must be in (0, 1], got {}",
                self.rebuild_dead_share
            ));
        }
        Ok(())
    }

    /// Whether graphs and kept lists made with `other` serve for these settings: equal but
    /// for `far_neighbours` and `near_radius`, which only choose the far bands' breadth for
    /// the writes to come (so a checkpoint made before them, or with other values, is still
    /// loaded rather than rebuilt from the store).
    pub fn same_state(&self, other: &IndexParams) -> bool {
        // What a state file holds is what a checkpoint must match.
        persist::FileParams::from(*self) == persist::FileParams::from(*other)
    }

    fn bands(&self) -> usize {
        ((1.0 / self.band_width).ceil() as usize).max(1)
    }
}

/// An earlier episode the graphs nominate for a new one, and the new episode's frames to
/// match it on (see [`IndexParams::match_radius`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Candidate {
    pub slot: Slot,
    pub rows: std::ops::Range<usize>,
}

/// A frame as a graph holds it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IndexedFrame {
    pub slot: Slot,
    pub k: u32,
    pub g: f64,
}

/// One band's graph. Data ids are positions in `frames`; a point's data is its frame's
/// [`rows::key`], its vector is in the task's [`VectorTable`].
pub(crate) struct BandGraph {
    pub(crate) graph: Hnsw<'static, u64, SharedL2>,
    pub(crate) frames: Vec<IndexedFrame>,
    pub(crate) dead: usize,
}

impl BandGraph {
    fn new(params: &IndexParams, expected: usize, table: &VectorTable) -> Self {
        BandGraph {
            graph: Hnsw::new(
                params.links,
                expected.max(1024),
                16,
                params.ef_construction,
                SharedL2 {
                    table: table.clone(),
                },
            ),
            frames: Vec::new(),
            dead: 0,
        }
    }
}

/// A task's band graphs.
pub struct TaskIndex {
    params: IndexParams,
    tau: f64,
    /// Representatives below this similarity are never kept (the pair engine's floor).
    keep: f64,
    proj: Projection,
    /// The rows every band's points are measured on, per slot.
    table: VectorTable,
    pub(crate) bands: Vec<BandGraph>,
    /// Indexed by slot: whether the episode's points are live.
    live: Vec<bool>,
    live_count: usize,
    /// Bands rebuilt (deletions, or a graph file that could not be loaded) since start.
    rebuilds: usize,
    /// Bands loaded from a checkpoint at start.
    bands_loaded: usize,
    /// Per band: the rebuild running in the background, if any.
    pending: Vec<Option<Rebuild>>,
}

/// A band's rebuild in flight.
struct Rebuild {
    /// In a mutex only to keep the index `Sync` (queries share it across threads); only the
    /// writer, holding `&mut`, reads it.
    done: std::sync::Mutex<mpsc::Receiver<BandGraph>>,
    /// Frames inserted into the old graph since the rebuild started, in order: they are
    /// inserted into the new one before it is swapped in.
    inserted: Vec<IndexedFrame>,
    /// The episodes whose frames the rebuild inserts (their rows must stay in the table).
    holds: HashSet<Slot>,
}

/// An episode to index: its slot, its frames, and the writer's own copy of it when there is
/// one (the graphs then measure on it instead of a copy).
pub type ToIndex<'a> = (Slot, EpisodeView<'a>, Option<&'a Arc<Episode>>);

/// What `/v1/stats` reports of a task's graphs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IndexStats {
    /// Bands holding points.
    pub bands: usize,
    /// Points in the graphs, tombstones included.
    pub points: usize,
    /// Tombstones: points of deleted episodes not yet rebuilt away.
    pub dead: usize,
    pub live_episodes: usize,
    /// Bands whose graph was loaded from the checkpoint at start (0 when built here).
    pub bands_loaded: usize,
    /// Bands rebuilt since start: after deletions, or from the store when a checkpointed
    /// graph could not be loaded.
    pub bands_rebuilt: usize,
    /// The settings the graphs run with, and the task size the engine switched at: what an
    /// export of a past version needs to recompute these labels the same way. Absent from
    /// stats recorded before they were added.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "recorded_params"
    )]
    pub params: Option<IndexParams>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub switch_frames: Option<usize>,
}

/// Settings as recorded in a past version's stats (see [`recorded`]).
fn recorded_params<'de, D>(d: D) -> Result<Option<IndexParams>, D::Error>
where
    D: serde::Deserializer<'de>,
{
    Option::<serde_json::Value>::deserialize(d)?
        .map(recorded_from)
        .transpose()
        .map_err(serde::de::Error::custom)
}

/// Settings as recorded by a past version (stats, checkpoint manifests). Those recorded
/// before `match_radius`, `min_nominations` and `sure_rank` existed matched whole episodes
/// (radius 1) and every nominated one, whatever today's defaults; those recorded before
/// `far_neighbours` asked far bands as much as near ones.
pub fn recorded<'de, D>(d: D) -> Result<IndexParams, D::Error>
where
    D: serde::Deserializer<'de>,
{
    recorded_from(serde_json::Value::deserialize(d)?).map_err(serde::de::Error::custom)
}

fn recorded_from(mut v: serde_json::Value) -> Result<IndexParams, serde_json::Error> {
    if let Some(map) = v.as_object_mut() {
        map.entry("match_radius").or_insert(serde_json::json!(1.0));
        map.entry("min_nominations").or_insert(serde_json::json!(1));
        map.entry("sure_rank").or_insert(serde_json::json!(0));
        let c = map
            .get("episodes_per_query")
            .cloned()
            .unwrap_or(serde_json::json!(IndexParams::default().episodes_per_query));
        map.entry("far_neighbours").or_insert(c);
    }
    serde_json::from_value(v)
}

impl TaskIndex {
    /// An empty index over `proj`.
    pub fn new(params: IndexParams, tau: f64, keep: f64, proj: Projection) -> Self {
        let table = VectorTable::default();
        let bands = (0..params.bands())
            .map(|_| BandGraph::new(&params, 0, &table))
            .collect();
        TaskIndex {
            params,
            tau,
            keep,
            proj,
            table,
            bands,
            live: Vec::new(),
            live_count: 0,
            rebuilds: 0,
            bands_loaded: 0,
            pending: (0..params.bands()).map(|_| None).collect(),
        }
    }

    /// The graphs' sizes, for the stats.
    pub fn stats(&self) -> IndexStats {
        IndexStats {
            bands: self.bands.iter().filter(|b| !b.frames.is_empty()).count(),
            points: self.bands.iter().map(|b| b.frames.len()).sum(),
            dead: self.bands.iter().map(|b| b.dead).sum(),
            live_episodes: self.live_count,
            bands_loaded: self.bands_loaded,
            bands_rebuilt: self.rebuilds,
            params: Some(self.params),
            switch_frames: None,
        }
    }

    /// Fits the projection on an even sample of `episodes`' frames and indexes them all, in
    /// the order given (ingest order).
    pub fn build(params: IndexParams, tau: f64, keep: f64, episodes: &[ToIndex<'_>]) -> Self {
        let views: Vec<EpisodeView<'_>> = episodes.iter().map(|(_, v, _)| *v).collect();
        let proj = fit_projection(&views, &params);
        let mut index = TaskIndex::new(params, tau, keep, proj);
        for (slot, v, shared) in episodes {
            index.insert_episode(*slot, *v, *shared);
        }
        index
    }

    /// The rows the graphs measure frames `ks` of an episode on: the writer's episode itself
    /// when there is no projection and it is given, else a copy of those frames (projected).
    fn rows_of(
        &self,
        embeddings: EmbRef<'_>,
        dim: usize,
        shared: Option<&Arc<Episode>>,
        ks: Vec<u32>,
    ) -> Arc<dyn Rows> {
        match shared {
            // The writer's own vectors: nothing to copy.
            Some(e) if self.proj.is_identity() => Arc::clone(e) as Arc<dyn Rows>,
            _ if self.proj.is_identity() => Arc::new(OwnedRows::pick(embeddings, dim, ks)),
            _ => Arc::new(OwnedRows::pick(embeddings, dim, ks).projected(&self.proj)),
        }
    }

    /// Live episodes indexed.
    pub fn live_episodes(&self) -> usize {
        self.live_count
    }

    /// Takes the far-band search settings of `p` (those [`IndexParams::same_state`] lets
    /// differ from what the index was made with).
    pub fn set_search(&mut self, p: &IndexParams) {
        self.params.far_neighbours = p.far_neighbours;
        self.params.near_radius = p.near_radius;
    }

    fn band_of(&self, g: f64) -> usize {
        let nb = self.bands.len();
        ((g / self.params.band_width).floor().max(0.0) as usize).min(nb - 1)
    }

    /// Adds every frame of episode `slot` to the graph of its band. Bands are filled in
    /// parallel, each in frame order, so a graph does not depend on the thread count.
    pub fn insert_episode(
        &mut self,
        slot: Slot,
        view: EpisodeView<'_>,
        shared: Option<&Arc<Episode>>,
    ) {
        let s = slot as usize;
        if self.live.len() <= s {
            self.live.resize(s + 1, false);
        }
        if !self.live[s] {
            self.live[s] = true;
            self.live_count += 1;
        }
        let mut per_band: Vec<Vec<u32>> = vec![Vec::new(); self.bands.len()];
        let mut held = Vec::new();
        let n = view.g.len();
        for (k, &g) in view.g.iter().enumerate() {
            if k % self.params.insert_stride.max(1) == 0 || k + 1 == n {
                per_band[self.band_of(g)].push(k as u32);
                held.push(k as u32);
            }
        }
        let rows = self.rows_of(view.embeddings, view.dim, shared, held);
        self.table.set(slot, Some(rows));
        for (pending, ks) in self.pending.iter_mut().zip(&per_band) {
            if let Some(r) = pending.as_mut() {
                r.inserted.extend(ks.iter().map(|&k| IndexedFrame {
                    slot,
                    k,
                    g: view.g[k as usize],
                }));
            }
        }
        self.bands
            .par_iter_mut()
            .zip(per_band.par_iter())
            .for_each(|(band, ks)| {
                for &k in ks {
                    let id = band.frames.len();
                    band.frames.push(IndexedFrame {
                        slot,
                        k,
                        g: view.g[k as usize],
                    });
                    band.graph.insert_slice((&[key(slot, k)], id));
                }
            });
    }

    /// Marks episode `slot` deleted, and starts a background rebuild of each band whose
    /// dead share passed the threshold (one at a time per band). Its rows stay in the table
    /// while a graph holds its points (tombstones are still walked through).
    pub fn remove_episode(&mut self, slot: Slot) {
        let s = slot as usize;
        if s >= self.live.len() || !self.live[s] {
            return;
        }
        self.live[s] = false;
        self.live_count -= 1;
        for band in self.bands.iter_mut() {
            band.dead += band.frames.iter().filter(|f| f.slot == slot).count();
        }
        self.rebuild_due();
    }

    fn is_live(&self, slot: Slot) -> bool {
        self.live.get(slot as usize).copied().unwrap_or(false)
    }

    /// Starts a background rebuild of every band whose dead share passed the threshold and
    /// that has none in flight.
    pub fn rebuild_due(&mut self) {
        let share = self.params.rebuild_dead_share;
        let due: Vec<usize> = (0..self.bands.len())
            .filter(|&b| {
                let band = &self.bands[b];
                band.dead > 0
                    && band.dead as f64 >= share * band.frames.len() as f64
                    && self.pending[b].is_none()
            })
            .collect();
        for b in due {
            self.start_rebuild(b);
        }
    }

    /// Starts rebuilding band `b` from its live frames on a background thread.
    fn start_rebuild(&mut self, b: usize) {
        let input: Vec<IndexedFrame> = self.bands[b]
            .frames
            .iter()
            .filter(|f| self.is_live(f.slot))
            .copied()
            .collect();
        let holds: HashSet<Slot> = input.iter().map(|f| f.slot).collect();
        let (tx, rx) = mpsc::channel();
        let (params, table, dead) = (self.params, self.table.clone(), self.bands[b].dead);
        let spawned = std::thread::Builder::new()
            .name(format!("urvc-band-{b}"))
            .spawn(move || {
                let fresh = build_band(&params, &table, input);
                tracing::info!(
                    band = b,
                    dead,
                    live = fresh.frames.len(),
                    "band graph rebuilt without deleted episodes"
                );
                // The writer may have stopped waiting (shut down): nothing to do then.
                let _ = tx.send(fresh);
            });
        match spawned {
            Ok(_) => {
                self.pending[b] = Some(Rebuild {
                    done: std::sync::Mutex::new(rx),
                    inserted: Vec::new(),
                    holds,
                })
            }
            // No thread to be had: the tombstones keep being filtered; retried at the next
            // deletion in this band.
            Err(e) => tracing::warn!(band = b, "band rebuild not started: {e}"),
        }
    }

    /// Swaps in the rebuilt graphs that are ready, after inserting the frames that arrived
    /// meanwhile. Returns how many were swapped.
    pub fn poll_rebuilds(&mut self) -> usize {
        self.collect_rebuilds(false)
    }

    /// Waits for every rebuild in flight and swaps it in.
    pub fn finish_rebuilds(&mut self) {
        self.collect_rebuilds(true);
    }

    fn collect_rebuilds(&mut self, wait: bool) -> usize {
        let mut swapped = 0;
        for b in 0..self.pending.len() {
            let Some(r) = self.pending[b].as_ref() else {
                continue;
            };
            let got = {
                let rx = match r.done.lock() {
                    Ok(rx) => rx,
                    Err(p) => p.into_inner(),
                };
                if wait {
                    rx.recv().map_err(|_| mpsc::TryRecvError::Disconnected)
                } else {
                    rx.try_recv()
                }
            };
            let mut fresh = match got {
                Ok(f) => f,
                Err(mpsc::TryRecvError::Empty) => continue,
                Err(mpsc::TryRecvError::Disconnected) => {
                    tracing::error!(
                        band = b,
                        "band rebuild thread died; tombstones stay filtered"
                    );
                    self.pending[b] = None;
                    continue;
                }
            };
            let Some(r) = self.pending[b].take() else {
                continue;
            };
            for f in r.inserted {
                let id = fresh.frames.len();
                fresh.frames.push(f);
                fresh.graph.insert_slice((&[key(f.slot, f.k)], id));
            }
            // Episodes deleted while it was being built are tombstones in it too.
            fresh.dead = fresh
                .frames
                .iter()
                .filter(|f| !self.is_live(f.slot))
                .count();
            self.bands[b] = fresh;
            self.rebuilds += 1;
            swapped += 1;
        }
        if swapped > 0 {
            self.release_rows();
        }
        swapped
    }

    /// Drops the rows of deleted episodes that no graph, and no rebuild in flight, holds.
    fn release_rows(&mut self) {
        let mut held: HashSet<Slot> = self
            .bands
            .iter()
            .flat_map(|b| b.frames.iter().map(|f| f.slot))
            .collect();
        held.extend(self.pending.iter().flatten().flat_map(|r| r.holds.iter()));
        for s in self.table.slots() {
            if !self.is_live(s) && !held.contains(&s) {
                self.table.set(s, None);
            }
        }
    }

    /// Rebuilds one band's graph from its live frames, here and now (at load, for a graph
    /// file that could not be read or whose tombstones' vectors are gone).
    fn rebuild_band(&mut self, b: usize) {
        let old = std::mem::replace(
            &mut self.bands[b],
            BandGraph::new(&self.params, 0, &self.table),
        );
        let dead = old.dead;
        let live: Vec<IndexedFrame> = old
            .frames
            .into_iter()
            .filter(|f| self.is_live(f.slot))
            .collect();
        let fresh = build_band(&self.params, &self.table, live);
        tracing::info!(
            band = b,
            dead,
            live = fresh.frames.len(),
            "band graph rebuilt from its live frames"
        );
        self.bands[b] = fresh;
        self.rebuilds += 1;
    }
    /// The live indexed episodes nominated as holding representatives of `view`'s frames,
    /// in slot order. With no more live episodes than a query nominates, every one is.
    pub fn candidates(&self, view: EpisodeView<'_>) -> Vec<Candidate> {
        let c = self.params.episodes_per_query;
        let n = view.len();
        if self.live_count <= c {
            return self
                .live_slots()
                .into_iter()
                .map(|slot| Candidate { slot, rows: 0..n })
                .collect();
        }
        let mut y = Vec::new();
        let y: &[f32] = if self.proj.is_identity() {
            view.embeddings.f32_in(&mut y)
        } else {
            self.proj.project(&view.embeddings.f32(), &mut y);
            &y
        };
        let queries = query_frames(n, self.params.query_stride);
        let p = self.proj.out_dim;
        let found: Vec<Vec<Slot>> = queries
            .par_iter()
            .map(|&k| self.nominate(&y[k * p..(k + 1) * p], view.g[k]))
            .collect();
        let mut span: HashMap<Slot, Nominated> = HashMap::new();
        for (&q, slots) in queries.iter().zip(&found) {
            for (rank, &s) in slots.iter().enumerate() {
                let e = span.entry(s).or_insert(Nominated {
                    first: q,
                    last: q,
                    times: 0,
                    best_rank: rank,
                });
                e.first = e.first.min(q);
                e.last = e.last.max(q);
                e.times += 1;
                e.best_rank = e.best_rank.min(rank);
            }
        }
        let r = self.params.match_radius;
        let (min, sure) = (self.params.min_nominations, self.params.sure_rank);
        let nominated = span.len();
        let mut out: Vec<Candidate> = span
            .into_iter()
            .filter(|(_, e)| e.times >= min || e.best_rank < sure)
            .map(|(slot, e)| {
                let (from, to) = (view.g[e.first] - r, view.g[e.last] + r);
                let lo = view.g.partition_point(|&x| x < from);
                let hi = lo + view.g[lo..].partition_point(|&x| x <= to);
                Candidate { slot, rows: lo..hi }
            })
            .collect();
        out.sort_unstable_by_key(|c| c.slot);
        tracing::trace!(nominated, matched = out.len(), "candidate episodes");
        out
    }

    fn live_slots(&self) -> Vec<Slot> {
        (0..self.live.len())
            .filter(|&s| self.live[s])
            .map(|s| s as Slot)
            .collect()
    }

    /// The `c` live episodes closest to one projected query frame within its band.
    ///
    /// Each overlapping band within `near_radius` of the query is asked for `c` neighbours,
    /// and each far one (see [`IndexParams::far_neighbours`]) once for `far_neighbours`; only
    /// if all of them together hold fewer than `c` distinct live in-band episodes is the near
    /// bands' breadth doubled (up to `8c`), and a band stops being asked once it is exhausted
    /// or its farthest neighbour can no longer reach the keep threshold.
    fn nominate(&self, q: &[f32], g: f64) -> Vec<Slot> {
        with_query(q, || self.nominate_query(g))
    }

    /// [`Self::nominate`] for the query this thread lent the distance.
    fn nominate_query(&self, g: f64) -> Vec<Slot> {
        let c = self.params.episodes_per_query;
        let first = self.band_of((g - self.tau).max(0.0));
        let last = self.band_of((g + self.tau).min(1.0));
        // Projected squared distance beyond which similarity cannot reach `keep`.
        let reach = 2.0 * (1.0 - self.keep) as f32;
        let mut best: HashMap<Slot, f32> = HashMap::new();
        // Far bands are asked once, for `far` neighbours at a breadth scaled to match.
        let (w, near) = (self.params.band_width, self.params.near_radius);
        let far = self.params.far_neighbours.min(c);
        let far_ef = (self.params.ef_search * far).div_ceil(c.max(1)).max(far);
        let mut open: Vec<(&BandGraph, bool)> = self.bands[first..=last]
            .iter()
            .enumerate()
            .map(|(i, band)| {
                let (lo, hi) = ((first + i) as f64 * w, (first + i + 1) as f64 * w);
                (band, (lo - g).max(g - hi) > near)
            })
            .filter(|&(band, is_far)| !(band.frames.is_empty() || (is_far && far == 0)))
            .collect();
        let mut want = c;
        while !open.is_empty() {
            open.retain(|&(band, is_far)| {
                let size = band.frames.len();
                let (k, ef) = if is_far && far < c {
                    (far.min(size), far_ef)
                } else {
                    (want.min(size), self.params.ef_search)
                };
                let hits = band.graph.search(&[QUERY], k, ef.max(k));
                for h in &hits {
                    let Some(f) = band.frames.get(h.d_id) else {
                        continue;
                    };
                    if !self.live[f.slot as usize] || !in_band(f.g, g, self.tau) {
                        continue;
                    }
                    let e = best.entry(f.slot).or_insert(f32::INFINITY);
                    *e = e.min(h.distance);
                }
                let farthest = hits.last().map_or(f32::INFINITY, |h| h.distance);
                !(is_far && far < c) && hits.len() >= k && k < size && farthest * farthest <= reach
            });
            if best.len() >= c || want >= 8 * c {
                break;
            }
            want *= 2;
        }
        let mut ranked: Vec<(Slot, f32)> = best.into_iter().collect();
        ranked.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        ranked.truncate(c);
        ranked.into_iter().map(|(s, _)| s).collect()
    }
}

/// An earlier episode as a new one's query frames nominated it.
struct Nominated {
    /// The first and last query frame that nominated it.
    first: usize,
    last: usize,
    /// How many query frames did.
    times: usize,
    /// Its best rank among one query's nominations.
    best_rank: usize,
}

/// The query frames of an `n`-frame episode: every `stride`-th, and the last.
fn query_frames(n: usize, stride: usize) -> Vec<usize> {
    let mut queries: Vec<usize> = (0..n).step_by(stride.max(1)).collect();
    if n > 0 && queries.last() != Some(&(n - 1)) {
        queries.push(n - 1);
    }
    queries
}

/// A band's graph over `frames`, in order (their rows are in `table`).
fn build_band(params: &IndexParams, table: &VectorTable, frames: Vec<IndexedFrame>) -> BandGraph {
    let mut fresh = BandGraph::new(params, frames.len(), table);
    for (id, f) in frames.iter().enumerate() {
        fresh.graph.insert_slice((&[key(f.slot, f.k)], id));
    }
    fresh.frames = frames;
    fresh
}

/// Fits a projection on an even sample of at most `params.fit_frames` frames of `views`.
pub fn fit_projection(views: &[EpisodeView<'_>], params: &IndexParams) -> Projection {
    fit_on_sample(views, params.fit_frames, params.proj_dim)
}

/// The episode pairs `(a, b, rows)`, `a < b`, that the `hnsw` engine matches for a task
/// whose episodes are `views` in ingest order, `rows` being `b`'s frames to match — exactly
/// as the service adds them one at a time: every earlier episode on all frames until the task
/// holds `switch_frames` frames, then the graphs are built (the projection fitted on the
/// episodes so far) and each later episode is matched against the earlier ones its frames
/// nominate.
pub fn candidate_pairs(
    views: &[EpisodeView<'_>],
    tau: f64,
    keep: f64,
    params: &IndexParams,
    switch_frames: usize,
) -> Vec<(usize, usize, std::ops::Range<usize>)> {
    let mut index: Option<TaskIndex> = None;
    let mut frames = 0usize;
    let mut out = Vec::new();
    for (b, v) in views.iter().enumerate() {
        match index.as_mut() {
            Some(ix) => {
                out.extend(
                    ix.candidates(*v)
                        .into_iter()
                        .map(|c| (c.slot as usize, b, c.rows)),
                );
                ix.insert_episode(b as Slot, *v, None);
            }
            None => {
                out.extend((0..b).map(|a| (a, b, 0..v.len())));
                frames += v.len();
                if frames >= switch_frames {
                    let so_far: Vec<ToIndex<'_>> = views[..=b]
                        .iter()
                        .enumerate()
                        .map(|(s, v)| (s as Slot, *v, None))
                        .collect();
                    index = Some(TaskIndex::build(*params, tau, keep, &so_far));
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{time_labels, validate, EpisodeRecord};
    use crate::synth::{generate, SynthConfig};

    fn episodes(n: usize) -> Vec<Arc<Episode>> {
        generate(&SynthConfig {
            episodes: n,
            frames: 16,
            dim: 12,
            seed: 3,
            ..SynthConfig::default()
        })
        .into_iter()
        .map(|r| Arc::new(validate(r).expect("valid synthetic episode")))
        .collect()
    }

    /// Settings recorded before `match_radius`, `min_nominations`, `sure_rank` and
    /// `far_neighbours` existed read as what those versions did (whole episodes, every
    /// nominated one, far bands asked like near ones), not as today's defaults; settings
    /// recorded with them read back unchanged.
    #[test]
    fn settings_recorded_before_the_nomination_keys_read_as_those_versions_did() {
        let now = IndexParams {
            links: 11,
            match_radius: 0.4,
            min_nominations: 3,
            sure_rank: 5,
            episodes_per_query: 40,
            far_neighbours: 9,
            ..IndexParams::default()
        };
        let mut old = serde_json::to_value(now).expect("json");
        assert_eq!(recorded_from(old.clone()).expect("read"), now);
        if let Some(m) = old.as_object_mut() {
            for k in [
                "match_radius",
                "min_nominations",
                "sure_rank",
                "far_neighbours",
            ] {
                assert!(m.remove(k).is_some(), "{k} is recorded");
            }
        }
        let read = recorded_from(old).expect("read");
        assert_eq!(
            read,
            IndexParams {
                match_radius: 1.0,
                min_nominations: 1,
                sure_rank: 0,
                far_neighbours: 40,
                ..now
            }
        );
    }

    /// A far band (every frame more than a band width from the query) is asked for
    /// `far_neighbours`, or not at all with 0: here the only frame like the query lies in one,
    /// so its episode is nominated first unless far bands are skipped.
    #[test]
    fn far_bands_are_asked_for_far_neighbours_or_skipped() {
        let n = 40usize;
        let g = time_labels(&(0..n as u64).collect::<Vec<_>>(), n as u64);
        let episode = |id: &str, row: &dyn Fn(f64) -> Vec<f32>| {
            let rec: EpisodeRecord = serde_json::from_value(serde_json::json!({
                "episode_id": id,
                "embeddings": g.iter().map(|&x| row(x)).collect::<Vec<_>>(),
            }))
            .expect("record");
            Arc::new(validate(rec).expect("valid episode"))
        };
        // Like the query only at g = 0.175 (band 0, far from a query at 0.45); the others
        // are alike everywhere, less so.
        let eps = [
            episode("far", &|x| {
                if (0.16..0.19).contains(&x) {
                    vec![1.0, 0.0, 0.0]
                } else {
                    vec![0.0, 1.0, 0.0]
                }
            }),
            episode("near", &|_| vec![0.8, 0.6, 0.0]),
            episode("weak", &|_| vec![0.6, 0.8, 0.0]),
        ];
        let indexed: Vec<ToIndex<'_>> = eps
            .iter()
            .enumerate()
            .map(|(s, e)| {
                let view = EpisodeView {
                    embeddings: e.embeddings.view(),
                    g: &g,
                    dim: e.dim,
                };
                (s as Slot, view, Some(e))
            })
            .collect();
        let nominated = |far: usize, near: f64| {
            let params = IndexParams {
                episodes_per_query: 2,
                far_neighbours: far,
                near_radius: near,
                insert_stride: 1,
                ..IndexParams::default()
            };
            let index = TaskIndex::build(params, 0.3, 0.0, &indexed);
            index.nominate(&[1.0, 0.0, 0.0], 0.45)
        };
        assert_eq!(nominated(2, 0.2), [0, 1], "asked like a near band");
        assert_eq!(nominated(1, 0.2), [0, 1], "asked for one neighbour");
        assert_eq!(nominated(0, 0.2), [1, 2], "skipped");
        assert_eq!(nominated(0, 0.3), [0, 1], "near: within 0.3 of the query");
    }

    /// State made with other far-band settings serves (they only steer the writes to come);
    /// any other setting, or the graphs' own, does not.
    #[test]
    fn state_made_with_other_far_band_settings_serves() {
        let now = IndexParams::default();
        let old = recorded_from(serde_json::json!({"episodes_per_query": 56})).expect("read");
        assert_eq!(old.far_neighbours, 56, "recorded as that version searched");
        assert!(now.same_state(&old));
        let other = IndexParams {
            near_radius: 0.05,
            far_neighbours: 9,
            ..now
        };
        assert!(now.same_state(&other) && other.same_state(&now));
        for changed in [
            IndexParams {
                ef_search: 65,
                ..now
            },
            IndexParams {
                insert_stride: 7,
                ..now
            },
            IndexParams {
                episodes_per_query: 57,
                ..now
            },
        ] {
            assert!(!now.same_state(&changed), "{changed:?}");
        }
    }

    #[test]
    fn query_frames_are_every_strideth_and_the_last() {
        assert_eq!(query_frames(7, 3), [0, 3, 6]);
        assert_eq!(query_frames(8, 3), [0, 3, 6, 7]);
        assert_eq!(query_frames(1, 3), [0]);
        assert_eq!(query_frames(4, 1), [0, 1, 2, 3]);
        assert!(query_frames(0, 3).is_empty());
    }

    /// With `min_nominations = k` and `sure_rank = r`, the candidates are the episodes that
    /// at least `k` query frames nominate or one ranks among its first `r` (each query's
    /// nominations taken on their own), so raising `k` only ever drops candidates, and
    /// `k = 1` keeps every nominated one.
    #[test]
    fn candidates_are_those_nominated_often_enough() {
        let eps = episodes(40);
        let gs: Vec<Vec<f64>> = eps.iter().map(|e| e.time_labels()).collect();
        let view = |s: usize| EpisodeView {
            embeddings: eps[s].embeddings.view(),
            g: &gs[s],
            dim: eps[s].dim,
        };
        let base = IndexParams {
            episodes_per_query: 3,
            query_stride: 2,
            insert_stride: 1,
            ..IndexParams::default()
        };
        let indexed: Vec<ToIndex<'_>> = (0..30)
            .map(|s| (s as Slot, view(s), Some(&eps[s])))
            .collect();
        let mut index = TaskIndex::build(base, 0.3, 0.0, &indexed);
        let mut dropped = [0usize; 3];
        for s in 30..40 {
            let v = view(s);
            // Per nominated episode: how many queries nominated it, its best rank.
            let mut seen: HashMap<Slot, (usize, usize)> = HashMap::new();
            for q in query_frames(v.len(), base.query_stride) {
                let y = v.embeddings.f32();
                let found = index.nominate(&y[q * v.dim..(q + 1) * v.dim], v.g[q]);
                for (rank, slot) in found.into_iter().enumerate() {
                    let e = seen.entry(slot).or_insert((0, rank));
                    e.0 += 1;
                    e.1 = e.1.min(rank);
                }
            }
            for sure in [0, 1, 2] {
                let mut last: Option<Vec<Slot>> = None;
                for k in 1..=4 {
                    index.params.min_nominations = k;
                    index.params.sure_rank = sure;
                    let got: Vec<Slot> = index.candidates(v).into_iter().map(|c| c.slot).collect();
                    let mut want: Vec<Slot> = seen
                        .iter()
                        .filter(|&(_, &(t, best))| t >= k || best < sure)
                        .map(|(&s, _)| s)
                        .collect();
                    want.sort_unstable();
                    assert_eq!(
                        got, want,
                        "episode {s}, min_nominations {k}, sure_rank {sure}"
                    );
                    if let Some(l) = &last {
                        assert!(got.iter().all(|x| l.contains(x)));
                        dropped[sure] += l.len() - got.len();
                    }
                    last = Some(got);
                }
            }
        }
        assert!(
            dropped[0] > 0,
            "raising min_nominations dropped no candidate"
        );
    }

    /// Deleting past the dead share rebuilds in the background: meanwhile the deleted
    /// episodes are never nominated and new frames go into both graphs; once swapped in, the
    /// band holds exactly the live frames, new ones included.
    #[test]
    fn background_rebuild_drops_the_dead_and_keeps_what_arrived_meanwhile() {
        let eps = episodes(12);
        let gs: Vec<Vec<f64>> = eps.iter().map(|e| e.time_labels()).collect();
        let view = |s: Slot| -> Option<EpisodeView<'_>> {
            let e = eps.get(s as usize)?;
            Some(EpisodeView {
                embeddings: e.embeddings.view(),
                g: &gs[s as usize],
                dim: e.dim,
            })
        };
        let params = IndexParams {
            episodes_per_query: 2,
            rebuild_dead_share: 0.2,
            insert_stride: 1,
            ..IndexParams::default()
        };
        let initial: Vec<ToIndex<'_>> = (0..10)
            .map(|s| (s, view(s).expect("view"), Some(&eps[s as usize])))
            .collect();
        let mut index = TaskIndex::build(params, 0.3, 0.0, &initial);
        let before = index.stats();
        let frames =
            |slots: &[Slot]| -> usize { slots.iter().map(|&s| eps[s as usize].len()).sum() };
        assert_eq!(before.points, frames(&[0, 1, 2, 3, 4, 5, 6, 7, 8, 9]));
        index.remove_episode(1);
        assert!(
            index.pending.iter().all(Option::is_none),
            "10% dead: below the share"
        );
        index.remove_episode(4);
        assert!(
            index.pending.iter().any(Option::is_some),
            "20% dead: rebuilds started"
        );
        // Arrives, and is deleted, while the rebuilds run.
        index.insert_episode(10, view(10).expect("view"), Some(&eps[10]));
        index.remove_episode(7);
        for s in 0..12 {
            if let Some(v) = view(s) {
                let c = index.candidates(v);
                assert!(!c.iter().any(|x| [1, 4, 7].contains(&x.slot)), "{c:?}");
            }
        }
        index.finish_rebuilds();
        assert!(index.pending.iter().all(Option::is_none));
        let after = index.stats();
        // Episode 7 died after the rebuilds took their input: a tombstone in the new graphs.
        assert_eq!(after.dead, frames(&[7]), "{after:?}");
        assert_eq!(
            after.points,
            frames(&[0, 2, 3, 5, 6, 7, 8, 9, 10]),
            "{after:?}"
        );
        assert_eq!(after.live_episodes, 8);
        assert!(after.bands_rebuilt >= 1);
        let mut slots: Vec<Slot> = index
            .bands
            .iter()
            .flat_map(|b| b.frames.iter().map(|f| f.slot))
            .collect();
        slots.sort_unstable();
        slots.dedup();
        assert_eq!(slots, vec![0, 2, 3, 5, 6, 7, 8, 9, 10]);
        for b in &index.bands {
            assert_eq!(b.graph.get_nb_point(), b.frames.len());
        }
        // The graphs measure on the episodes themselves (no copy), and the rows of 1 and 4,
        // which no graph holds any more, are let go; 7's stay for its tombstones.
        assert_eq!(Arc::strong_count(&eps[0]), 2, "the test's and the table's");
        assert_eq!(Arc::strong_count(&eps[1]), 1);
        assert_eq!(Arc::strong_count(&eps[4]), 1);
        assert_eq!(Arc::strong_count(&eps[7]), 2);
        assert_eq!(
            index.table.slots(),
            vec![0, 2, 3, 5, 6, 7, 8, 9, 10],
            "rows held"
        );
    }
}
