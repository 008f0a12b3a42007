//! A data directory's store read without taking its lock: what exports read, beside a live
//! `urvc serve` (SQLite's WAL lets it read while the service commits). It never writes.
//!
//! The store keeps everything needed to reproduce any past corpus version: each episode row
//! records the version that added it and, once deleted, the version that deleted it (its
//! vectors stay in the append-only segments), and the stats history records the parameters
//! each task was corrected with. So the episodes live at version `V` are the rows with
//! `version_added ≤ V` and no deletion at or before `V`, in `seq` (ingest) order.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use rusqlite::{params, Connection, OpenFlags, OptionalExtension};

use super::{decode_episode, read_vectors, Row, SegmentFiles, StoreError, EPISODE_COLUMNS};
use crate::model::Episode;

/// A read-only view of a data directory's store.
pub struct StoreAtRest {
    dir: PathBuf,
    conn: Connection,
}

/// The store as it was at one corpus version, read in one transaction.
pub(crate) struct VersionAtRest {
    /// The version read.
    pub version: u64,
    /// The latest committed version.
    pub latest: u64,
    /// The episodes live at `version`, in ingest order.
    pub rows: Vec<Row>,
    /// Each of their tasks' stats JSON as last recorded at or before `version`.
    pub stats: HashMap<String, Option<String>>,
}

impl StoreAtRest {
    /// Opens `dir/urvc.db` read-only; a directory without one is a clear error.
    pub fn open(dir: &Path) -> Result<Self, StoreError> {
        let db = dir.join("urvc.db");
        if !db.is_file() {
            return Err(StoreError::Corrupt(format!(
                "no urvc.db in {}: is this the --data-dir of a urvc serve?",
                dir.display()
            )));
        }
        let conn = Connection::open_with_flags(
            &db,
            OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
        )?;
        conn.busy_timeout(std::time::Duration::from_secs(5))?;
        Ok(StoreAtRest {
            dir: dir.to_path_buf(),
            conn,
        })
    }

    /// The data directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The latest committed corpus version (0 for an empty store).
    pub fn latest_version(&self) -> Result<u64, StoreError> {
        Ok(self
            .conn
            .query_row("SELECT COALESCE(MAX(version), 0) FROM versions", [], |r| {
                r.get::<_, i64>(0)
            })? as u64)
    }

    /// The store at `version` (default the latest; a later one is returned as asked, with
    /// no rows, for the caller to refuse), of `task` only when given.
    pub(crate) fn at_version(
        &mut self,
        version: Option<u64>,
        task: Option<&str>,
    ) -> Result<VersionAtRest, StoreError> {
        // One read transaction: every query sees the same committed state.
        let tx = self.conn.unchecked_transaction()?;
        let latest: u64 =
            tx.query_row("SELECT COALESCE(MAX(version), 0) FROM versions", [], |r| {
                r.get::<_, i64>(0)
            })? as u64;
        let v = version.unwrap_or(latest);
        if v > latest {
            return Ok(VersionAtRest {
                version: v,
                latest,
                rows: Vec::new(),
                stats: HashMap::new(),
            });
        }
        let rows: Vec<Row> = {
            let mut stmt = tx.prepare(&format!(
                "SELECT {EPISODE_COLUMNS} FROM episodes
                 WHERE version_added <= ?1 AND (version_deleted IS NULL OR version_deleted > ?1)
                 ORDER BY seq"
            ))?;
            let it = stmt.query_map(params![v as i64], Row::from_sql)?;
            it.collect::<Result<_, _>>()?
        };
        let rows: Vec<Row> = rows
            .into_iter()
            .filter(|r| task.is_none_or(|t| r.task == t))
            .collect();
        let mut stats = HashMap::new();
        for r in &rows {
            if stats.contains_key(&r.task) {
                continue;
            }
            let s: Option<String> = tx
                .query_row(
                    "SELECT stats FROM stats_history WHERE task = ?1 AND version <= ?2
                     ORDER BY version DESC LIMIT 1",
                    params![r.task, v as i64],
                    |row| row.get(0),
                )
                .optional()?;
            stats.insert(r.task.clone(), s);
        }
        Ok(VersionAtRest {
            version: v,
            latest,
            rows,
            stats,
        })
    }

    /// Reads one row's vectors from its segment and checks the episode against its hash.
    /// `bytes` is a buffer reused across rows.
    pub(crate) fn read_episode(
        &self,
        row: &Row,
        files: &mut SegmentFiles,
        bytes: &mut Vec<u8>,
    ) -> Result<Episode, StoreError> {
        let bad = |what: String| {
            StoreError::Corrupt(format!("episode {:?} (seq {}): {what}", row.id, row.seq))
        };
        let read = read_vectors(files, row, bytes).map_err(|e| {
            bad(format!(
                "reading its vectors from {}: {e}",
                files.path(row.segment).display()
            ))
        })?;
        decode_episode(row, read).map_err(|e| bad(e.to_string()))
    }

    /// The segment files of this store, for reading episodes from.
    pub fn segments(&self) -> SegmentFiles {
        SegmentFiles::new(&self.dir.join("segments"))
    }
}
