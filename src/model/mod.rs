//! Plain data: the episode record of SPEC §4 as it arrives, the validated [`Episode`] the
//! engine works on, the correction [`Params`], and the per-episode [`Labels`] it produces.
//!
//! Validation lives here so that every entry point (the command line, the HTTP service, the
//! MCAP reader) refuses the same inputs with the same words. An [`InputError`] names the
//! episode, the field and the frame, so a person can find the culprit in a 2 GB JSON Lines file.

use std::collections::HashMap;
use std::fmt;
use std::io::BufRead;

use base64::Engine as _;
use serde::de::{self, DeserializeSeed, SeqAccess, Visitor};
use serde::{Deserialize, Deserializer, Serialize};

pub use crate::vectors::{EmbRef, Embeddings, Precision};

/// The task of an episode that names none.
pub const DEFAULT_TASK: &str = "default";
/// Longest accepted `episode_id`.
pub const MAX_ID_LEN: usize = 128;
/// A vector whose L2 norm is below this cannot be normalised and is refused.
pub const MIN_NORM: f64 = 1e-12;

// The ranges of the integers an episode carries (SPEC §4, the README's formats, OpenAPI).
// Each is enforced by `validate`, the one door of every input (JSON, NDJSON, MCAP metadata,
// LeRobot import), and checked again by the exports before they write an index.

/// The most frames a recording may have: `num_frames ≤ 2^24` (16,777,216 frames, 155 hours at
/// 30 fps), so every `frame_index` is below it. A dataset-resolution export writes a row per
/// recording frame, so this also bounds what one episode can make an export allocate, and
/// every frame index is an integer that an f32 and a JSON number hold exactly.
pub const MAX_NUM_FRAMES: u64 = 1 << 24;
/// The largest `meta.episode_index`, and the largest dataset-wide frame index an episode may
/// reach (`meta.dataset_from_index + num_frames − 1`): 2^53 − 1, the largest integer a JSON
/// number holds exactly, far inside the int64 columns LeRobot and openpi read.
pub const MAX_DATASET_INDEX: u64 = (1 << 53) - 1;
/// The largest embedding dimension (`dim`, or the length of each `embeddings` row).
pub const MAX_DIM: usize = 1 << 16;

/// An episode as written in the JSON Lines input (SPEC §4), before validation.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeRecord {
    pub episode_id: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task: Option<String>,
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "deserialize_rows"
    )]
    pub embeddings: Option<Vec<Vec<f32>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub embeddings_b64: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dtype: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dim: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame_index: Option<Vec<u64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub num_frames: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub progress_true: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub meta: Option<serde_json::Value>,
}

/// A validated episode: embeddings L2-normalised, frame indices strictly increasing.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub id: String,
    pub task: String,
    /// Embedding dimension `D`.
    pub dim: usize,
    /// `n × D` row-major, each row of unit L2 norm (as validated; rounded to f16 where
    /// `engine.vectors = "f16"`).
    pub embeddings: Embeddings,
    /// Original frame index of each stored frame, strictly increasing.
    pub frame_index: Vec<u64>,
    /// Original recording length `T`, greater than every frame index.
    pub num_frames: u64,
    pub progress_true: Option<Vec<f64>>,
    pub meta: Option<serde_json::Value>,
}

impl Episode {
    /// Number of stored frames `n`.
    pub fn len(&self) -> usize {
        self.frame_index.len()
    }

    /// Whether the episode has no frames (never true of a validated episode).
    pub fn is_empty(&self) -> bool {
        self.frame_index.is_empty()
    }

    /// The embedding of stored frame `k`, in f32 (borrowed unless the episode is held in
    /// f16).
    pub fn frame(&self, k: usize) -> std::borrow::Cow<'_, [f32]> {
        self.embeddings
            .view()
            .slice(k * self.dim..(k + 1) * self.dim)
            .f32()
    }

    /// Checks the invariants every validated episode holds (SPEC §2): a valid id, at least
    /// one frame, `n × D` values with rows of unit norm (to 1e-3, which f16 rows also meet),
    /// strictly increasing frame indices below `T`, every integer in its range (`T ≤ 2^24`,
    /// LeRobot indices ≤ 2^53 − 1), and one `progress_true` per frame. The
    /// fuzz targets and tests hold every accepted input to it; the message names what fails.
    pub fn check_invariants(&self) -> Result<(), String> {
        if !is_valid_id(&self.id) {
            return Err(format!("accepted id {:?}", self.id));
        }
        if self.dim == 0 || self.frame_index.is_empty() {
            return Err(format!("dim {} with {} frames", self.dim, self.len()));
        }
        if self.embeddings.len() != self.len() * self.dim {
            return Err(format!(
                "{} values for {} frames of dim {}",
                self.embeddings.len(),
                self.len(),
                self.dim
            ));
        }
        for k in 0..self.len() {
            let norm = self
                .frame(k)
                .iter()
                .map(|&x| f64::from(x) * f64::from(x))
                .sum::<f64>()
                .sqrt();
            if (norm - 1.0).abs() >= 1e-3 {
                return Err(format!("row {k} has norm {norm}"));
            }
        }
        if !self.frame_index.windows(2).all(|w| w[0] < w[1]) {
            return Err("frame_index is not strictly increasing".into());
        }
        if self.num_frames <= *self.frame_index.last().unwrap_or(&0) {
            return Err(format!(
                "num_frames {} is not past every frame index",
                self.num_frames
            ));
        }
        if self.num_frames > MAX_NUM_FRAMES || self.dim > MAX_DIM {
            return Err(format!(
                "num_frames {} or dim {} past its range",
                self.num_frames, self.dim
            ));
        }
        if let Some(m) = self.meta.as_ref().and_then(serde_json::Value::as_object) {
            let ok = |key: &str| m.get(key).is_none_or(|v| v.as_u64().is_some());
            if !ok("episode_index") || !ok("dataset_from_index") {
                return Err(format!(
                    "meta {:?} has a LeRobot index that is not an integer",
                    m
                ));
            }
            if self.lerobot_index().is_some_and(|i| i > MAX_DATASET_INDEX)
                || self
                    .dataset_indices()
                    .is_some_and(|r| r.end > MAX_DATASET_INDEX + 1)
            {
                return Err("a LeRobot index past 2^53 − 1".into());
            }
        }
        if let Some(p) = &self.progress_true {
            if p.len() != self.len() {
                return Err(format!(
                    "{} progress_true values for {} frames",
                    p.len(),
                    self.len()
                ));
            }
        }
        Ok(())
    }

    /// The same episode with its embeddings held at `p` (see [`crate::vectors`]).
    pub fn with_precision(mut self, p: Precision) -> Episode {
        if self.embeddings.precision() != p {
            self.embeddings = std::mem::take(&mut self.embeddings).into_precision(p);
        }
        self
    }

    /// Whether `other` is this episode sent again: every field equal, and the embeddings
    /// equal to within the rounding of their normalisation — at most 4 units in the last
    /// place of f32 (1 of f16 when the corpus holds f16) per component. A rig that
    /// normalises its vectors before sending gets, from urvc's own normalisation, values a
    /// few units in the last place from the ones first stored; two recordings never agree
    /// that closely on every component of every frame.
    pub fn same_content(&self, other: &Episode) -> bool {
        if self == other {
            return true;
        }
        if self.id != other.id
            || self.task != other.task
            || self.dim != other.dim
            || self.frame_index != other.frame_index
            || self.num_frames != other.num_frames
            || self.progress_true != other.progress_true
            || self.meta != other.meta
            || self.embeddings.len() != other.embeddings.len()
            || self.embeddings.precision() != other.embeddings.precision()
        {
            return false;
        }
        let (rel, abs) = match self.embeddings.precision() {
            Precision::F32 => (f32::EPSILON * 4.0, f32::MIN_POSITIVE),
            Precision::F16 => (1.0 / 1024.0, 1.0 / 16_777_216.0),
        };
        (0..self.len()).all(|k| {
            let (a, b) = (self.frame(k), other.frame(k));
            a.iter()
                .zip(b.iter())
                .all(|(&x, &y)| (x - y).abs() <= rel * x.abs().max(y.abs()) + abs)
        })
    }

    /// Time labels `g_k = (idx_k + 1) / T` (SPEC §2).
    pub fn time_labels(&self) -> Vec<f64> {
        time_labels(&self.frame_index, self.num_frames)
    }

    /// `meta.episode_index` when it is a non-negative integer (the user's LeRobot index).
    pub fn lerobot_index(&self) -> Option<u64> {
        self.meta.as_ref()?.get("episode_index")?.as_u64()
    }

    /// The dataset-wide indices of the recording's frames, `meta.dataset_from_index ..
    /// + num_frames`, when the meta gives where it starts.
    pub fn dataset_indices(&self) -> Option<std::ops::Range<u64>> {
        let from = self.meta.as_ref()?.get("dataset_from_index")?.as_u64()?;
        Some(from..from.saturating_add(self.num_frames))
    }

    /// The record that, validated again, gives this episode (embeddings as nested arrays).
    pub fn to_record(&self) -> EpisodeRecord {
        EpisodeRecord {
            episode_id: self.id.clone(),
            task: Some(self.task.clone()),
            embeddings: Some(
                self.embeddings
                    .view()
                    .f32()
                    .chunks(self.dim)
                    .map(<[f32]>::to_vec)
                    .collect(),
            ),
            frame_index: Some(self.frame_index.clone()),
            num_frames: Some(self.num_frames),
            progress_true: self.progress_true.clone(),
            meta: self.meta.clone(),
            ..EpisodeRecord::default()
        }
    }
}

/// Time labels `(idx + 1) / T` of frames with original indices `frame_index`.
pub fn time_labels(frame_index: &[u64], num_frames: u64) -> Vec<f64> {
    let t = num_frames as f64;
    frame_index.iter().map(|&i| (i as f64 + 1.0) / t).collect()
}

mod error;
mod labels;
mod params;
mod validate;

pub use error::{InputError, InputErrorKind, ReadError};
pub use labels::Labels;
pub use params::{Params, Refine};
pub use validate::{check_task_dim, is_valid_id, parse_episode, read_jsonl, validate};

/// Deserializes `embeddings` row by row so that a type error names its frame.
fn deserialize_rows<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Vec<Vec<f32>>>, D::Error> {
    struct Rows;
    struct Row;
    impl<'de> Visitor<'de> for Rows {
        type Value = Vec<Vec<f32>>;
        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str("an array of embedding vectors")
        }
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
            let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0));
            loop {
                let k = out.len();
                match seq.next_element_seed(Row) {
                    Ok(Some(row)) => out.push(row),
                    Ok(None) => return Ok(out),
                    Err(e) => return Err(de::Error::custom(format!("embeddings[{k}]: {e}"))),
                }
            }
        }
    }
    impl<'de> DeserializeSeed<'de> for Row {
        type Value = Vec<f32>;
        fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Vec<f32>, D::Error> {
            Vec::<f32>::deserialize(d)
        }
    }
    d.deserialize_seq(Rows).map(Some)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_labels_are_one_indexed_over_recording_length() {
        assert_eq!(time_labels(&[0, 4, 9], 10), vec![0.1, 0.5, 1.0]);
    }

    #[test]
    fn ids_follow_spec_alphabet() {
        assert!(is_valid_id("rig3-2026-12-01-0042"));
        assert!(is_valid_id("a.b_c:d"));
        assert!(!is_valid_id(""));
        assert!(!is_valid_id("a/b"));
        assert!(!is_valid_id(".. /x"));
        assert!(!is_valid_id(&"x".repeat(129)));
        assert!(is_valid_id(&"x".repeat(128)));
    }

    #[test]
    fn b64_with_a_dim_that_overflows_a_row_is_refused() {
        // Found by tests/fuzz.rs: `2 * dim` overflowed (a divide by zero once wrapped).
        for dim in [usize::MAX, usize::MAX / 2 + 1] {
            let text = format!(
                r#"{{"episode_id":"a","embeddings_b64":"AAA8","dtype":"f16","dim":{dim}}}"#
            );
            let e = parse_episode(&text).unwrap_err();
            assert_eq!(e.field.as_deref(), Some("dim"), "{e}");
        }
    }

    /// A validated episode (f32 or rounded to f16) holds the invariants; each broken one is
    /// named.
    #[test]
    fn invariants_hold_for_validated_episodes_and_name_what_breaks() {
        let e = parse_episode(
            r#"{"episode_id":"a","embeddings":[[3,4],[1,0],[0,2]],"frame_index":[0,2,5],"num_frames":6}"#,
        )
        .unwrap();
        assert_eq!(e.check_invariants(), Ok(()));
        let h = e.clone().with_precision(Precision::F16);
        assert_eq!(h.check_invariants(), Ok(()));
        let mut bad = e.clone();
        bad.embeddings = vec![3.0, 4.0, 1.0, 0.0, 0.0, 1.0].into();
        assert!(bad.check_invariants().unwrap_err().contains("row 0"));
        let mut bad = e.clone();
        bad.frame_index = vec![0, 2, 2];
        assert!(bad.check_invariants().unwrap_err().contains("strictly"));
        let mut bad = e.clone();
        bad.num_frames = 5;
        assert!(bad.check_invariants().unwrap_err().contains("num_frames"));
        let mut bad = e;
        bad.progress_true = Some(vec![0.5]);
        assert!(bad
            .check_invariants()
            .unwrap_err()
            .contains("progress_true"));
    }

    #[test]
    fn b64_f16_and_f32_decode_to_same_normalised_rows() {
        let rows = [[1.0f32, 2.0], [0.5, -0.25]];
        let f32_bytes: Vec<u8> = rows
            .iter()
            .flatten()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let f16_bytes: Vec<u8> = rows
            .iter()
            .flatten()
            .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
            .collect();
        let b = base64::engine::general_purpose::STANDARD;
        let a = parse_episode(&format!(
            r#"{{"episode_id":"a","embeddings_b64":"{}","dtype":"f32","dim":2}}"#,
            b.encode(&f32_bytes)
        ))
        .unwrap();
        let h = parse_episode(&format!(
            r#"{{"episode_id":"a","embeddings_b64":"{}","dtype":"f16","dim":2}}"#,
            b.encode(&f16_bytes)
        ))
        .unwrap();
        assert_eq!(a.len(), 2);
        assert_eq!(a.embeddings, h.embeddings);
        let n = (5.0f64).sqrt();
        assert!((f64::from(a.embeddings.view().at(0).unwrap()) - 1.0 / n).abs() < 1e-7);
    }
}
