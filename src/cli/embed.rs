//! `urvc embed`: one MCAP recording into one episode line.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use super::encoder::{bad_encoder, EncoderArgs};
use super::io::write_lines;
use super::BadInput;

/// Embed an MCAP recording into one episode (a JSON line): its camera frames through an
/// ONNX image encoder, or, when it carries them, its embeddings as they are.
#[derive(Args)]
pub struct EmbedArgs {
    #[command(flatten)]
    pub encoder: EncoderArgs,
    /// The MCAP recording (foxglove.CompressedImage JSON/protobuf, ROS 2 sensor_msgs images,
    /// or a topic of float vectors).
    #[arg(long, short)]
    pub input: PathBuf,
    /// Where to write the episode (JSON Lines, one line; `-` for stdout).
    #[arg(long, short)]
    pub output: PathBuf,
    /// The camera (or embedding) topic; default the first embedding topic, else the first
    /// image topic. Repeat for several cameras (their embeddings are concatenated).
    #[arg(long = "topic")]
    pub topics: Vec<String>,
    /// Frames kept per second of log time (0 keeps every frame).
    #[arg(long, default_value_t = urvc::ingest::McapOptions::default().fps)]
    pub fps: f64,
    /// Episode id; default the recording's `urvc.episode_id` metadata, else the file's stem.
    #[arg(long)]
    pub episode_id: Option<String>,
    /// Task; default the recording's `urvc.task` metadata, else "default".
    #[arg(long)]
    pub task: Option<String>,
}

pub fn run(a: EmbedArgs) -> Result<()> {
    let EmbedArgs {
        encoder,
        input,
        output,
        topics,
        fps,
        episode_id,
        task,
    } = a;
    use urvc::ingest::IngestError;
    let encoder = encoder.load(None)?;
    // A recording that names no episode is called after its file, as users expect.
    let stem = input
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .filter(|s| urvc::model::is_valid_id(s));
    let opts = urvc::ingest::McapOptions {
        topics,
        fps,
        episode_id,
        fallback_episode_id: stem,
        task,
    };
    let bar = ProgressBar::new(0).with_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} frames, eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message("embedding");
    let record = urvc::ingest::episode_from_mcap_with_progress(
        &input,
        &opts,
        encoder.as_ref(),
        &mut |done, total| {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
        },
    );
    bar.finish_and_clear();
    let record = record.map_err(|e| -> anyhow::Error {
        match e {
            IngestError::Encoder(e) => bad_encoder(e),
            other => BadInput(other.to_string()).into(),
        }
    })?;
    eprintln!(
        "urvc: episode {:?}: {} of {} frames from {}",
        record.episode_id,
        record.frame_index.as_ref().map_or(0, Vec::len),
        record.num_frames.unwrap_or(0),
        input.display()
    );
    write_lines(&output, |w| {
        serde_json::to_writer(&mut *w, &record)?;
        w.write_all(b"\n")?;
        Ok(())
    })
}
