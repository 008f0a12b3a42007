//! Label exports for training pipelines, at a stated corpus version.
//!
//! - [`pinned`]: the corpus as it was at a version, read from the store (read-only) and
//!   corrected again by the engine its stats recorded (exact, or hnsw with the recorded graph
//!   settings; both deterministic), so an export of version `V` is the same bytes whenever it
//!   is made, however many ingests came after.
//! - [`resolution`]: labels for every frame of the recording an episode stands for (SPEC §4
//!   "Labels at dataset resolution"), which the LeRobot and openpi forms are written at.
//! - [`lerobot`]: the LeRobot progress sidecar (one parquet file in LeRobot's frame-signal
//!   format, with the column RA-BC reads).
//! - [`openpi`]: the openpi / χ0 prompt form (`meta/tasks.jsonl` + per-episode `task_index`
//!   parquet in LeRobot's layout).
//! - [`dataset`]: a relabelled copy of the user's LeRobot dataset (v2.1 or v3.0) whose tasks
//!   are χ0's advantage prompts and whose frames carry the matching `task_index`.
//! - JSON Lines of the SPEC labels (here).
//!
//! An export is a list of files (relative path, bytes) built in memory from an
//! [`ExportCorpus`]; the command line writes them under `--output`, the HTTP route answers
//! with the one file or a tar of the directory. Nothing here depends on time, threads or
//! hash-map order: every byte is a function of the corpus version and the parameters.

pub mod dataset;
pub mod lerobot;
pub mod openpi;
pub mod pinned;
pub mod resolution;

use std::collections::{BTreeMap, HashMap};

use crate::corpus::Snapshot;
use crate::model::{Labels, Params, MAX_DATASET_INDEX, MAX_NUM_FRAMES};

/// Why an export could not be made. Each names what to change.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("corpus version {asked} does not exist (the latest is {latest})")]
    UnknownVersion { asked: u64, latest: u64 },
    #[error("corpus version {asked} is no longer kept in memory by the service (the oldest kept is {oldest_kept}) and the store could not be read to recompute it: {reason}")]
    VersionUnreachable {
        asked: u64,
        oldest_kept: u64,
        reason: String,
    },
    #[error("no episode of task {0:?} is stored at this corpus version")]
    UnknownTask(String),
    #[error("unknown export format {0:?}: expected lerobot, lerobot-dataset, openpi or jsonl")]
    UnknownFormat(String),
    #[error("the lerobot-dataset export copies a LeRobot dataset from disk: run `urvc export --format lerobot-dataset --dataset DIR --output NEWDIR` where the dataset is")]
    NeedsDataset,
    #[error("a dataset-resolution export of these episodes needs {rows} rows, more than the {max} one export holds; the longest episode, {largest:?}, claims {largest_frames} frames (num_frames)")]
    TooManyRows {
        rows: u64,
        max: u64,
        largest: String,
        largest_frames: u64,
    },
    #[error("episode {second:?} starts at dataset index {second_from}, inside episode {first:?} (indices {}..{}); fix their meta.dataset_from_index or the --episode-map", first_range.0, first_range.1)]
    OverlappingIndex {
        first: String,
        first_range: (u64, u64),
        second: String,
        second_from: u64,
    },
    #[error("episode {episode:?}: {what}; the export writes no wrong index — delete the episode and ingest it again with the value in range")]
    IndexOutOfRange { episode: String, what: String },
    #[error("episode {id:?} is labelled as LeRobot episode {episode_index}, which the dataset does not have; export only this dataset's episodes (--task) or fix their meta.episode_index (--episode-map)")]
    NotInDataset { id: String, episode_index: u64 },
    #[error("episode {id:?} (LeRobot episode {episode_index}) was stored with {stored} frames but the dataset's episode has {dataset}: it was imported from another dataset or another version of it")]
    LengthMismatch {
        id: String,
        episode_index: u64,
        stored: u64,
        dataset: u64,
    },
    #[error("{} dataset episode(s) have no labels in the store: {}{}; import them first (urvc import lerobot), or export a dataset without them", missing.len(), missing.iter().take(20).map(u64::to_string).collect::<Vec<_>>().join(", "), if missing.len() > 20 { ", …" } else { "" })]
    Unlabelled { missing: Vec<u64> },
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error(transparent)]
    Dataset(#[from] crate::ingest::lerobot::LerobotError),
    #[error("episode map: {0}")]
    EpisodeMap(String),
    #[error("episode_index {index} is given to both {first:?} and {second:?}; fix their meta.episode_index or the --episode-map")]
    DuplicateEpisodeIndex {
        index: u64,
        first: String,
        second: String,
    },
    #[error("no parameters are recorded for task {task:?} at or before corpus version {version} (the stats history of the store lacks it)")]
    NoParams { task: String, version: u64 },
    #[error("the store at {dir}: {message}")]
    Store { dir: String, message: String },
    #[error("writing parquet: {0}")]
    Parquet(#[from] parquet::errors::ParquetError),
}

/// The export formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// LeRobot progress sidecar: one parquet file in the frame-signal format.
    Lerobot,
    /// A relabelled copy of a LeRobot dataset (command line only: it reads the dataset).
    LerobotDataset,
    /// openpi / χ0 prompt form: a directory (`meta/tasks.jsonl`, `data/chunk-*/episode_*.parquet`).
    Openpi,
    /// The SPEC labels, one JSON object per episode.
    Jsonl,
}

impl std::str::FromStr for Format {
    type Err = ExportError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "lerobot" => Ok(Format::Lerobot),
            "lerobot-dataset" => Ok(Format::LerobotDataset),
            "openpi" => Ok(Format::Openpi),
            "jsonl" => Ok(Format::Jsonl),
            other => Err(ExportError::UnknownFormat(other.to_string())),
        }
    }
}

impl Format {
    /// Whether the export is a directory of files rather than one file.
    pub fn is_directory(self) -> bool {
        matches!(self, Format::Openpi | Format::LerobotDataset)
    }
}

/// One exported episode: its labels (with `corpus_version` the exported version) and what
/// the LeRobot mapping needs.
#[derive(Debug, Clone)]
pub struct ExportEpisode {
    pub labels: Labels,
    /// The recording's length `T` (LeRobot's episode length).
    pub num_frames: u64,
    pub meta: Option<serde_json::Value>,
}

/// One task at the exported version: its parameters and its episodes in ingest order.
#[derive(Debug, Clone)]
pub struct ExportTask {
    pub params: Params,
    pub episodes: Vec<ExportEpisode>,
}

/// The labels of a corpus version (or of one of its tasks), ready to be written.
#[derive(Debug, Clone)]
pub struct ExportCorpus {
    pub corpus_version: u64,
    pub tasks: BTreeMap<String, ExportTask>,
    /// Every exported episode id in ingest order (across tasks): the default LeRobot
    /// `episode_index` is the position in this list.
    pub order: Vec<String>,
}

impl ExportCorpus {
    /// The export of a published snapshot (the service's labels as they are served).
    pub fn from_snapshot(snap: &Snapshot, task: Option<&str>) -> Result<Self, ExportError> {
        if let Some(t) = task {
            if !snap.tasks.contains_key(t) {
                return Err(ExportError::UnknownTask(t.to_string()));
            }
        }
        let mut tasks: BTreeMap<String, ExportTask> = BTreeMap::new();
        let mut order = Vec::new();
        for info in snap.order.iter() {
            if task.is_some_and(|t| t != info.task) {
                continue;
            }
            let Some(ts) = snap.tasks.get(&info.task) else {
                continue;
            };
            let Some(entry) = ts.labels.get(&info.episode_id) else {
                continue;
            };
            let mut labels = entry.labels.clone();
            labels.corpus_version = snap.version;
            tasks
                .entry(info.task.clone())
                .or_insert_with(|| ExportTask {
                    params: ts.stats.task.params,
                    episodes: Vec::new(),
                })
                .episodes
                .push(ExportEpisode {
                    labels,
                    num_frames: entry.episode.num_frames,
                    meta: entry.episode.meta.clone(),
                });
            order.push(info.episode_id.clone());
        }
        Ok(ExportCorpus {
            corpus_version: snap.version,
            tasks,
            order,
        })
    }

    /// Every episode in ingest order, with its task.
    pub fn episodes_in_order(&self) -> Vec<(&str, &ExportEpisode)> {
        let by_id: HashMap<&str, (&str, &ExportEpisode)> = self
            .tasks
            .iter()
            .flat_map(|(t, ts)| {
                ts.episodes
                    .iter()
                    .map(move |e| (e.labels.episode_id.as_str(), (t.as_str(), e)))
            })
            .collect();
        self.order
            .iter()
            .filter_map(|id| by_id.get(id.as_str()).copied())
            .collect()
    }

    /// The parameters of each task, as JSON (for file metadata).
    pub fn params_json(&self) -> String {
        let m: BTreeMap<&str, &Params> = self
            .tasks
            .iter()
            .map(|(t, ts)| (t.as_str(), &ts.params))
            .collect();
        serde_json::to_string(&m).unwrap_or_default()
    }
}

/// Where an episode sits in the user's LeRobot dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LerobotPlace {
    pub episode_index: u64,
    /// The dataset-wide `index` of the episode's frame 0.
    pub from_index: u64,
}

/// A user's mapping from urvc episode ids to LeRobot places (`--episode-map FILE`): a JSON
/// object whose values are an `episode_index`, or `{"episode_index": i, "dataset_from_index": j}`.
#[derive(Debug, Clone, Default)]
pub struct EpisodeMap {
    entries: HashMap<String, (u64, Option<u64>)>,
}

impl EpisodeMap {
    /// Parses the mapping file's text.
    pub fn parse(text: &str) -> Result<Self, ExportError> {
        let v: serde_json::Value = serde_json::from_str(text).map_err(|e| {
            ExportError::EpisodeMap(format!(
                "not JSON ({e}); expected an object {{\"<episode_id>\": <episode_index>, …}}"
            ))
        })?;
        let obj = v.as_object().ok_or_else(|| {
            ExportError::EpisodeMap(
                "expected a JSON object {\"<episode_id>\": <episode_index>, …}".into(),
            )
        })?;
        let mut entries = HashMap::new();
        for (id, val) in obj {
            let bad = || {
                ExportError::EpisodeMap(format!(
                    "the value of {id:?} must be a non-negative integer or {{\"episode_index\": i, \"dataset_from_index\": j}}, got {val}"
                ))
            };
            let entry = match val {
                serde_json::Value::Number(n) => (n.as_u64().ok_or_else(bad)?, None),
                serde_json::Value::Object(o) => {
                    for k in o.keys() {
                        if k != "episode_index" && k != "dataset_from_index" {
                            return Err(bad());
                        }
                    }
                    let i = o
                        .get("episode_index")
                        .and_then(serde_json::Value::as_u64)
                        .ok_or_else(bad)?;
                    let from = match o.get("dataset_from_index") {
                        None => None,
                        Some(f) => Some(f.as_u64().ok_or_else(bad)?),
                    };
                    (i, from)
                }
                _ => return Err(bad()),
            };
            entries.insert(id.clone(), entry);
        }
        Ok(EpisodeMap { entries })
    }
}

/// Each exported episode's LeRobot place, by episode id: `episode_index` from the mapping
/// file, else `meta.episode_index`, else the episode's position in ingest order among the
/// exported episodes; the frame-0 `index` from the mapping's or the meta's
/// `dataset_from_index`, else the sum of the recording lengths of the exported episodes
/// with a smaller `episode_index` (right when the export covers the whole dataset).
pub fn lerobot_places(
    corpus: &ExportCorpus,
    map: Option<&EpisodeMap>,
) -> Result<HashMap<String, LerobotPlace>, ExportError> {
    let mut chosen: Vec<(u64, Option<u64>, &str, u64)> = Vec::new();
    for (pos, (_, e)) in corpus.episodes_in_order().into_iter().enumerate() {
        let id = e.labels.episode_id.as_str();
        let from_meta = |key: &str| {
            e.meta
                .as_ref()
                .and_then(|m| m.get(key))
                .and_then(serde_json::Value::as_u64)
        };
        let (index, from) = match map.and_then(|m| m.entries.get(id)) {
            Some(&(i, f)) => (i, f.or_else(|| from_meta("dataset_from_index"))),
            None => (
                from_meta("episode_index").unwrap_or(pos as u64),
                from_meta("dataset_from_index"),
            ),
        };
        chosen.push((index, from, id, e.num_frames));
    }
    chosen.sort_by_key(|c| c.0);
    let mut out = HashMap::with_capacity(chosen.len());
    let mut running = 0u64;
    let out_of_range = |id: &str, what: String| ExportError::IndexOutOfRange {
        episode: id.to_string(),
        what,
    };
    for (i, w) in chosen.iter().enumerate() {
        if w.0 > MAX_DATASET_INDEX {
            return Err(out_of_range(
                w.2,
                format!("its episode_index {} is past 2^53 − 1", w.0),
            ));
        }
        let from = w.1.unwrap_or(running);
        if from
            .checked_add(w.3)
            .is_none_or(|end| end > MAX_DATASET_INDEX + 1)
        {
            return Err(out_of_range(
                w.2,
                format!(
                    "its {} frames from dataset index {from} reach past 2^53 − 1",
                    w.3
                ),
            ));
        }
        if i > 0 && chosen[i - 1].0 == w.0 {
            return Err(ExportError::DuplicateEpisodeIndex {
                index: w.0,
                first: chosen[i - 1].2.to_string(),
                second: w.2.to_string(),
            });
        }
        out.insert(
            w.2.to_string(),
            LerobotPlace {
                episode_index: w.0,
                from_index: from,
            },
        );
        running = running
            .checked_add(w.3)
            .filter(|&r| r <= MAX_DATASET_INDEX + 1)
            .ok_or_else(|| {
                out_of_range(
                    w.2,
                    "the dataset indices of the episodes up to it run past 2^53 − 1".into(),
                )
            })?;
    }
    Ok(out)
}

/// One file of an export: its path relative to the output, and its bytes.
pub type ExportFile = (String, Vec<u8>);

/// Refuses an episode whose recording length or frame indices are out of SPEC's ranges
/// (possible only in a store written before ingest enforced them): an export would write
/// wrapped or negative indices for it.
pub fn check_ranges(corpus: &ExportCorpus) -> Result<(), ExportError> {
    for (_, e) in corpus.episodes_in_order() {
        let last = e.labels.frame_index.last().copied().unwrap_or(0);
        let what = if e.num_frames == 0 || e.num_frames > MAX_NUM_FRAMES {
            format!("its num_frames {} is outside 1 … 2^24", e.num_frames)
        } else if last >= e.num_frames {
            format!(
                "its frame_index {last} is not below its num_frames {}",
                e.num_frames
            )
        } else {
            continue;
        };
        return Err(ExportError::IndexOutOfRange {
            episode: e.labels.episode_id.clone(),
            what,
        });
    }
    Ok(())
}

/// Builds the files of an export.
pub fn render(
    corpus: &ExportCorpus,
    format: Format,
    map: Option<&EpisodeMap>,
) -> Result<Vec<ExportFile>, ExportError> {
    check_ranges(corpus)?;
    match format {
        Format::Jsonl => Ok(vec![("labels.jsonl".into(), jsonl(corpus))]),
        Format::Lerobot => {
            let places = lerobot_places(corpus, map)?;
            Ok(vec![(
                "progress.parquet".into(),
                lerobot::sidecar(corpus, &places)?,
            )])
        }
        Format::Openpi => {
            let places = lerobot_places(corpus, map)?;
            openpi::files(corpus, &places)
        }
        Format::LerobotDataset => Err(ExportError::NeedsDataset),
    }
}

/// The SPEC labels as JSON Lines, in ingest order.
pub fn jsonl(corpus: &ExportCorpus) -> Vec<u8> {
    let mut out = Vec::new();
    for (_, e) in corpus.episodes_in_order() {
        if serde_json::to_writer(&mut out, &e.labels).is_ok() {
            out.push(b'\n');
        }
    }
    out
}

/// The files of a directory-shaped export as one tar archive, with fixed headers (no time,
/// no owner), so equal exports give equal archives.
pub fn tar(files: &[ExportFile]) -> std::io::Result<Vec<u8>> {
    let mut b = ::tar::Builder::new(Vec::new());
    for (path, bytes) in files {
        let mut h = ::tar::Header::new_ustar();
        h.set_size(bytes.len() as u64);
        h.set_mode(0o644);
        h.set_mtime(0);
        h.set_uid(0);
        h.set_gid(0);
        h.set_entry_type(::tar::EntryType::Regular);
        b.append_data(&mut h, path, bytes.as_slice())?;
    }
    b.into_inner()
}

/// The urvc identity written into every exported file's metadata.
pub fn created_by() -> String {
    format!("urvc version {}", env!("CARGO_PKG_VERSION"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(id: &str, num_frames: u64, meta: Option<serde_json::Value>) -> ExportEpisode {
        ExportEpisode {
            labels: Labels {
                episode_id: id.into(),
                task: "t".into(),
                corpus_version: 1,
                frame_index: [0].into(),
                g: [1.0].into(),
                corrected: [1.0].into(),
                advantage: [0.0].into(),
                positive: [true].into(),
                num_matches: [0].into(),
            },
            num_frames,
            meta,
        }
    }

    fn corpus(eps: Vec<ExportEpisode>) -> ExportCorpus {
        ExportCorpus {
            corpus_version: 1,
            order: eps.iter().map(|e| e.labels.episode_id.clone()).collect(),
            tasks: BTreeMap::from([(
                "t".to_string(),
                ExportTask {
                    params: Params::default(),
                    episodes: eps,
                },
            )]),
        }
    }

    /// A store written before ingest enforced the ranges may hold an episode whose length
    /// wrapped to 0, or one past 2^24 frames: every format refuses it, naming it, rather
    /// than write a wrong or negative index.
    #[test]
    fn every_format_refuses_an_out_of_range_episode_naming_it() {
        for (n, words) in [
            (0, "num_frames 0"),
            (MAX_NUM_FRAMES + 1, "outside 1 … 2^24"),
        ] {
            let c = corpus(vec![episode("ok", 10, None), episode("wrapped", n, None)]);
            for format in [Format::Jsonl, Format::Lerobot, Format::Openpi] {
                let e = render(&c, format, None).expect_err("refused");
                let msg = e.to_string();
                assert!(msg.contains("\"wrapped\"") && msg.contains(words), "{msg}");
            }
        }
        // A frame index at or past the recording's length.
        let mut past = episode("past", 5, None);
        past.labels.frame_index = [5].into();
        let e = render(&corpus(vec![past]), Format::Lerobot, None).expect_err("refused");
        assert!(
            e.to_string()
                .contains("frame_index 5 is not below its num_frames 5"),
            "{e}"
        );
    }

    /// Dataset indices that would run past 2^53 − 1 (the meta's, a map's, or the running sum
    /// of lengths) are refused naming the episode; the last index that fits is written.
    #[test]
    fn dataset_indices_past_2_53_are_refused_naming_the_episode() {
        let top = MAX_DATASET_INDEX + 1;
        let fits = episode(
            "fits",
            10,
            Some(serde_json::json!({"dataset_from_index": top - 10})),
        );
        let p = lerobot_places(&corpus(vec![fits]), None).expect("the last 10 indices fit");
        assert_eq!(p["fits"].from_index, top - 10);
        let over = episode(
            "over",
            10,
            Some(serde_json::json!({"dataset_from_index": top - 9})),
        );
        let e = lerobot_places(&corpus(vec![over]), None).expect_err("past 2^53");
        assert!(e.to_string().contains("\"over\""), "{e}");
        let map =
            EpisodeMap::parse(&format!(r#"{{"a": {{"episode_index": {top}}}}}"#)).expect("map");
        let e =
            lerobot_places(&corpus(vec![episode("a", 3, None)]), Some(&map)).expect_err("index");
        assert!(
            e.to_string().contains("episode_index") && e.to_string().contains("\"a\""),
            "{e}"
        );
    }

    #[test]
    fn episode_indices_come_from_the_map_then_meta_then_ingest_order() {
        let c = corpus(vec![
            episode("a", 10, None),
            episode("b", 20, Some(serde_json::json!({"episode_index": 5}))),
            episode("c", 30, None),
        ]);
        let p = lerobot_places(&c, None).expect("places");
        // a: position 0, c: position 2, b: meta 5; frame-0 index = lengths of those before.
        assert_eq!(
            p["a"],
            LerobotPlace {
                episode_index: 0,
                from_index: 0
            }
        );
        assert_eq!(
            p["c"],
            LerobotPlace {
                episode_index: 2,
                from_index: 10
            }
        );
        assert_eq!(
            p["b"],
            LerobotPlace {
                episode_index: 5,
                from_index: 40
            }
        );
        let map =
            EpisodeMap::parse(r#"{"a": 9, "c": {"episode_index": 1, "dataset_from_index": 700}}"#)
                .expect("map");
        let p = lerobot_places(&c, Some(&map)).expect("places");
        assert_eq!(
            p["c"],
            LerobotPlace {
                episode_index: 1,
                from_index: 700
            }
        );
        assert_eq!(
            p["b"],
            LerobotPlace {
                episode_index: 5,
                from_index: 30
            }
        );
        assert_eq!(
            p["a"],
            LerobotPlace {
                episode_index: 9,
                from_index: 50
            }
        );
    }

    #[test]
    fn clashing_indices_and_malformed_maps_are_refused() {
        let c = corpus(vec![
            episode("a", 10, Some(serde_json::json!({"episode_index": 1}))),
            episode("b", 10, None),
        ]);
        let e = lerobot_places(&c, None).expect_err("a and b both take 1");
        assert!(
            matches!(e, ExportError::DuplicateEpisodeIndex { index: 1, .. }),
            "{e}"
        );
        for bad in [
            "[1]",
            r#"{"a": -1}"#,
            r#"{"a": "3"}"#,
            r#"{"a": {"episode": 1}}"#,
            "{",
        ] {
            assert!(EpisodeMap::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn tar_of_equal_files_is_equal_and_holds_them() {
        let files = vec![("meta/x.txt".to_string(), b"hello".to_vec())];
        let a = tar(&files).expect("tar");
        assert_eq!(a, tar(&files).expect("tar"));
        let mut ar = ::tar::Archive::new(a.as_slice());
        let mut e = ar
            .entries()
            .expect("entries")
            .next()
            .expect("one")
            .expect("entry");
        assert_eq!(e.header().mtime().expect("mtime"), 0);
        let mut s = String::new();
        std::io::Read::read_to_string(&mut e, &mut s).expect("read");
        assert_eq!(s, "hello");
    }
}
