//! Images in: episodes built from robot recordings instead of precomputed embeddings.
//!
//! - [`encoder`]: the ONNX image encoder (SigLIP-2 by default) run through ONNX Runtime loaded
//!   at run time, with its preprocessing; shared by reference across requests.
//! - [`mcap`]: reads an MCAP recording (memory-mapped) into an [`EpisodeRecord`]: picks the
//!   camera or embedding topic, subsamples to a frame rate, decodes and embeds the images.
//! - [`lerobot`]: LeRobot datasets (v2.1 and v3.0: parquet tables and MP4 videos) read into
//!   episodes, their cameras' frames decoded and embedded.
//! - [`video`]: frames out of MP4 files at given times, decoded by FFmpeg's libraries.
//! - [`thumbnail`]: the small JPEG kept per stored frame of an image recording.
//! - [`decode`]: the hand-written decoders of the few message layouts read (protobuf and JSON
//!   `foxglove.CompressedImage`, ROS 2 CDR `sensor_msgs` images and `std_msgs` float arrays).
//!
//! Nothing here prints or exits: the command line (`urvc embed`) and the HTTP service call
//! [`mcap::episode_from_mcap`] and turn an [`IngestError`] into an exit code or a 4xx.
//!
//! [`EpisodeRecord`]: crate::model::EpisodeRecord

pub mod decode;
pub mod encoder;
pub mod lerobot;
pub mod mcap;
pub mod thumbnail;
pub mod video;

use std::path::PathBuf;

pub use self::encoder::{Encoder, EncoderConfig, EncoderError, ResizeFilter};
pub use self::mcap::{
    episode_from_mcap, episode_from_mcap_with, episode_from_mcap_with_progress, McapHooks,
    McapOptions,
};

use crate::model::InputError;

/// Frames kept per second of a recording or episode by default (MCAP recordings, LeRobot
/// imports, the service's `[mcap] fps`): enough to follow a manipulation's progress, a fifth
/// to a sixth of a camera's frames to embed.
pub const DEFAULT_FPS: f64 = 5.0;

/// Why a recording could not become an episode. Each names the file, topic or message.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error("cannot read {}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{name} is not a readable MCAP file (truncated or corrupt): {reason}")]
    Corrupt { name: String, reason: String },
    #[error(
        "{name} has no image or embedding topic; topics found: {}",
        list_or_none(topics)
    )]
    NoImageTopic { name: String, topics: Vec<String> },
    #[error(
        "{name} has no topic {topic:?}; topics found: {}",
        list_or_none(topics)
    )]
    TopicNotFound {
        name: String,
        topic: String,
        topics: Vec<String>,
    },
    #[error(
        "topic {topic} ({schema}, {encoding}) is neither an image topic (foxglove.CompressedImage, \
         sensor_msgs/msg/CompressedImage, sensor_msgs/msg/Image) nor a float-vector topic"
    )]
    UnsupportedTopic {
        topic: String,
        schema: String,
        encoding: String,
    },
    #[error("topic {topic}, message {index}: malformed message: {reason}")]
    BadMessage {
        topic: String,
        index: u64,
        reason: String,
    },
    #[error("topic {topic}, message {index}: undecodable image (format {format:?}): {reason}")]
    UndecodableImage {
        topic: String,
        index: u64,
        format: String,
        reason: String,
    },
    #[error("topic {topic}, message {index}: {source}")]
    RawImage {
        topic: String,
        index: u64,
        #[source]
        source: decode::RawImageError,
    },
    #[error(
        "topic {topic} holds images but no image encoder is configured (give a model: \
         `urvc embed --model`, or the service's [encoder] model)"
    )]
    NoEncoder { topic: String },
    #[error(
        "no episode id: pass one (--episode-id, or ?episode_id=) or record it in an MCAP \
         metadata record under the key urvc.episode_id"
    )]
    NoEpisodeId,
    #[error("bad option: {0}")]
    BadOption(String),
    #[error(transparent)]
    Encoder(#[from] EncoderError),
    #[error("{0}")]
    Invalid(#[from] InputError),
}

impl IngestError {
    /// A stable machine-readable code, for the service's `{"error": {"code": …}}`.
    pub fn code(&self) -> &'static str {
        match self {
            IngestError::Io { .. } => "io",
            IngestError::Corrupt { .. } => "bad_mcap",
            IngestError::NoImageTopic { .. } => "no_image_topic",
            IngestError::TopicNotFound { .. } => "topic_not_found",
            IngestError::UnsupportedTopic { .. } => "unsupported_topic",
            IngestError::BadMessage { .. } => "bad_message",
            IngestError::UndecodableImage { .. } => "undecodable_image",
            IngestError::RawImage {
                source: decode::RawImageError::Encoding(_),
                ..
            } => "unknown_encoding",
            IngestError::RawImage { .. } => "bad_raw_image",
            IngestError::NoEncoder { .. } => "no_encoder",
            IngestError::NoEpisodeId => "missing_episode_id",
            IngestError::BadOption(_) => "bad_option",
            IngestError::Encoder(_) => "encoder",
            IngestError::Invalid(_) => "bad_episode",
        }
    }

    /// Whether the recording or the request is at fault (a 4xx), rather than the server's
    /// encoder, library or disk (a 5xx / startup error).
    pub fn is_bad_input(&self) -> bool {
        !matches!(
            self,
            IngestError::Io { .. } | IngestError::Encoder(_) | IngestError::NoEncoder { .. }
        )
    }
}

fn list_or_none(topics: &[String]) -> String {
    if topics.is_empty() {
        "none (the file has no messages)".to_string()
    } else {
        topics.join(", ")
    }
}
