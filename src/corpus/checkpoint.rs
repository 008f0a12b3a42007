//! Checkpoints of the writer's derived state, for the hnsw engine.
//!
//! Why: the exact engine's state is a function of the stored episodes, and replaying them
//! at start reproduces it bit for bit. The hnsw engine's is not cheap to replay (at 10^4
//! episodes the replay is the whole ingest again) and depends on the order the graphs were
//! grown and rebuilt in. So the writer saves, under `<data_dir>/index/`, every task's graphs
//! (hnsw_rs dumps), the frames they index, the tombstones, and the kept representatives of
//! every frame; at start they are loaded instead of rebuilt.
//!
//! Layout: `index/v<version>/` holds `manifest.json`, one `tNNNNN.state` per task (bincode,
//! fixed-width little-endian) and its graphs' dumps; `index/CURRENT` names the complete one.
//! A checkpoint directory is written in full and fsynced before `CURRENT` is renamed onto
//! it, so a crash while checkpointing leaves the previous checkpoint in force.
//!
//! What is checked at load, and what happens otherwise:
//! - the manifest's format, parameters and engine settings must be this run's, and each
//!   task file's length and xxh3 must match the manifest: else the checkpoint is ignored and
//!   the state is rebuilt from the store (logged);
//! - every stored episode the checkpoint lacks must be newer than it: those are then added
//!   on top (after a crash the store is ahead of the last checkpoint); episodes the
//!   checkpoint holds and the store no longer does were deleted since, and are dropped;
//! - a band graph whose dump is missing or damaged is rebuilt from the store's vectors
//!   ([`crate::index::persist`]).
//!
//! What a restart cannot preserve: hnsw_rs draws each inserted point's level from a
//! generator it seeds afresh for every graph, loaded or new, and exposes no way to resume it.
//! Graphs grown after a restart therefore get other levels than they would have without
//! one, and later nominations can differ within the engine's agreement bound. Labels served
//! right after the restart are those from before it.
//!
//! One file, though long: a checkpoint's writing, reading and checking against the store are
//! one file format and must be read together.

use std::collections::HashMap;
use std::io::{BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use bincode::Options;
use serde::{Deserialize, Serialize};

use super::kept::{FrameId, KeptLists, Rows, RowsF32};
use super::{episode_of, CorpusOptions, Member, TaskState, Writer};
use crate::correct::matches::Slot;
use crate::index::persist::{file_sum, io_err, write_atomically, FileSum, IndexFile, PersistError};
use crate::index::Engine;
use crate::index::{IndexParams, TaskIndex};
use crate::model::{Params, Precision};
use crate::store::StoredEpisode;

/// Directory under the data directory.
pub(super) const DIR: &str = "index";
const CURRENT: &str = "CURRENT";
const MANIFEST: &str = "manifest.json";
/// 4: each slot's kept lists as [`Rows`] (f32 keys, or 16-bit codes in capped rows, and
/// frame ids); 3 (still read): rows with f32 keys only; 1 (still read): a list of `(sim,
/// slot, k)` entries per frame. (2, rows of f64 similarities, was written only by a
/// development build; it is not read.)
const FORMAT: u32 = 4;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct EngineKey {
    switch_frames: usize,
    #[serde(deserialize_with = "crate::index::recorded")]
    index: IndexParams,
}

#[derive(Serialize, Deserialize)]
struct Manifest {
    format: u32,
    corpus_version: u64,
    params: Params,
    engine: EngineKey,
    /// How the vectors were held (checkpoints from before the setting were f32).
    #[serde(default)]
    vectors: Precision,
    tasks: Vec<TaskEntry>,
}

#[derive(Serialize, Deserialize)]
struct TaskEntry {
    task: String,
    file: FileSum,
}

/// A task's state as written (borrowing the writer's)...
#[derive(Serialize)]
struct TaskFileRef<'a> {
    /// By slot: the ingest sequence number of the episode in it; `None` once deleted.
    seqs: Vec<Option<u64>>,
    kept: &'a [Rows],
    index: Option<IndexFile>,
}

/// ...and as read back (the same encoding).
#[derive(Deserialize)]
pub(super) struct TaskFile {
    seqs: Vec<Option<u64>>,
    kept: Vec<Rows>,
    index: Option<IndexFile>,
}

/// A task's state as format 3 wrote it.
#[derive(Deserialize)]
struct TaskFileV3 {
    seqs: Vec<Option<u64>>,
    kept: Vec<RowsF32>,
    index: Option<IndexFile>,
}

impl From<TaskFileV3> for TaskFile {
    fn from(f: TaskFileV3) -> TaskFile {
        TaskFile {
            seqs: f.seqs,
            kept: f.kept.into_iter().map(Rows::from).collect(),
            index: f.index,
        }
    }
}

/// A task's state as format 1 wrote it.
#[derive(Serialize, Deserialize)]
struct TaskFileV1 {
    seqs: Vec<Option<u64>>,
    /// `kept[slot][k]`: frame `k`'s representatives, sorted as the lists are.
    kept: Vec<Vec<Vec<KeptV1>>>,
    index: Option<IndexFile>,
}

/// A representative as format 1 wrote it.
#[derive(Serialize, Deserialize)]
struct KeptV1 {
    sim: f64,
    slot: Slot,
    k: u32,
}

impl TaskFileV1 {
    /// Its lists as rows, the frames numbered densely by slot (a slot holds as many frames
    /// as it has lists), after checking that each representative is at a frame of a slot.
    fn into_current(self) -> Result<TaskFile, String> {
        let frames: Vec<usize> = self.kept.iter().map(Vec::len).collect();
        let Some((base, _)) = super::kept::bases(frames.iter().copied()) else {
            return Err("more frames than a task can hold".into());
        };
        let kept = self
            .kept
            .into_iter()
            .map(|lists| {
                let lists = lists
                    .into_iter()
                    .map(|l| {
                        l.into_iter()
                            .map(|e| match frames.get(e.slot as usize) {
                                Some(&n) if (e.k as usize) < n => {
                                    Ok((e.sim, (base[e.slot as usize] + e.k as usize) as FrameId))
                                }
                                _ => Err("a representative in an unknown frame".to_string()),
                            })
                            .collect::<Result<Vec<_>, _>>()
                    })
                    .collect::<Result<Vec<_>, _>>()?;
                Ok(Rows::from_lists(lists, None))
            })
            .collect::<Result<Vec<_>, String>>()?;
        Ok(TaskFile {
            seqs: self.seqs,
            kept,
            index: self.index,
        })
    }
}

/// A checkpoint that passed every check against the store.
pub(super) struct Checkpoint {
    dir: PathBuf,
    pub(super) corpus_version: u64,
    tasks: Vec<(String, TaskFile)>,
}

/// What loading a checkpoint did.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Restored {
    pub(super) corpus_version: u64,
    pub(super) bands_loaded: usize,
    pub(super) bands_rebuilt: usize,
    pub(super) added_since: usize,
    pub(super) deleted_since: usize,
}

fn codec() -> impl Options {
    bincode::DefaultOptions::new()
        .with_fixint_encoding()
        .with_little_endian()
}

fn engine_key(engine: &Engine) -> Option<EngineKey> {
    match *engine {
        Engine::Exact => None,
        Engine::Hnsw {
            switch_frames,
            index,
        } => Some(EngineKey {
            switch_frames,
            index,
        }),
    }
}

/// A writer that hashes what passes through it.
struct Hashing<W> {
    inner: W,
    hash: twox_hash::XxHash3_64,
    len: u64,
}

impl<W: Write> Write for Hashing<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        std::hash::Hasher::write(&mut self.hash, &buf[..n]);
        self.len += n as u64;
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

fn sync_dir(dir: &Path) -> Result<(), PersistError> {
    std::fs::File::open(dir)
        .and_then(|f| f.sync_all())
        .map_err(|e| io_err(dir, e))
}

/// Writes the writer's state as the checkpoint of its current version, then makes it the
/// current one and removes the older ones. Does nothing with the exact engine.
pub(super) fn save(w: &Writer) -> Result<Option<PathBuf>, PersistError> {
    let Some(engine) = engine_key(&w.opts.engine) else {
        return Ok(None);
    };
    let root = w.store.dir().join(DIR);
    std::fs::create_dir_all(&root).map_err(|e| io_err(&root, e))?;
    let name = format!("v{:012}", w.version);
    let dir = root.join(&name);
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(|e| io_err(&dir, e))?;
    }
    std::fs::create_dir(&dir).map_err(|e| io_err(&dir, e))?;
    let mut tasks = Vec::with_capacity(w.tasks.len());
    for (i, (task, ts)) in w.tasks.iter().enumerate() {
        let stem = format!("t{i:05}");
        let index = ts
            .index
            .as_ref()
            .map(|ix| ix.save(&dir, &stem))
            .transpose()?;
        let file = TaskFileRef {
            seqs: ts
                .members
                .iter()
                .map(|m| m.as_ref().map(|m| m.seq))
                .collect(),
            kept: ts.kept.all_rows(),
            index,
        };
        let fname = format!("{stem}.state");
        let path = dir.join(&fname);
        let f = std::fs::File::create(&path).map_err(|e| io_err(&path, e))?;
        let mut out = Hashing {
            inner: BufWriter::new(f),
            hash: twox_hash::XxHash3_64::new(),
            len: 0,
        };
        codec()
            .serialize_into(&mut out, &file)
            .map_err(|e| io_err(&path, std::io::Error::other(e)))?;
        out.flush().map_err(|e| io_err(&path, e))?;
        let (len, xxh3) = (out.len, std::hash::Hasher::finish(&out.hash));
        let f = out
            .inner
            .into_inner()
            .map_err(|e| io_err(&path, e.into_error()))?;
        f.sync_all().map_err(|e| io_err(&path, e))?;
        tasks.push(TaskEntry {
            task: task.clone(),
            file: FileSum {
                name: fname,
                len,
                xxh3,
            },
        });
    }
    let manifest = Manifest {
        format: FORMAT,
        corpus_version: w.version,
        params: w.opts.params,
        engine,
        vectors: w.opts.vectors,
        tasks,
    };
    let text =
        serde_json::to_vec_pretty(&manifest).map_err(|e| io_err(&dir, std::io::Error::other(e)))?;
    write_atomically(&dir.join(MANIFEST), &text)?;
    sync_dir(&dir)?;
    write_atomically(&root.join(CURRENT), name.as_bytes())?;
    sync_dir(&root)?;
    // The older checkpoints are superseded; failing to remove one costs only disk space.
    if let Ok(entries) = std::fs::read_dir(&root) {
        for e in entries.flatten() {
            let n = e.file_name();
            let n = n.to_string_lossy();
            if n.starts_with('v') && n != name && e.path().is_dir() {
                if let Err(err) = std::fs::remove_dir_all(e.path()) {
                    tracing::warn!("old checkpoint {n} not removed: {err}");
                }
            }
        }
    }
    Ok(Some(dir))
}

/// The current checkpoint under `data_dir`, if there is one and it is this run's and
/// consistent with the stored `episodes` at `store_version`. Every reason to ignore one is
/// logged.
pub(super) fn load(
    data_dir: &Path,
    opts: &CorpusOptions,
    store_version: u64,
    episodes: &[StoredEpisode],
) -> Option<Checkpoint> {
    let key = engine_key(&opts.engine)?;
    let root = data_dir.join(DIR);
    let name = match std::fs::read_to_string(root.join(CURRENT)) {
        Ok(n) => n.trim().to_string(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            if !episodes.is_empty() {
                tracing::info!("no index checkpoint: the hnsw state is rebuilt from the store");
            }
            return None;
        }
        Err(e) => {
            tracing::warn!("index checkpoint not readable ({e}): rebuilt from the store");
            return None;
        }
    };
    match check(&root, &name, opts, &key, store_version, episodes) {
        Ok(c) => Some(c),
        Err(why) => {
            tracing::warn!(checkpoint = %name, "index checkpoint not used ({why}): the hnsw state is rebuilt from the store");
            None
        }
    }
}

fn check(
    root: &Path,
    name: &str,
    opts: &CorpusOptions,
    key: &EngineKey,
    store_version: u64,
    episodes: &[StoredEpisode],
) -> Result<Checkpoint, String> {
    if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric()) {
        return Err(format!("{CURRENT} names {name:?}"));
    }
    let dir = root.join(name);
    let text = std::fs::read(dir.join(MANIFEST)).map_err(|e| format!("{MANIFEST}: {e}"))?;
    let m: Manifest = serde_json::from_slice(&text).map_err(|e| format!("{MANIFEST}: {e}"))?;
    if ![FORMAT, 3, 1].contains(&m.format) {
        return Err(format!("format {} (this build writes {FORMAT})", m.format));
    }
    if m.params != opts.params
        || m.engine.switch_frames != key.switch_frames
        || !m.engine.index.same_state(&key.index)
    {
        return Err("made with other engine parameters".into());
    }
    if m.vectors != opts.vectors {
        return Err(format!(
            "made with vectors held in {}, this run holds them in {}",
            m.vectors.as_str(),
            opts.vectors.as_str()
        ));
    }
    if m.corpus_version > store_version {
        return Err(format!(
            "it is at corpus version {}, the store at {store_version}",
            m.corpus_version
        ));
    }
    let by_seq: HashMap<u64, &StoredEpisode> = episodes.iter().map(|e| (e.seq, e)).collect();
    let mut covered = 0usize;
    let mut tasks = Vec::with_capacity(m.tasks.len());
    for t in m.tasks {
        let path = dir.join(&t.file.name);
        let (len, xxh3) = file_sum(&path).map_err(|e| format!("{}: {e}", t.file.name))?;
        if len != t.file.len || xxh3 != t.file.xxh3 {
            return Err(format!("{} is damaged (length or checksum)", t.file.name));
        }
        let f = std::fs::File::open(&path).map_err(|e| format!("{}: {e}", t.file.name))?;
        let read = BufReader::new(f);
        // The state file decoded as the layout its format wrote, at most `len` bytes.
        fn decode<T: serde::de::DeserializeOwned>(
            read: impl std::io::Read,
            len: u64,
            name: &str,
        ) -> Result<T, String> {
            codec()
                .with_limit(len)
                .deserialize_from(read)
                .map_err(|e| format!("{name}: {e}"))
        }
        let name = &t.file.name;
        let file: TaskFile = match m.format {
            1 => decode::<TaskFileV1>(read, len, name)?
                .into_current()
                .map_err(|e| format!("{}: {e}", t.task))?,
            3 => decode::<TaskFileV3>(read, len, name)?.into(),
            _ => decode(read, len, name)?,
        };
        covered += check_task(&t.task, &file, &by_seq)?;
        tasks.push((t.task, file));
    }
    // Stored episodes the checkpoint lacks must have come after it.
    let newer = episodes
        .iter()
        .filter(|e| e.version_added > m.corpus_version)
        .count();
    if covered + newer != episodes.len() {
        return Err(format!(
            "the store holds {} episodes from before it that it lacks",
            episodes.len() - covered - newer
        ));
    }
    Ok(Checkpoint {
        dir,
        corpus_version: m.corpus_version,
        tasks,
    })
}

/// Whether a task's state in a checkpoint is consistent with itself and with the stored
/// episodes (by ingest seq); the number of its slots that hold a stored episode.
fn check_task(
    task: &str,
    file: &TaskFile,
    by_seq: &HashMap<u64, &StoredEpisode>,
) -> Result<usize, String> {
    let mut covered = 0usize;
    let slots = file.seqs.len();
    if file.kept.len() != slots {
        return Err(format!(
            "{task}: kept lists for {} of {slots} slots",
            file.kept.len()
        ));
    }
    for (slot, (seq, rows)) in file.seqs.iter().zip(&file.kept).enumerate() {
        match seq.map(|s| by_seq.get(&s)) {
            // A deleted slot holds no frames.
            None if rows.frames() > 0 => {
                return Err(format!("{task}: kept lists for a deleted slot"));
            }
            // Deleted, or deleted since the checkpoint (restore drops it).
            None | Some(None) => {}
            Some(Some(e)) => {
                covered += 1;
                if e.episode.task != task || e.episode.len() != rows.frames() {
                    return Err(format!(
                        "slot {slot} of task {task} does not hold episode {} as stored",
                        e.episode.id
                    ));
                }
            }
        }
    }
    // Each representative must lie in a frame of another slot (of an episode the store
    // may no longer hold: those are dropped at restore).
    KeptLists::check(&file.kept).map_err(|e| format!("{task}: {e}"))?;
    if let Some(ix) = &file.index {
        let unknown = ix.live.len() > slots
            || ix
                .bands
                .iter()
                .flat_map(|b| &b.frames)
                .any(|f| f.slot as usize >= slots);
        if unknown {
            return Err(format!("{task}: graph points in unknown slots"));
        }
    }
    Ok(covered)
}

/// Puts a checked checkpoint's state into a fresh writer, then brings it up to the store:
/// episodes deleted since are dropped, episodes added since are added in ingest order.
/// Every live frame is left dirty, so the next publish labels the whole corpus.
pub(super) fn restore(w: &mut Writer, ck: Checkpoint, episodes: Vec<StoredEpisode>) -> Restored {
    let mut by_seq: HashMap<u64, StoredEpisode> =
        episodes.into_iter().map(|e| (e.seq, e)).collect();
    let mut out = Restored {
        corpus_version: ck.corpus_version,
        ..Restored::default()
    };
    for (task, file) in ck.tasks {
        let mut ts = TaskState::default();
        let mut gone: Vec<Slot> = Vec::new();
        for (slot, seq) in file.seqs.iter().enumerate() {
            let slot = slot as Slot;
            match seq.and_then(|s| by_seq.remove(&s)) {
                Some(stored) => {
                    let m = Member::new(stored);
                    let e = &m.episode;
                    w.task_dim
                        .entry(task.clone())
                        .or_insert_with(|| (e.dim, e.id.clone()));
                    w.by_id.insert(e.id.clone(), (task.clone(), slot));
                    w.infos.insert(m.seq, Arc::clone(&m.info));
                    ts.order.insert(m.seq, slot);
                    ts.frames += m.g.len();
                    ts.dirty.insert(slot, (0..m.g.len() as u32).collect());
                    ts.members.push(Some(m));
                }
                None => {
                    if seq.is_some() {
                        gone.push(slot);
                    }
                    ts.members.push(None);
                }
            }
        }
        let members = &ts.members;
        let kept = KeptLists::from_rows(file.kept, |s| {
            members.get(s as usize)?.as_ref().map(|m| &m.g[..])
        });
        ts.kept = kept;
        let cap = w
            .opts
            .engine
            .task_params(&w.opts.params, file.index.is_some())
            .top_m;
        if let Some(m) = cap {
            // Checkpoints written when lists kept 2m: cut to what is kept now.
            ts.kept.cap_all(super::kept_cap(m));
        }
        if let Some(ixf) = file.index {
            let members = &ts.members;
            let (mut index, report) = TaskIndex::load(ixf, &ck.dir, &|s| episode_of(members, s));
            if let Engine::Hnsw { index: ip, .. } = &w.opts.engine {
                index.set_search(ip);
            }
            out.bands_loaded += report.loaded;
            out.bands_rebuilt += report.rebuilt;
            ts.index = Some(index);
        }
        for slot in gone {
            ts.forget(slot);
            out.deleted_since += 1;
        }
        // A checkpoint can hold bands whose rebuild was in flight when it was written.
        if let Some(index) = ts.index.as_mut() {
            index.rebuild_due();
            // Not checkpointed: any basis gives the same labels, and refitting costs less
            // than writing and checking the rows would.
            if let Engine::Hnsw { index: ip, .. } = w.opts.engine {
                ts.fit_bounds(w.opts.bound_dim, ip.fit_frames);
            }
        }
        if ts.order.is_empty() {
            w.task_dim.remove(&task);
        } else {
            w.tasks.insert(task, ts);
        }
    }
    let mut rest: Vec<StoredEpisode> = by_seq.into_values().collect();
    rest.sort_by_key(|e| e.seq);
    out.added_since = rest.len();
    for e in rest {
        w.add(e);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Episode;

    fn v1(kept: Vec<Vec<Vec<(f64, Slot, u32)>>>) -> TaskFileV1 {
        TaskFileV1 {
            seqs: (0..kept.len() as u64).map(Some).collect(),
            kept: kept
                .into_iter()
                .map(|frames| {
                    frames
                        .into_iter()
                        .map(|l| {
                            l.into_iter()
                                .map(|(sim, slot, k)| KeptV1 { sim, slot, k })
                                .collect()
                        })
                        .collect()
                })
                .collect(),
            index: None,
        }
    }

    #[test]
    fn format_1_lists_become_rows_of_dense_frame_ids() {
        // Slots of 2, 0 (deleted) and 3 frames: ids 0-1 and 2-4.
        let file = v1(vec![
            vec![vec![(0.9, 2, 1), (0.5, 2, 2)], vec![]],
            vec![],
            vec![vec![(0.8, 0, 1)], vec![], vec![(0.7, 0, 0)]],
        ])
        .into_current()
        .expect("converts");
        KeptLists::check(&file.kept).expect("consistent");
        let row = |s: usize, k: usize| {
            let r = &file.kept[s];
            (r.best(k), r.ids(k).collect::<Vec<_>>())
        };
        assert_eq!(row(0, 0), (0.9, vec![3, 4]));
        assert_eq!(file.kept[1].frames(), 0);
        assert_eq!(row(2, 0), (0.8, vec![1]));
        assert_eq!(row(2, 1), (f64::NEG_INFINITY, vec![]));
        assert_eq!(row(2, 2), (0.7, vec![0]));
        for bad in [(0.9, 2, 3), (0.9, 1, 0), (0.9, 7, 0)] {
            let err =
                v1(vec![vec![vec![bad]], vec![], vec![vec![], vec![], vec![]]]).into_current();
            assert!(err.is_err_and(|e| e.contains("unknown frame")), "{bad:?}");
        }
    }

    #[test]
    fn format_3_rows_are_read_with_their_f32_keys() {
        // Format 3's encoding of one slot of two frames, written field by field as its
        // `Rows` derived it: stride 2; lengths; f32 keys; id words (frame 0's second entry
        // flagged exact: 0.5 is an f32, 0.9 is not); the exact bests.
        #[derive(Serialize)]
        struct OldRows(usize, Vec<u32>, Vec<f32>, Vec<u32>, Vec<f64>);
        #[derive(Serialize)]
        struct Old {
            seqs: Vec<Option<u64>>,
            kept: Vec<OldRows>,
            index: Option<IndexFile>,
        }
        let exact = 1u32 << 31;
        let bytes = codec()
            .serialize(&Old {
                seqs: vec![Some(3), Some(4)],
                kept: vec![
                    OldRows(
                        2,
                        vec![2, 0],
                        vec![0.9f64 as f32, 0.5, 0.0, 0.0],
                        vec![2, 3 | exact, 0, 0],
                        vec![0.9, f64::NEG_INFINITY],
                    ),
                    OldRows(
                        2,
                        vec![0, 0],
                        vec![0.0; 4],
                        vec![0; 4],
                        vec![f64::NEG_INFINITY; 2],
                    ),
                ],
                index: None,
            })
            .expect("encodes");
        let old: TaskFileV3 = codec().deserialize(&bytes).expect("format 3 reads");
        let file = TaskFile::from(old);
        KeptLists::check(&file.kept).expect("consistent");
        let r = &file.kept[0];
        assert_eq!(r.ids(0).collect::<Vec<_>>(), vec![2, 3]);
        assert_eq!(r.best(0), 0.9);
        // The flag still says the last key is its similarity: ρ on it needs no recomputation,
        // and the full list's floor is that key itself.
        assert_eq!(r.reach(0, 0.5, &mut |_| unreachable!("an exact key")), 2);
        assert_eq!(r.floor(0, 2), 0.5);
        assert_eq!(file.kept[1].ids(0).count(), 0);
        // Written again, it is format 4 and reads back the same.
        let again: TaskFile = codec()
            .deserialize(
                &codec()
                    .serialize(&TaskFileRef {
                        seqs: file.seqs.clone(),
                        kept: &file.kept,
                        index: None,
                    })
                    .expect("encodes"),
            )
            .expect("reads");
        assert_eq!(again.kept[0].ids(0).collect::<Vec<_>>(), vec![2, 3]);
    }

    /// Slots 0 and 2 hold `eps` (seqs 10 and 11), slot 1 is deleted with `deleted_frames`
    /// frames left in its kept lists; each episode's frame 0 keeps the other's frame 0.
    fn task_file(eps: &[&Episode], deleted_frames: usize) -> TaskFile {
        let rows = |n: usize, other: usize| {
            let mut lists = vec![Vec::new(); n];
            lists[0].push((0.9, other as FrameId));
            Rows::from_lists(lists, None)
        };
        TaskFile {
            seqs: vec![Some(10), None, Some(11)],
            kept: vec![
                rows(eps[0].len(), eps[0].len() + deleted_frames),
                Rows::from_lists(vec![Vec::new(); deleted_frames], None),
                rows(eps[1].len(), 0),
            ],
            index: None,
        }
    }

    #[test]
    fn a_task_file_is_checked_against_itself_and_the_store() {
        let (eps, _) = crate::testutil::synth_corpus(2, 8, 6);
        let stored: Vec<StoredEpisode> = eps
            .into_iter()
            .zip([10, 11])
            .map(|(e, seq)| StoredEpisode {
                seq,
                version_added: seq,
                content_hash: seq,
                episode: Arc::new(e),
            })
            .collect();
        let by_seq: HashMap<u64, &StoredEpisode> = stored.iter().map(|e| (e.seq, e)).collect();
        let eps: Vec<&Episode> = stored.iter().map(|e| &*e.episode).collect();
        let task = eps[0].task.clone();
        let good = task_file(&eps, 0);
        assert_eq!(check_task(&task, &good, &by_seq), Ok(2));
        // A slot whose episode the store no longer holds is not covered (restore drops it).
        let first: HashMap<u64, &StoredEpisode> = [(10, by_seq[&10])].into_iter().collect();
        assert_eq!(check_task(&task, &good, &first), Ok(1));

        let refused =
            |task: &str, file: &TaskFile| check_task(task, file, &by_seq).expect_err("refused");
        let deleted = refused(&task, &task_file(&eps, 1));
        assert!(
            deleted.ends_with("kept lists for a deleted slot"),
            "{deleted}"
        );
        let mut short = task_file(&eps, 0);
        short.kept.pop();
        let e = refused(&task, &short);
        assert!(e.ends_with("kept lists for 2 of 3 slots"), "{e}");
        let e = refused("another task", &good);
        assert!(e.contains("does not hold episode"), "{e}");
        let mut longer = task_file(&eps, 0);
        longer.kept[2] = Rows::from_lists(vec![Vec::new(); eps[1].len() + 1], None);
        let e = refused(&task, &longer);
        assert!(e.starts_with("slot 2 of task"), "{e}");
        let mut own = task_file(&eps, 0);
        own.kept[0] = Rows::from_lists(vec![vec![(0.9, 1)]; eps[0].len()], None);
        let e = refused(&task, &own);
        assert!(
            e.contains("slot 0: a representative in an unknown frame"),
            "{e}"
        );
    }
}
