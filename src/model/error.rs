//! What was wrong with an input, naming the episode, the field and the frame.

use std::fmt;

use serde::Serialize;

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
    /// `meta.episode_index` or `meta.dataset_from_index` out of range or not an integer.
    BadMeta,
    /// `meta.episode_index` already belongs to another episode of the task.
    EpisodeIndexTaken,
    /// The dataset indices of `meta.dataset_from_index` overlap another episode's.
    DatasetIndexOverlap,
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
            InputErrorKind::BadMeta => "bad_meta",
            InputErrorKind::EpisodeIndexTaken => "episode_index_taken",
            InputErrorKind::DatasetIndexOverlap => "dataset_index_overlap",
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
    pub(crate) fn new(kind: InputErrorKind, message: impl Into<String>) -> Self {
        InputError {
            kind,
            line: None,
            episode: None,
            field: None,
            frame: None,
            message: message.into(),
        }
    }

    pub(crate) fn field(mut self, field: &str) -> Self {
        self.field = Some(field.to_string());
        self
    }

    pub(crate) fn frame(mut self, frame: usize) -> Self {
        self.frame = Some(frame);
        self
    }

    pub(crate) fn episode(mut self, id: &str) -> Self {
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

/// Why a JSON Lines input could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("{0}")]
    Input(InputError),
    #[error("line {0}: {1}")]
    Io(usize, std::io::Error),
}
