//! Published versions: what readers see of the corpus (episodes, labels, stats), kept a few
//! versions deep and swapped under a lock held only for the pointer.

use super::*;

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
    pub(super) json: OnceLock<Vec<u8>>,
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
/// are held. The JSON is `TaskStats`'s with these keys after it.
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
    /// With `hnsw` or `auto`: the frames at which the task switches (or switched) from the
    /// exact engine to the graphs.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub switch_frames: Option<usize>,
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
            switch_frames: None,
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

pub(super) fn info_of(stored: &StoredEpisode) -> EpisodeInfo {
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

pub(super) fn publish_snapshot(shared: &Shared, snap: Arc<Snapshot>, keep: usize) {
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
