//! The corrected labels of one episode (SPEC §4 "Labels").

use std::sync::Arc;

use serde::{Deserialize, Serialize};

/// The corrected labels of one episode (SPEC §4 "Labels").
///
/// The per-frame series are shared slices: the service keeps `server.keep_versions`
/// versions, and between two of them most episodes' series do not change (only `positive`
/// follows the task-wide threshold), so a version shares them with the previous one and
/// with the writer instead of copying every episode's labels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Labels {
    pub episode_id: String,
    pub task: String,
    pub corpus_version: u64,
    pub frame_index: Arc<[u64]>,
    pub g: Arc<[f64]>,
    pub corrected: Arc<[f64]>,
    pub advantage: Arc<[f64]>,
    pub positive: Arc<[bool]>,
    pub num_matches: Arc<[u32]>,
}
