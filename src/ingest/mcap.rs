//! An MCAP recording to an episode: the topic to use, the frames to keep, their embeddings.
//!
//! The file is memory-mapped and read twice by the `mcap` crate's message stream: first only
//! the message headers (topics, counts, log times), then the kept messages' bodies, decoded and
//! embedded in batches. Two passes keep memory at one batch of images, whatever the length of
//! the recording; decompressing the chunks twice costs less than the encoder.
//!
//! Frames are ordered by log time. `frame_index` is a message's index among its topic's
//! messages and `num_frames` the topic's message count, so the time labels `(idx + 1) / T`
//! describe the whole recording even when only a few frames per second are embedded.

use std::collections::HashMap;
use std::fs::File;
use std::path::Path;

use image::RgbImage;
use mcap::records::Record;
use serde::{Deserialize, Serialize};

use super::decode::{self, ImagePayload};
use super::{Encoder, IngestError};
use crate::model::{validate, EpisodeRecord};

/// Metadata keys read from the recording when the options do not give them.
pub const META_EPISODE_ID: &str = "urvc.episode_id";
pub const META_TASK: &str = "urvc.task";

/// Which frames of a recording make the episode, and what it is called.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct McapOptions {
    /// The camera (or embedding) topic. Default: the recording's first float-vector topic if
    /// it carries embeddings, else its first image topic.
    pub topic: Option<String>,
    /// Frames kept per second of log time: the first message of each `1/fps` interval after
    /// the topic's first message. 0 keeps every message.
    pub fps: f64,
    /// The episode id; default the metadata key `urvc.episode_id`.
    pub episode_id: Option<String>,
    /// The task; default the metadata key `urvc.task`, else the default task.
    pub task: Option<String>,
}

impl Default for McapOptions {
    fn default() -> Self {
        McapOptions {
            topic: None,
            fps: 5.0,
            episode_id: None,
            task: None,
        }
    }
}

/// How a topic's messages are laid out, from its schema name and message encoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    FoxgloveJson,
    FoxgloveProtobuf,
    Ros2Compressed,
    Ros2Raw,
    Ros2Float32Array,
    Ros2Float64Array,
    JsonVector,
    Unsupported,
}

impl Layout {
    fn of(schema: &str, encoding: &str, first_message: &[u8]) -> Layout {
        match (schema, encoding) {
            ("foxglove.CompressedImage", "json") => Layout::FoxgloveJson,
            ("foxglove.CompressedImage", "protobuf") => Layout::FoxgloveProtobuf,
            ("sensor_msgs/msg/CompressedImage", "cdr") => Layout::Ros2Compressed,
            ("sensor_msgs/msg/Image", "cdr") => Layout::Ros2Raw,
            ("std_msgs/msg/Float32MultiArray", "cdr") => Layout::Ros2Float32Array,
            ("std_msgs/msg/Float64MultiArray", "cdr") => Layout::Ros2Float64Array,
            (_, "json") if decode::is_json_vector(first_message) => Layout::JsonVector,
            _ => Layout::Unsupported,
        }
    }

    fn is_image(self) -> bool {
        matches!(
            self,
            Layout::FoxgloveJson
                | Layout::FoxgloveProtobuf
                | Layout::Ros2Compressed
                | Layout::Ros2Raw
        )
    }

    fn is_vector(self) -> bool {
        matches!(
            self,
            Layout::Ros2Float32Array | Layout::Ros2Float64Array | Layout::JsonVector
        )
    }
}

/// One channel as seen in the first pass.
struct Topic {
    channel_id: u16,
    name: String,
    schema: String,
    encoding: String,
    layout: Layout,
    /// Log time of each message, in stream order.
    log_times: Vec<u64>,
}

impl Topic {
    fn describe(&self) -> String {
        format!(
            "{} ({}, {}, {} messages)",
            self.name,
            if self.schema.is_empty() {
                "no schema"
            } else {
                &self.schema
            },
            self.encoding,
            self.log_times.len()
        )
    }
}

/// Reads the recording at `path` into an episode record (validated, so the service can ingest
/// it as is). Images are embedded by `encoder`; a float-vector topic needs none.
pub fn episode_from_mcap(
    path: &Path,
    opts: &McapOptions,
    encoder: Option<&Encoder>,
) -> Result<EpisodeRecord, IngestError> {
    episode_from_mcap_with_progress(path, opts, encoder, &mut |_, _| {})
}

/// [`episode_from_mcap`], calling `progress(done, total)` as frames are embedded.
pub fn episode_from_mcap_with_progress(
    path: &Path,
    opts: &McapOptions,
    encoder: Option<&Encoder>,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<EpisodeRecord, IngestError> {
    let io_err = |source| IngestError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = File::open(path).map_err(io_err)?;
    let len = file.metadata().map_err(io_err)?.len();
    let name = path.display().to_string();
    if len == 0 {
        return Err(IngestError::Corrupt {
            name,
            reason: "the file is empty".into(),
        });
    }
    // SAFETY: the map is only read, and only while `file` is open in this call. Mapping is
    // unsound if another process truncates or rewrites the file meanwhile; the inputs here are
    // a recording the user names on the command line or the service's own private temporary
    // file, neither of which is modified while it is being read. A concurrent writer could at
    // worst make reads see changed bytes (or SIGBUS on truncation), not break memory safety of
    // the values we build, which are copied out and validated.
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(io_err)?;
    episode_from_mcap_bytes(&map, &name, opts, encoder, progress)
}

/// The same over a recording already in memory; `name` is used in error messages.
pub fn episode_from_mcap_bytes(
    buf: &[u8],
    name: &str,
    opts: &McapOptions,
    encoder: Option<&Encoder>,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<EpisodeRecord, IngestError> {
    if !(opts.fps.is_finite() && opts.fps >= 0.0) {
        return Err(IngestError::BadOption(format!(
            "fps must be a finite number ≥ 0 (0 keeps every frame), got {}",
            opts.fps
        )));
    }
    let corrupt = |e: mcap::McapError| IngestError::Corrupt {
        name: name.to_string(),
        reason: e.to_string(),
    };
    let metadata = read_metadata(buf).map_err(corrupt)?;
    let topics = scan_topics(buf).map_err(corrupt)?;
    let listing = || topics.iter().map(Topic::describe).collect::<Vec<_>>();

    let topic = match &opts.topic {
        Some(t) => {
            topics
                .iter()
                .find(|x| &x.name == t)
                .ok_or_else(|| IngestError::TopicNotFound {
                    name: name.to_string(),
                    topic: t.clone(),
                    topics: listing(),
                })?
        }
        None => topics
            .iter()
            .find(|x| x.layout.is_vector())
            .or_else(|| topics.iter().find(|x| x.layout.is_image()))
            .ok_or_else(|| IngestError::NoImageTopic {
                name: name.to_string(),
                topics: listing(),
            })?,
    };
    if topic.layout == Layout::Unsupported {
        return Err(IngestError::UnsupportedTopic {
            topic: topic.name.clone(),
            schema: topic.schema.clone(),
            encoding: topic.encoding.clone(),
        });
    }
    if topic.layout.is_image() && encoder.is_none() {
        return Err(IngestError::NoEncoder {
            topic: topic.name.clone(),
        });
    }

    let episode_id = opts
        .episode_id
        .clone()
        .or_else(|| metadata.get(META_EPISODE_ID).cloned())
        .ok_or(IngestError::NoEpisodeId)?;
    let task = opts
        .task
        .clone()
        .or_else(|| metadata.get(META_TASK).cloned());

    let kept = keep_frames(&topic.log_times, opts.fps);
    let total = kept.iter().filter(|k| k.is_some()).count();
    progress(0, total);

    let mut rows: Vec<(u64, Vec<f32>)> = Vec::with_capacity(total);
    let mut batch = Batch::new(encoder);
    let mut ordinal = 0usize;
    let stream = mcap::read::RawMessageStream::new(buf).map_err(corrupt)?;
    for message in stream {
        let message = message.map_err(corrupt)?;
        if message.header.channel_id != topic.channel_id {
            continue;
        }
        let frame = kept.get(ordinal).copied().flatten();
        ordinal += 1;
        let Some(frame) = frame else { continue };
        let data: &[u8] = &message.data;
        if topic.layout.is_vector() {
            let v =
                decode_vector(topic.layout, data).map_err(|reason| IngestError::BadMessage {
                    topic: topic.name.clone(),
                    index: frame,
                    reason,
                })?;
            rows.push((frame, v));
            progress(rows.len(), total);
        } else {
            let img = decode_image(topic, frame, data)?;
            if batch.push(frame, &img) {
                batch.flush(&mut rows)?;
                progress(rows.len(), total);
            }
        }
    }
    batch.flush(&mut rows)?;
    progress(rows.len(), total);
    rows.sort_by_key(|(frame, _)| *frame);

    let record = EpisodeRecord {
        episode_id,
        task,
        frame_index: Some(rows.iter().map(|(f, _)| *f).collect()),
        embeddings: Some(rows.into_iter().map(|(_, v)| v).collect()),
        num_frames: Some(topic.log_times.len() as u64),
        meta: Some(serde_json::json!({
            "mcap": {"topic": topic.name, "schema": topic.schema, "fps": opts.fps}
        })),
        ..EpisodeRecord::default()
    };
    validate(record.clone())?;
    Ok(record)
}

/// The `key → value` pairs of the recording's metadata records; a record named `urvc` wins
/// over others that carry the same keys.
fn read_metadata(buf: &[u8]) -> Result<HashMap<String, String>, mcap::McapError> {
    let mut found = HashMap::new();
    let mut from_urvc = HashMap::new();
    for record in mcap::read::LinearReader::new(buf)? {
        if let Record::Metadata(m) = record? {
            let target = if m.name == "urvc" {
                &mut from_urvc
            } else {
                &mut found
            };
            for (k, v) in m.metadata {
                if k.starts_with("urvc.") {
                    target.entry(k).or_insert(v);
                }
            }
        }
    }
    found.extend(from_urvc);
    Ok(found)
}

/// First pass: every channel that has messages, in order of its first message, with the log
/// time of each message and a layout judged from the schema (and, for JSON, the first message).
fn scan_topics(buf: &[u8]) -> Result<Vec<Topic>, mcap::McapError> {
    let mut topics: Vec<Topic> = Vec::new();
    let mut by_channel: HashMap<u16, usize> = HashMap::new();
    let mut stream = mcap::read::RawMessageStream::new(buf)?;
    while let Some(message) = stream.next() {
        let message = message?;
        let id = message.header.channel_id;
        let k = match by_channel.get(&id) {
            Some(&k) => k,
            None => {
                let channel = stream
                    .get_channel(id)
                    .ok_or(mcap::McapError::UnknownChannel(message.header.sequence, id))?;
                let schema = channel
                    .schema
                    .as_ref()
                    .map_or(String::new(), |s| s.name.clone());
                let layout = Layout::of(&schema, &channel.message_encoding, &message.data);
                topics.push(Topic {
                    channel_id: id,
                    name: channel.topic.clone(),
                    schema,
                    encoding: channel.message_encoding.clone(),
                    layout,
                    log_times: Vec::new(),
                });
                by_channel.insert(id, topics.len() - 1);
                topics.len() - 1
            }
        };
        topics[k].log_times.push(message.header.log_time);
    }
    Ok(topics)
}

/// For each message (in stream order), its frame index if it is kept. Messages are ranked by
/// log time (stream order breaks ties); the first of each `1/fps` interval after the first
/// message is kept, or every message when `fps` is 0.
fn keep_frames(log_times: &[u64], fps: f64) -> Vec<Option<u64>> {
    let mut order: Vec<usize> = (0..log_times.len()).collect();
    order.sort_by_key(|&i| (log_times[i], i));
    let mut kept = vec![None; log_times.len()];
    let Some(&first) = order.first() else {
        return kept;
    };
    let t0 = log_times[first];
    let mut last_bucket: Option<u64> = None;
    for (frame, &i) in order.iter().enumerate() {
        let bucket = if fps == 0.0 {
            frame as u64
        } else {
            ((log_times[i] - t0) as f64 * fps / 1e9).floor() as u64
        };
        if last_bucket.is_none_or(|b| bucket > b) {
            kept[i] = Some(frame as u64);
            last_bucket = Some(bucket);
        }
    }
    kept
}

fn decode_vector(layout: Layout, data: &[u8]) -> Result<Vec<f32>, String> {
    match layout {
        Layout::Ros2Float32Array => decode::ros2_float32_array(data),
        Layout::Ros2Float64Array => decode::ros2_float64_array(data),
        _ => decode::json_vector(data),
    }
}

/// Decodes message `frame` of an image topic to RGB, naming the topic and message on failure.
fn decode_image(topic: &Topic, frame: u64, data: &[u8]) -> Result<RgbImage, IngestError> {
    let malformed = |reason: String| IngestError::BadMessage {
        topic: topic.name.clone(),
        index: frame,
        reason,
    };
    let payload = match topic.layout {
        Layout::FoxgloveJson => decode::foxglove_json_image(data),
        Layout::FoxgloveProtobuf => decode::foxglove_protobuf_image(data),
        Layout::Ros2Compressed => decode::ros2_compressed_image(data),
        _ => decode::ros2_image(data),
    }
    .map_err(malformed)?;
    match payload {
        ImagePayload::Compressed { format, data } => {
            decode::decode_compressed(&data).map_err(|reason| IngestError::UndecodableImage {
                topic: topic.name.clone(),
                index: frame,
                format,
                reason,
            })
        }
        ImagePayload::Raw(raw) => raw.to_rgb().map_err(|source| IngestError::RawImage {
            topic: topic.name.clone(),
            index: frame,
            source,
        }),
    }
}

/// Preprocessed images waiting for one encoder call.
struct Batch<'e> {
    encoder: Option<&'e Encoder>,
    pixels: Vec<f32>,
    frames: Vec<u64>,
}

impl<'e> Batch<'e> {
    fn new(encoder: Option<&'e Encoder>) -> Self {
        Batch {
            encoder,
            pixels: Vec::new(),
            frames: Vec::new(),
        }
    }

    /// Adds an image; true when the batch is full.
    fn push(&mut self, frame: u64, img: &RgbImage) -> bool {
        let Some(enc) = self.encoder else {
            return false;
        };
        let per = enc.pixels_per_image();
        let start = self.pixels.len();
        self.pixels.resize(start + per, 0.0);
        enc.preprocess_into(img, &mut self.pixels[start..]);
        self.frames.push(frame);
        self.frames.len() >= enc.batch_size()
    }

    fn flush(&mut self, rows: &mut Vec<(u64, Vec<f32>)>) -> Result<(), IngestError> {
        let (Some(enc), false) = (self.encoder, self.frames.is_empty()) else {
            return Ok(());
        };
        let flat = enc.embed_preprocessed(&self.pixels, self.frames.len())?;
        let dim = flat.len() / self.frames.len();
        rows.extend(
            self.frames
                .drain(..)
                .zip(flat.chunks(dim).map(<[f32]>::to_vec)),
        );
        self.pixels.clear();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_follow_schema_and_encoding() {
        assert!(Layout::of("foxglove.CompressedImage", "protobuf", b"").is_image());
        assert_eq!(
            Layout::of("foxglove.CompressedImage", "cbor", b""),
            Layout::Unsupported
        );
        assert!(Layout::of("my.Embedding", "json", br#"{"data": [0.5, 1]}"#).is_vector());
        assert_eq!(
            Layout::of("my.Pose", "json", br#"{"x": 1}"#),
            Layout::Unsupported
        );
    }

    #[test]
    fn subsampling_keeps_the_first_message_of_each_interval() {
        // 10 Hz for 1 s, out of order in the stream; 5 fps keeps every second one.
        let mut times: Vec<u64> = (0..10).map(|i| 1_000_000_000 + i * 100_000_000).collect();
        times.swap(0, 3);
        let kept = keep_frames(&times, 5.0);
        let mut frames: Vec<u64> = kept.iter().flatten().copied().collect();
        frames.sort();
        assert_eq!(frames, vec![0, 2, 4, 6, 8]);
        assert_eq!(kept[3], Some(0));
        assert_eq!(keep_frames(&times, 0.0).iter().flatten().count(), 10);
        assert!(keep_frames(&[], 5.0).is_empty());
    }
}
