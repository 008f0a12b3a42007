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
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use rusqlite::{params, Connection, OpenFlags, OptionalExtension};

use super::{ExportCorpus, ExportEpisode, ExportError, ExportTask};
use crate::correct::{correct_task, RunOptions};
use crate::model::{Episode, Params};
use crate::store::content_hash;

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

/// One episode row, before its vectors are read.
struct Row {
    seq: i64,
    id: String,
    task: String,
    dim: usize,
    frames: usize,
    num_frames: u64,
    frame_index: Vec<u8>,
    progress_true: Option<Vec<u8>>,
    meta: Option<String>,
    hash: String,
    segment: u32,
    offset: u64,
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
    /// again by the exact engine on up to `threads` threads (the labels do not depend on it).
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
                .prepare(
                    "SELECT seq, episode_id, task, dim, frames, num_frames, frame_index,
                            progress_true, meta, content_hash, segment, byte_offset
                     FROM episodes
                     WHERE version_added <= ?1 AND (version_deleted IS NULL OR version_deleted > ?1)
                     ORDER BY seq",
                )
                .map_err(err)?;
            let it = stmt
                .query_map(params![v as i64], |r| {
                    Ok(Row {
                        seq: r.get(0)?,
                        id: r.get(1)?,
                        task: r.get(2)?,
                        dim: r.get::<_, i64>(3)? as usize,
                        frames: r.get::<_, i64>(4)? as usize,
                        num_frames: r.get::<_, i64>(5)? as u64,
                        frame_index: r.get(6)?,
                        progress_true: r.get(7)?,
                        meta: r.get(8)?,
                        hash: r.get(9)?,
                        segment: r.get(10)?,
                        offset: r.get::<_, i64>(11)? as u64,
                    })
                })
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
        let mut params_of: HashMap<String, Params> = HashMap::new();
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
            let params = stats
                .and_then(|s| serde_json::from_str::<serde_json::Value>(&s).ok())
                .and_then(|s| serde_json::from_value::<Params>(s.get("params")?.clone()).ok())
                .ok_or_else(|| ExportError::NoParams {
                    task: r.task.clone(),
                    version: v,
                })?;
            params_of.insert(r.task.clone(), params);
        }
        drop(tx);
        let mut files: HashMap<u32, File> = HashMap::new();
        let mut episodes = Vec::with_capacity(rows.len());
        let mut order = Vec::with_capacity(rows.len());
        for row in rows {
            order.push(row.id.clone());
            episodes.push(self.read_episode(row, &mut files)?);
        }
        let mut tasks = std::collections::BTreeMap::new();
        let mut by_task: std::collections::BTreeMap<&str, Vec<&Episode>> = Default::default();
        for e in &episodes {
            by_task.entry(e.task.as_str()).or_default().push(e);
        }
        for (name, eps) in by_task {
            let params = params_of[name];
            let result = correct_task(
                name,
                &eps,
                &params,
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
    fn read_episode(
        &self,
        row: Row,
        files: &mut HashMap<u32, File>,
    ) -> Result<Episode, ExportError> {
        let bad = |what: &str| {
            store_err(
                &self.dir,
                format!("episode {:?} (seq {}): {what}", row.id, row.seq),
            )
        };
        let file = match files.entry(row.segment) {
            std::collections::hash_map::Entry::Occupied(o) => o.into_mut(),
            std::collections::hash_map::Entry::Vacant(slot) => {
                let path = self
                    .dir
                    .join("segments")
                    .join(format!("{:06}.vec", row.segment));
                slot.insert(
                    File::open(&path)
                        .map_err(|e| store_err(&self.dir, format!("{}: {e}", path.display())))?,
                )
            }
        };
        let mut bytes = vec![0u8; row.frames * row.dim * 4];
        file.read_exact_at(&mut bytes, row.offset)
            .map_err(|e| bad(&format!("reading its vectors: {e}")))?;
        let embeddings: Vec<f32> = bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if row.frame_index.len() != row.frames * 8 {
            return Err(bad("frame_index has the wrong length"));
        }
        let frame_index: Vec<u64> = row
            .frame_index
            .chunks_exact(8)
            .map(|c| u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect();
        let progress_true = row.progress_true.as_ref().map(|b| {
            b.chunks_exact(8)
                .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect::<Vec<f64>>()
        });
        let meta = match &row.meta {
            None => None,
            Some(m) => Some(serde_json::from_str(m).map_err(|_| bad("meta is not JSON"))?),
        };
        let episode = Episode {
            id: row.id.clone(),
            task: row.task.clone(),
            dim: row.dim,
            embeddings,
            frame_index,
            num_frames: row.num_frames,
            progress_true,
            meta,
        };
        if format!("{:016x}", content_hash(&episode)) != row.hash {
            return Err(bad("content does not match its hash"));
        }
        Ok(episode)
    }
}
