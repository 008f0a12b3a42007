//! Durable state: SQLite (schema in `migrations/`) for tasks, episodes, corpus versions and
//! the stats history, and append-only vector segments ([`segment`]) read back at open;
//! [`thumbnails`] keeps the frame previews of episodes that came from images.
//!
//! An ingest is one durable step: the vectors are appended and fsynced first, then the
//! episode rows and the new version are committed in one SQLite transaction (WAL,
//! `synchronous = FULL`). A crash between the two leaves only orphan bytes at a segment's
//! end, trimmed at the next open, so there is never a row without its vectors. Derived state
//! (matches, labels) is not stored: it is recomputed from the episodes at start.
//!
//! Calls here block (fsync, SQLite): the service calls them from its writer thread only.
//!
//! One file, though long: an ingest is one durable step across the segments and the
//! database, and its ordering (fsync before commit, orphans trimmed at open) is read here
//! whole; the segment files, the thumbnails and the read-only view have their own.

pub mod at_rest;
pub mod segment;
pub mod thumbnails;

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use rusqlite::{params, Connection, OptionalExtension};
use rusqlite_migration::{Migrations, M};

use crate::model::{Episode, Precision};
pub(crate) use segment::SegmentFiles;
use segment::Segments;

/// Why the store failed; each names the file or the row at fault.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{what} {path}: {source}")]
    Io {
        path: PathBuf,
        what: String,
        source: std::io::Error,
    },
    #[error("database: {0}")]
    Sql(#[from] rusqlite::Error),
    #[error("database schema: {0}")]
    Migration(#[from] rusqlite_migration::Error),
    #[error("store is corrupt: {0}")]
    Corrupt(String),
    #[error("data directory {0} is in use by another urvc process")]
    Locked(PathBuf),
}

impl StoreError {
    /// Whether the file system ran out of space or quota: `ENOSPC` / `EDQUOT` from a file
    /// write, or SQLite's `SQLITE_FULL` (its own mapping of the same).
    pub fn is_storage_full(&self) -> bool {
        match self {
            StoreError::Io { source, .. } => is_disk_full(source),
            StoreError::Sql(q) => q.sqlite_error_code() == Some(rusqlite::ErrorCode::DiskFull),
            _ => false,
        }
    }
}

/// Whether an I/O error means the file system ran out of space or quota.
pub fn is_disk_full(e: &std::io::Error) -> bool {
    matches!(e.raw_os_error(), Some(libc::ENOSPC | libc::EDQUOT))
}

/// An episode as the store holds it, with its place in the corpus history.
#[derive(Debug, Clone)]
pub struct StoredEpisode {
    /// Ingest order (unique, increasing).
    pub seq: u64,
    /// The corpus version in which it was (last) added.
    pub version_added: u64,
    pub content_hash: u64,
    /// Shared with the published snapshots (readers see the vectors without a copy).
    pub episode: std::sync::Arc<Episode>,
}

/// What [`Store::open`] found.
pub struct Opened {
    pub store: Store,
    /// Live episodes in ingest order.
    pub episodes: Vec<StoredEpisode>,
    /// The latest committed corpus version (0 for a new store).
    pub version: u64,
    /// Orphan vector bytes trimmed from segment ends (a crash between fsync and commit).
    pub orphan_bytes: u64,
}

/// The open store: one SQLite connection and the vector segments. Single writer.
pub struct Store {
    dir: PathBuf,
    conn: Connection,
    segments: Segments,
    next_seq: u64,
    /// Held for the store's lifetime: an exclusive `flock` on `LOCK`, so a second process on
    /// the same directory fails at open instead of interleaving appends.
    _lock: File,
}

fn migrations() -> Migrations<'static> {
    Migrations::new(vec![M::up(include_str!("../../migrations/001_init.sql"))])
}

fn io_err(path: &Path, what: &str, e: std::io::Error) -> StoreError {
    StoreError::Io {
        path: path.to_path_buf(),
        what: what.to_string(),
        source: e,
    }
}

/// Opens (creating if needed) a connection to the database in `dir`, schema migrated.
fn connect(dir: &Path) -> Result<Connection, StoreError> {
    let mut conn = Connection::open(dir.join("urvc.db"))?;
    conn.pragma_update(None, "journal_mode", "WAL")?;
    conn.pragma_update(None, "synchronous", "FULL")?;
    conn.pragma_update(None, "foreign_keys", "ON")?;
    conn.busy_timeout(std::time::Duration::from_secs(5))?;
    migrations().to_latest(&mut conn)?;
    Ok(conn)
}

/// Takes the data directory's `LOCK` (an exclusive `flock`, not waited for), held while the
/// returned file is open (see [`Store::open`] on children).
fn lock_dir(dir: &Path) -> Result<File, StoreError> {
    use std::os::fd::AsRawFd;
    let path = dir.join("LOCK");
    let f = File::create(&path).map_err(|e| io_err(&path, "creating", e))?;
    // SAFETY: flock on a file descriptor we own; no memory is involved.
    let rc = unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if rc != 0 {
        return Err(StoreError::Locked(dir.to_path_buf()));
    }
    Ok(f)
}

/// FNV-1a 64: a stable content hash (std's hashers may change between releases).
#[derive(Clone, Copy)]
struct Fnv(u64);

impl Fnv {
    fn new() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }
    fn bytes(&mut self, b: &[u8]) {
        for &x in b {
            self.0 ^= u64::from(x);
            self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
        }
    }
    fn field(&mut self, b: &[u8]) {
        self.bytes(&(b.len() as u64).to_le_bytes());
        self.bytes(b);
    }
}

/// The content hash of a validated episode: equal for equal episodes, so a re-POST of the
/// same episode is recognised as a no-op and checked at load against bit rot.
pub fn content_hash(e: &Episode) -> u64 {
    let mut h = Fnv::new();
    h.field(e.id.as_bytes());
    h.field(e.task.as_bytes());
    h.field(&(e.dim as u64).to_le_bytes());
    h.field(&f32_bytes(&e.embeddings.view().f32()));
    h.field(&u64_bytes(&e.frame_index));
    h.field(&e.num_frames.to_le_bytes());
    match &e.progress_true {
        Some(p) => h.field(&f64_bytes(p)),
        None => h.field(b"-"),
    }
    match &e.meta {
        Some(m) => h.field(m.to_string().as_bytes()),
        None => h.field(b"-"),
    }
    h.0
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}
fn u64_bytes(v: &[u64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}
fn f64_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

/// An episode row as read back, before its vectors are attached. The store and the export
/// (which reads a data directory at rest) read rows the same way: [`EPISODE_COLUMNS`],
/// [`Row::from_sql`], [`decode_episode`].
pub(crate) struct Row {
    pub(crate) seq: u64,
    pub(crate) id: String,
    pub(crate) task: String,
    pub(crate) dim: usize,
    pub(crate) frames: usize,
    pub(crate) num_frames: u64,
    pub(crate) frame_index: Vec<u8>,
    pub(crate) progress_true: Option<Vec<u8>>,
    pub(crate) meta: Option<String>,
    pub(crate) hash: String,
    pub(crate) segment: u32,
    pub(crate) offset: u64,
    pub(crate) version_added: u64,
}

/// The columns [`Row::from_sql`] reads, in its order.
pub(crate) const EPISODE_COLUMNS: &str = "seq, episode_id, task, dim, frames, num_frames, \
     frame_index, progress_true, meta, content_hash, segment, byte_offset, version_added";

impl Row {
    /// A row selected with [`EPISODE_COLUMNS`].
    pub(crate) fn from_sql(r: &rusqlite::Row<'_>) -> rusqlite::Result<Row> {
        Ok(Row {
            seq: r.get::<_, i64>(0)? as u64,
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
            version_added: r.get::<_, i64>(12)? as u64,
        })
    }

    /// Bytes of its vectors in its segment.
    pub(crate) fn vector_bytes(&self) -> usize {
        self.frames * self.dim * 4
    }
}

/// The episode a row and its vector bytes describe, checked against its content hash; the
/// error says what is wrong with it.
pub(crate) fn decode_episode(row: &Row, vectors: &[u8]) -> Result<Episode, &'static str> {
    if vectors.len() != row.vector_bytes() {
        return Err("vectors lie past the end of their segment");
    }
    let embeddings: Vec<f32> = vectors
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    if row.frame_index.len() != row.frames * 8 {
        return Err("frame_index has the wrong length");
    }
    let frame_index: Vec<u64> = row
        .frame_index
        .chunks_exact(8)
        .map(|c| u64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
        .collect();
    let progress_true = row.progress_true.as_ref().map(|b| {
        b.chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
            .collect::<Vec<f64>>()
    });
    let meta = match &row.meta {
        None => None,
        Some(m) => Some(serde_json::from_str(m).map_err(|_| "meta is not JSON")?),
    };
    let episode = Episode {
        id: row.id.clone(),
        task: row.task.clone(),
        dim: row.dim,
        embeddings: embeddings.into(),
        frame_index,
        num_frames: row.num_frames,
        progress_true,
        meta,
    };
    if format!("{:016x}", content_hash(&episode)) != row.hash {
        return Err("content does not match its hash");
    }
    Ok(episode)
}

impl Store {
    /// Opens the store in `dir` (creating it), trims orphan vectors, and loads every live
    /// episode, verifying each against its content hash.
    ///
    /// The store holds the directory's lock, an `flock` on its `LOCK` file, until it is
    /// dropped; another open meanwhile fails with [`StoreError::Locked`]. An `flock` lasts
    /// while any descriptor of the file is open, and a child process holds a copy of every
    /// descriptor from its fork until its exec (std opens files close-on-exec). So in a
    /// program that spawns children on other threads, a store just dropped can still be
    /// locked while a spawn is under way, and reopening it at once can fail. `urvc serve`
    /// spawns none; the tests that do keep spawns and open stores apart with one mutex
    /// (`tests/audit_cli.rs`).
    pub fn open(dir: &Path) -> Result<Opened, StoreError> {
        Store::open_at(dir, Precision::F32)
    }

    /// [`Store::open`], the episodes held at `precision` (each checked against its hash as
    /// stored, then rounded: the corpus is never in memory at f32 as a whole).
    pub fn open_at(dir: &Path, precision: Precision) -> Result<Opened, StoreError> {
        std::fs::create_dir_all(dir).map_err(|e| io_err(dir, "creating", e))?;
        let lock = lock_dir(dir)?;
        let conn = connect(dir)?;
        let (segments, orphan_bytes) = {
            let mut ends: HashMap<u32, u64> = HashMap::new();
            let mut stmt = conn.prepare(
                "SELECT segment, MAX(byte_offset + frames * dim * 4) FROM episodes GROUP BY segment",
            )?;
            let rows = stmt.query_map([], |r| Ok((r.get::<_, u32>(0)?, r.get::<_, i64>(1)?)))?;
            for row in rows {
                let (s, end) = row?;
                ends.insert(s, end as u64);
            }
            Segments::open(&dir.join("segments"), &ends)?
        };
        let version: u64 = conn
            .query_row("SELECT COALESCE(MAX(version), 0) FROM versions", [], |r| {
                r.get::<_, i64>(0)
            })
            .map(|v| v as u64)?;
        let next_seq: u64 = conn
            .query_row("SELECT COALESCE(MAX(seq), 0) + 1 FROM episodes", [], |r| {
                r.get::<_, i64>(0)
            })
            .map(|v| v as u64)?;
        let rows: Vec<Row> = {
            let mut stmt = conn.prepare(&format!(
                "SELECT {EPISODE_COLUMNS} FROM episodes WHERE state = 'live' ORDER BY seq"
            ))?;
            let it = stmt.query_map([], Row::from_sql)?;
            it.collect::<Result<_, _>>()?
        };
        let mut files = segments.files();
        let mut bytes = Vec::new();
        let mut episodes = Vec::with_capacity(rows.len());
        for row in rows {
            episodes.push(row_to_episode(row, &mut files, &mut bytes, precision)?);
        }
        Ok(Opened {
            store: Store {
                dir: dir.to_path_buf(),
                conn,
                segments,
                next_seq,
                _lock: lock,
            },
            episodes,
            version,
            orphan_bytes,
        })
    }

    /// The data directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Makes `episodes` durable as corpus version `version`: vectors appended and fsynced,
    /// then rows, tasks and the version committed together. Returns each episode's seq.
    pub fn ingest(
        &mut self,
        episodes: &[(&Episode, u64)],
        version: u64,
    ) -> Result<Vec<u64>, StoreError> {
        let mut extents = Vec::with_capacity(episodes.len());
        for (e, _) in episodes {
            extents.push(
                self.segments
                    .append(&f32_bytes(&e.embeddings.view().f32()))?,
            );
        }
        let tx = self.conn.transaction()?;
        let mut seqs = Vec::with_capacity(episodes.len());
        {
            let mut task_stmt =
                tx.prepare_cached("INSERT OR IGNORE INTO tasks (name, dim) VALUES (?1, ?2)")?;
            let mut ep_stmt = tx.prepare_cached(
                "INSERT INTO episodes (seq, episode_id, task, dim, frames, num_frames, frame_index,
                     progress_true, meta, content_hash, segment, byte_offset, version_added)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13)",
            )?;
            for (i, ((e, hash), ext)) in episodes.iter().zip(&extents).enumerate() {
                let seq = self.next_seq + i as u64;
                task_stmt.execute(params![e.task, e.dim as i64])?;
                ep_stmt.execute(params![
                    seq as i64,
                    e.id,
                    e.task,
                    e.dim as i64,
                    e.len() as i64,
                    e.num_frames as i64,
                    u64_bytes(&e.frame_index),
                    e.progress_true.as_deref().map(f64_bytes),
                    e.meta.as_ref().map(ToString::to_string),
                    format!("{hash:016x}"),
                    ext.segment,
                    ext.offset as i64,
                    version as i64,
                ])?;
                seqs.push(seq);
            }
            let ids: Vec<&str> = episodes.iter().map(|(e, _)| e.id.as_str()).collect();
            tx.execute(
                "INSERT INTO versions (version, op, episodes, at_ms) VALUES (?1, 'ingest', ?2, ?3)",
                params![version as i64, serde_json::json!(ids).to_string(), now_ms()],
            )?;
        }
        tx.commit()?;
        self.next_seq += episodes.len() as u64;
        Ok(seqs)
    }

    /// Marks live episode `id` deleted as corpus version `version` (its vectors stay in the
    /// append-only segment, unreferenced by any live row). Returns whether it existed.
    pub fn delete(&mut self, id: &str, version: u64) -> Result<bool, StoreError> {
        let tx = self.conn.transaction()?;
        let n = tx.execute(
            "UPDATE episodes SET state = 'deleted', version_deleted = ?2
             WHERE episode_id = ?1 AND state = 'live'",
            params![id, version as i64],
        )?;
        if n == 0 {
            return Ok(false);
        }
        tx.execute(
            "INSERT INTO versions (version, op, episodes, at_ms) VALUES (?1, 'delete', ?2, ?3)",
            params![
                version as i64,
                serde_json::json!([id]).to_string(),
                now_ms()
            ],
        )?;
        tx.commit()?;
        Ok(true)
    }

    /// Records a task's stats at a version (derived data: a lost row is rewritten at start).
    pub fn record_stats(
        &mut self,
        task: &str,
        version: u64,
        stats: &str,
    ) -> Result<(), StoreError> {
        self.conn.execute(
            "INSERT OR REPLACE INTO stats_history (task, version, stats) VALUES (?1, ?2, ?3)",
            params![task, version as i64, stats],
        )?;
        Ok(())
    }
}

/// Reads `row`'s vectors from its segment into `buf` (resized to them) and returns them.
pub(crate) fn read_vectors<'b>(
    files: &mut SegmentFiles,
    row: &Row,
    buf: &'b mut Vec<u8>,
) -> std::io::Result<&'b [u8]> {
    buf.resize(row.vector_bytes(), 0);
    files.read(row.segment, row.offset, buf)?;
    Ok(buf)
}

/// The episode of `row`, its vectors read from the segments through `bytes` (a buffer
/// reused across rows).
fn row_to_episode(
    row: Row,
    files: &mut SegmentFiles,
    bytes: &mut Vec<u8>,
    precision: Precision,
) -> Result<StoredEpisode, StoreError> {
    let bad =
        |what: &str| StoreError::Corrupt(format!("episode {:?} (seq {}): {what}", row.id, row.seq));
    let bytes = read_vectors(files, &row, bytes).map_err(|e| match e.kind() {
        std::io::ErrorKind::UnexpectedEof => bad("vectors lie past the end of their segment"),
        _ => StoreError::Io {
            path: files.path(row.segment),
            what: "reading".into(),
            source: e,
        },
    })?;
    let episode = decode_episode(&row, bytes).map_err(bad)?;
    let hash = content_hash(&episode);
    let episode = episode.with_precision(precision);
    Ok(StoredEpisode {
        seq: row.seq,
        version_added: row.version_added,
        content_hash: hash,
        episode: std::sync::Arc::new(episode),
    })
}

/// A read-only view of the history tables for the HTTP layer (WAL lets it read while the
/// writer commits).
pub struct HistoryReader {
    conn: Connection,
}

impl HistoryReader {
    /// Opens a second connection to the database of `dir` (which [`Store::open`] created).
    pub fn open(dir: &Path) -> Result<Self, StoreError> {
        let conn = Connection::open_with_flags(
            dir.join("urvc.db"),
            rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY | rusqlite::OpenFlags::SQLITE_OPEN_NO_MUTEX,
        )?;
        conn.busy_timeout(std::time::Duration::from_secs(5))?;
        Ok(HistoryReader { conn })
    }

    /// The stats of `task` over corpus versions, oldest first, at most `limit` (the latest).
    pub fn stats_history(&self, task: &str, limit: usize) -> Result<Vec<String>, StoreError> {
        let mut stmt = self.conn.prepare_cached(
            "SELECT stats FROM (SELECT version, stats FROM stats_history WHERE task = ?1
                 ORDER BY version DESC LIMIT ?2) ORDER BY version",
        )?;
        let rows = stmt.query_map(params![task, limit as i64], |r| r.get::<_, String>(0))?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    /// Episodes ingested since `since_ms` (milliseconds since the Unix epoch), from the
    /// versions table.
    pub fn episodes_ingested_since(&self, since_ms: i64) -> Result<u64, StoreError> {
        Ok(self.conn.query_row(
            "SELECT COALESCE(SUM(json_array_length(episodes)), 0) FROM versions
             WHERE op = 'ingest' AND at_ms >= ?1",
            [since_ms],
            |r| r.get::<_, i64>(0),
        )? as u64)
    }

    /// Whether `task` has ever had stats recorded.
    pub fn has_task(&self, task: &str) -> Result<bool, StoreError> {
        Ok(self
            .conn
            .query_row("SELECT 1 FROM tasks WHERE name = ?1", params![task], |_| {
                Ok(())
            })
            .optional()?
            .is_some())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{validate, EpisodeRecord};
    use std::io::Write;

    fn episode(id: &str) -> Episode {
        validate(EpisodeRecord {
            episode_id: id.into(),
            embeddings: Some(vec![vec![1.0, 2.0], vec![0.5, -1.0], vec![3.0, 0.0]]),
            meta: Some(serde_json::json!({"rig": 3})),
            progress_true: Some(vec![0.0, 0.5, 1.0]),
            ..EpisodeRecord::default()
        })
        .unwrap()
    }

    #[test]
    fn orphan_vectors_after_a_crash_are_trimmed_and_rows_survive() {
        let dir = std::env::temp_dir().join(format!("urvc-store-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (a, b) = (episode("a"), episode("b"));
        {
            let mut s = Store::open(&dir).unwrap().store;
            s.ingest(&[(&a, content_hash(&a))], 1).unwrap();
            s.ingest(&[(&b, content_hash(&b))], 2).unwrap();
            assert!(s.delete("a", 3).unwrap());
            assert!(!s.delete("a", 4).unwrap());
        }
        // A crash after the vectors' fsync but before the row's commit leaves bytes that no
        // row points at.
        let seg = dir.join("segments/000001.vec");
        let len = std::fs::metadata(&seg).unwrap().len();
        std::fs::OpenOptions::new()
            .append(true)
            .open(&seg)
            .unwrap()
            .write_all(&[7u8; 20])
            .unwrap();
        let opened = Store::open(&dir).unwrap();
        assert_eq!(opened.orphan_bytes, 20);
        assert_eq!(std::fs::metadata(&seg).unwrap().len(), len);
        assert_eq!(opened.version, 3);
        assert_eq!(opened.episodes.len(), 1);
        assert_eq!(*opened.episodes[0].episode, b);
        assert_eq!(opened.episodes[0].seq, 2);
        // A second process on the same directory is refused while this one holds it.
        assert!(matches!(Store::open(&dir), Err(StoreError::Locked(_))));
        drop(opened);
        std::fs::remove_dir_all(&dir).ok();
    }

    /// A store holding one episode, closed, its only segment's path and length.
    fn one_episode_store() -> (tempfile::TempDir, PathBuf, u64) {
        let dir = tempfile::tempdir().expect("tempdir");
        let a = episode("a");
        {
            let mut s = Store::open(dir.path()).unwrap().store;
            s.ingest(&[(&a, content_hash(&a))], 1).unwrap();
        }
        let seg = dir.path().join("segments/000001.vec");
        let len = std::fs::metadata(&seg).unwrap().len();
        (dir, seg, len)
    }

    #[test]
    fn a_segment_shorter_than_its_rows_is_refused_by_name_and_left_as_it_is() {
        let (dir, seg, len) = one_episode_store();
        std::fs::OpenOptions::new()
            .write(true)
            .open(&seg)
            .unwrap()
            .set_len(len - 4)
            .unwrap();
        let e = Store::open(dir.path()).err().expect("refused").to_string();
        assert!(e.starts_with("store is corrupt: segment "), "{e}");
        assert!(e.contains("000001.vec"), "{e}");
        assert!(
            e.ends_with(&format!(
                "is {} bytes but rows point up to byte {len}",
                len - 4
            )),
            "{e}"
        );
        assert_eq!(std::fs::metadata(&seg).unwrap().len(), len - 4);
    }

    #[test]
    fn a_missing_segment_that_rows_point_into_is_refused_by_name_and_nothing_is_created() {
        let (dir, seg, len) = one_episode_store();
        let segments = dir.path().join("segments");
        std::fs::remove_file(&seg).unwrap();
        let e = Store::open(dir.path()).err().expect("refused").to_string();
        assert_eq!(
            e,
            format!(
                "store is corrupt: segment {} is missing but rows point up to byte {len} of it",
                seg.display()
            )
        );
        assert!(!seg.exists(), "the refusal must not create the segment");
        // The whole directory gone: refused the same way, and not made again.
        std::fs::remove_dir(&segments).unwrap();
        let e = Store::open(dir.path()).err().expect("refused").to_string();
        assert!(e.contains("000001.vec is missing"), "{e}");
        assert!(
            !segments.exists(),
            "the refusal must not create the directory"
        );
    }
}
