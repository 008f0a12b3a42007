//! `urvc synth`: a synthetic corpus with known progress.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use urvc::synth::{generate, SynthConfig};

use super::io::write_lines;
use super::BadInput;

#[derive(Args)]
pub struct SynthArgs {
    /// Where to write the corpus (`-` for stdout).
    #[arg(long, short)]
    output: PathBuf,
    /// Number of episodes.
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    /// Mean stored frames per episode at nominal speed.
    #[arg(long, default_value_t = 150)]
    frames: usize,
    /// Embedding dimension.
    #[arg(long, default_value_t = 768)]
    dim: usize,
    /// Seed; the same flags and seed give the same file.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Task name of every episode.
    #[arg(long, default_value = "default")]
    task: String,
    /// Speed varies in [1−j, 1+j]; 0 makes every episode the same length.
    #[arg(long, default_value_t = 0.3)]
    speed_jitter: f64,
    /// Expected slips (progress drops) per episode; 0 with --stall-rate 0 makes time a good proxy.
    #[arg(long, default_value_t = 0.8)]
    slip_rate: f64,
    /// Mean slip size in progress units.
    #[arg(long, default_value_t = 0.15)]
    slip_size: f64,
    /// Expected stalls (flat progress) per episode.
    #[arg(long, default_value_t = 0.8)]
    stall_rate: f64,
    /// Mean stall length as a share of the episode.
    #[arg(long, default_value_t = 0.08)]
    stall_len: f64,
    /// Weight of the progress-driven part of the embedding; 0 makes embeddings uninformative.
    #[arg(long, default_value_t = 1.0)]
    progress_weight: f64,
    /// Scale of the per-episode appearance offset.
    #[arg(long, default_value_t = 0.25)]
    appearance: f64,
    /// Scale of per-frame noise.
    #[arg(long, default_value_t = 0.15)]
    noise: f64,
    /// Weight of a component shared by every frame of the task (a common scene); large values
    /// make every pair of frames similar, as generic embeddings do when progress is small.
    #[arg(long, default_value_t = 0.0)]
    shared: f64,
    /// Keep every s-th recorded frame (frame_index/num_frames then describe the recording).
    #[arg(long, default_value_t = 1)]
    frame_step: usize,
    /// Leave out progress_true.
    #[arg(long)]
    no_truth: bool,
}

pub fn run(a: SynthArgs) -> Result<()> {
    let cfg = SynthConfig {
        episodes: a.episodes,
        frames: a.frames,
        dim: a.dim,
        seed: a.seed,
        task: a.task,
        speed_jitter: a.speed_jitter,
        slip_rate: a.slip_rate,
        slip_size: a.slip_size,
        stall_rate: a.stall_rate,
        stall_len: a.stall_len,
        progress_weight: a.progress_weight,
        appearance: a.appearance,
        noise: a.noise,
        shared: a.shared,
        frame_step: a.frame_step,
        with_truth: !a.no_truth,
    };
    if cfg.dim == 0 || cfg.frames == 0 {
        return Err(BadInput("--dim and --frames must be at least 1".into()).into());
    }
    let records = generate(&cfg);
    write_lines(&a.output, |w| {
        for r in &records {
            serde_json::to_writer(&mut *w, r)?;
            w.write_all(b"\n")?;
        }
        Ok(())
    })
}
