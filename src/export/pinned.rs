//! The corpus as it was at a past version, from the store alone (read-only).
//!
//! The service keeps only a few past versions in memory; the store keeps everything needed
//! to reproduce any of them: each episode row records the version that added it and, once
//! deleted, the version that deleted it (its vectors stay in the append-only segments), and
//! the stats history records the parameters each task was corrected with. So the episodes
//! live at version `V` are the rows with `version_added ≤ V` and no deletion at or before
//! `V`, in `seq` (ingest) order; their labels are recomputed by the exact engine with the
//! task's parameters as last recorded at or before `V`. The result does not depend on what
//! was ingested after `V` — which is what makes a pinned export byte-identical when repeated.
//!
//! This opens `urvc.db` read-only and never takes the data directory's lock, so it runs
//! beside a live `urvc serve` (SQLite's WAL lets it read while the service commits).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::{ExportCorpus, ExportEpisode, ExportError, ExportTask};
use crate::correct::RunOptions;
use crate::index::{correct_task, Engine};
use crate::model::{Episode, Params, Precision};

fn store_err(dir: &Path, message: impl std::fmt::Display) -> ExportError {
    ExportError::Store {
        dir: dir.display().to_string(),
        message: message.to_string(),
    }
}

/// A read-only view of a data directory's store, for exports.
pub struct StoreAtRest {
    store: crate::store::at_rest::StoreAtRest,
}

impl StoreAtRest {
    /// Opens `dir/urvc.db` read-only; a directory without one is a clear error.
    pub fn open(dir: &Path) -> Result<Self, ExportError> {
        let store = crate::store::at_rest::StoreAtRest::open(dir).map_err(|e| match e {
            crate::store::StoreError::Corrupt(m) if m.starts_with("no urvc.db") => store_err(
                dir,
                "no urvc.db here: is this the --data-dir of a urvc serve?",
            ),
            other => store_err(dir, other),
        })?;
        Ok(StoreAtRest { store })
    }

    /// The latest committed corpus version (0 for an empty store).
    pub fn latest_version(&self) -> Result<u64, ExportError> {
        self.store
            .latest_version()
            .map_err(|e| store_err(self.store.dir(), e))
    }

    /// The corpus at `version` (default the latest), of `task` only when given, corrected
    /// again by the engine each task's stats recorded, on up to `threads` threads (the labels
    /// do not depend on it).
    pub fn corpus_at(
        &mut self,
        version: Option<u64>,
        task: Option<&str>,
        threads: usize,
    ) -> Result<ExportCorpus, ExportError> {
        let dir: PathBuf = self.store.dir().to_path_buf();
        let at = self
            .store
            .at_version(version, task)
            .map_err(|e| store_err(&dir, e))?;
        let v = at.version;
        if v > at.latest {
            return Err(ExportError::UnknownVersion {
                asked: v,
                latest: at.latest,
            });
        }
        if let Some(t) = task {
            if at.rows.is_empty() {
                return Err(ExportError::UnknownTask(t.to_string()));
            }
        }
        let mut params_of: HashMap<String, (Params, Engine, Precision)> = HashMap::new();
        for (name, recorded) in &at.stats {
            let stats = recorded
                .as_deref()
                .and_then(|s| serde_json::from_str::<serde_json::Value>(s).ok());
            let params = stats
                .as_ref()
                .and_then(|s| serde_json::from_value::<Params>(s.get("params")?.clone()).ok())
                .ok_or_else(|| ExportError::NoParams {
                    task: name.clone(),
                    version: v,
                })?;
            // As the service held the vectors (recorded since the setting; f32 before it).
            let vectors = stats
                .as_ref()
                .and_then(|s| serde_json::from_value::<Precision>(s.get("vectors")?.clone()).ok())
                .unwrap_or_default();
            params_of.insert(name.clone(), (params, engine_of(stats.as_ref()), vectors));
        }
        let mut files = self.store.segments();
        let mut bytes = Vec::new();
        let mut episodes = Vec::with_capacity(at.rows.len());
        let mut order = Vec::with_capacity(at.rows.len());
        for row in &at.rows {
            order.push(row.id.clone());
            let vectors = params_of.get(&row.task).map_or(Precision::F32, |p| p.2);
            episodes.push(
                self.store
                    .read_episode(row, &mut files, &mut bytes)
                    .map_err(|e| store_err(&dir, e))?
                    .with_precision(vectors),
            );
        }
        let mut tasks = std::collections::BTreeMap::new();
        let mut by_task: std::collections::BTreeMap<&str, Vec<&Episode>> = Default::default();
        for e in &episodes {
            by_task.entry(e.task.as_str()).or_default().push(e);
        }
        for (name, eps) in by_task {
            let (params, engine, _) = params_of[name];
            let result = correct_task(
                name,
                &eps,
                &params,
                engine,
                RunOptions {
                    corpus_version: v,
                    threads,
                    ..RunOptions::default()
                },
                &mut |_| {},
            );
            let exported = result
                .labels
                .into_iter()
                .zip(&eps)
                .map(|(labels, e)| ExportEpisode {
                    labels,
                    num_frames: e.num_frames,
                    meta: e.meta.clone(),
                })
                .collect();
            tasks.insert(
                name.to_string(),
                ExportTask {
                    params,
                    episodes: exported,
                },
            );
        }
        Ok(ExportCorpus {
            corpus_version: v,
            tasks,
            order,
        })
    }
}

/// The engine a task's recorded stats say its labels came from: `hnsw`, with the graph
/// settings and switch size recorded with it, or else exact. The hnsw engine is
/// deterministic given the episodes in ingest order, so this recomputes the labels the
/// service published, unless it restarted or deleted episodes in between (those change which
/// pairs its graphs nominate, within the agreement bound).
fn engine_of(stats: Option<&serde_json::Value>) -> Engine {
    let Some(s) = stats else {
        return Engine::Exact;
    };
    if s.get("engine").and_then(|e| e.as_str()) != Some("hnsw") {
        return Engine::Exact;
    }
    let ix = s.get("index");
    let params = ix
        .and_then(|i| i.get("params"))
        .and_then(|p| serde_json::from_value::<crate::index::IndexParams>(p.clone()).ok());
    let switch = ix
        .and_then(|i| i.get("switch_frames"))
        .and_then(|f| f.as_u64());
    match (params, switch) {
        (Some(index), Some(switch_frames)) => Engine::Hnsw {
            index,
            switch_frames: switch_frames as usize,
        },
        _ => Engine::Exact,
    }
}
