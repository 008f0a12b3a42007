//! LeRobot datasets in: the two on-disk layouts LeRobot writes, read without LeRobot.
//!
//! - v3.0 (lerobot ≥ 0.4): `meta/info.json`, `meta/tasks.parquet`,
//!   `meta/episodes/chunk-*/file-*.parquet` (one row per episode: `length`, `tasks`,
//!   `dataset_from_index`, and per camera the MP4 file and the `from_timestamp` /
//!   `to_timestamp` of the episode inside it: many episodes share one file), data files that
//!   hold many episodes each.
//! - v2.1 (and v2.0; openpi's pinned lerobot): `meta/info.json`, `meta/tasks.jsonl`,
//!   `meta/episodes.jsonl`, one data file and one MP4 per camera per episode.
//!
//! [`meta`] reads the metadata of either into one [`Dataset`]; [`table`] reads an episode's
//! rows of the data files (timestamps, indices, an optional precomputed embedding column);
//! [`import`] turns episodes into urvc episodes: the chosen cameras' frames decoded at the
//! episode's timestamps ([`crate::ingest::video`]), subsampled, embedded by the ONNX encoder.
//!
//! The rules are LeRobot's own (lerobot 0.4.4 for v3.0, 0.3.3 for v2.1): frame `k` of an
//! episode is the video frame nearest `from_timestamp + timestamp_k`, within `tolerance_s`
//! (LeRobot's default 1e-4 s), and `index − frame_index` is the episode's
//! `dataset_from_index`.

pub mod import;
pub mod meta;
pub mod table;

use std::path::PathBuf;

pub use self::import::{
    embed_episodes, plan_episodes, EpisodePlan, ImportOptions, ImportProgress, Sampling,
};
pub use self::meta::{Dataset, EpisodeMeta, Layout, VideoSpan};
pub use self::table::FrameTable;

/// Why a dataset, or one of its episodes, could not be read. Each names the file, the key or
/// the episode, and what to do.
#[derive(Debug, thiserror::Error)]
pub enum LerobotError {
    #[error("{} is not a LeRobot dataset: it has no meta/info.json", dir.display())]
    NotADataset { dir: PathBuf },
    #[error("cannot read {}: {reason}", path.display())]
    Read { path: PathBuf, reason: String },
    #[error("{}: {reason}", path.display())]
    Malformed { path: PathBuf, reason: String },
    #[error("{}: codebase_version {version:?} is not one urvc reads (v2.0, v2.1 or v3.0); convert the dataset with LeRobot's own converter first", path.display())]
    UnknownVersion { path: PathBuf, version: String },
    #[error(
        "camera {camera:?} is not a video feature of this dataset; its video features are: {}",
        list_or_none(known)
    )]
    UnknownCamera { camera: String, known: Vec<String> },
    #[error("this dataset has no colour video feature to embed (features: {}); pass --camera for a depth video, or --embedding-column with a column of precomputed embeddings", list_or_none(features))]
    NoCamera { features: Vec<String> },
    #[error("column {column:?} is not in the data files (columns: {}); pass the name of a float-vector column", list_or_none(known))]
    UnknownColumn { column: String, known: Vec<String> },
    #[error("episode {episode}: {reason}")]
    Episode { episode: u64, reason: String },
    #[error("episode {episode}: {}: {reason}", path.display())]
    Video {
        episode: u64,
        path: PathBuf,
        reason: String,
    },
    #[error("episode {episode}: {source}")]
    Encoder {
        episode: u64,
        #[source]
        source: crate::ingest::EncoderError,
    },
    #[error("bad option: {0}")]
    BadOption(String),
}

impl LerobotError {
    /// The dataset episode this error is about, when it is about one: the import skips that
    /// episode and goes on; any other error stops it before anything is stored.
    pub fn episode(&self) -> Option<u64> {
        match self {
            LerobotError::Episode { episode, .. }
            | LerobotError::Video { episode, .. }
            | LerobotError::Encoder { episode, .. } => Some(*episode),
            _ => None,
        }
    }
}

fn list_or_none(items: &[String]) -> String {
    if items.is_empty() {
        "none".into()
    } else {
        items.join(", ")
    }
}
