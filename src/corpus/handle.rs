//! The handle the HTTP layer holds: it submits writes to the writer thread and reads
//! published versions, and the answers to writes.

use super::*;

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

impl PendingGuard {
    pub(super) fn new(shared: &Arc<Shared>, tasks: Vec<String>) -> Self {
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

/// The handle the HTTP layer holds: submits writes, reads published versions.
#[derive(Clone)]
pub struct CorpusHandle {
    pub(super) tx: mpsc::Sender<Job>,
    pub(super) shared: Arc<Shared>,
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
