//! The `urvc` command line, a file per command group: the only place that reads files,
//! prints, and picks exit codes. Bad input exits with status 2 and one line naming the
//! culprit; other failures exit 1.

pub mod audit;
pub mod correct;
pub mod embed;
mod encoder;
pub mod export;
pub mod import;
mod io;
mod plot;
pub mod serve;
pub mod synth;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "urvc",
    version,
    about = "Unsupervised Robotic Value Correction: corrects time-derived progress labels of robot demonstrations",
    long_about = "Unsupervised Robotic Value Correction.\n\nEach frame's corrected progress is the mean time label of its most similar frames in the other episodes of its task, within a band of normalized time and above a similarity threshold. Input is JSON Lines, one episode per line (see README). Use `-` for stdin/stdout."
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
    /// Correct a corpus and write per-episode labels as JSON Lines.
    Correct(correct::CorrectArgs),
    /// Print the stats of each task (JSON, one object per task per line).
    Stats(correct::StatsArgs),
    /// The scaling study: coverage and roughness over seeded random subsets of each size.
    Scaling(correct::ScalingArgs),
    /// Write a synthetic corpus with known progress (see `urvc::synth` for the model).
    Synth(synth::SynthArgs),
    /// Run the HTTP service: rigs POST episodes, training jobs GET corrected labels.
    Serve(serve::ServeArgs),
    /// Export the labels of a stored corpus at a corpus version, for training pipelines.
    Export(export::ExportArgs),
    /// How far the labels a stored corpus serves are from the exact engine's, on a sample of
    /// its episodes (each matched against all others). Stop the service first.
    Audit(audit::AuditArgs),
    /// Embed an MCAP recording into one episode (a JSON line): its camera frames through an
    /// ONNX image encoder, or, when it carries them, its embeddings as they are.
    Embed(embed::EmbedArgs),
    /// Import a dataset in another format: each of its episodes embedded and stored.
    Import {
        #[command(subcommand)]
        which: import::ImportCommand,
    },
}

/// An error in what the user gave: exit status 2.
#[derive(Debug)]
pub struct BadInput(pub String);

impl std::fmt::Display for BadInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for BadInput {}

/// Runs one command.
pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Correct(a) => correct::correct(a),
        Command::Stats(a) => correct::stats(a),
        Command::Scaling(a) => correct::scaling(a),
        Command::Synth(a) => synth::run(a),
        Command::Serve(a) => serve::run(a),
        Command::Export(a) => export::run(a),
        Command::Audit(a) => audit::run(a),
        Command::Embed(a) => embed::run(a),
        Command::Import {
            which: import::ImportCommand::Lerobot(a),
        } => import::run(a),
    }
}
