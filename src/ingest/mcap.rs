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
//!
//! One file, though long: the two passes over the recording (headers, then the kept messages)
//! and the topic layouts they decode share their record walk.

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
    /// The camera (or embedding) topics. Default: the recording's first float-vector topic if
    /// it carries embeddings, else its first image topic. With several, the first sets the
    /// frames, each other adds its message nearest in log time, and a frame's embedding is the
    /// concatenation of the per-topic unit vectors (so similarity is the mean per-camera cosine).
    pub topics: Vec<String>,
    /// Frames kept per second of log time: the first message of each `1/fps` interval after
    /// the topic's first message. 0 keeps every message.
    pub fps: f64,
    /// The episode id; default the metadata key `urvc.episode_id`, else `fallback_episode_id`.
    pub episode_id: Option<String>,
    /// The id of a recording that names none (`urvc embed` gives the file's stem).
    pub fallback_episode_id: Option<String>,
    /// The task; default the metadata key `urvc.task`, else the default task.
    pub task: Option<String>,
}

impl Default for McapOptions {
    fn default() -> Self {
        McapOptions {
            topics: Vec::new(),
            fps: super::DEFAULT_FPS,
            episode_id: None,
            fallback_episode_id: None,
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
    episode_from_mcap_with(
        path,
        opts,
        encoder,
        McapHooks {
            progress,
            frame_image: None,
            name: None,
        },
    )
}

/// A callback given each stored frame's position and decoded picture.
pub type FrameImageHook<'a> = &'a mut dyn FnMut(usize, &RgbImage);

/// What a caller sees of a recording as it is read, besides the episode.
pub struct McapHooks<'a> {
    /// Called with `(done, total)` frames as they are embedded.
    pub progress: &'a mut dyn FnMut(usize, usize),
    /// Called with each stored frame's position `k` and its decoded picture (of the first
    /// topic), when the frames come from images; the pictures of a frame are seen once each,
    /// in no particular order of `k`.
    pub frame_image: Option<FrameImageHook<'a>>,
    /// How error messages name the recording; default its path.
    pub name: Option<&'a str>,
}

/// [`episode_from_mcap`] with [`McapHooks`].
pub fn episode_from_mcap_with(
    path: &Path,
    opts: &McapOptions,
    encoder: Option<&Encoder>,
    hooks: McapHooks<'_>,
) -> Result<EpisodeRecord, IngestError> {
    let io_err = |source| IngestError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = File::open(path).map_err(io_err)?;
    let len = file.metadata().map_err(io_err)?.len();
    let name = hooks
        .name
        .map_or_else(|| path.display().to_string(), str::to_string);
    if len == 0 {
        return Err(IngestError::Corrupt {
            name,
            reason: "the file is empty".into(),
        });
    }
    // SAFETY: `Mmap::map` is sound as long as no one modifies or truncates the file while it is
    // mapped (the `&[u8]` we read through must not change under us). That holds for the
    // inputs here: a recording the user names to `urvc embed`, which nothing writes while it is
    // being read, and the service's private temporary file, fully written and closed before
    // this call and deleted only after it. The map lives only inside this call, and everything
    // built from it is copied out.
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(io_err)?;
    episode_from_mcap_bytes(&map, &name, opts, encoder, hooks)
}

/// The same over a recording already in memory; `name` is used in error messages.
///
/// The `mcap` crate can panic on some corrupt files (an unchecked subtraction in its linear
/// reader, found by tests/fuzz.rs): such a panic is caught and answered as a corrupt file,
/// so a hostile upload cannot take a request worker (or `urvc embed`) down with it.
pub fn episode_from_mcap_bytes(
    buf: &[u8],
    name: &str,
    opts: &McapOptions,
    encoder: Option<&Encoder>,
    hooks: McapHooks<'_>,
) -> Result<EpisodeRecord, IngestError> {
    // Unwind safety: on a panic the partial result is dropped and nothing shared was being
    // mutated by the reader; the encoder's session is behind its own lock.
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        read_episode(buf, name, opts, encoder, hooks)
    }))
    .unwrap_or_else(|_| {
        Err(IngestError::Corrupt {
            name: name.to_string(),
            reason: "the MCAP reader failed on malformed records".into(),
        })
    })
}

fn read_episode(
    buf: &[u8],
    name: &str,
    opts: &McapOptions,
    encoder: Option<&Encoder>,
    hooks: McapHooks<'_>,
) -> Result<EpisodeRecord, IngestError> {
    let McapHooks {
        progress,
        mut frame_image,
        name: _,
    } = hooks;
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

    let find = |t: &String| {
        topics
            .iter()
            .find(|x| &x.name == t)
            .ok_or_else(|| IngestError::TopicNotFound {
                name: name.to_string(),
                topic: t.clone(),
                topics: listing(),
            })
    };
    let chosen: Vec<&Topic> = if opts.topics.is_empty() {
        vec![topics
            .iter()
            .find(|x| x.layout.is_vector())
            .or_else(|| topics.iter().find(|x| x.layout.is_image()))
            .ok_or_else(|| IngestError::NoImageTopic {
                name: name.to_string(),
                topics: listing(),
            })?]
    } else {
        opts.topics.iter().map(find).collect::<Result<_, _>>()?
    };
    for (k, topic) in chosen.iter().enumerate() {
        if chosen[..k].iter().any(|t| t.channel_id == topic.channel_id) {
            return Err(IngestError::BadOption(format!(
                "topic {} is given twice",
                topic.name
            )));
        }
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
    }

    let episode_id = opts
        .episode_id
        .clone()
        .or_else(|| metadata.get(META_EPISODE_ID).cloned())
        .or_else(|| opts.fallback_episode_id.clone())
        .ok_or(IngestError::NoEpisodeId)?;
    let task = opts
        .task
        .clone()
        .or_else(|| metadata.get(META_TASK).cloned());

    // The first topic sets the frames; every other topic contributes, to each frame, its
    // message nearest in log time (the earlier on a tie).
    let primary = chosen[0];
    let kept = keep_frames(&primary.log_times, opts.fps);
    let mut frames: Vec<(u64, usize)> = kept
        .iter()
        .enumerate()
        .filter_map(|(ordinal, f)| f.map(|f| (f, ordinal)))
        .collect();
    frames.sort_unstable();
    let by_time: Vec<Vec<(u64, usize)>> = chosen
        .iter()
        .map(|t| {
            let mut v: Vec<(u64, usize)> = t.log_times.iter().copied().zip(0..).collect();
            v.sort_unstable();
            v
        })
        .collect();
    let mut targets: HashMap<(u16, usize), Vec<Slot>> = HashMap::new();
    for (slot, &(_, ordinal)) in frames.iter().enumerate() {
        targets
            .entry((primary.channel_id, ordinal))
            .or_default()
            .push(Slot {
                frame: slot,
                part: 0,
            });
        let t = primary.log_times[ordinal];
        for (part, other) in chosen.iter().enumerate().skip(1) {
            targets
                .entry((other.channel_id, nearest(&by_time[part], t)))
                .or_default()
                .push(Slot { frame: slot, part });
        }
    }
    let ranks: Vec<Vec<u64>> = chosen.iter().map(|t| ranks(&t.log_times)).collect();
    let total = targets.len();
    progress(0, total);

    let mut parts: Vec<Vec<Option<Vec<f32>>>> = vec![vec![None; chosen.len()]; frames.len()];
    let mut batch = Batch::new(encoder);
    let mut done = 0usize;
    let mut ordinals: HashMap<u16, usize> = HashMap::new();
    for message in Messages::new(buf) {
        let message = message.map_err(corrupt)?;
        let channel = message.channel.id;
        let Some(part) = chosen.iter().position(|t| t.channel_id == channel) else {
            continue;
        };
        let ordinal = ordinals.entry(channel).or_insert(0);
        let key = (channel, *ordinal);
        *ordinal += 1;
        let Some(slots) = targets.remove(&key) else {
            continue;
        };
        let topic = chosen[part];
        let index = ranks[part][key.1];
        let data: &[u8] = &message.data;
        if topic.layout.is_vector() {
            let v =
                decode_vector(topic.layout, data).map_err(|reason| IngestError::BadMessage {
                    topic: topic.name.clone(),
                    index,
                    reason,
                })?;
            for s in slots {
                parts[s.frame][s.part] = Some(v.clone());
            }
            done += 1;
            progress(done, total);
        } else {
            let img = decode_image(topic, index, data)?;
            if let Some(f) = frame_image.as_mut() {
                for s in slots.iter().filter(|s| s.part == 0) {
                    f(s.frame, &img);
                }
            }
            if batch.push(slots, &img) {
                done += batch.flush(&mut parts)?;
                progress(done, total);
            }
        }
    }
    done += batch.flush(&mut parts)?;
    progress(done, total);

    let mut embeddings = Vec::with_capacity(frames.len());
    for (slot, row) in parts.into_iter().enumerate() {
        let mut joined = Vec::new();
        for (part, v) in row.into_iter().enumerate() {
            let Some(mut v) = v else {
                // Only a stream that changed between the passes can leave a hole.
                return Err(IngestError::Corrupt {
                    name: name.to_string(),
                    reason: format!(
                        "message for frame {} of {} vanished",
                        slot, chosen[part].name
                    ),
                });
            };
            if chosen.len() > 1 {
                // Unit parts: the concatenation's cosine is the mean of the per-topic cosines.
                let norm = v
                    .iter()
                    .map(|&x| f64::from(x) * f64::from(x))
                    .sum::<f64>()
                    .sqrt();
                if norm.is_finite() && norm >= crate::model::MIN_NORM {
                    v.iter_mut()
                        .for_each(|x| *x = (f64::from(*x) / norm) as f32);
                }
            }
            joined.extend(v);
        }
        embeddings.push(joined);
    }
    let names: Vec<&str> = chosen.iter().map(|t| t.name.as_str()).collect();
    let schemas: Vec<&str> = chosen.iter().map(|t| t.schema.as_str()).collect();
    let record = EpisodeRecord {
        episode_id,
        task,
        frame_index: Some(frames.iter().map(|&(f, _)| f).collect()),
        embeddings: Some(embeddings),
        num_frames: Some(primary.log_times.len() as u64),
        meta: Some(serde_json::json!({
            "mcap": {"topics": names, "schemas": schemas, "fps": opts.fps}
        })),
        ..EpisodeRecord::default()
    };
    validate(record.clone())?;
    Ok(record)
}

/// The ordinal of the message nearest in log time to `t` (the earlier on a tie), in `sorted`
/// `(log time, ordinal)` pairs.
fn nearest(sorted: &[(u64, usize)], t: u64) -> usize {
    let i = sorted.partition_point(|&(x, _)| x < t);
    match (i.checked_sub(1).map(|j| sorted[j]), sorted.get(i)) {
        (Some((before, a)), Some(&(after, b))) => {
            if t - before <= after - t {
                a
            } else {
                b
            }
        }
        (Some((_, a)), None) => a,
        (None, Some(&(_, b))) => b,
        (None, None) => 0,
    }
}

/// Where one decoded message goes: frame (position among the kept frames) and part (topic).
#[derive(Debug, Clone, Copy)]
struct Slot {
    frame: usize,
    part: usize,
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
    for message in Messages::new(buf) {
        let message = message?;
        let id = message.channel.id;
        let k = match by_channel.get(&id) {
            Some(&k) => k,
            None => {
                let channel = &message.channel;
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
        topics[k].log_times.push(message.log_time);
    }
    Ok(topics)
}

/// The messages of an in-memory MCAP file in file order, linked to their channels.
///
/// Why not `mcap::read::RawMessageStream`: in mcap 0.26 it reads the records inside chunks
/// with no bound on their length, so a chunk claiming a record of ~2^63 bytes makes it
/// allocate that much and the process aborts (found by cargo-fuzz; an abort is not a panic,
/// `catch_unwind` cannot stop it). The sans-io reader here takes a record length limit,
/// which applies inside chunks too: a record or decompressed chunk longer than
/// [`record_limit`] is a corrupt-file error.
struct Messages<'a> {
    buf: &'a [u8],
    reader: mcap::sans_io::MessageReader,
}

/// The longest record (or decompressed chunk) a file of `len` bytes may hold: four times the
/// file (compressed chunks expand), at least 1 MiB, at most 1 GiB.
fn record_limit(len: usize) -> usize {
    len.saturating_mul(4).clamp(1 << 20, 1 << 30)
}

impl<'a> Messages<'a> {
    fn new(buf: &'a [u8]) -> Self {
        let options = mcap::sans_io::LinearReaderOptions::default()
            .with_record_length_limit(record_limit(buf.len()));
        Messages {
            buf,
            reader: mcap::sans_io::MessageReader::new_with_options(options),
        }
    }
}

impl Iterator for Messages<'_> {
    type Item = Result<mcap::Message<'static>, mcap::McapError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            match self.reader.next_event()? {
                Ok(mcap::sans_io::MessageReadEvent::ReadRequest(need)) => {
                    let len = need.min(self.buf.len());
                    self.reader.insert(len).copy_from_slice(&self.buf[..len]);
                    self.reader.notify_read(len);
                    self.buf = &self.buf[len..];
                }
                Ok(mcap::sans_io::MessageReadEvent::Message(m)) => return Some(Ok(m)),
                Err(e) => return Some(Err(e)),
            }
        }
    }
}

/// Each message's (stream order) index among its topic's messages ranked by log time, stream
/// order breaking ties: its `frame_index`.
fn ranks(log_times: &[u64]) -> Vec<u64> {
    let mut order: Vec<usize> = (0..log_times.len()).collect();
    order.sort_by_key(|&i| (log_times[i], i));
    let mut rank = vec![0; log_times.len()];
    for (r, &i) in order.iter().enumerate() {
        rank[i] = r as u64;
    }
    rank
}

/// For each message (in stream order), its frame index if it is kept: the first of each
/// `1/fps` interval after the topic's first message, or every message when `fps` is 0.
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

/// Preprocessed images waiting for one encoder call, each with the slots it fills.
struct Batch<'e> {
    encoder: Option<&'e Encoder>,
    pixels: Vec<f32>,
    slots: Vec<Vec<Slot>>,
}

impl<'e> Batch<'e> {
    fn new(encoder: Option<&'e Encoder>) -> Self {
        Batch {
            encoder,
            pixels: Vec::new(),
            slots: Vec::new(),
        }
    }

    /// Adds an image; true when the batch is full.
    fn push(&mut self, slots: Vec<Slot>, img: &RgbImage) -> bool {
        let Some(enc) = self.encoder else {
            return false;
        };
        let per = enc.pixels_per_image();
        let start = self.pixels.len();
        self.pixels.resize(start + per, 0.0);
        enc.preprocess_into(img, &mut self.pixels[start..]);
        self.slots.push(slots);
        self.slots.len() >= enc.batch_size()
    }

    /// Embeds the waiting images into their slots; returns how many images it embedded.
    fn flush(&mut self, parts: &mut [Vec<Option<Vec<f32>>>]) -> Result<usize, IngestError> {
        let (Some(enc), false) = (self.encoder, self.slots.is_empty()) else {
            return Ok(0);
        };
        let n = self.slots.len();
        let flat = enc.embed_preprocessed(&self.pixels, n)?;
        let dim = flat.len() / n;
        for (slots, row) in self.slots.drain(..).zip(flat.chunks(dim)) {
            for s in slots {
                parts[s.frame][s.part] = Some(row.to_vec());
            }
        }
        self.pixels.clear();
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_message_prefers_the_earlier_on_a_tie() {
        let sorted = [(10, 3), (20, 0), (30, 1)];
        assert_eq!(nearest(&sorted, 0), 3);
        assert_eq!(nearest(&sorted, 15), 3);
        assert_eq!(nearest(&sorted, 16), 0);
        assert_eq!(nearest(&sorted, 99), 1);
    }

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
