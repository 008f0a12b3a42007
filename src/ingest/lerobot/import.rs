//! LeRobot episodes to urvc episodes: which frames, from which cameras, embedded how.
//!
//! [`plan_episodes`] checks what applies to the whole dataset (the cameras, the options) and
//! names each episode; [`embed_episodes`] reads, decodes and embeds them one after the other,
//! on two threads: one reads an episode's rows, decodes its cameras' frames (FFmpeg, with
//! its own decoder threads) and preprocesses them; the caller's thread runs the encoder on
//! the batches as they come and hands each finished episode on. So decoding the next frames
//! overlaps the encoder's work on the last ones, and both cores stay busy.
//!
//! An episode that fails (a video shorter than the episode, an undecodable stream, rows that
//! disagree with the metadata) is reported with its reason and the others go on; nothing of
//! it is handed on, so nothing of it is stored.
//!
//! One file, though long: the decode thread and the encoder thread speak one protocol
//! (`Work`), written and read together.

use std::sync::mpsc;

use serde_json::{json, Value};

use super::meta::{Dataset, EpisodeMeta};
use super::table::{DataFiles, FrameTable};
use super::LerobotError;
use crate::ingest::video::each_frame_at;
use crate::ingest::Encoder;
use crate::model::{EpisodeRecord, MAX_ID_LEN};

/// LeRobot's own default `tolerance_s`: a video frame serves a timestamp only if it is
/// closer than this.
pub const DEFAULT_TOLERANCE_S: f64 = 1e-4;

/// Which frames of an episode are embedded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sampling {
    /// Every frame.
    All,
    /// The first frame of each `1 / fps` interval of the episode's timestamps.
    Fps(f64),
    /// Every `n`-th frame, from frame 0.
    Stride(usize),
}

impl Sampling {
    /// How the meta records it.
    fn describe(self) -> String {
        match self {
            Sampling::All => "all".into(),
            Sampling::Fps(f) => format!("fps {f}"),
            Sampling::Stride(n) => format!("stride {n}"),
        }
    }

    /// The positions kept among frames at `timestamps` (seconds, increasing).
    pub fn keep(self, timestamps: &[f64]) -> Vec<usize> {
        match self {
            Sampling::All => (0..timestamps.len()).collect(),
            Sampling::Stride(n) => (0..timestamps.len()).step_by(n.max(1)).collect(),
            Sampling::Fps(fps) => {
                let Some(&t0) = timestamps.first() else {
                    return Vec::new();
                };
                let mut out = Vec::new();
                let mut last: Option<i64> = None;
                for (k, &t) in timestamps.iter().enumerate() {
                    // LeRobot's timestamps are f32 multiples of 1/fps: k/30 may land a hair
                    // below its interval's start, hence the slack.
                    let bucket = ((t - t0) * fps + 1e-6).floor() as i64;
                    if last.is_none_or(|b| bucket > b) {
                        out.push(k);
                        last = Some(bucket);
                    }
                }
                out
            }
        }
    }
}

/// How a dataset is imported.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// Video feature keys whose frames are embedded (concatenated as per-camera unit vectors,
    /// as the MCAP path does); empty: every video feature but depth maps (an image encoder
    /// is trained on colour pictures).
    pub cameras: Vec<String>,
    pub sampling: Sampling,
    /// A data-file column of precomputed embeddings, used instead of the videos.
    pub embedding_column: Option<String>,
    /// A video frame serves a timestamp only if it is less than this far from it (LeRobot's
    /// `tolerance_s`).
    pub tolerance_s: f64,
    /// Every episode's urvc task; default the episode's own (first) task string.
    pub task: Option<String>,
    /// urvc episode ids are this followed by the six-digit `episode_index`.
    pub id_prefix: String,
    /// Only these episode indices (default all).
    pub episodes: Option<Vec<u64>>,
    /// FFmpeg decoder threads (0: FFmpeg's choice).
    pub decode_threads: usize,
    /// The encoder's name as recorded with each episode (its model file's name).
    pub encoder_name: Option<String>,
}

impl ImportOptions {
    /// Defaults for `dataset`: every camera, 5 frames per second, ids `<dir name>-ep`.
    pub fn new(dataset: &Dataset) -> Self {
        ImportOptions {
            cameras: Vec::new(),
            sampling: Sampling::Fps(crate::ingest::DEFAULT_FPS),
            embedding_column: None,
            tolerance_s: DEFAULT_TOLERANCE_S,
            task: None,
            id_prefix: default_id_prefix(dataset),
            episodes: None,
            decode_threads: 0,
            encoder_name: None,
        }
    }
}

/// The dataset directory's own name (what the import records, and the ids start with).
fn dataset_name(dataset: &Dataset) -> String {
    dataset
        .root
        .canonicalize()
        .unwrap_or_else(|_| dataset.root.clone())
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// `<dataset directory name>-ep`, with the characters an episode id may not hold replaced.
pub fn default_id_prefix(dataset: &Dataset) -> String {
    let clean: String = dataset_name(dataset)
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "._:-".contains(c) {
                c
            } else {
                '_'
            }
        })
        .take(MAX_ID_LEN - 12)
        .collect();
    let clean = clean.trim_matches('.');
    if clean.is_empty() {
        "lerobot-ep".into()
    } else {
        format!("{clean}-ep")
    }
}

/// One episode to import: its urvc id and task, and the meta stored with it.
#[derive(Debug, Clone)]
pub struct EpisodePlan {
    pub episode: EpisodeMeta,
    pub id: String,
    pub task: String,
    /// `meta.lerobot` of the stored episode: what it was imported from and how. An episode
    /// already stored under `id` with the same value is the same import.
    pub source: Value,
}

/// Checks the options against the dataset and plans every episode: an unknown camera or
/// embedding column, or an episode filter naming an episode that is not there, is an error
/// before anything is read.
pub fn plan_episodes(
    dataset: &Dataset,
    opts: &ImportOptions,
) -> Result<(Vec<String>, Vec<EpisodePlan>), LerobotError> {
    if !(opts.tolerance_s.is_finite() && opts.tolerance_s > 0.0) {
        return Err(LerobotError::BadOption(format!(
            "--tolerance-s must be a number > 0, got {}",
            opts.tolerance_s
        )));
    }
    match opts.sampling {
        Sampling::Fps(f) if !(f.is_finite() && f > 0.0) => {
            return Err(LerobotError::BadOption(format!(
                "--fps must be a number > 0, got {f}"
            )))
        }
        Sampling::Stride(0) => {
            return Err(LerobotError::BadOption(
                "--stride must be at least 1".into(),
            ))
        }
        _ => {}
    }
    let cameras: Vec<String> = if opts.embedding_column.is_some() {
        Vec::new()
    } else if opts.cameras.is_empty() {
        let colour: Vec<String> = dataset
            .video_keys
            .iter()
            .filter(|k| !dataset.depth_keys.contains(k))
            .cloned()
            .collect();
        if colour.is_empty() {
            return Err(LerobotError::NoCamera {
                features: dataset.feature_keys.clone(),
            });
        }
        colour
    } else {
        for c in &opts.cameras {
            if !dataset.video_keys.contains(c) {
                return Err(LerobotError::UnknownCamera {
                    camera: c.clone(),
                    known: dataset.video_keys.clone(),
                });
            }
        }
        opts.cameras.clone()
    };
    if let Some(col) = &opts.embedding_column {
        if let Some(first) = dataset.episodes.first() {
            let path = dataset.root.join(&first.data_file);
            let names = super::table::column_names(&path)?;
            if !names.iter().any(|n| n == col) {
                return Err(LerobotError::UnknownColumn {
                    column: col.clone(),
                    known: names,
                });
            }
        }
    }
    let selected: Vec<&EpisodeMeta> = match &opts.episodes {
        None => dataset.episodes.iter().collect(),
        Some(list) => {
            let mut out = Vec::with_capacity(list.len());
            for &i in list {
                out.push(dataset.episode(i).ok_or_else(|| {
                    LerobotError::BadOption(format!(
                        "--episodes: the dataset has no episode {i} (its episodes run {}..={})",
                        dataset.episodes.first().map_or(0, |e| e.episode_index),
                        dataset.episodes.last().map_or(0, |e| e.episode_index)
                    ))
                })?);
            }
            out
        }
    };
    let dataset_name = dataset_name(dataset);
    let mut plans = Vec::with_capacity(selected.len());
    for ep in selected {
        let id = format!("{}{:06}", opts.id_prefix, ep.episode_index);
        if !crate::model::is_valid_id(&id) {
            return Err(LerobotError::BadOption(format!(
                "--id-prefix {:?} gives the episode id {id:?}, which is not 1–{MAX_ID_LEN} of [A-Za-z0-9._:-]",
                opts.id_prefix
            )));
        }
        let task = match (&opts.task, ep.tasks.first()) {
            (Some(t), _) => t.clone(),
            (None, Some(t)) => t.clone(),
            (None, None) => crate::model::DEFAULT_TASK.to_string(),
        };
        let mut source = json!({
            "dataset": dataset_name,
            "codebase_version": dataset.codebase_version,
            "fps": dataset.fps,
            "length": ep.length,
            "tasks": ep.tasks,
            "sampling": opts.sampling.describe(),
        });
        if let Some(col) = &opts.embedding_column {
            source["embedding_column"] = json!(col);
        } else {
            source["cameras"] = json!(cameras);
            source["encoder"] = json!(opts.encoder_name);
        }
        plans.push(EpisodePlan {
            episode: ep.clone(),
            id,
            task,
            source,
        });
    }
    Ok((cameras, plans))
}

/// What the import has done so far.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ImportProgress {
    /// Episodes finished (handed on or failed).
    pub episodes: usize,
    /// Frames embedded (one per camera per kept frame), for frames/s.
    pub frames: usize,
    /// Seconds spent in the encoder.
    pub encode_secs: f64,
}

/// What the decode thread sends the encoder thread.
enum Work {
    /// An episode's rows were read and its frames chosen.
    Start {
        pos: usize,
        table: FrameTable,
        kept: Vec<usize>,
    },
    /// Preprocessed images of one camera, frames `first..first + n`, for the encoder.
    Pixels {
        pos: usize,
        camera: usize,
        first: usize,
        n: usize,
        pixels: Vec<f32>,
    },
    /// Every frame of the episode was sent.
    Done {
        pos: usize,
    },
    Failed {
        pos: usize,
        error: LerobotError,
    },
}

/// Reads, decodes and embeds `plans` in order (see the module doc), calling `done` with
/// each episode's record, or its error, as it finishes, and `progress` after each batch.
/// With `embedding_column` set in `opts` no encoder is needed and none is used.
pub fn embed_episodes(
    dataset: &Dataset,
    cameras: &[String],
    plans: &[EpisodePlan],
    opts: &ImportOptions,
    encoder: Option<&Encoder>,
    done: &mut dyn FnMut(&EpisodePlan, Result<EpisodeRecord, LerobotError>),
    progress: &mut dyn FnMut(ImportProgress),
) -> Result<(), LerobotError> {
    if opts.embedding_column.is_none() && encoder.is_none() {
        return Err(LerobotError::BadOption(
            "embedding the cameras needs an image encoder (--model), or pass --embedding-column"
                .into(),
        ));
    }
    let batch = encoder.map_or(64, Encoder::batch_size).max(1);
    // A few batches in flight: enough to keep the encoder fed while the decoder works on
    // the next frames, bounded so that memory holds at most these.
    let (tx, rx) = mpsc::sync_channel::<Work>(4);
    let mut stats = ImportProgress::default();
    std::thread::scope(|scope| -> Result<(), LerobotError> {
        let producer =
            scope.spawn(move || decode_all(dataset, cameras, plans, opts, encoder, batch, tx));
        let mut current: Option<Assembly> = None;
        for work in rx {
            match work {
                Work::Start { pos, table, kept } => {
                    current = Some(Assembly::new(pos, table, kept, cameras.len()));
                }
                Work::Pixels {
                    pos,
                    camera,
                    first,
                    n,
                    pixels,
                } => {
                    let Some(a) = current.as_mut().filter(|a| a.pos == pos) else {
                        continue;
                    };
                    if a.failed.is_some() {
                        continue;
                    }
                    let Some(enc) = encoder else { continue };
                    let t = std::time::Instant::now();
                    match enc.embed_preprocessed(&pixels, n) {
                        Ok(rows) => {
                            let dim = rows.len() / n.max(1);
                            for (j, row) in rows.chunks(dim).enumerate() {
                                a.parts[first + j][camera] = row.to_vec();
                            }
                            stats.frames += n;
                        }
                        Err(source) => {
                            a.failed = Some(LerobotError::Encoder {
                                episode: plans[pos].episode.episode_index,
                                source,
                            })
                        }
                    }
                    stats.encode_secs += t.elapsed().as_secs_f64();
                    progress(stats);
                }
                Work::Done { pos } => {
                    if let Some(a) = current.take().filter(|a| a.pos == pos) {
                        let plan = &plans[pos];
                        let result = match a.failed {
                            Some(e) => Err(e),
                            None => Ok(a.record(plan)),
                        };
                        if let Ok(r) = &result {
                            if opts.embedding_column.is_some() {
                                stats.frames += r.frame_index.as_ref().map_or(0, Vec::len);
                            }
                        }
                        done(plan, result);
                    }
                    stats.episodes += 1;
                    progress(stats);
                }
                Work::Failed { pos, error } => {
                    if current.as_ref().is_some_and(|a| a.pos == pos) {
                        current = None;
                    }
                    done(&plans[pos], Err(error));
                    stats.episodes += 1;
                    progress(stats);
                }
            }
        }
        producer
            .join()
            .unwrap_or_else(|_| Err(LerobotError::BadOption("the decode thread panicked".into())))
    })
}

/// An episode's embeddings as they arrive, per kept frame per camera.
struct Assembly {
    pos: usize,
    table: FrameTable,
    kept: Vec<usize>,
    parts: Vec<Vec<Vec<f32>>>,
    failed: Option<LerobotError>,
}

impl Assembly {
    fn new(pos: usize, table: FrameTable, kept: Vec<usize>, cameras: usize) -> Self {
        let parts = vec![vec![Vec::new(); cameras]; kept.len()];
        Assembly {
            pos,
            table,
            kept,
            parts,
            failed: None,
        }
    }

    fn record(self, plan: &EpisodePlan) -> EpisodeRecord {
        let embeddings: Vec<Vec<f32>> = match &self.table.embedding {
            Some(all) => self.kept.iter().map(|&k| all[k].clone()).collect(),
            None => self.parts.into_iter().map(|cams| cams.concat()).collect(),
        };
        let from = self.table.index.first().copied().unwrap_or_default();
        let mut meta = json!({
            "episode_index": plan.episode.episode_index,
            "dataset_from_index": from,
            "lerobot": plan.source,
        });
        if let Some(t) = plan.episode.tasks.first() {
            if Some(t) != Some(&plan.task) {
                meta["lerobot_task"] = json!(t);
            }
        }
        EpisodeRecord {
            episode_id: plan.id.clone(),
            task: Some(plan.task.clone()),
            embeddings: Some(embeddings),
            frame_index: Some(
                self.kept
                    .iter()
                    .map(|&k| self.table.frame_index[k])
                    .collect(),
            ),
            num_frames: Some(plan.episode.length),
            meta: Some(meta),
            ..EpisodeRecord::default()
        }
    }
}

/// The decode thread: every planned episode's rows, frames and preprocessed pixels, in order.
fn decode_all(
    dataset: &Dataset,
    cameras: &[String],
    plans: &[EpisodePlan],
    opts: &ImportOptions,
    encoder: Option<&Encoder>,
    batch: usize,
    tx: mpsc::SyncSender<Work>,
) -> Result<(), LerobotError> {
    let mut files = DataFiles::default();
    for (pos, plan) in plans.iter().enumerate() {
        let ep = &plan.episode;
        let table = match files.episode(dataset, ep, opts.embedding_column.as_deref()) {
            Ok(t) => t,
            Err(error) if error.episode().is_some() => {
                if tx.send(Work::Failed { pos, error }).is_err() {
                    return Ok(());
                }
                continue;
            }
            Err(e) => return Err(e),
        };
        let kept = opts.sampling.keep(&table.timestamp);
        let wanted_ts: Vec<f64> = kept.iter().map(|&k| table.timestamp[k]).collect();
        if let Some(embedding) = &table.embedding {
            if let Some(k) = kept.iter().find(|&&k| embedding[k].is_empty()) {
                let error = LerobotError::Episode {
                    episode: ep.episode_index,
                    reason: format!("frame {k} has an empty embedding"),
                };
                if tx.send(Work::Failed { pos, error }).is_err() {
                    return Ok(());
                }
                continue;
            }
        }
        if tx.send(Work::Start { pos, table, kept }).is_err() {
            return Ok(());
        }
        if let Some(enc) = encoder.filter(|_| opts.embedding_column.is_none()) {
            let per = enc.pixels_per_image();
            let mut failed = None;
            'cameras: for (c, key) in cameras.iter().enumerate() {
                let Some(span) = ep.videos.get(key) else {
                    failed = Some(LerobotError::Episode {
                        episode: ep.episode_index,
                        reason: format!("the metadata gives no video file for camera {key:?}"),
                    });
                    break;
                };
                let path = dataset.root.join(&span.path);
                let absolute: Vec<f64> =
                    wanted_ts.iter().map(|t| span.from_timestamp + t).collect();
                // Frames go to the encoder a batch at a time as they are decoded, so a long
                // episode is never held whole.
                let mut pixels: Vec<f32> = Vec::with_capacity(per * batch);
                let mut first = 0usize;
                let mut closed = false;
                let flush = |pixels: &mut Vec<f32>, first: &mut usize| -> bool {
                    let n = pixels.len() / per;
                    if n == 0 {
                        return true;
                    }
                    let work = Work::Pixels {
                        pos,
                        camera: c,
                        first: *first,
                        n,
                        pixels: std::mem::replace(pixels, Vec::with_capacity(per * batch)),
                    };
                    *first += n;
                    tx.send(work).is_ok()
                };
                let decoded = each_frame_at(
                    &path,
                    &absolute,
                    opts.tolerance_s,
                    opts.decode_threads,
                    &mut |img| {
                        let start = pixels.len();
                        pixels.resize(start + per, 0.0);
                        enc.preprocess_into(&img, &mut pixels[start..]);
                        if pixels.len() / per >= batch && !flush(&mut pixels, &mut first) {
                            closed = true;
                            return false;
                        }
                        true
                    },
                );
                if closed {
                    return Ok(());
                }
                if let Err(e) = decoded {
                    failed = Some(LerobotError::Video {
                        episode: ep.episode_index,
                        path,
                        reason: video_reason(&e),
                    });
                    break 'cameras;
                }
                if !flush(&mut pixels, &mut first) {
                    return Ok(());
                }
            }
            if let Some(error) = failed {
                if tx.send(Work::Failed { pos, error }).is_err() {
                    return Ok(());
                }
                continue;
            }
        }
        if tx.send(Work::Done { pos }).is_err() {
            return Ok(());
        }
    }
    Ok(())
}

/// A video error's words without the path (the episode error names the file already).
fn video_reason(e: &crate::ingest::video::VideoError) -> String {
    let full = e.to_string();
    let prefix = format!("{}: ", e.path().display());
    full.strip_prefix(&prefix)
        .map_or(full.clone(), str::to_string)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampling_by_fps_keeps_the_first_frame_of_each_interval() {
        // 30 fps timestamps as LeRobot stores them (f32), kept at 5 fps: every 6th frame.
        let ts: Vec<f64> = (0..31).map(|k| f64::from(k as f32 / 30.0)).collect();
        assert_eq!(Sampling::Fps(5.0).keep(&ts), vec![0, 6, 12, 18, 24, 30]);
        // At or above the dataset's rate every frame is kept.
        assert_eq!(Sampling::Fps(30.0).keep(&ts).len(), 31);
        assert_eq!(Sampling::Fps(100.0).keep(&ts).len(), 31);
        assert_eq!(Sampling::Stride(10).keep(&ts), vec![0, 10, 20, 30]);
        assert_eq!(Sampling::All.keep(&ts).len(), 31);
        assert!(Sampling::Fps(5.0).keep(&[]).is_empty());
    }
}
