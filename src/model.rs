//! Plain data: the episode record of SPEC §4 as it arrives, the validated [`Episode`] the
//! engine works on, the correction [`Params`], and the per-episode [`Labels`] it produces.
//!
//! Validation lives here so that every entry point (the command line, the HTTP service, the
//! MCAP reader) refuses the same inputs with the same words. An [`InputError`] names the
//! episode, the field and the frame, so a person can find the culprit in a 2 GB JSON Lines file.

use std::collections::HashMap;
use std::fmt;
use std::io::BufRead;
use std::sync::Arc;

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
    /// strictly increasing frame indices below `T`, and one `progress_true` per frame. The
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

    /// Time labels `g_k = (idx_k + 1) / T` (SPEC §2).
    pub fn time_labels(&self) -> Vec<f64> {
        time_labels(&self.frame_index, self.num_frames)
    }

    /// `meta.episode_index` when it is a non-negative integer (the user's LeRobot index).
    pub fn lerobot_index(&self) -> Option<u64> {
        self.meta.as_ref()?.get("episode_index")?.as_u64()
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

/// The correction's parameters (SPEC §2), with the paper's defaults.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Params {
    /// Band `τ`: candidates lie within this distance in normalized time.
    pub tau: f64,
    /// Threshold `ρ`: a representative is kept only if its cosine similarity is at least this.
    pub rho: f64,
    /// Cap `m`: keep at most this many matches per frame, the most similar (none = uncapped).
    pub top_m: Option<usize>,
    /// Horizon fraction `h`: the advantage looks `max(1, round(h·n))` stored frames ahead.
    pub horizon: f64,
    /// Share `q` of a task's frames labelled positive.
    pub positive_frac: f64,
    /// Options beyond the paper, all off by default (then the labels are exactly SPEC §2's).
    pub refine: Refine,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            tau: 0.3,
            rho: 0.90,
            top_m: None,
            horizon: 0.05,
            positive_frac: 0.2,
            refine: Refine::default(),
        }
    }
}

/// Options beyond the paper. Each is off by default; with all off the labels are bit for bit
/// those of SPEC §2. They are batch options (`urvc correct`/`stats`): centring and a quantile
/// threshold depend on the whole task, which an incremental service does not have in advance.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Refine {
    /// Threshold relative to the data: `ρ` becomes this quantile of the task's per-(frame,
    /// other episode) best in-band similarities (e.g. 0.8 keeps the top 20% of them).
    pub rho_quantile: Option<f64>,
    /// Keep only the episodes whose representative is within `δ` of the frame's best match.
    pub delta: Option<f64>,
    /// Similarity-weighted mean with weights `exp((s − s_max) / T)` instead of the plain mean.
    pub temperature: Option<f64>,
    /// Subtract the task's mean embedding (and renormalise) before similarity.
    pub center: bool,
    /// Whiten the task's embeddings (centre, then unit variance along each principal axis).
    pub whiten: bool,
}

impl Refine {
    /// Whether every option is off.
    pub fn is_off(&self) -> bool {
        *self == Refine::default()
    }
}

impl Params {
    /// Checks ranges, naming the parameter that is out of range.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.tau.is_finite() && self.tau >= 0.0) {
            return Err(format!("tau must be a finite number ≥ 0, got {}", self.tau));
        }
        if !(self.rho.is_finite() && (-1.0..=1.0).contains(&self.rho)) {
            return Err(format!("rho must lie in [-1, 1], got {}", self.rho));
        }
        if self.top_m == Some(0) {
            return Err("top_m must be at least 1 (omit it for uncapped)".into());
        }
        if !(self.horizon.is_finite() && self.horizon >= 0.0) {
            return Err(format!(
                "horizon must be a finite number ≥ 0, got {}",
                self.horizon
            ));
        }
        if !(self.positive_frac.is_finite() && (0.0..=1.0).contains(&self.positive_frac)) {
            return Err(format!(
                "positive_frac must lie in [0, 1], got {}",
                self.positive_frac
            ));
        }
        let r = &self.refine;
        if let Some(q) = r.rho_quantile {
            if !(q.is_finite() && (0.0..=1.0).contains(&q)) {
                return Err(format!("rho_quantile must lie in [0, 1], got {q}"));
            }
        }
        if let Some(d) = r.delta {
            if !(d.is_finite() && d >= 0.0) {
                return Err(format!("delta must be a finite number ≥ 0, got {d}"));
            }
        }
        if let Some(t) = r.temperature {
            if !(t.is_finite() && t > 0.0) {
                return Err(format!("temperature must be a finite number > 0, got {t}"));
            }
        }
        Ok(())
    }
}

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

/// What was wrong with an input, as a stable machine-readable code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InputErrorKind {
    /// Not JSON, or JSON of the wrong shape (a string where a number belongs).
    BadJson,
    UnknownField,
    MissingField,
    BadId,
    BadTask,
    BadEmbedding,
    DimensionMismatch,
    BadFrameIndex,
    BadNumFrames,
    BadProgress,
    BadEncoding,
    DuplicateEpisode,
    EmptyEpisode,
}

impl InputErrorKind {
    /// The code as it appears in error bodies.
    pub fn as_str(self) -> &'static str {
        match self {
            InputErrorKind::BadJson => "bad_json",
            InputErrorKind::UnknownField => "unknown_field",
            InputErrorKind::MissingField => "missing_field",
            InputErrorKind::BadId => "bad_id",
            InputErrorKind::BadTask => "bad_task",
            InputErrorKind::BadEmbedding => "bad_embedding",
            InputErrorKind::DimensionMismatch => "dimension_mismatch",
            InputErrorKind::BadFrameIndex => "bad_frame_index",
            InputErrorKind::BadNumFrames => "bad_num_frames",
            InputErrorKind::BadProgress => "bad_progress",
            InputErrorKind::BadEncoding => "bad_encoding",
            InputErrorKind::DuplicateEpisode => "duplicate_episode",
            InputErrorKind::EmptyEpisode => "empty_episode",
        }
    }
}

/// A refused input, naming where it is: line, episode, field and frame, where known.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub struct InputError {
    pub kind: InputErrorKind,
    /// 1-based line of a JSON Lines input.
    pub line: Option<usize>,
    pub episode: Option<String>,
    pub field: Option<String>,
    pub frame: Option<usize>,
    pub message: String,
}

impl InputError {
    fn new(kind: InputErrorKind, message: impl Into<String>) -> Self {
        InputError {
            kind,
            line: None,
            episode: None,
            field: None,
            frame: None,
            message: message.into(),
        }
    }

    fn field(mut self, field: &str) -> Self {
        self.field = Some(field.to_string());
        self
    }

    fn frame(mut self, frame: usize) -> Self {
        self.frame = Some(frame);
        self
    }

    fn episode(mut self, id: &str) -> Self {
        self.episode = Some(id.to_string());
        self
    }

    /// The same error located at `line` of a JSON Lines input.
    pub fn at_line(mut self, line: usize) -> Self {
        self.line = Some(line);
        self
    }
}

impl fmt::Display for InputError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut parts = Vec::new();
        if let Some(line) = self.line {
            parts.push(format!("line {line}"));
        }
        if let Some(ep) = &self.episode {
            parts.push(format!("episode {ep:?}"));
        }
        if let Some(field) = &self.field {
            parts.push(format!("field `{field}`"));
        }
        if let Some(frame) = self.frame {
            parts.push(format!("frame {frame}"));
        }
        if parts.is_empty() {
            write!(f, "{}", self.message)
        } else {
            write!(f, "{}: {}", parts.join(", "), self.message)
        }
    }
}

/// Whether `id` is 1–128 characters of `[A-Za-z0-9._:-]` (SPEC §4), and not only dots:
/// `.` and `..` are path segments that HTTP clients resolve away (RFC 3986 §5.2.4), so such
/// an episode could not be addressed as `/v1/episodes/{id}`.
pub fn is_valid_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= MAX_ID_LEN
        && !id.bytes().all(|b| b == b'.')
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b':' | b'-'))
}

/// Parses one episode from JSON text and validates it.
pub fn parse_episode(text: &str) -> Result<Episode, InputError> {
    let record: EpisodeRecord = serde_json::from_str(text).map_err(|e| json_error(text, &e))?;
    validate(record)
}

/// Turns a serde error into an [`InputError`], naming the episode if its id can still be read.
fn json_error(text: &str, err: &serde_json::Error) -> InputError {
    #[derive(Deserialize)]
    struct IdOnly {
        episode_id: Option<serde_json::Value>,
    }
    let msg = err.to_string();
    let kind = if msg.starts_with("unknown field") {
        InputErrorKind::UnknownField
    } else if msg.starts_with("missing field") {
        InputErrorKind::MissingField
    } else {
        InputErrorKind::BadJson
    };
    let mut e = InputError::new(kind, msg);
    if let Ok(IdOnly {
        episode_id: Some(serde_json::Value::String(id)),
    }) = serde_json::from_str::<IdOnly>(text)
    {
        e = e.episode(&id);
    }
    e
}

/// Validates a record: id, task, embeddings (decoded and L2-normalised), frame indices,
/// recording length and ground-truth progress.
pub fn validate(record: EpisodeRecord) -> Result<Episode, InputError> {
    let id = record.episode_id;
    let with_ep = |e: InputError| e.episode(&id);
    if !is_valid_id(&id) {
        return Err(with_ep(
            InputError::new(
                InputErrorKind::BadId,
                "must be 1–128 characters of A-Z a-z 0-9 . _ : -, not only dots",
            )
            .field("episode_id"),
        ));
    }
    let task = record.task.unwrap_or_else(|| DEFAULT_TASK.to_string());
    if task.is_empty() || task.len() > 256 || task.chars().any(char::is_control) {
        return Err(with_ep(
            InputError::new(
                InputErrorKind::BadTask,
                "must be 1–256 characters with no control characters",
            )
            .field("task"),
        ));
    }
    let (dim, mut embeddings) = match (record.embeddings, record.embeddings_b64) {
        (Some(_), Some(_)) => {
            return Err(with_ep(
                InputError::new(
                    InputErrorKind::BadEncoding,
                    "give either `embeddings` or `embeddings_b64`, not both",
                )
                .field("embeddings_b64"),
            ))
        }
        (None, None) => {
            return Err(with_ep(
                InputError::new(
                    InputErrorKind::MissingField,
                    "missing: give `embeddings` (nested arrays) or `embeddings_b64` with `dtype` and `dim`",
                )
                .field("embeddings"),
            ))
        }
        (Some(rows), None) => {
            if record.dtype.is_some() || record.dim.is_some() {
                let f = if record.dtype.is_some() { "dtype" } else { "dim" };
                return Err(with_ep(
                    InputError::new(
                        InputErrorKind::BadEncoding,
                        "only goes with `embeddings_b64`",
                    )
                    .field(f),
                ));
            }
            flatten_rows(rows).map_err(with_ep)?
        }
        (None, Some(b64)) => {
            decode_b64(&b64, record.dtype.as_deref(), record.dim).map_err(with_ep)?
        }
    };
    let n = embeddings.len() / dim.max(1);
    if n == 0 {
        return Err(with_ep(
            InputError::new(
                InputErrorKind::EmptyEpisode,
                "an episode needs at least one frame",
            )
            .field("embeddings"),
        ));
    }
    normalise_rows(&mut embeddings, dim).map_err(with_ep)?;

    let frame_index = match record.frame_index {
        None => (0..n as u64).collect(),
        Some(fi) => {
            if fi.len() != n {
                return Err(with_ep(
                    InputError::new(
                        InputErrorKind::BadFrameIndex,
                        format!("has {} entries but there are {n} embeddings", fi.len()),
                    )
                    .field("frame_index"),
                ));
            }
            if let Some(k) = (1..n).find(|&k| fi[k] <= fi[k - 1]) {
                return Err(with_ep(
                    InputError::new(
                        InputErrorKind::BadFrameIndex,
                        format!(
                            "must be strictly increasing, but {} follows {}",
                            fi[k],
                            fi[k - 1]
                        ),
                    )
                    .field("frame_index")
                    .frame(k),
                ));
            }
            fi
        }
    };
    let last = frame_index[n - 1];
    let num_frames = match record.num_frames {
        None => last + 1,
        Some(t) => {
            if t <= last {
                return Err(with_ep(
                    InputError::new(
                        InputErrorKind::BadNumFrames,
                        format!("is {t} but must exceed the largest frame_index, {last}"),
                    )
                    .field("num_frames"),
                ));
            }
            t
        }
    };
    if let Some(p) = &record.progress_true {
        if p.len() != n {
            return Err(with_ep(
                InputError::new(
                    InputErrorKind::BadProgress,
                    format!("has {} entries but there are {n} embeddings", p.len()),
                )
                .field("progress_true"),
            ));
        }
        if let Some(k) = p.iter().position(|v| !v.is_finite()) {
            return Err(with_ep(
                InputError::new(InputErrorKind::BadProgress, "is not a finite number")
                    .field("progress_true")
                    .frame(k),
            ));
        }
    }
    Ok(Episode {
        id,
        task,
        dim,
        embeddings: Embeddings::F32(embeddings),
        frame_index,
        num_frames,
        progress_true: record.progress_true,
        meta: record.meta,
    })
}

fn flatten_rows(rows: Vec<Vec<f32>>) -> Result<(usize, Vec<f32>), InputError> {
    let dim = rows.first().map_or(0, Vec::len);
    if rows.is_empty() {
        return Ok((0, Vec::new()));
    }
    if dim == 0 {
        return Err(
            InputError::new(InputErrorKind::BadEmbedding, "is an empty vector")
                .field("embeddings")
                .frame(0),
        );
    }
    let mut flat = Vec::with_capacity(rows.len() * dim);
    for (k, row) in rows.into_iter().enumerate() {
        if row.len() != dim {
            return Err(InputError::new(
                InputErrorKind::DimensionMismatch,
                format!(
                    "has dimension {} but frame 0 has {dim}: expected dimension {dim}",
                    row.len()
                ),
            )
            .field("embeddings")
            .frame(k));
        }
        flat.extend_from_slice(&row);
    }
    Ok((dim, flat))
}

fn decode_b64(
    b64: &str,
    dtype: Option<&str>,
    dim: Option<usize>,
) -> Result<(usize, Vec<f32>), InputError> {
    let dim = match dim {
        Some(d) if d > 0 => d,
        Some(_) => {
            return Err(
                InputError::new(InputErrorKind::BadEncoding, "must be at least 1").field("dim"),
            )
        }
        None => {
            return Err(InputError::new(
                InputErrorKind::MissingField,
                "missing: `embeddings_b64` needs `dim`",
            )
            .field("dim"))
        }
    };
    let width = match dtype {
        Some("f32") => 4,
        Some("f16") => 2,
        Some(other) => {
            return Err(InputError::new(
                InputErrorKind::BadEncoding,
                format!("is {other:?}; expected \"f32\" or \"f16\""),
            )
            .field("dtype"))
        }
        None => {
            return Err(InputError::new(
                InputErrorKind::MissingField,
                "missing: `embeddings_b64` needs `dtype` (\"f32\" or \"f16\")",
            )
            .field("dtype"))
        }
    };
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(b64.trim())
        .map_err(|e| {
            InputError::new(InputErrorKind::BadEncoding, format!("is not base64: {e}"))
                .field("embeddings_b64")
        })?;
    // A hostile `dim` must not overflow (in release a wrapped 0 would divide by zero).
    let Some(row_bytes) = usize::checked_mul(width, dim) else {
        return Err(InputError::new(
            InputErrorKind::DimensionMismatch,
            format!("is {dim}; a row of that many values cannot exist"),
        )
        .field("dim"));
    };
    if bytes.len() % row_bytes != 0 {
        return Err(InputError::new(
            InputErrorKind::DimensionMismatch,
            format!(
                "holds {} bytes, not a whole number of {dim}-dimensional {} rows ({row_bytes} bytes each)",
                bytes.len(),
                dtype.unwrap_or_default()
            ),
        )
        .field("embeddings_b64"));
    }
    let values: Vec<f32> = if width == 4 {
        bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    } else {
        bytes
            .chunks_exact(2)
            .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect()
    };
    Ok((dim, values))
}

/// L2-normalises each row in place; refuses non-finite components and near-zero rows.
fn normalise_rows(flat: &mut [f32], dim: usize) -> Result<(), InputError> {
    for (k, row) in flat.chunks_exact_mut(dim).enumerate() {
        if let Some(c) = row.iter().position(|v| !v.is_finite()) {
            return Err(InputError::new(
                InputErrorKind::BadEmbedding,
                format!("component {c} is {} (not finite)", row[c]),
            )
            .field("embeddings")
            .frame(k));
        }
        let norm = row
            .iter()
            .map(|&v| f64::from(v) * f64::from(v))
            .sum::<f64>()
            .sqrt();
        if norm < MIN_NORM {
            return Err(InputError::new(
                InputErrorKind::BadEmbedding,
                format!("is a zero vector (norm {norm:e} < 1e-12)"),
            )
            .field("embeddings")
            .frame(k));
        }
        for v in row.iter_mut() {
            *v = (f64::from(*v) / norm) as f32;
        }
    }
    Ok(())
}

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

/// Reads JSON Lines episodes, validating each and refusing duplicate ids and, within a task,
/// a dimension that differs from the task's first episode. Blank lines are skipped.
/// Episodes come back in file order, which is their ingest order.
pub fn read_jsonl<R: BufRead>(reader: R) -> Result<Vec<Episode>, ReadError> {
    let mut episodes = Vec::new();
    let mut seen: HashMap<String, usize> = HashMap::new();
    let mut task_dim: HashMap<String, (usize, String)> = HashMap::new();
    for (i, line) in reader.lines().enumerate() {
        let lineno = i + 1;
        let line = line.map_err(|e| ReadError::Io(lineno, e))?;
        if line.trim().is_empty() {
            continue;
        }
        let ep = parse_episode(&line).map_err(|e| ReadError::Input(e.at_line(lineno)))?;
        if let Some(first) = seen.get(&ep.id) {
            return Err(ReadError::Input(
                InputError::new(
                    InputErrorKind::DuplicateEpisode,
                    format!("duplicate episode_id; first seen on line {first}"),
                )
                .episode(&ep.id)
                .field("episode_id")
                .at_line(lineno),
            ));
        }
        check_task_dim(&mut task_dim, &ep).map_err(|e| ReadError::Input(e.at_line(lineno)))?;
        seen.insert(ep.id.clone(), lineno);
        episodes.push(ep);
    }
    Ok(episodes)
}

/// Refuses `ep` if its task already has episodes of another dimension; records it otherwise.
pub fn check_task_dim(
    task_dim: &mut HashMap<String, (usize, String)>,
    ep: &Episode,
) -> Result<(), InputError> {
    match task_dim.get(&ep.task) {
        Some((d, first)) if *d != ep.dim => Err(InputError::new(
            InputErrorKind::DimensionMismatch,
            format!(
                "has dimension {} but task {:?} has dimension {d} (from episode {first:?}): expected dimension {d}",
                ep.dim, ep.task
            ),
        )
        .episode(&ep.id)
        .field("embeddings")),
        Some(_) => Ok(()),
        None => {
            task_dim.insert(ep.task.clone(), (ep.dim, ep.id.clone()));
            Ok(())
        }
    }
}

/// Why a JSON Lines input could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("{0}")]
    Input(InputError),
    #[error("line {0}: {1}")]
    Io(usize, std::io::Error),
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
