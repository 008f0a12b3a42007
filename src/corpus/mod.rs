//! The single writer: applies ingests and deletions in order, keeps each task's match state
//! up to date one episode at a time, and publishes immutable corpus versions to readers.
//!
//! Why one writer on its own OS thread: every write is fsync + matrix products, CPU-bound
//! and blocking, so it must not run on the async runtime; one writer makes ingest order
//! total (it is part of the math: it breaks ties and orients every pair product) and needs
//! no locking of the match state. Readers never touch that state: they clone an
//! `Arc<Snapshot>` out of a `RwLock` held only for the pointer swap, so a GET never waits on
//! a recomputation and always sees one whole version.
//!
//! Incremental = batch, exactly: a new episode `b` is matched against every stored episode
//! `a` of its task with `match_pair(a, b)` — `a` the earlier-ingested, the same orientation
//! the batch engine uses, so the f32 products are bit-identical. (With the hnsw engine, the
//! earlier episodes its graphs nominate, each on the window of `b` that nominated it:
//! `match_pair_rows`, which the batch hnsw engine calls with the same windows.) Only frames whose match
//! lists changed (every frame of `b`, and each old frame that gained a representative in
//! `b`; on deletion, each frame that had one in the deleted episode) get their corrected
//! label recomputed; advantages are recomputed for the episodes holding those frames, then
//! the task-wide positive ranking and the stats.

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::sync::atomic::{AtomicI64, AtomicU64, AtomicUsize, Ordering};
use std::sync::{mpsc, Arc, Mutex, OnceLock, RwLock};
use std::time::{Duration, Instant};

use rayon::prelude::*;
use serde::Serialize;

mod checkpoint;
mod kept;

use crate::correct::advantage::{advantage, positive_update, Selection};
use crate::correct::bound::{BoundBasis, BoundRows};
use crate::correct::exact::{
    match_pair_rows_wanted, nomination_margin, score_deferred, EpisodeView, MatchParams,
    PairMatches, PairScratch, Rep, Wanted, NOT_DEFERRED,
};
use crate::correct::matches::{corrected_from_ranked, Slot};
use crate::correct::metrics::{self, TaskStats};
use crate::index::{Candidate, Engine, TaskIndex, ToIndex};
use crate::model::{
    check_task_dim, EmbRef, Episode, InputError, InputErrorKind, Labels, Params, Precision,
};
use crate::store::{content_hash, Opened, Store, StoreError, StoredEpisode};
use kept::{exact_sim, FrameId, KeptLists, Rows};

/// Why a write was refused or failed. Refusals leave the corpus unchanged.
#[derive(Debug, thiserror::Error)]
pub enum CorpusError {
    #[error("{0}")]
    Input(InputError),
    #[error("episode {id:?} is already stored with different content (since corpus version {version}); delete it first or use a new episode_id")]
    Conflict { id: String, version: u64 },
    #[error("no episode {0:?}")]
    NotFound(String),
    #[error("storage failed: {0}")]
    Store(#[from] StoreError),
    #[error("task {task:?} would hold {frames} frames with this request, more than the {max} one task can hold; nothing of it was stored — put further episodes under another task", max = kept::MAX_TASK_FRAMES)]
    TaskFull { task: String, frames: usize },
    #[error("the service is shutting down")]
    ShuttingDown,
}

/// The published view of one stored episode: what `GET /v1/episodes` lists.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeInfo {
    pub episode_id: String,
    pub task: String,
    /// Ingest order.
    pub seq: u64,
    pub version_added: u64,
    pub frames: usize,
    pub num_frames: u64,
    pub dim: usize,
    pub content_hash: String,
    pub has_progress_true: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub meta: Option<serde_json::Value>,
}

/// One episode's labels in a published version, with its JSON rendered once on first read.
#[derive(Debug)]
pub struct LabelsEntry {
    pub labels: Labels,
    /// The stored episode these labels belong to (its embeddings, frame indices and meta),
    /// shared, not copied: exports, diagnostics and the retrieval view read it.
    pub episode: Arc<Episode>,
    /// Ingest order of the episode (part of the ETag).
    pub seq: u64,
    json: OnceLock<Vec<u8>>,
}

impl LabelsEntry {
    /// The labels as JSON (rendered once; a busy GET path then only copies bytes).
    pub fn json(&self) -> &[u8] {
        self.json
            .get_or_init(|| serde_json::to_vec(&self.labels).unwrap_or_default())
    }
}

/// A task's stats as the service publishes and records them: SPEC's ([`TaskStats`]) and what
/// only the service knows — the engine that matched the task, its graphs, how its vectors
/// are held. The JSON is `TaskStats`'s with these three keys after it.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct ServiceStats {
    #[serde(flatten)]
    pub task: TaskStats,
    /// `exact` or `hnsw`.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub engine: Option<String>,
    /// With the hnsw engine: the task's graphs.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub index: Option<crate::index::IndexStats>,
    /// How the embeddings were held (`engine.vectors`; pinned exports read it back to
    /// recompute the same labels).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub vectors: Option<Precision>,
}

impl ServiceStats {
    /// SPEC's stats, with nothing of the service's yet.
    pub fn of(task: TaskStats) -> Self {
        ServiceStats {
            task,
            engine: None,
            index: None,
            vectors: None,
        }
    }
}

/// One task as of a version.
#[derive(Debug)]
pub struct TaskSnapshot {
    pub task: String,
    /// The corpus version in which this task last changed; its labels and stats carry it.
    pub version: u64,
    pub labels: HashMap<String, Arc<LabelsEntry>>,
    pub stats: ServiceStats,
}

/// An immutable corpus version: everything a reader needs, consistent by construction.
#[derive(Debug, Default)]
pub struct Snapshot {
    pub version: u64,
    pub tasks: BTreeMap<String, Arc<TaskSnapshot>>,
    pub episodes: Arc<HashMap<String, Arc<EpisodeInfo>>>,
    /// Episodes in ingest order.
    pub order: Arc<Vec<Arc<EpisodeInfo>>>,
    pub frames: usize,
}

/// A fixed-bucket latency histogram (Prometheus-style cumulative buckets at render time).
#[derive(Debug)]
pub struct Histogram {
    pub bounds: &'static [f64],
    counts: Vec<AtomicU64>,
    sum_micros: AtomicU64,
    count: AtomicU64,
}

impl Histogram {
    fn new(bounds: &'static [f64]) -> Self {
        Histogram {
            bounds,
            counts: bounds.iter().map(|_| AtomicU64::new(0)).collect(),
            sum_micros: AtomicU64::new(0),
            count: AtomicU64::new(0),
        }
    }

    /// Records one observation in seconds.
    pub fn observe(&self, secs: f64) {
        if let Some(i) = self.bounds.iter().position(|&b| secs <= b) {
            self.counts[i].fetch_add(1, Ordering::Relaxed);
        }
        self.sum_micros
            .fetch_add((secs * 1e6) as u64, Ordering::Relaxed);
        self.count.fetch_add(1, Ordering::Relaxed);
    }

    /// Cumulative counts per bound, the sum in seconds, and the total count.
    pub fn read(&self) -> (Vec<u64>, f64, u64) {
        let mut acc = 0;
        let cum = self
            .counts
            .iter()
            .map(|c| {
                acc += c.load(Ordering::Relaxed);
                acc
            })
            .collect();
        (
            cum,
            self.sum_micros.load(Ordering::Relaxed) as f64 / 1e6,
            self.count.load(Ordering::Relaxed),
        )
    }
}

/// Counters the writer and the HTTP layer update and `/metrics` renders.
#[derive(Debug)]
pub struct Telemetry {
    pub ingest_requests: AtomicU64,
    pub episodes_ingested: AtomicU64,
    pub episodes_unchanged: AtomicU64,
    pub episodes_deleted: AtomicU64,
    /// Writes queued or in progress.
    pub queue_depth: AtomicI64,
    /// Refused or failed requests by error code.
    pub errors: Mutex<BTreeMap<String, u64>>,
    /// Time from a write's start to its version's publication.
    pub recompute: Histogram,
}

impl Default for Telemetry {
    fn default() -> Self {
        Telemetry {
            ingest_requests: AtomicU64::new(0),
            episodes_ingested: AtomicU64::new(0),
            episodes_unchanged: AtomicU64::new(0),
            episodes_deleted: AtomicU64::new(0),
            queue_depth: AtomicI64::new(0),
            errors: Mutex::new(BTreeMap::new()),
            recompute: Histogram::new(&[
                0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
            ]),
        }
    }
}

impl Telemetry {
    /// Counts a refused or failed request under its error code.
    pub fn error(&self, code: &str) {
        if let Ok(mut m) = self.errors.lock() {
            *m.entry(code.to_string()).or_default() += 1;
        }
    }
}

/// Published versions: the latest and a few past ones. The lock is held only to swap or
/// clone `Arc`s, never during a recomputation.
#[derive(Debug, Default)]
struct Versions {
    latest: Arc<Snapshot>,
    /// Past versions still answerable by `?version=`, oldest first (the latest included).
    kept: VecDeque<Arc<Snapshot>>,
}

/// What readers and the HTTP layer share with the writer.
#[derive(Debug, Default)]
struct Shared {
    versions: RwLock<Versions>,
    /// Writes queued or in progress per task: labels of such a task are not up to date.
    pending: Mutex<HashMap<String, usize>>,
    telemetry: Telemetry,
}

/// A past version lookup's outcome.
pub enum PastVersion {
    Found(Arc<Snapshot>),
    /// Older than the oldest kept version.
    Gone {
        oldest_kept: u64,
    },
    /// Newer than the latest version.
    Future,
}

/// How one episode of an ingest request fared.
#[derive(Debug, Clone, Serialize)]
pub struct IngestedEpisode {
    pub episode_id: String,
    /// `created`, or `unchanged` for an identical re-POST.
    pub status: &'static str,
    /// The corpus version in which the episode was included.
    pub corpus_version: u64,
}

/// The answer to an ingest request.
#[derive(Debug, Clone, Serialize)]
pub struct IngestOutcome {
    /// The corpus version that holds every episode of the request.
    pub corpus_version: u64,
    pub episodes: Vec<IngestedEpisode>,
}

/// The answer to a deletion.
#[derive(Debug, Clone, Serialize)]
pub struct DeleteOutcome {
    pub episode_id: String,
    pub corpus_version: u64,
}

/// Marks tasks as having a write in flight until dropped (after the writer published).
struct PendingGuard {
    shared: Arc<Shared>,
    tasks: Vec<String>,
}

impl PendingGuard {
    fn new(shared: &Arc<Shared>, tasks: Vec<String>) -> Self {
        if let Ok(mut p) = shared.pending.lock() {
            for t in &tasks {
                *p.entry(t.clone()).or_default() += 1;
            }
        }
        shared.telemetry.queue_depth.fetch_add(1, Ordering::Relaxed);
        PendingGuard {
            shared: Arc::clone(shared),
            tasks,
        }
    }
}

impl Drop for PendingGuard {
    fn drop(&mut self) {
        if let Ok(mut p) = self.shared.pending.lock() {
            for t in &self.tasks {
                if let Some(n) = p.get_mut(t) {
                    *n -= 1;
                    if *n == 0 {
                        p.remove(t);
                    }
                }
            }
        }
        self.shared
            .telemetry
            .queue_depth
            .fetch_sub(1, Ordering::Relaxed);
    }
}

type Reply<T> = tokio::sync::oneshot::Sender<Result<T, CorpusError>>;

enum Job {
    Ingest {
        /// Episodes with their 1-based line in an NDJSON body.
        episodes: Vec<(Episode, Option<usize>)>,
        reply: Reply<IngestOutcome>,
        pending: PendingGuard,
    },
    Delete {
        id: String,
        reply: Reply<DeleteOutcome>,
        pending: PendingGuard,
    },
}

/// The handle the HTTP layer holds: submits writes, reads published versions.
#[derive(Clone)]
pub struct CorpusHandle {
    tx: mpsc::Sender<Job>,
    shared: Arc<Shared>,
}

/// How the writer runs.
#[derive(Debug, Clone, Copy)]
pub struct CorpusOptions {
    pub params: Params,
    pub threads: usize,
    pub keep_versions: usize,
    pub engine: Engine,
    /// With the hnsw engine: the writer checkpoints its state (graphs and match state) every
    /// this many versions and at a clean shutdown; 0: at a clean shutdown only.
    pub checkpoint_every: u64,
    /// How episodes' embeddings are held (the store must be opened at the same: see
    /// [`Store::open_at`]); ingested episodes are rounded to it before anything else.
    pub vectors: Precision,
    /// With the hnsw engine: directions of the bounds that let a write skip the products
    /// that cannot reach the keep floor ([`crate::correct::bound`]); 0: none. The labels
    /// do not depend on it.
    pub bound_dim: usize,
}

impl CorpusOptions {
    /// The writer `urvc serve` runs with `config`.
    pub fn from_config(config: &crate::config::Config) -> Self {
        CorpusOptions {
            params: config.engine.params(),
            threads: config.engine.threads(),
            keep_versions: config.server.keep_versions,
            engine: config.engine.engine(),
            checkpoint_every: config.engine.checkpoint_every,
            vectors: config.engine.vectors,
            bound_dim: config.engine.bound_dim,
        }
    }
}

/// What start-up rebuilt.
#[derive(Debug, Clone, Copy)]
pub struct Startup {
    pub episodes: usize,
    pub frames: usize,
    pub version: u64,
    /// Time until labels could be served.
    pub rebuild_secs: f64,
    /// Labels came from the file a clean shutdown saved (match state rebuilt behind them).
    pub from_saved_labels: bool,
    /// The hnsw state came from the index checkpoint of this corpus version (not replayed).
    pub from_checkpoint: Option<u64>,
}

/// Starts the writer on the opened store: rebuilds every task's match state from the stored
/// episodes (derived state is never persisted, so it cannot be stale), publishes the current
/// version, then serves writes until every handle is dropped.
pub fn start(
    opened: Opened,
    opts: CorpusOptions,
) -> Result<(CorpusHandle, std::thread::JoinHandle<()>, Startup), CorpusError> {
    let t0 = Instant::now();
    let shared = Arc::new(Shared::default());
    let dir = opened.store.dir().to_path_buf();
    let n = opened.episodes.len();
    let frames = opened.episodes.iter().map(|e| e.episode.len()).sum();
    let version = opened.version;
    let saved = load_saved_labels(&dir, version, &opts, &opened.episodes);
    let from_saved = saved.is_some();
    let ckpt = checkpoint::load(&dir, &opts, version, &opened.episodes);
    let from_checkpoint = ckpt.as_ref().map(|c| c.corpus_version);
    let mut writer = Writer::new(opened.store, opts, version, Arc::clone(&shared))?;
    let episodes = opened.episodes;
    let rebuild = move |writer: &mut Writer| -> Result<(), CorpusError> {
        let touched: HashSet<String> = episodes.iter().map(|e| e.episode.task.clone()).collect();
        match ckpt {
            Some(ck) => {
                let t = Instant::now();
                let r = checkpoint::restore(writer, ck, episodes);
                writer.checkpointed = r.corpus_version;
                tracing::info!(
                    checkpoint_version = r.corpus_version,
                    bands_loaded = r.bands_loaded,
                    bands_rebuilt = r.bands_rebuilt,
                    added_since = r.added_since,
                    deleted_since = r.deleted_since,
                    secs = format!("{:.3}", t.elapsed().as_secs_f64()),
                    "hnsw state loaded from the index checkpoint"
                );
            }
            None => {
                for stored in episodes {
                    writer.add(stored);
                }
            }
        }
        writer.publish(&touched)
    };
    let (tx, rx) = mpsc::channel();
    let spawn = |body: Box<dyn FnOnce() + Send>| {
        std::thread::Builder::new()
            .name("urvc-writer".into())
            .spawn(body)
            .map_err(|e| {
                CorpusError::Store(StoreError::Io {
                    path: "urvc-writer".into(),
                    what: "spawning thread".into(),
                    source: e,
                })
            })
    };
    let join = match saved {
        // The labels saved at the last clean shutdown are those of this very version: serve
        // them now, and rebuild the match state (needed only by the next write) behind them.
        // Writes that arrive meanwhile wait in the queue.
        Some(snapshot) => {
            publish_snapshot(&shared, Arc::new(snapshot), opts.keep_versions);
            spawn(Box::new(move || {
                let t = Instant::now();
                if let Err(e) = rebuild(&mut writer) {
                    tracing::error!("rebuilding the match state failed: {e}");
                    return;
                }
                tracing::info!(
                    secs = format!("{:.3}", t.elapsed().as_secs_f64()),
                    "match state rebuilt behind the saved labels; writes are applied from now on"
                );
                writer.run(rx);
            }))?
        }
        // After a crash (or a parameter change) the saved labels are stale: recompute them
        // before the service answers anything.
        None => {
            rebuild(&mut writer)?;
            spawn(Box::new(move || writer.run(rx)))?
        }
    };
    let startup = Startup {
        episodes: n,
        frames,
        version,
        rebuild_secs: t0.elapsed().as_secs_f64(),
        from_saved_labels: from_saved,
        from_checkpoint,
    };
    Ok((CorpusHandle { tx, shared }, join, startup))
}

/// Name of the labels file written at a clean shutdown.
const SAVED_LABELS: &str = "labels-at-shutdown.json";

/// What a clean shutdown leaves: the derived labels and stats of its last version.
#[derive(Serialize, serde::Deserialize)]
struct SavedLabels {
    corpus_version: u64,
    params: Params,
    /// How the vectors were held (files from before the setting were f32).
    #[serde(default)]
    vectors: Precision,
    /// The engine that computed them; files from before the field do not say, and are not
    /// used (the labels of another engine or other index settings must not be served).
    #[serde(default)]
    engine: Option<Engine>,
    tasks: Vec<SavedTask>,
}

#[derive(Serialize, serde::Deserialize)]
struct SavedTask {
    task: String,
    version: u64,
    stats: ServiceStats,
    /// In ingest order.
    labels: Vec<Labels>,
    seqs: Vec<u64>,
}

/// Saves the latest version's labels (write to a temporary file, fsync, rename), so that
/// the next start can serve them before its match state is rebuilt.
fn save_labels(
    dir: &std::path::Path,
    snap: &Snapshot,
    params: &Params,
    vectors: Precision,
    engine: Engine,
) -> std::io::Result<()> {
    let tasks = snap
        .tasks
        .values()
        .map(|t| {
            let mut entries: Vec<&Arc<LabelsEntry>> = t.labels.values().collect();
            entries.sort_by_key(|e| e.seq);
            SavedTask {
                task: t.task.clone(),
                version: t.version,
                stats: t.stats.clone(),
                seqs: entries.iter().map(|e| e.seq).collect(),
                labels: entries.into_iter().map(|e| e.labels.clone()).collect(),
            }
        })
        .collect();
    let saved = SavedLabels {
        corpus_version: snap.version,
        params: *params,
        vectors,
        engine: Some(engine),
        tasks,
    };
    let tmp = dir.join(format!("{SAVED_LABELS}.tmp"));
    {
        let f = std::fs::File::create(&tmp)?;
        let mut w = std::io::BufWriter::new(f);
        serde_json::to_writer(&mut w, &saved).map_err(std::io::Error::other)?;
        let f = w.into_inner().map_err(|e| e.into_error())?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, dir.join(SAVED_LABELS))?;
    std::fs::File::open(dir)?.sync_all()
}

/// The saved labels, if they belong to exactly this corpus version and these parameters and
/// cover exactly the stored episodes; else `None` (they are then recomputed).
fn load_saved_labels(
    dir: &std::path::Path,
    version: u64,
    opts: &CorpusOptions,
    episodes: &[StoredEpisode],
) -> Option<Snapshot> {
    let text = std::fs::read(dir.join(SAVED_LABELS)).ok()?;
    let saved: SavedLabels = match serde_json::from_slice(&text) {
        Ok(s) => s,
        Err(e) => {
            tracing::warn!("ignoring unreadable {SAVED_LABELS}: {e}");
            return None;
        }
    };
    if saved.corpus_version != version
        || saved.params != opts.params
        || saved.vectors != opts.vectors
    {
        return None;
    }
    if !saved.engine.is_some_and(|e| e.same_state(&opts.engine)) {
        tracing::info!(
            "{SAVED_LABELS} was computed by another engine or other index settings: recomputing"
        );
        return None;
    }
    let infos: BTreeMap<u64, Arc<EpisodeInfo>> = episodes
        .iter()
        .map(|e| (e.seq, Arc::new(info_of(e))))
        .collect();
    let by_seq: HashMap<u64, &StoredEpisode> = episodes.iter().map(|e| (e.seq, e)).collect();
    let mut tasks = BTreeMap::new();
    let mut covered = 0;
    for t in saved.tasks {
        let mut labels = HashMap::new();
        for (l, seq) in t.labels.into_iter().zip(t.seqs) {
            let e = by_seq.get(&seq)?;
            if e.episode.id != l.episode_id || e.episode.len() != l.corrected.len() {
                return None;
            }
            covered += 1;
            labels.insert(
                l.episode_id.clone(),
                Arc::new(LabelsEntry {
                    labels: l,
                    seq,
                    episode: Arc::clone(&e.episode),
                    json: OnceLock::new(),
                }),
            );
        }
        tasks.insert(
            t.task.clone(),
            Arc::new(TaskSnapshot {
                task: t.task,
                version: t.version,
                labels,
                stats: t.stats,
            }),
        );
    }
    if covered != episodes.len() {
        return None;
    }
    let order: Vec<Arc<EpisodeInfo>> = infos.into_values().collect();
    Some(Snapshot {
        version,
        tasks,
        frames: order.iter().map(|i| i.frames).sum(),
        episodes: Arc::new(
            order
                .iter()
                .map(|i| (i.episode_id.clone(), Arc::clone(i)))
                .collect(),
        ),
        order: Arc::new(order),
    })
}

fn info_of(stored: &StoredEpisode) -> EpisodeInfo {
    let e = &stored.episode;
    EpisodeInfo {
        episode_id: e.id.clone(),
        task: e.task.clone(),
        seq: stored.seq,
        version_added: stored.version_added,
        frames: e.len(),
        num_frames: e.num_frames,
        dim: e.dim,
        content_hash: format!("{:016x}", stored.content_hash),
        has_progress_true: e.progress_true.is_some(),
        meta: e.meta.clone(),
    }
}

fn publish_snapshot(shared: &Shared, snap: Arc<Snapshot>, keep: usize) {
    let mut v = match shared.versions.write() {
        Ok(v) => v,
        Err(p) => p.into_inner(),
    };
    v.latest = Arc::clone(&snap);
    v.kept.push_back(snap);
    let excess = v.kept.len().saturating_sub(keep.max(1));
    let dropped: Vec<Arc<Snapshot>> = v.kept.drain(..excess).collect();
    // Readers wait on the lock: the versions that fall out (a map of every episode's
    // labels each, at 10^4 episodes) are freed after it is released.
    drop(v);
    drop(dropped);
}

impl CorpusHandle {
    /// The latest published version.
    pub fn latest(&self) -> Arc<Snapshot> {
        match self.shared.versions.read() {
            Ok(v) => Arc::clone(&v.latest),
            Err(p) => Arc::clone(&p.into_inner().latest),
        }
    }

    /// A kept past (or the latest) version.
    pub fn version(&self, v: u64) -> PastVersion {
        let guard = match self.shared.versions.read() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        };
        if v > guard.latest.version {
            return PastVersion::Future;
        }
        // Every version is published, so the newest kept snapshot at or below `v` is `v`.
        match guard.kept.iter().rev().find(|s| s.version <= v) {
            Some(s) if guard.kept.front().is_some_and(|f| f.version <= v) => {
                PastVersion::Found(Arc::clone(s))
            }
            _ => PastVersion::Gone {
                oldest_kept: guard
                    .kept
                    .front()
                    .map_or(guard.latest.version, |s| s.version),
            },
        }
    }

    /// Whether no write touching `task` is queued or in progress.
    pub fn task_settled(&self, task: &str) -> bool {
        self.shared
            .pending
            .lock()
            .is_ok_and(|p| !p.contains_key(task))
    }

    /// The shared counters.
    pub fn telemetry(&self) -> &Telemetry {
        &self.shared.telemetry
    }

    /// Ingests validated episodes (with their NDJSON lines) as one all-or-nothing write.
    pub async fn ingest(
        &self,
        episodes: Vec<(Episode, Option<usize>)>,
    ) -> Result<IngestOutcome, CorpusError> {
        let mut tasks: Vec<String> = episodes.iter().map(|(e, _)| e.task.clone()).collect();
        tasks.sort();
        tasks.dedup();
        let pending = PendingGuard::new(&self.shared, tasks);
        let (reply, rx) = tokio::sync::oneshot::channel();
        self.tx
            .send(Job::Ingest {
                episodes,
                reply,
                pending,
            })
            .map_err(|_| CorpusError::ShuttingDown)?;
        rx.await.map_err(|_| CorpusError::ShuttingDown)?
    }

    /// Deletes a stored episode.
    pub async fn delete(&self, id: String) -> Result<DeleteOutcome, CorpusError> {
        let task = self
            .latest()
            .episodes
            .get(&id)
            .map(|e| e.task.clone())
            .ok_or_else(|| CorpusError::NotFound(id.clone()))?;
        let pending = PendingGuard::new(&self.shared, vec![task]);
        let (reply, rx) = tokio::sync::oneshot::channel();
        self.tx
            .send(Job::Delete { id, reply, pending })
            .map_err(|_| CorpusError::ShuttingDown)?;
        rx.await.map_err(|_| CorpusError::ShuttingDown)?
    }
}

/// A stored episode inside the writer, with its derived labels.
///
/// The series the published labels carry are shared with them (and so with every kept
/// version that has not seen them change): relabelling a frame copies its episode's series
/// only if a published version still holds them.
struct Member {
    episode: Arc<Episode>,
    frame_index: Arc<[u64]>,
    g: Arc<[f64]>,
    seq: u64,
    corrected: Arc<[f64]>,
    num_matches: Arc<[u32]>,
    advantage: Arc<[f64]>,
    /// As last published: a write whose positive selection leaves an episode's labels as
    /// they were shares them with the versions before it instead of a copy per version.
    positive: Arc<[bool]>,
    /// What it adds to its task's stats, as of its current labels.
    sums: metrics::EpisodeSums,
    info: Arc<EpisodeInfo>,
}

/// Above this many frames carrying `progress_true`, a task's ground-truth Spearmans (which
/// rank every frame) are computed on each write over an even sample of its episodes; the
/// stats say over how many frames (`spearman_frames`). ~20 ms of sorting here.
const GROUND_TRUTH_RANK_FRAMES: usize = 100_000;

impl Member {
    /// Its labels as the metrics read them; `best_kept` is its frames' best kept similarities
    /// (its kept rows' [`Rows::bests`]).
    fn metrics_view<'a>(&'a self, best_kept: &'a [f64]) -> metrics::EpisodeView<'a> {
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
    fn new(stored: StoredEpisode) -> Self {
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

/// One task's state in the writer.
///
/// Why not `correct::matches::MatchState`: it keeps each frame's representatives in arrival
/// order and sorts them on every read, which is right for one batch read, but the service
/// re-reads almost every frame on every ingest (each gains a representative in the new
/// episode), and at 10^5 frames those sorts were 80% of the POST→labels latency. The same
/// kept representatives are held here already in the order the labels use, so a frame's
/// corrected label is a prefix mean; the batch engine keeps `MatchState`, and the service
/// tests hold the two to the same labels.
#[derive(Default)]
struct TaskState {
    /// The kept representatives of every frame, sorted by similarity descending, ties by
    /// ingest order; one [`Rows`] per slot, so `kept.slots() == members.len()`.
    kept: KeptLists,
    /// Indexed by slot; `None` once deleted (slots are never reused).
    members: Vec<Option<Member>>,
    /// Slots in ingest order.
    order: BTreeMap<u64, Slot>,
    /// Frames whose matches changed since the last relabel, per slot.
    dirty: HashMap<Slot, Vec<u32>>,
    /// Episodes whose advantages must be recomputed.
    dirty_episodes: HashSet<Slot>,
    /// Live frames of the task.
    frames: usize,
    /// The band graphs, once the task has switched to the hnsw engine (it never switches
    /// back: the graphs are kept up to date through deletions).
    index: Option<TaskIndex>,
    /// Where the last positive threshold was, for the next write's selection to start there
    /// and relabel only the episodes it can change.
    positive_selection: Option<Selection>,
    /// The ground truth's ranks over the episodes the stats last sampled.
    truth_ranks: Option<metrics::TruthRanks>,
    /// With the index and `bound_dim`: the bound basis and each live episode's bound rows.
    bounds: Option<TaskBounds>,
    /// Episodes added but not yet put in the graphs: a write's own episode goes in while its
    /// labels are computed ([`Writer::publish`]); everything else that reads the graphs puts
    /// them in first ([`TaskState::index_pending`]).
    unindexed: Vec<Slot>,
}

/// A task's bounds on similarities ([`crate::correct::bound`]).
struct TaskBounds {
    basis: BoundBasis,
    /// By slot; `None` for deleted episodes.
    rows: Vec<Option<BoundRows>>,
}

impl TaskState {
    fn view(&self, slot: Slot) -> Option<EpisodeView<'_>> {
        view_of(&self.members, slot)
    }

    /// Drops episode `slot` from the match state: every frame it served loses that
    /// representative (the others keep their order) and is marked dirty; its graph points
    /// become tombstones. Returns its member, if it was still there.
    fn forget(&mut self, slot: Slot) -> Option<Member> {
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

fn episode_of(members: &[Option<Member>], slot: Slot) -> Option<Arc<Episode>> {
    Some(Arc::clone(&members.get(slot as usize)?.as_ref()?.episode))
}

impl TaskState {
    /// Fits the bound basis (`d` directions) on the live episodes and computes the bound
    /// rows of each: at the switch to hnsw and after a checkpoint's load. Which basis is
    /// fitted changes only how many products a write skips, never its result.
    fn fit_bounds(&mut self, d: usize, fit_frames: usize) {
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
    fn index_pending(&mut self) {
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
    fn poll_rebuilds(&mut self) {
        if let Some(index) = self.index.as_mut() {
            index.poll_rebuilds();
        }
    }
}

/// A member's vectors as held, and their dimension (for the kept lists' exact rescores).
fn vectors_of(members: &[Option<Member>], slot: Slot) -> Option<(EmbRef<'_>, usize)> {
    view_of(members, slot).map(|v| (v.embeddings, v.dim))
}

fn view_of(members: &[Option<Member>], slot: Slot) -> Option<EpisodeView<'_>> {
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

struct Writer {
    store: Store,
    opts: CorpusOptions,
    mp: MatchParams,
    version: u64,
    tasks: BTreeMap<String, TaskState>,
    /// Live episode id → (task, slot).
    by_id: HashMap<String, (String, Slot)>,
    /// Each task's dimension and the episode that fixed it.
    task_dim: HashMap<String, (usize, String)>,
    infos: BTreeMap<u64, Arc<EpisodeInfo>>,
    shared: Arc<Shared>,
    scratch: Vec<PairScratch>,
    /// The corpus version of the last index checkpoint written or loaded (0: none).
    checkpointed: u64,
    /// The threads a write's parallel parts run on (none with one thread). They live as long
    /// as the writer, so what a thread allocates for itself — the GEMM library's packing
    /// space, which is twice the L3 size — is allocated once, not on every write.
    pool: Option<Arc<rayon::ThreadPool>>,
}

impl Writer {
    fn new(
        store: Store,
        opts: CorpusOptions,
        version: u64,
        shared: Arc<Shared>,
    ) -> Result<Self, CorpusError> {
        let pool = if opts.threads > 1 {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(opts.threads)
                .thread_name(|i| format!("urvc-match-{i}"))
                .build()
                .map_err(|e| {
                    CorpusError::Store(StoreError::Io {
                        path: "urvc-match".into(),
                        what: "starting the writer's threads".into(),
                        source: std::io::Error::other(e),
                    })
                })?;
            Some(Arc::new(pool))
        } else {
            None
        };
        Ok(Writer {
            store,
            mp: MatchParams::for_params(&opts.params, false),
            opts,
            version,
            tasks: BTreeMap::new(),
            by_id: HashMap::new(),
            task_dim: HashMap::new(),
            infos: BTreeMap::new(),
            shared,
            scratch: Vec::new(),
            checkpointed: 0,
            pool,
        })
    }

    /// Runs `op` on the writer's threads, so that the parallel parts inside it use them.
    fn on_pool<R: Send>(&mut self, op: impl FnOnce(&mut Self) -> R + Send) -> R {
        match self.pool.clone() {
            Some(pool) => pool.install(|| op(self)),
            None => op(self),
        }
    }

    /// Checkpoints the hnsw engine's state (nothing with the exact engine). A failure is
    /// logged and costs only the next start's time: the checkpoint is derived data.
    fn checkpoint(&mut self) {
        for ts in self.tasks.values_mut() {
            ts.index_pending();
        }
        let t = Instant::now();
        match checkpoint::save(self) {
            Ok(Some(dir)) => {
                self.checkpointed = self.version;
                tracing::info!(
                    version = self.version,
                    dir = %dir.display(),
                    secs = format!("{:.3}", t.elapsed().as_secs_f64()),
                    "index checkpoint written"
                );
            }
            Ok(None) => self.checkpointed = self.version,
            Err(e) => {
                // Not retried at every write: the next attempt is a period later.
                self.checkpointed = self.version;
                tracing::warn!("index checkpoint not written: {e}");
            }
        }
    }

    /// Records a finished write's recompute latency (ingests and deletions alike).
    fn observe_recompute(&self, t0: Instant) {
        self.shared
            .telemetry
            .recompute
            .observe(t0.elapsed().as_secs_f64());
    }

    fn run(mut self, rx: mpsc::Receiver<Job>) {
        // Ends when every handle is gone: the HTTP server has stopped and drained, so the
        // write in progress and every queued one are finished first.
        for job in rx {
            let t0 = Instant::now();
            match job {
                Job::Ingest {
                    episodes,
                    reply,
                    pending,
                } => {
                    let r = self.ingest(episodes);
                    if r.is_ok() {
                        self.observe_recompute(t0);
                    }
                    drop(pending);
                    let _ = reply.send(r);
                }
                Job::Delete { id, reply, pending } => {
                    let r = self.delete(&id);
                    if r.is_ok() {
                        self.observe_recompute(t0);
                    }
                    drop(pending);
                    let _ = reply.send(r);
                }
            }
            let every = self.opts.checkpoint_every;
            if every > 0 && self.version >= self.checkpointed + every {
                self.checkpoint();
            }
        }
        if self.version != self.checkpointed {
            self.checkpoint();
        }
        let latest = self.latest();
        match save_labels(
            self.store.dir(),
            &latest,
            &self.opts.params,
            self.opts.vectors,
            self.opts.engine,
        ) {
            Ok(()) => tracing::info!(
                version = self.version,
                "writer stopped: every write is flushed, labels saved for a fast restart"
            ),
            Err(e) => tracing::warn!(
                "writer stopped; labels not saved ({e}): the next start recomputes them"
            ),
        }
    }

    fn ingest(
        &mut self,
        episodes: Vec<(Episode, Option<usize>)>,
    ) -> Result<IngestOutcome, CorpusError> {
        let at = |e: InputError, line: Option<usize>| match line {
            Some(l) => e.at_line(l),
            None => e,
        };
        // Held (and stored, hashed and compared) as the corpus holds them.
        let p = self.opts.vectors;
        let episodes: Vec<(Episode, Option<usize>)> = episodes
            .into_iter()
            .map(|(e, line)| (e.with_precision(p), line))
            .collect();
        // Check everything before anything is stored: the request is all-or-nothing.
        let mut task_dim = self.task_dim.clone();
        let mut seen: HashMap<&str, Option<usize>> = HashMap::new();
        let mut outcome = Vec::with_capacity(episodes.len());
        let mut fresh: Vec<(usize, u64)> = Vec::new();
        // Frames each task would hold with the request's new episodes.
        let mut task_frames: HashMap<&str, usize> = HashMap::new();
        for (i, (e, line)) in episodes.iter().enumerate() {
            if let Some(first) = seen.insert(&e.id, *line) {
                let where_ = first.map_or(String::new(), |l| format!("; first seen on line {l}"));
                return Err(CorpusError::Input(at(
                    InputError {
                        kind: InputErrorKind::DuplicateEpisode,
                        line: None,
                        episode: Some(e.id.clone()),
                        field: Some("episode_id".into()),
                        frame: None,
                        message: format!("duplicate episode_id in one request{where_}"),
                    },
                    *line,
                )));
            }
            let hash = content_hash(e);
            if let Some((task, slot)) = self.by_id.get(&e.id) {
                let m = self.tasks[task].members[*slot as usize]
                    .as_ref()
                    .ok_or_else(|| CorpusError::NotFound(e.id.clone()))?;
                if *m.episode == *e {
                    outcome.push(IngestedEpisode {
                        episode_id: e.id.clone(),
                        status: "unchanged",
                        corpus_version: m.info.version_added,
                    });
                    continue;
                }
                return Err(CorpusError::Conflict {
                    id: e.id.clone(),
                    version: m.info.version_added,
                });
            }
            check_task_dim(&mut task_dim, e).map_err(|err| CorpusError::Input(at(err, *line)))?;
            let held = task_frames
                .entry(&e.task)
                .or_insert_with(|| self.tasks.get(&e.task).map_or(0, |t| t.kept.frames()));
            if !kept::frames_fit(*held, e.len()) {
                return Err(CorpusError::TaskFull {
                    task: e.task.clone(),
                    frames: held.saturating_add(e.len()),
                });
            }
            *held += e.len();
            fresh.push((i, hash));
            outcome.push(IngestedEpisode {
                episode_id: e.id.clone(),
                status: "created",
                corpus_version: 0,
            });
        }
        self.shared
            .telemetry
            .episodes_unchanged
            .fetch_add((episodes.len() - fresh.len()) as u64, Ordering::Relaxed);
        if fresh.is_empty() {
            let v = outcome
                .iter()
                .map(|o| o.corpus_version)
                .max()
                .unwrap_or(self.version);
            return Ok(IngestOutcome {
                corpus_version: v,
                episodes: outcome,
            });
        }
        let version = self.version + 1;
        let batch: Vec<(&Episode, u64)> = fresh.iter().map(|&(i, h)| (&episodes[i].0, h)).collect();
        let t0 = Instant::now();
        let seqs = self.store.ingest(&batch, version)?;
        let t_store = t0.elapsed();
        // Durable from here on; the in-memory state follows.
        self.version = version;
        self.task_dim = task_dim;
        let mut touched = HashSet::new();
        let mut episodes: Vec<Option<Episode>> =
            episodes.into_iter().map(|(e, _)| Some(e)).collect();
        for (&(i, hash), seq) in fresh.iter().zip(seqs) {
            let Some(episode) = episodes[i].take() else {
                continue;
            };
            touched.insert(episode.task.clone());
            self.add(StoredEpisode {
                seq,
                version_added: version,
                content_hash: hash,
                episode: Arc::new(episode),
            });
        }
        for o in &mut outcome {
            if o.status == "created" {
                o.corpus_version = version;
            }
        }
        self.shared
            .telemetry
            .episodes_ingested
            .fetch_add(fresh.len() as u64, Ordering::Relaxed);
        let t_match = t0.elapsed();
        self.publish(&touched)?;
        tracing::debug!(
            version,
            episodes = fresh.len(),
            store_ms = t_store.as_secs_f64() * 1e3,
            match_ms = (t_match - t_store).as_secs_f64() * 1e3,
            label_ms = (t0.elapsed() - t_match).as_secs_f64() * 1e3,
            "ingest applied"
        );
        Ok(IngestOutcome {
            corpus_version: version,
            episodes: outcome,
        })
    }

    fn delete(&mut self, id: &str) -> Result<DeleteOutcome, CorpusError> {
        let Some((task, slot)) = self.by_id.get(id).cloned() else {
            return Err(CorpusError::NotFound(id.to_string()));
        };
        let version = self.version + 1;
        if !self.store.delete(id, version)? {
            return Err(CorpusError::NotFound(id.to_string()));
        }
        self.version = version;
        self.by_id.remove(id);
        let ts = self.tasks.entry(task.clone()).or_default();
        ts.poll_rebuilds();
        if let Some(m) = ts.forget(slot) {
            self.infos.remove(&m.seq);
        }
        if ts.order.is_empty() {
            self.tasks.remove(&task);
            self.task_dim.remove(&task);
        }
        self.shared
            .telemetry
            .episodes_deleted
            .fetch_add(1, Ordering::Relaxed);
        let touched = HashSet::from([task]);
        self.publish(&touched)?;
        Ok(DeleteOutcome {
            episode_id: id.to_string(),
            corpus_version: version,
        })
    }

    /// Adds a stored episode as the newest of its task: matches it against every earlier
    /// episode (earlier as `a`), and marks the frames whose matches changed.
    fn add(&mut self, stored: StoredEpisode) {
        self.on_pool(|w| w.add_here(stored));
    }

    /// [`Self::add`], on the current thread.
    fn add_here(&mut self, stored: StoredEpisode) {
        let member = Member::new(stored);
        let (seq, episode, g) = (member.seq, Arc::clone(&member.episode), &member.g);
        let info = Arc::clone(&member.info);
        self.task_dim
            .entry(episode.task.clone())
            .or_insert_with(|| (episode.dim, episode.id.clone()));
        self.infos.insert(seq, Arc::clone(&info));
        let episode_task = episode.task.clone();
        let ts = self.tasks.entry(episode.task.clone()).or_default();
        ts.index_pending();
        ts.poll_rebuilds();
        let slot = ts.members.len() as Slot;
        let n = episode.len();
        // The new episode meets every candidate: widened once if it is held in f16.
        let wide = episode.embeddings.view().f32();
        let t0 = Instant::now();
        let earlier: Vec<Candidate> = match &ts.index {
            None => ts
                .order
                .values()
                .map(|&slot| Candidate { slot, rows: 0..n })
                .collect(),
            Some(index) => index.candidates(EpisodeView {
                embeddings: EmbRef::F32(&wide),
                g,
                dim: episode.dim,
            }),
        };
        let cap = ts.index.as_ref().and(self.opts.params.top_m).map(kept_cap);
        let t_nominate = t0.elapsed();
        let own_bounds = ts
            .bounds
            .as_ref()
            .map(|tb| tb.basis.rows(EmbRef::F32(&wide), episode.dim));
        let (pairs, t_against) = {
            let b = EpisodeView {
                embeddings: EmbRef::F32(&wide),
                g,
                dim: episode.dim,
            };
            // With capped lists, an earlier frame wants a representative only above the last
            // entry of its list once the list is full.
            let floors: Vec<Option<Vec<f64>>> = earlier
                .iter()
                .map(|c| {
                    let (c_max, rows) = (cap?, ts.kept.rows(c.slot)?);
                    Some((0..rows.frames()).map(|k| rows.floor(k, c_max)).collect())
                })
                .collect();
            let views: Vec<Matched<'_>> = earlier
                .iter()
                .zip(&floors)
                .filter_map(|(c, f)| Some((ts.members[c.slot as usize].as_ref()?, c, f)))
                .map(|(m, c, f)| {
                    let v = EpisodeView::of(&m.episode, &m.g);
                    let bounds = ts
                        .bounds
                        .as_ref()
                        .and_then(|tb| tb.rows.get(c.slot as usize)?.as_ref())
                        .zip(own_bounds.as_ref())
                        .map(|(ra, rb)| (ra.view(), rb.view()));
                    let wanted = Wanted {
                        a_above: f.as_deref().filter(|f| f.len() == v.len()),
                        defer_b: cap.is_some(),
                        bounds,
                    };
                    (v, c.rows.clone(), wanted)
                })
                .collect();
            let mut pairs =
                match_against(&views, b, &self.mp, self.opts.threads, &mut self.scratch);
            let t_against = t0.elapsed();
            if let Some(c) = cap {
                score_wanted(&views, b, &mut pairs, c, &self.mp, self.pool.is_some());
            }
            (pairs, t_against)
        };
        let t_pairs = t0.elapsed();
        // The new episode's own frames: one representative per earlier episode, gathered in
        // ingest order, then stably sorted by similarity so that ties keep that order.
        let pairs_matched = pairs.len();
        let mut own: Vec<Vec<(f64, FrameId)>> = vec![Vec::new(); n];
        let earlier: Vec<Slot> = earlier
            .into_iter()
            .filter(|c| ts.members[c.slot as usize].is_some())
            .map(|c| c.slot)
            .collect();
        for (&a, pair) in earlier.iter().zip(&pairs) {
            for (list, rep) in own.iter_mut().zip(&pair.b_in_a) {
                if let Some(r) = rep {
                    list.push((r.sim, ts.kept.id(a, r.k as usize)));
                }
            }
        }
        let own = Rows::from_lists(own, cap);
        // The ids the new episode's frames get.
        let own_id = ts.kept.next_id(0);
        // Each earlier frame with a representative in the new episode gains it at its place.
        // Episodes' lists are disjoint, so they are updated on several threads.
        let mut pair_of: Vec<Option<&PairMatches>> = vec![None; ts.kept.slots()];
        for (&a, p) in earlier.iter().zip(&pairs) {
            pair_of[a as usize] = Some(p);
        }
        let (all_rows, ids) = ts.kept.rows_mut();
        let mut work: Vec<(Slot, &mut Rows, &PairMatches)> = all_rows
            .filter_map(|(s, f)| pair_of[s as usize].map(|p| (s, f, p)))
            .collect();
        let members = &ts.members;
        let vectors = |s: Slot| vectors_of(members, s);
        let apply = |(a, rows, pair): &mut (Slot, &mut Rows, &PairMatches)| {
            let mut changed = Vec::new();
            for (k, rep) in pair.a_in_b.iter().enumerate() {
                if let Some(r) = rep {
                    // Not when it is below every kept one of a full list.
                    let mut exact = |id| exact_sim(ids, &vectors, (*a, k), id);
                    if rows.insert(k, r.sim, own_id + r.k, cap, &mut exact) {
                        changed.push(k as u32);
                    }
                }
            }
            (*a, changed)
        };
        let changed: Vec<(Slot, Vec<u32>)> = if self.pool.is_none() {
            work.iter_mut().map(apply).collect()
        } else {
            work.par_iter_mut().map(apply).collect()
        };
        drop(work);
        for (a, frames) in changed {
            if !frames.is_empty() {
                ts.dirty.entry(a).or_default().extend(frames);
            }
        }
        ts.kept.push(own, g);
        ts.dirty.insert(slot, (0..n as u32).collect());
        ts.order.insert(seq, slot);
        ts.frames += n;
        self.by_id
            .insert(episode.id.clone(), (episode.task.clone(), slot));
        ts.members.push(Some(member));
        let t_kept = t0.elapsed();
        if ts.index.is_some() {
            ts.unindexed.push(slot);
            if let (Some(tb), Some(rows)) = (ts.bounds.as_mut(), own_bounds) {
                if tb.rows.len() <= slot as usize {
                    tb.rows.resize_with(slot as usize + 1, || None);
                }
                tb.rows[slot as usize] = Some(rows);
            }
            tracing::debug!(
                pairs = pairs_matched,
                nominate_ms = t_nominate.as_secs_f64() * 1e3,
                pairs_ms = (t_pairs - t_nominate).as_secs_f64() * 1e3,
                wanted_ms = (t_pairs - t_against).as_secs_f64() * 1e3,
                kept_ms = (t_kept - t_pairs).as_secs_f64() * 1e3,
                "episode matched"
            );
        } else if let Engine::Hnsw {
            switch_frames,
            index,
        } = self.opts.engine
        {
            if ts.frames >= switch_frames {
                let t = Instant::now();
                let live: Vec<ToIndex<'_>> = ts
                    .order
                    .values()
                    .filter_map(|&s| {
                        let m = ts.members.get(s as usize)?.as_ref()?;
                        Some((s, ts.view(s)?, Some(&m.episode)))
                    })
                    .collect();
                let mut ip = index;
                ip.episodes_per_query = ip
                    .episodes_per_query
                    .max(self.opts.params.top_m.unwrap_or(0));
                let built = TaskIndex::build(ip, self.opts.params.tau, self.mp.keep, &live);
                drop(live);
                if let Some(m) = self.opts.params.top_m {
                    ts.kept.cap_all(kept_cap(m));
                }
                tracing::info!(
                    task = %episode_task,
                    frames = ts.frames,
                    episodes = built.live_episodes(),
                    secs = format!("{:.2}", t.elapsed().as_secs_f64()),
                    "task switched from the exact engine to hnsw (band graphs built)"
                );
                ts.index = Some(built);
                ts.fit_bounds(self.opts.bound_dim, index.fit_frames);
            }
        }
    }

    /// Relabels the touched tasks' dirty frames, and publishes the current version.
    fn publish(&mut self, touched: &HashSet<String>) -> Result<(), CorpusError> {
        self.on_pool(|w| w.publish_here(touched))
    }

    /// [`Self::publish`], on the current thread.
    fn publish_here(&mut self, touched: &HashSet<String>) -> Result<(), CorpusError> {
        let t0 = Instant::now();
        let mut stats_took = Duration::ZERO;
        let prev = self.latest();
        let mut tasks = prev.tasks.clone();
        for name in touched {
            match self.tasks.get_mut(name) {
                None => {
                    tasks.remove(name);
                }
                Some(ts) => {
                    let mut snap = index_while_relabelling(
                        name,
                        ts,
                        &self.opts.params,
                        self.version,
                        self.opts.threads,
                    );
                    snap.stats.vectors = Some(self.opts.vectors);
                    if let (Some(ix), Engine::Hnsw { switch_frames, .. }) =
                        (snap.stats.index.as_mut(), self.opts.engine)
                    {
                        ix.switch_frames = Some(switch_frames);
                    }
                    let t = Instant::now();
                    if let Ok(json) = serde_json::to_string(&snap.stats) {
                        // Derived data: a failure here loses one history row, not an episode.
                        if let Err(e) = self.store.record_stats(name, self.version, &json) {
                            tracing::warn!(task = %name, "stats history not recorded: {e}");
                        }
                    }
                    stats_took += t.elapsed();
                    tasks.insert(name.clone(), Arc::new(snap));
                }
            }
        }
        let t_tasks = t0.elapsed();
        let order: Vec<Arc<EpisodeInfo>> = self.infos.values().cloned().collect();
        let episodes: HashMap<String, Arc<EpisodeInfo>> = order
            .iter()
            .map(|i| (i.episode_id.clone(), Arc::clone(i)))
            .collect();
        let snap = Arc::new(Snapshot {
            version: self.version,
            tasks,
            frames: order.iter().map(|i| i.frames).sum(),
            episodes: Arc::new(episodes),
            order: Arc::new(order),
        });
        let t_snapshot = t0.elapsed();
        publish_snapshot(&self.shared, snap, self.opts.keep_versions);
        tracing::debug!(
            version = self.version,
            tasks_ms = t_tasks.as_secs_f64() * 1e3,
            stats_history_ms = stats_took.as_secs_f64() * 1e3,
            episodes_ms = (t_snapshot - t_tasks).as_secs_f64() * 1e3,
            swap_ms = (t0.elapsed() - t_snapshot).as_secs_f64() * 1e3,
            "published"
        );
        Ok(())
    }

    fn latest(&self) -> Arc<Snapshot> {
        match self.shared.versions.read() {
            Ok(v) => Arc::clone(&v.latest),
            Err(p) => Arc::clone(&p.into_inner().latest),
        }
    }
}

/// An earlier episode to match a new one against: its view, the new episode's frames to
/// match, and the representatives wanted.
type Matched<'v> = (EpisodeView<'v>, std::ops::Range<usize>, Wanted<'v>);

/// Scores the new episode's deferred representatives ([`Wanted::defer_b`]) that can still be
/// among its frame's best `cap`, whose list is cut to `cap` after this. For each frame, the
/// `cap`-th largest lower bound on a representative's exact score that is certain to be kept
/// is a threshold; a deferred one whose f32 score plus the f32 error bound is below it
/// ranks strictly below `cap` others, so it would be cut. Only the others are scored in f64.
fn score_wanted(
    views: &[Matched<'_>],
    b: EpisodeView<'_>,
    pairs: &mut [PairMatches],
    cap: usize,
    mp: &MatchParams,
    parallel: bool,
) {
    // Exact scores lie within half the margin of f32 ones: a whole margin is safe.
    let margin = f64::from(nomination_margin(b.dim));
    let deferred = |p: &PairMatches, j: usize| {
        p.b_deferred
            .get(j)
            .copied()
            .filter(|&i| i != NOT_DEFERRED)
            .map(|i| (i as usize, p.b_best_band[j]))
    };
    // Frame `j`'s scores: (pair, representative) for each deferred one that can matter.
    // Frames are independent (each reads and sets only its own entries), so they are
    // scored on the writer's threads and set afterwards.
    let pairs_read: &[PairMatches] = pairs;
    let frame = |(lows, scratch): &mut (Vec<f64>, PairScratch), j: usize| {
        lows.clear();
        lows.extend(
            pairs_read
                .iter()
                .filter_map(|p| match (p.b_in_a[j], deferred(p, j)) {
                    (Some(r), _) => Some(r.sim),
                    (None, Some((_, m1))) => Some(f64::from(m1) - margin),
                    (None, None) => None,
                }),
        );
        lows.retain(|&low| low >= mp.keep);
        let threshold = if lows.len() >= cap && cap > 0 {
            *lows
                .select_nth_unstable_by(cap - 1, |x, y| y.total_cmp(x))
                .1
        } else {
            f64::NEG_INFINITY
        };
        pairs_read
            .iter()
            .zip(views)
            .enumerate()
            .filter_map(|(at, (p, (a, _, _)))| {
                let (i, m1) = deferred(p, j)?;
                (f64::from(m1) + margin >= threshold)
                    .then(|| (at, score_deferred(*a, b, (i, j), m1, mp, scratch)))
            })
            .collect::<Vec<_>>()
    };
    let init = || (Vec::with_capacity(pairs_read.len()), PairScratch::default());
    let scored: Vec<Vec<(usize, Option<Rep>)>> = if parallel {
        (0..b.len()).into_par_iter().map_init(init, frame).collect()
    } else {
        let mut state = init();
        (0..b.len()).map(|j| frame(&mut state, j)).collect()
    };
    for (j, frame) in scored.into_iter().enumerate() {
        for (at, rep) in frame {
            pairs[at].b_in_a[j] = rep;
        }
    }
}

/// Matches `b`, on the given frames, against each of `earlier` (as `a`), on up to
/// `threads` threads.
fn match_against(
    earlier: &[Matched<'_>],
    b: EpisodeView<'_>,
    mp: &MatchParams,
    threads: usize,
    scratch: &mut Vec<PairScratch>,
) -> Vec<PairMatches> {
    let threads = threads.clamp(1, earlier.len().max(1));
    if scratch.len() < threads {
        scratch.resize_with(threads, PairScratch::default);
    }
    if threads == 1 {
        let s = &mut scratch[0];
        return earlier
            .iter()
            .map(|(a, rows, w)| match_pair_rows_wanted(*a, b, rows.clone(), mp, *w, s))
            .collect();
    }
    // Each worker takes the next episode when it is done with one (pairs differ widely in
    // size: their frame ranges and how much of them the bounds skip); results are put back
    // in order.
    let next = AtomicUsize::new(0);
    let mut parts: Vec<Vec<(usize, PairMatches)>> = (0..threads).map(|_| Vec::new()).collect();
    rayon::scope(|sc| {
        for (s, part) in scratch.iter_mut().zip(parts.iter_mut()) {
            let next = &next;
            sc.spawn(move |_| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some((a, rows, w)) = earlier.get(i) else {
                    break;
                };
                part.push((i, match_pair_rows_wanted(*a, b, rows.clone(), mp, *w, s)));
            });
        }
    });
    let mut out: Vec<Option<PairMatches>> = (0..earlier.len()).map(|_| None).collect();
    for (i, p) in parts.into_iter().flatten() {
        out[i] = Some(p);
    }
    out.into_iter().map(Option::unwrap_or_default).collect()
}

/// Relabels a task ([`relabel`]) while the episodes its write added go into the graphs, as
/// two tasks of the writer's threads when it has two (the one that finishes first helps
/// with the other's parallel parts): the labels do not read the graphs, and the graphs do
/// not read the labels (at 2,500 episodes the inserts were ~8 ms of a write and the positive
/// selection and stats ran on one core).
fn index_while_relabelling(
    task: &str,
    ts: &mut TaskState,
    params: &Params,
    version: u64,
    threads: usize,
) -> TaskSnapshot {
    if threads <= 1 {
        ts.index_pending();
    }
    let pending = std::mem::take(&mut ts.unindexed);
    let mut snap = match ts.index.take() {
        Some(mut index) if !pending.is_empty() => {
            let members: Vec<(Slot, Arc<Episode>, Arc<[f64]>)> = pending
                .into_iter()
                .filter_map(|s| {
                    let m = ts.members.get(s as usize)?.as_ref()?;
                    Some((s, Arc::clone(&m.episode), Arc::clone(&m.g)))
                })
                .collect();
            let (took, snap) = rayon::join(
                || {
                    let t = Instant::now();
                    for (slot, episode, g) in &members {
                        index.insert_episode(*slot, EpisodeView::of(episode, g), Some(episode));
                    }
                    t.elapsed()
                },
                || relabel(task, ts, params, version, threads),
            );
            tracing::debug!(
                task,
                episodes = members.len(),
                insert_ms = took.as_secs_f64() * 1e3,
                "inserted in the graphs while relabelling"
            );
            ts.index = Some(index);
            snap
        }
        index => {
            ts.index = index;
            relabel(task, ts, params, version, threads)
        }
    };
    snap.stats.engine = Some(if ts.index.is_some() { "hnsw" } else { "exact" }.to_string());
    snap.stats.index = ts.index.as_ref().map(TaskIndex::stats);
    snap
}

/// A frame's recomputed labels.
struct FrameUpdate {
    k: u32,
    corrected: f64,
    num_matches: u32,
}

/// Recomputes a task's dirty frames, the advantages of the episodes holding them, the
/// positive ranking and the stats, and returns the task's new snapshot.
fn relabel(
    task: &str,
    ts: &mut TaskState,
    params: &Params,
    version: u64,
    threads: usize,
) -> TaskSnapshot {
    let t0 = Instant::now();
    let dirty: Vec<(Slot, Vec<u32>)> = std::mem::take(&mut ts.dirty)
        .into_iter()
        .filter(|(s, _)| ts.members[*s as usize].is_some())
        .map(|(s, mut frames)| {
            frames.sort_unstable();
            frames.dedup();
            (s, frames)
        })
        .collect();
    {
        let kept = &ts.kept;
        let members = &ts.members;
        let vectors = |s: Slot| vectors_of(members, s);
        let compute = |(slot, frames): &(Slot, Vec<u32>)| -> Vec<FrameUpdate> {
            let own = members[*slot as usize]
                .as_ref()
                .map_or(&[][..], |m| &m.g[..]);
            let ids = kept.frame_ids();
            frames
                .iter()
                .map(|&k| {
                    let k_ = k as usize;
                    let Some(rows) = kept.rows(*slot) else {
                        return FrameUpdate {
                            k,
                            corrected: own[k_],
                            num_matches: 0,
                        };
                    };
                    let mut exact = |id| exact_sim(ids, &vectors, (*slot, k_), id);
                    debug_assert!(rows.best_is_exact(k_, &mut exact), "slot {slot} frame {k}");
                    // The list is sorted, so those reaching ρ are a prefix of it. Lists
                    // never hold a deleted episode's entries ([`TaskState::forget`]).
                    let reach = rows.reach(k_, params.rho, &mut exact);
                    let (corrected, n) = corrected_from_ranked(
                        own[k_],
                        reach,
                        params.top_m,
                        rows.ids(k_).map(|id| ids.time_label(id)),
                    );
                    FrameUpdate {
                        k,
                        corrected,
                        num_matches: n as u32,
                    }
                })
                .collect()
        };
        let work: usize = dirty.iter().map(|(_, f)| f.len()).sum();
        // On the writer's threads (see `Writer::pool`) once there is enough to share.
        let updates: Vec<Vec<FrameUpdate>> = if threads > 1 && work >= 512 {
            dirty.par_iter().map(compute).collect()
        } else {
            dirty.iter().map(compute).collect()
        };
        for ((slot, _), up) in dirty.iter().zip(updates) {
            if let Some(m) = ts.members[*slot as usize].as_mut() {
                // Copies of the series only where a published version still shares them.
                let corrected = Arc::make_mut(&mut m.corrected);
                let num_matches = Arc::make_mut(&mut m.num_matches);
                for u in up {
                    corrected[u.k as usize] = u.corrected;
                    num_matches[u.k as usize] = u.num_matches;
                }
                ts.dirty_episodes.insert(*slot);
            }
        }
    }
    let dirty_episodes = std::mem::take(&mut ts.dirty_episodes);
    let kept = &ts.kept;
    let update = |slot: Slot, m: &mut Member| {
        m.advantage = advantage(&m.corrected, params.horizon).into();
        m.sums = metrics::episode_sums(&m.metrics_view(kept.bests(slot)), params);
    };
    if threads > 1 && dirty_episodes.len() >= 64 {
        // Every member is visited to hand the dirty ones out as disjoint borrows.
        ts.members
            .par_iter_mut()
            .enumerate()
            .filter(|(s, _)| dirty_episodes.contains(&(*s as Slot)))
            .for_each(|(s, m)| {
                if let Some(m) = m.as_mut() {
                    update(s as Slot, m);
                }
            });
    } else {
        for &slot in &dirty_episodes {
            if let Some(m) = ts.members[slot as usize].as_mut() {
                update(slot, m);
            }
        }
    }
    let t_frames = t0.elapsed();
    let slots: Vec<Slot> = ts
        .order
        .values()
        .copied()
        .filter(|&s| ts.members[s as usize].is_some())
        .collect();
    let members: Vec<&Member> = slots
        .iter()
        .filter_map(|&s| ts.members[s as usize].as_ref())
        .collect();
    let kept = &ts.kept;
    let advs: Vec<&[f64]> = members.iter().map(|m| &m.advantage[..]).collect();
    let changed: Vec<bool> = slots.iter().map(|s| dirty_episodes.contains(s)).collect();
    let (selection, truth_ranks) = (&mut ts.positive_selection, &mut ts.truth_ranks);
    let mut select = || {
        let t = Instant::now();
        let p = positive_update(&advs, &changed, params.positive_frac, selection);
        (p, t.elapsed())
    };
    let mut aggregate = || {
        let t = Instant::now();
        let sums: Vec<&metrics::EpisodeSums> = members.iter().map(|m| &m.sums).collect();
        let with_truth: Vec<(Slot, &Member)> = slots
            .iter()
            .copied()
            .zip(members.iter().copied())
            .filter(|(_, m)| m.episode.progress_true.is_some())
            .collect();
        let truth_frames: usize = with_truth.iter().map(|(_, m)| m.g.len()).sum();
        // Ranking every frame on every write is O(N log N): past the limit, an even sample
        // of the episodes (the same ones from one write to the next while the task grows
        // slowly).
        let step = truth_frames.div_ceil(GROUND_TRUTH_RANK_FRAMES).max(1);
        let sampled: Vec<(Slot, &Member)> = with_truth.iter().copied().step_by(step).collect();
        let ids: Vec<u64> = sampled.iter().map(|(_, m)| m.seq).collect();
        let views: Vec<metrics::EpisodeView<'_>> = sampled
            .iter()
            .map(|&(s, m)| m.metrics_view(kept.bests(s)))
            .collect();
        let spearmans =
            metrics::global_spearmans_with(&views.iter().collect::<Vec<_>>(), &ids, truth_ranks);
        let stats = metrics::aggregate(task, &sums, &spearmans, params, version);
        (stats, t.elapsed())
    };
    // The positive selection and the stats each read every frame of the task, and neither
    // needs the other: on two threads when the writer has them.
    let ((positive, positive_took), (stats, stats_took)) = if threads > 1 {
        rayon::join(select, aggregate)
    } else {
        (select(), aggregate())
    };
    let t_selected = t0.elapsed();
    // Each episode's positive labels are shared with its member (and so with the versions
    // before) unless this selection changed them; then its labels, in slot order.
    let mut labels = HashMap::with_capacity(slots.len());
    for (&s, p) in slots.iter().zip(positive) {
        let Some(m) = ts.members[s as usize].as_mut() else {
            continue;
        };
        if let Some(p) = p.filter(|p| *m.positive != **p) {
            m.positive = p.into();
        }
        let m = &*m;
        let entry = LabelsEntry {
            labels: Labels {
                episode_id: m.episode.id.clone(),
                task: task.to_string(),
                corpus_version: version,
                frame_index: Arc::clone(&m.frame_index),
                g: Arc::clone(&m.g),
                corrected: Arc::clone(&m.corrected),
                advantage: Arc::clone(&m.advantage),
                positive: Arc::clone(&m.positive),
                num_matches: Arc::clone(&m.num_matches),
            },
            seq: m.seq,
            episode: Arc::clone(&m.episode),
            json: OnceLock::new(),
        };
        labels.insert(m.episode.id.clone(), Arc::new(entry));
    }
    tracing::debug!(
        task,
        version,
        frames_ms = t_frames.as_secs_f64() * 1e3,
        positive_ms = positive_took.as_secs_f64() * 1e3,
        stats_ms = stats_took.as_secs_f64() * 1e3,
        selected_ms = (t_selected - t_frames).as_secs_f64() * 1e3,
        labels_ms = (t0.elapsed() - t_selected).as_secs_f64() * 1e3,
        "relabelled"
    );
    TaskSnapshot {
        task: task.to_string(),
        version,
        labels,
        stats: ServiceStats::of(stats),
    }
}
