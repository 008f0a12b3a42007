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

use rusqlite::{params, Connection, OpenFlags, OptionalExtension};

use super::{ExportCorpus, ExportEpisode, ExportError, ExportTask};
use crate::correct::RunOptions;
use crate::index::{correct_task, Engine};
use crate::model::{Episode, Params, Precision};
use crate::store::{decode_episode, read_vectors, Row, SegmentFiles, EPISODE_COLUMNS};

fn store_err(dir: &Path, message: impl std::fmt::Display) -> ExportError {
    ExportError::Store {
        dir: dir.display().to_string(),
        message: message.to_string(),
    }
}

/// A read-only view of a data directory's store.
pub struct StoreAtRest {
    dir: PathBuf,
    conn: Connection,
}

impl StoreAtRest {
    /// Opens `dir/urvc.db` read-only; a directory without one is a clear error.
    pub fn open(dir: &Path) -> Result<Self, ExportError> {
        let db = dir.join("urvc.db");
        if !db.is_file() {
            return Err(store_err(
                dir,
                "no urvc.db here: is this the --data-dir of a urvc serve?",
            ));
        }
        let conn = Connection::open_with_flags(
            &db,
            OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
        )
        .map_err(|e| store_err(dir, e))?;
        conn.busy_timeout(std::time::Duration::from_secs(5))
            .map_err(|e| store_err(dir, e))?;
        Ok(StoreAtRest {
            dir: dir.to_path_buf(),
            conn,
        })
    }

    /// The latest committed corpus version (0 for an empty store).
    pub fn latest_version(&self) -> Result<u64, ExportError> {
        self.conn
            .query_row("SELECT COALESCE(MAX(version), 0) FROM versions", [], |r| {
                r.get::<_, i64>(0)
            })
            .map(|v| v as u64)
            .map_err(|e| store_err(&self.dir, e))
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
        let dir = self.dir.clone();
        let err = |e: rusqlite::Error| store_err(&dir, e);
        // One read transaction: every query sees the same committed state.
        let tx = self.conn.unchecked_transaction().map_err(err)?;
        let latest: u64 = tx
            .query_row("SELECT COALESCE(MAX(version), 0) FROM versions", [], |r| {
                r.get::<_, i64>(0)
            })
            .map_err(err)? as u64;
        let v = version.unwrap_or(latest);
        if v > latest {
            return Err(ExportError::UnknownVersion { asked: v, latest });
        }
        let rows: Vec<Row> = {
            let mut stmt = tx
                .prepare(&format!(
                    "SELECT {EPISODE_COLUMNS} FROM episodes
                     WHERE version_added <= ?1 AND (version_deleted IS NULL OR version_deleted > ?1)
                     ORDER BY seq"
                ))
                .map_err(err)?;
            let it = stmt
                .query_map(params![v as i64], Row::from_sql)
                .map_err(err)?;
            it.collect::<Result<_, _>>().map_err(err)?
        };
        let rows: Vec<Row> = rows
            .into_iter()
            .filter(|r| task.is_none_or(|t| r.task == t))
            .collect();
        if let Some(t) = task {
            if rows.is_empty() {
                return Err(ExportError::UnknownTask(t.to_string()));
            }
        }
        let mut params_of: HashMap<String, (Params, Engine, Precision)> = HashMap::new();
        for r in &rows {
            if params_of.contains_key(&r.task) {
                continue;
            }
            let stats: Option<String> = tx
                .query_row(
                    "SELECT stats FROM stats_history WHERE task = ?1 AND version <= ?2
                     ORDER BY version DESC LIMIT 1",
                    params![r.task, v as i64],
                    |row| row.get(0),
                )
                .optional()
                .map_err(err)?;
            let stats = stats.and_then(|s| serde_json::from_str::<serde_json::Value>(&s).ok());
            let params = stats
                .as_ref()
                .and_then(|s| serde_json::from_value::<Params>(s.get("params")?.clone()).ok())
                .ok_or_else(|| ExportError::NoParams {
                    task: r.task.clone(),
                    version: v,
                })?;
            // As the service held the vectors (recorded since the setting; f32 before it).
            let vectors = stats
                .as_ref()
                .and_then(|s| serde_json::from_value::<Precision>(s.get("vectors")?.clone()).ok())
                .unwrap_or_default();
            params_of.insert(r.task.clone(), (params, engine_of(stats.as_ref()), vectors));
        }
        drop(tx);
        let mut files = SegmentFiles::new(&self.dir.join("segments"));
        let mut bytes = Vec::new();
        let mut episodes = Vec::with_capacity(rows.len());
        let mut order = Vec::with_capacity(rows.len());
        for row in rows {
            order.push(row.id.clone());
            let vectors = params_of.get(&row.task).map_or(Precision::F32, |p| p.2);
            episodes.push(
                self.read_episode(row, &mut files, &mut bytes)?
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

    /// Reads one row's vectors from its segment and checks the episode against its hash.
    /// `bytes` is a buffer reused across rows.
    fn read_episode(
        &self,
        row: Row,
        files: &mut SegmentFiles,
        bytes: &mut Vec<u8>,
    ) -> Result<Episode, ExportError> {
        let bad = |what: &str| {
            store_err(
                &self.dir,
                format!("episode {:?} (seq {}): {what}", row.id, row.seq),
            )
        };
        let bytes = read_vectors(files, &row, bytes).map_err(|e| {
            bad(&format!(
                "reading its vectors from {}: {e}",
                files.path(row.segment).display()
            ))
        })?;
        let episode = decode_episode(&row, bytes).map_err(bad)?;
        Ok(episode)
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
