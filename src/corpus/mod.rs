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
//!
//! # Layout, by stage
//!
//! - here: the errors, the writer's options, its state's types, and [`start`] (the rebuild
//!   from the store before the first version is published);
//! - `writer`: the writer's thread, its pool and its loop; the admission of each write;
//! - `matching`: adding an episode — its pairs, the products, the match lists;
//! - `relabel`: relabelling what changed and publishing the version;
//! - `task`: a task's members, match state, graphs and bounds;
//! - `kept`: the kept match lists of the hnsw engine, in rows;
//! - `snapshot`: the published versions readers see; `handle`: what the HTTP layer holds;
//! - `telemetry`: counters and histograms; `saved`: the labels saved at a clean shutdown;
//! - `checkpoint`: the hnsw state written to disk and loaded at start.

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

mod handle;
mod matching;
mod relabel;
mod saved;
mod snapshot;
mod task;
mod telemetry;
mod thumbnails;
mod writer;

pub use handle::{CorpusHandle, DeleteOutcome, IngestOutcome, IngestedEpisode};
use saved::*;
use snapshot::*;
pub use snapshot::{EpisodeInfo, LabelsEntry, PastVersion, ServiceStats, Snapshot, TaskSnapshot};
use task::*;
pub use telemetry::{Histogram, Telemetry};
pub use thumbnails::ThumbnailKeeper;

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

/// Marks tasks as having a write in flight until dropped (after the writer published).
struct PendingGuard {
    shared: Arc<Shared>,
    tasks: Vec<String>,
}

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

type Reply<T> = tokio::sync::oneshot::Sender<Result<T, CorpusError>>;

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
