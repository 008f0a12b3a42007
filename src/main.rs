//! The `urvc` command line: the only place that reads files, prints, and picks exit codes.
//! Bad input exits with status 2 and one line naming the culprit; other failures exit 1.

use std::fs::File;
use std::io::{self, BufRead, BufReader, BufWriter, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};

use urvc::correct::scaling::scaling_study;
use urvc::correct::{correct_corpus, CorrectError, RunOptions};
use urvc::model::{read_jsonl, Episode, Params, ReadError};
use urvc::synth::{generate, SynthConfig};

mod cli;

// mimalloc (see `urvc::alloc`); the `system-alloc` feature builds with the system's.
#[cfg(not(feature = "system-alloc"))]
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "urvc",
    version,
    about = "Unsupervised Robotic Value Correction: corrects time-derived progress labels of robot demonstrations",
    long_about = "Unsupervised Robotic Value Correction.\n\nEach frame's corrected progress is the mean time label of its most similar frames in the other episodes of its task, within a band of normalized time and above a similarity threshold. Input is JSON Lines, one episode per line (see README). Use `-` for stdin/stdout."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Correct a corpus and write per-episode labels as JSON Lines.
    Correct {
        #[command(flatten)]
        io: InputArg,
        /// Where to write the labels (JSON Lines, one episode per line; `-` for stdout).
        #[arg(long, short)]
        output: PathBuf,
        #[command(flatten)]
        engine: EngineArgs,
    },
    /// Print the stats of each task (JSON, one object per task per line).
    Stats {
        #[command(flatten)]
        io: InputArg,
        #[command(flatten)]
        engine: EngineArgs,
        /// Only this task.
        #[arg(long)]
        task: Option<String>,
        /// Indent the JSON.
        #[arg(long)]
        pretty: bool,
    },
    /// The scaling study: coverage and roughness over seeded random subsets of each size.
    Scaling {
        #[command(flatten)]
        io: InputArg,
        /// Subset sizes (episodes), comma-separated; sizes above a task's count are skipped.
        #[arg(long, value_delimiter = ',', default_value = "25,50,100")]
        sizes: Vec<usize>,
        /// Random subsets per size.
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        /// Seed of the subset draws.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// What to print: a table, the JSON rows, or the table followed by one JSON line.
        #[arg(long, value_enum, default_value_t = Format::Both)]
        format: Format,
        #[command(flatten)]
        engine: EngineArgs,
    },
    /// Write a synthetic corpus with known progress (see `urvc::synth` for the model).
    Synth(SynthArgs),
    /// Run the HTTP service: rigs POST episodes, training jobs GET corrected labels.
    Serve(ServeArgs),
    /// Export the labels of a stored corpus at a corpus version, for training pipelines.
    Export(ExportArgs),
    /// How far the labels a stored corpus serves are from the exact engine's, on a sample of
    /// its episodes (each matched against all others). Stop the service first.
    Audit(AuditArgs),
    /// Embed an MCAP recording into one episode (a JSON line): its camera frames through an
    /// ONNX image encoder, or, when it carries them, its embeddings as they are.
    Embed {
        /// The MCAP recording (foxglove.CompressedImage JSON/protobuf, ROS 2 sensor_msgs images,
        /// or a topic of float vectors).
        #[arg(long, short)]
        input: PathBuf,
        /// Where to write the episode (JSON Lines, one line; `-` for stdout).
        #[arg(long, short)]
        output: PathBuf,
        /// The ONNX image encoder (a SigLIP-2 vision tower; see README). Not needed when the
        /// recording carries embeddings.
        #[arg(long)]
        model: Option<PathBuf>,
        /// Encoder settings as TOML (the README's encoder config keys); flags override it.
        #[arg(long)]
        encoder_config: Option<PathBuf>,
        /// The camera (or embedding) topic; default the first embedding topic, else the first
        /// image topic. Repeat for several cameras (their embeddings are concatenated).
        #[arg(long = "topic")]
        topics: Vec<String>,
        /// Frames kept per second of log time (0 keeps every frame).
        #[arg(long, default_value_t = 5.0)]
        fps: f64,
        /// Episode id; default the recording's `urvc.episode_id` metadata.
        #[arg(long)]
        episode_id: Option<String>,
        /// Task; default the recording's `urvc.task` metadata, else "default".
        #[arg(long)]
        task: Option<String>,
        /// The ONNX Runtime shared library (libonnxruntime.so.1.32.0).
        #[arg(long, env = "ORT_DYLIB_PATH")]
        ort_lib: Option<PathBuf>,
        /// Images per encoder call.
        #[arg(long)]
        batch_size: Option<usize>,
        /// ONNX Runtime intra-op threads (0: one per core).
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Import a dataset in another format: each of its episodes embedded and stored.
    Import {
        #[command(subcommand)]
        which: ImportCommand,
    },
}

#[derive(Subcommand)]
enum ImportCommand {
    /// A LeRobot dataset (v3.0 or v2.1): each episode's camera frames decoded at its
    /// timestamps, subsampled, embedded by the ONNX encoder, and stored as one urvc episode
    /// (meta.episode_index and meta.dataset_from_index kept), into a data directory or a
    /// running service. Run again after an interruption: stored episodes are skipped.
    Lerobot(cli::import::ImportLerobotArgs),
}

/// `urvc serve`: flags override the config file, which overrides the defaults (an unset
/// flag leaves the file's or the environment's value).
#[derive(Args)]
struct ServeArgs {
    /// Configuration file (TOML; see config/urvc.toml) [default: built-in defaults].
    #[arg(long, env = "URVC_CONFIG")]
    config: Option<PathBuf>,
    /// Address to listen on [default: 127.0.0.1:7878].
    #[arg(long)]
    listen: Option<String>,
    /// Directory of the database and vector segments [default: ./urvc-data].
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// Matching engine.
    #[arg(long, value_enum)]
    engine: Option<Engine>,
    /// Band τ [default: 0.3].
    #[arg(long)]
    tau: Option<f64>,
    /// Threshold ρ [default: 0.90].
    #[arg(long)]
    rho: Option<f64>,
    /// Cap m [default: uncapped].
    #[arg(long)]
    top_m: Option<usize>,
    /// Horizon fraction h [default: 0.05].
    #[arg(long)]
    horizon: Option<f64>,
    /// Positive share q [default: 0.2].
    #[arg(long)]
    positive_frac: Option<f64>,
    /// Worker threads of the similarity products [default: the machine's cores].
    #[arg(long)]
    threads: Option<usize>,
    /// Seed a small synthetic corpus through the HTTP ingest path and print where to look.
    #[arg(long)]
    demo: bool,
}

fn engine_name(e: Engine) -> &'static str {
    match e {
        Engine::Exact => "exact",
        Engine::Hnsw => "hnsw",
        Engine::Auto => "auto",
    }
}

#[derive(Args)]
struct AuditArgs {
    /// Configuration file, the service's (TOML; see config/urvc.toml) [default: built-in
    /// defaults].
    #[arg(long, env = "URVC_CONFIG")]
    config: Option<PathBuf>,
    /// Directory of the database and vector segments [default: ./urvc-data].
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// Matching engine (as the service's `engine.kind`).
    #[arg(long, value_enum)]
    engine: Option<Engine>,
    /// Episodes per task whose exact labels are computed, evenly spaced in ingest order
    /// (each costs one episode pair per stored episode).
    #[arg(long, default_value_t = 16)]
    episodes: usize,
    /// Only this task.
    #[arg(long)]
    task: Option<String>,
    /// Worker threads [default: the machine's cores].
    #[arg(long)]
    threads: Option<usize>,
}

#[derive(Clone, Copy, ValueEnum)]
enum Format {
    Table,
    Json,
    Both,
}

#[derive(Args)]
struct InputArg {
    /// Episodes as JSON Lines (`-` for stdin).
    #[arg(long, short)]
    input: PathBuf,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Engine {
    /// Every in-band pair by blocked matrix products: the reference.
    Exact,
    /// Band-partitioned HNSW graphs nominate the episode pairs to match (needs a cap m;
    /// default 24): for corpora of thousands of episodes.
    Hnsw,
    /// The service only: exact until the corpus reaches `engine.auto_switch_frames`, then hnsw.
    Auto,
}

#[derive(Args)]
struct EngineArgs {
    /// Band τ: candidates lie within this distance in normalized time.
    #[arg(long, default_value_t = 0.3)]
    tau: f64,
    /// Threshold ρ: a representative counts only if its cosine similarity is at least this.
    #[arg(long, default_value_t = 0.90)]
    rho: f64,
    /// Cap m: use at most the m most similar matches per frame [default: uncapped; 24 with
    /// --engine hnsw].
    #[arg(long)]
    top_m: Option<usize>,
    /// Horizon fraction h: the advantage looks max(1, round(h·n)) frames ahead.
    #[arg(long, default_value_t = 0.05)]
    horizon: f64,
    /// Share q of a task's frames labelled `advantage: positive`.
    #[arg(long, default_value_t = 0.2)]
    positive_frac: f64,
    /// Matching engine.
    #[arg(long, value_enum, default_value_t = Engine::Exact)]
    engine: Engine,
    /// Worker threads for the similarity products [default: the machine's cores].
    #[arg(long)]
    threads: Option<usize>,
    /// How the embeddings are held: f32 as given, or rounded to f16 (half the memory; as
    /// `engine.vectors` of `urvc serve`, whose labels this then reproduces).
    #[arg(long, default_value = "f32")]
    vectors: urvc::vectors::Precision,
    /// hnsw: frames sampled to fit the graphs' projection; a task is matched exactly until it
    /// holds this many frames (as `urvc serve` with `engine.kind = "hnsw"`).
    #[arg(long, default_value_t = urvc::index::IndexParams::default().fit_frames, help_heading = "hnsw engine")]
    index_fit_frames: usize,
    /// hnsw: candidate episodes each query frame nominates (at least m).
    #[arg(long, default_value_t = urvc::index::IndexParams::default().episodes_per_query, help_heading = "hnsw engine")]
    index_episodes_per_query: usize,
    /// hnsw: normalised time around the nominating query frames a nominated episode is
    /// matched on (1 = all frames; as `engine.index.match_radius`).
    #[arg(long, default_value_t = urvc::index::IndexParams::default().match_radius, help_heading = "hnsw engine")]
    index_match_radius: f64,
    /// Beyond the paper: ρ becomes this quantile of the task's per-(frame, episode) best
    /// in-band similarities [default: off, ρ as given].
    #[arg(long, help_heading = "Options beyond the paper (off by default)")]
    rho_quantile: Option<f64>,
    /// Beyond the paper: keep only episodes whose match is within δ of the frame's best match.
    #[arg(long, help_heading = "Options beyond the paper (off by default)")]
    delta: Option<f64>,
    /// Beyond the paper: similarity-weighted mean, weights exp((s − s_max)/T) [default: plain mean].
    #[arg(long, help_heading = "Options beyond the paper (off by default)")]
    temperature: Option<f64>,
    /// Beyond the paper: subtract the task's mean embedding before similarity.
    #[arg(long, help_heading = "Options beyond the paper (off by default)")]
    center: bool,
    /// Beyond the paper: whiten the task's embeddings (centre, unit variance per principal axis).
    #[arg(long, help_heading = "Options beyond the paper (off by default)")]
    whiten: bool,
}

impl EngineArgs {
    fn params(&self) -> Result<Params> {
        let p = Params {
            tau: self.tau,
            rho: self.rho,
            top_m: self.top_m,
            horizon: self.horizon,
            positive_frac: self.positive_frac,
            refine: urvc::model::Refine {
                rho_quantile: self.rho_quantile,
                delta: self.delta,
                temperature: self.temperature,
                center: self.center,
                whiten: self.whiten,
            },
        };
        let mut p = p;
        match self.engine {
            Engine::Exact => {}
            Engine::Hnsw => {
                p.top_m = Some(p.top_m.unwrap_or(urvc::correct::DEFAULT_HNSW_TOP_M));
            }
            Engine::Auto => {
                return Err(BadInput(
                    "--engine auto is for `urvc serve` (it switches as the corpus grows); use exact or hnsw here".into(),
                )
                .into())
            }
        }
        p.validate().map_err(BadInput)?;
        Ok(p)
    }

    fn engine(&self) -> urvc::correct::Engine {
        match self.engine {
            Engine::Hnsw => {
                let index = urvc::index::IndexParams {
                    fit_frames: self.index_fit_frames,
                    episodes_per_query: self.index_episodes_per_query,
                    match_radius: self.index_match_radius,
                    ..urvc::index::IndexParams::default()
                };
                urvc::correct::Engine::Hnsw {
                    index,
                    switch_frames: index.fit_frames,
                }
            }
            Engine::Exact | Engine::Auto => urvc::correct::Engine::Exact,
        }
    }

    fn threads(&self) -> usize {
        self.threads.unwrap_or_else(|| {
            std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
        })
    }
}

#[derive(Args)]
struct SynthArgs {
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

/// An error in what the user gave: exit status 2.
#[derive(Debug)]
struct BadInput(String);

impl std::fmt::Display for BadInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for BadInput {}

fn main() -> ExitCode {
    #[cfg(not(feature = "system-alloc"))]
    urvc::alloc::set_defaults();
    // Colours only on a terminal: a log redirected to a file (systemd, docker, a rig's
    // supervisor) stays plain text that grep finds `key=value` in.
    tracing_subscriber::fmt()
        .with_writer(io::stderr)
        .with_ansi(io::IsTerminal::is_terminal(&io::stderr()))
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
                tracing_subscriber::EnvFilter::new("info,ort=warn,hnsw_rs=warn")
            }),
        )
        .init();
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let bad = e.downcast_ref::<BadInput>().is_some();
            eprintln!("urvc: error: {e:#}");
            ExitCode::from(if bad { 2 } else { 1 })
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Correct { io, output, engine } => {
            let params = engine.params()?;
            let episodes = load(&io.input, engine.vectors)?;
            let res = correct(&episodes, &params, false, engine.threads(), engine.engine())?;
            write_lines(&output, |w| {
                for l in res.labels_in_input_order(&episodes) {
                    serde_json::to_writer(&mut *w, l)?;
                    w.write_all(b"\n")?;
                }
                Ok(())
            })
        }
        Command::Stats {
            io,
            engine,
            task,
            pretty,
        } => {
            let params = engine.params()?;
            let mut episodes = load(&io.input, engine.vectors)?;
            if let Some(t) = &task {
                episodes.retain(|e| &e.task == t);
                if episodes.is_empty() {
                    return Err(BadInput(format!("no episode of task {t:?} in the input")).into());
                }
            }
            let res = correct(&episodes, &params, true, engine.threads(), engine.engine())?;
            for t in &res.tasks {
                if let Some(d) = &t.stats.diagnostics {
                    eprintln!(
                        "task {:?}: informative: {} — {}",
                        t.task, d.informative, d.reason
                    );
                    for w in &d.warnings {
                        eprintln!("task {:?}: warning: {w}", t.task);
                    }
                }
            }
            write_lines(Path::new("-"), |w| {
                for t in &res.tasks {
                    if pretty {
                        serde_json::to_writer_pretty(&mut *w, &t.stats)?;
                    } else {
                        serde_json::to_writer(&mut *w, &t.stats)?;
                    }
                    w.write_all(b"\n")?;
                }
                Ok(())
            })
        }
        Command::Scaling {
            io,
            sizes,
            repeats,
            seed,
            format,
            engine,
        } => {
            let params = engine.params()?;
            let episodes = load(&io.input, engine.vectors)?;
            let mut tasks: Vec<&str> = Vec::new();
            for e in &episodes {
                if !tasks.contains(&e.task.as_str()) {
                    tasks.push(&e.task);
                }
            }
            let mut rows = Vec::new();
            for t in tasks {
                let eps: Vec<&Episode> = episodes.iter().filter(|e| e.task == t).collect();
                rows.extend(scaling_study(
                    t,
                    &eps,
                    &sizes,
                    repeats,
                    seed,
                    &params,
                    engine.threads(),
                ));
            }
            if rows.is_empty() {
                return Err(BadInput(format!(
                    "no --sizes value fits: the input has {} episodes",
                    episodes.len()
                ))
                .into());
            }
            write_lines(Path::new("-"), |w| {
                if matches!(format, Format::Table | Format::Both) {
                    writeln!(
                        w,
                        "{:<16} {:>6} {:>7} {:>22} {:>22} {:>22}",
                        "task",
                        "size",
                        "repeats",
                        format!("coverage_band@{}", rows[0].coverage_at),
                        format!("coverage_any@{}", rows[0].coverage_at),
                        "roughness"
                    )?;
                    for r in &rows {
                        writeln!(
                            w,
                            "{:<16} {:>6} {:>7} {:>13.4} ± {:<6.4} {:>13.4} ± {:<6.4} {:>13.5} ± {:<6.5}",
                            r.task,
                            r.size,
                            r.repeats,
                            r.coverage_band_mean,
                            r.coverage_band_std,
                            r.coverage_any_mean,
                            r.coverage_any_std,
                            r.roughness_mean,
                            r.roughness_std
                        )?;
                    }
                }
                if matches!(format, Format::Json | Format::Both) {
                    serde_json::to_writer(&mut *w, &rows)?;
                    w.write_all(b"\n")?;
                }
                Ok(())
            })
        }
        Command::Synth(a) => {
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
        Command::Serve(a) => {
            let flags = urvc::config::Overrides {
                listen: a.listen,
                data_dir: a.data_dir,
                engine: a.engine.map(|e| engine_name(e).to_string()),
                tau: a.tau,
                rho: a.rho,
                top_m: a.top_m,
                horizon: a.horizon,
                positive_frac: a.positive_frac,
                threads: a.threads,
            };
            let cfg =
                urvc::config::Config::load(a.config.as_deref(), |k| std::env::var(k).ok(), &flags)
                    .map_err(|e| BadInput(e.to_string()))?;
            check_data_dir_writable(&cfg.server.data_dir)?;
            raise_open_file_limit();
            urvc::api::run(cfg, a.demo)?;
            Ok(())
        }
        Command::Export(a) => export(a),
        Command::Import {
            which: ImportCommand::Lerobot(a),
        } => cli::import::run(a),
        Command::Audit(a) => {
            let flags = urvc::config::Overrides {
                data_dir: a.data_dir,
                engine: a.engine.map(|e| engine_name(e).to_string()),
                threads: a.threads,
                ..urvc::config::Overrides::default()
            };
            let cfg =
                urvc::config::Config::load(a.config.as_deref(), |k| std::env::var(k).ok(), &flags)
                    .map_err(|e| BadInput(e.to_string()))?;
            if a.episodes == 0 {
                return Err(BadInput("--episodes: must be at least 1".into()).into());
            }
            let audits =
                urvc::audit::audit_data_dir(&cfg, a.task.as_deref(), a.episodes).map_err(|e| {
                    match e {
                        urvc::audit::AuditError::Store(_)
                        | urvc::audit::AuditError::Corpus(_)
                        | urvc::audit::AuditError::Threads(..) => anyhow::Error::new(e),
                        other => BadInput(other.to_string()).into(),
                    }
                })?;
            println!("{}", serde_json::to_string_pretty(&audits)?);
            eprintln!("| task | engine | episodes | audited | frames | MAE | p99 |Δĝ| | max |Δĝ| | share > 0.01 |");
            eprintln!("| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
            for t in &audits {
                eprintln!(
                    "| {} | {} | {} | {} | {} | {:.5} | {:.4} | {:.4} | {:.4} |",
                    t.task,
                    t.engine.as_deref().unwrap_or("–"),
                    t.episodes,
                    t.episodes_audited,
                    t.frames_audited,
                    t.mae,
                    t.p99_abs_error,
                    t.max_abs_error,
                    t.share_over_0_01
                );
            }
            Ok(())
        }
        Command::Embed {
            input,
            output,
            model,
            encoder_config,
            topics,
            fps,
            episode_id,
            task,
            ort_lib,
            batch_size,
            threads,
        } => {
            use urvc::ingest::{EncoderConfig, EncoderError, IngestError};
            let bad_encoder = |e: EncoderError| -> anyhow::Error {
                match e {
                    EncoderError::Run { .. } => e.into(),
                    other => BadInput(other.to_string()).into(),
                }
            };
            let mut cfg =
                match &encoder_config {
                    Some(p) => {
                        let text = std::fs::read_to_string(p).map_err(|e| {
                            BadInput(format!("cannot read --encoder-config {}: {e}", p.display()))
                        })?;
                        Some(toml::from_str::<EncoderConfig>(&text).map_err(|e| {
                            BadInput(format!("--encoder-config {}: {e}", p.display()))
                        })?)
                    }
                    None => None,
                };
            if let Some(m) = model {
                match &mut cfg {
                    Some(c) => c.model = m,
                    None => cfg = Some(EncoderConfig::new(m)),
                }
            }
            let encoder = match cfg {
                Some(mut c) => {
                    if ort_lib.is_some() {
                        c.ort_lib = ort_lib;
                    }
                    if let Some(b) = batch_size {
                        c.batch_size = b;
                    }
                    if let Some(t) = threads {
                        c.intra_threads = t;
                    }
                    Some(urvc::ingest::Encoder::load(&c).map_err(bad_encoder)?)
                }
                None => None,
            };
            let opts = urvc::ingest::McapOptions {
                topics,
                fps,
                episode_id,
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
    }
}

/// Refuses to serve from a data directory on a read-only file system (a `ro` mount or
/// volume), naming it, before anything is loaded: the service writes every ingest there. A
/// probe file is the one check that also holds for root, whom permission bits do not stop.
/// Other failures (a path under a regular file, …) are left to the store, which names them.
fn check_data_dir_writable(dir: &Path) -> Result<()> {
    if !dir.is_dir() {
        return Ok(());
    }
    let probe = dir.join(format!(".urvc-write-probe-{}", std::process::id()));
    match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&probe)
    {
        Ok(f) => {
            drop(f);
            let _ = std::fs::remove_file(&probe);
            Ok(())
        }
        Err(e) if e.raw_os_error() == Some(libc::EROFS) => anyhow::bail!(
            "the data directory {} is on a read-only file system ({e}): urvc serve stores every episode there; mount it read-write or pick another --data-dir (urvc export reads a data directory without writing to it)",
            dir.display()
        ),
        Err(e) if e.kind() == io::ErrorKind::PermissionDenied => anyhow::bail!(
            "the data directory {} is not writable by this user ({e}): urvc serve stores every episode there; give it write access or pick another --data-dir",
            dir.display()
        ),
        Err(_) => Ok(()),
    }
}

/// Raises the soft limit on open files to the hard limit: every connection is a descriptor,
/// and the common default soft limit (1024) would refuse connections long before the
/// service's own limits do. Logged; a failure only warns.
fn raise_open_file_limit() {
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit writes one `rlimit` into the valid, exclusively borrowed `lim`.
    if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) } != 0 {
        tracing::warn!(
            "cannot read the open-file limit: {}",
            io::Error::last_os_error()
        );
        return;
    }
    // Linux refuses more than fs.nr_open (default 2^20) even when the hard limit is infinite.
    let target = lim.rlim_max.min(1 << 20);
    if lim.rlim_cur >= target {
        return;
    }
    let raised = libc::rlimit {
        rlim_cur: target,
        rlim_max: lim.rlim_max,
    };
    // SAFETY: setrlimit only reads the valid `raised`; it changes no memory of this process.
    if unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &raised) } == 0 {
        tracing::info!(
            "open-file limit raised from {} to {target} (the hard limit)",
            lim.rlim_cur
        );
    } else {
        tracing::warn!(
            "open-file limit stays {} ({}): at most about that many connections at once",
            lim.rlim_cur,
            io::Error::last_os_error()
        );
    }
}

fn correct(
    episodes: &[Episode],
    params: &Params,
    coverage_any: bool,
    threads: usize,
    engine: urvc::correct::Engine,
) -> Result<urvc::correct::CorpusResult> {
    let total: u64 = {
        let mut per: std::collections::HashMap<&str, u64> = Default::default();
        for e in episodes {
            *per.entry(&e.task).or_default() += 1;
        }
        per.values().map(|n| n * n.saturating_sub(1) / 2).sum()
    };
    let bar = ProgressBar::new(total).with_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} episode pairs, eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message("correcting");
    let opts = RunOptions {
        engine,
        coverage_any,
        diagnostics: coverage_any,
        corpus_version: 0,
        threads,
        keep_used: false,
    };
    let res = correct_corpus(episodes, params, opts, &mut |d, _| {
        if d % 64 == 0 {
            bar.set_position(d);
        }
    });
    bar.finish_and_clear();
    res.map_err(|e| match e {
        CorrectError::Params(m) => BadInput(m).into(),
        other => BadInput(other.to_string()).into(),
    })
}

/// The episodes of a JSON Lines file (or stdin), held at `vectors`.
fn load(path: &Path, vectors: urvc::vectors::Precision) -> Result<Vec<Episode>> {
    let reader: Box<dyn BufRead> = if path == Path::new("-") {
        if io::stdin().is_terminal() {
            eprintln!("urvc: reading episodes from stdin…");
        }
        Box::new(BufReader::new(io::stdin().lock()))
    } else {
        let f = File::open(path)
            .map_err(|e| BadInput(format!("cannot open --input {}: {e}", path.display())))?;
        Box::new(BufReader::with_capacity(1 << 20, f))
    };
    let episodes = read_jsonl(reader).map_err(|e| match e {
        ReadError::Input(e) => BadInput(format!("{}: {e}", path.display())),
        ReadError::Io(line, e) => BadInput(format!("{}: line {line}: {e}", path.display())),
    })?;
    if episodes.is_empty() {
        return Err(BadInput(format!("{}: no episodes in the input", path.display())).into());
    }
    Ok(episodes
        .into_iter()
        .map(|e| e.with_precision(vectors))
        .collect())
}

/// Writes to stdout (`-`) or atomically to a file: a temporary file renamed into place, so a
/// failed run never leaves a half-written output behind.
fn write_lines(path: &Path, body: impl FnOnce(&mut dyn Write) -> Result<()>) -> Result<()> {
    if path == Path::new("-") {
        let stdout = io::stdout();
        let mut w = BufWriter::new(stdout.lock());
        body(&mut w)?;
        return match w.flush() {
            Err(e) if e.kind() == io::ErrorKind::BrokenPipe => Ok(()),
            other => other.context("writing to stdout"),
        };
    }
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .ok_or_else(|| BadInput(format!("--output {} is not a file path", path.display())))?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let f = File::create(&tmp)
        .map_err(|e| BadInput(format!("cannot create --output {}: {e}", path.display())))?;
    let mut w = BufWriter::with_capacity(1 << 20, f);
    let written = body(&mut w).and_then(|()| {
        let f = w.into_inner().map_err(|e| e.into_error())?;
        f.sync_all()?;
        Ok(())
    });
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(e.context(format!("writing {}", path.display())));
    }
    std::fs::rename(&tmp, path).with_context(|| format!("renaming into {}", path.display()))
}

/// `urvc export`: the labels of a service's data directory at a corpus version.
#[derive(Args)]
struct ExportArgs {
    /// The service's data directory (read-only; a running `urvc serve` may be using it).
    #[arg(long)]
    data_dir: PathBuf,
    /// `lerobot`: a progress sidecar parquet file in LeRobot's frame-signal format, one row
    /// per dataset frame (RA-BC reads its progress_sparse); `lerobot-dataset`: a copy of
    /// --dataset whose tasks are χ0's advantage prompts; `openpi`: a directory with
    /// `meta/tasks.jsonl` and per-episode `task_index` parquet (χ0's layout); `jsonl`: the
    /// SPEC labels, one episode per line.
    #[arg(long, value_enum)]
    format: ExportFormat,
    /// Where to write: a file (`-` for stdout) for lerobot and jsonl, a new directory for
    /// openpi and lerobot-dataset.
    #[arg(long, short)]
    output: PathBuf,
    /// The LeRobot dataset to copy (lerobot-dataset only; read, never written).
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Only this task (default: every task).
    #[arg(long)]
    task: Option<String>,
    /// The corpus version to export (default: the latest). The same version gives the same
    /// bytes whenever it is exported: its episodes are those live at that version, their
    /// labels recomputed with the parameters and engine recorded then.
    #[arg(long)]
    version: Option<u64>,
    /// A JSON object mapping episode ids to LeRobot episode indices (`{"id": 17}` or
    /// `{"id": {"episode_index": 17, "dataset_from_index": 5120}}`); default `meta.episode_index`,
    /// else ingest order.
    #[arg(long)]
    episode_map: Option<PathBuf>,
    /// Worker threads for the recomputation (results do not depend on it; default all cores).
    #[arg(long)]
    threads: Option<usize>,
}

#[derive(Clone, Copy, ValueEnum)]
enum ExportFormat {
    Lerobot,
    LerobotDataset,
    Openpi,
    Jsonl,
}

fn export(a: ExportArgs) -> Result<()> {
    use urvc::export::{render, EpisodeMap, ExportError, Format};
    let format = match a.format {
        ExportFormat::Lerobot => Format::Lerobot,
        ExportFormat::LerobotDataset => Format::LerobotDataset,
        ExportFormat::Openpi => Format::Openpi,
        ExportFormat::Jsonl => Format::Jsonl,
    };
    let bad = |e: ExportError| -> anyhow::Error {
        match e {
            ExportError::Parquet(_) | ExportError::Io { .. } => anyhow::Error::new(e),
            other => BadInput(other.to_string()).into(),
        }
    };
    let dataset = match (format, &a.dataset) {
        (Format::LerobotDataset, Some(d)) => {
            Some(urvc::ingest::lerobot::Dataset::open(d).map_err(|e| BadInput(e.to_string()))?)
        }
        (Format::LerobotDataset, None) => {
            return Err(BadInput(
                "--format lerobot-dataset copies a dataset: pass --dataset DIR (the LeRobot dataset the episodes were imported from)".into(),
            )
            .into())
        }
        (_, Some(_)) => {
            return Err(BadInput("--dataset is for --format lerobot-dataset only".into()).into())
        }
        (_, None) => None,
    };
    let map = match &a.episode_map {
        None => None,
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| BadInput(format!("cannot read --episode-map {}: {e}", p.display())))?;
            Some(
                EpisodeMap::parse(&text)
                    .map_err(|e| BadInput(format!("--episode-map {}: {e}", p.display())))?,
            )
        }
    };
    if format.is_directory() {
        check_new_dir(&a.output)?;
    }
    let threads = a
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let mut store = urvc::export::pinned::StoreAtRest::open(&a.data_dir).map_err(bad)?;
    let corpus = store
        .corpus_at(a.version, a.task.as_deref(), threads)
        .map_err(bad)?;
    if let Some(ds) = &dataset {
        let places = urvc::export::lerobot_places(&corpus, map.as_ref()).map_err(bad)?;
        let summary =
            urvc::export::dataset::relabel(&corpus, &places, ds, &a.output).map_err(bad)?;
        eprintln!(
            "urvc: wrote {} (corpus version {}): {} episodes, {} frames, {} positive; {} tasks; {} files rewritten, {} linked{}",
            a.output.display(),
            corpus.corpus_version,
            summary.episodes,
            summary.frames,
            summary.positive_frames,
            summary.tasks,
            summary.rewritten,
            summary.linked + summary.symlinked,
            if summary.symlinked > 0 {
                format!(" ({} as symlinks: another file system)", summary.symlinked)
            } else {
                String::new()
            }
        );
        return Ok(());
    }
    let files = render(&corpus, format, map.as_ref()).map_err(bad)?;
    if !format.is_directory() {
        let bytes = files.into_iter().next().map(|f| f.1).unwrap_or_default();
        write_lines(&a.output, |w| Ok(w.write_all(&bytes)?))?;
    } else {
        write_dir(&a.output, &files)?;
    }
    eprintln!(
        "urvc: exported corpus version {} ({} episodes) to {}",
        corpus.corpus_version,
        corpus.order.len(),
        a.output.display()
    );
    Ok(())
}

/// Refuses an output directory that exists with something in it (an export never mixes its
/// files with others').
fn check_new_dir(out: &Path) -> Result<()> {
    if out.exists()
        && std::fs::read_dir(out)
            .map(|mut d| d.next().is_some())
            .unwrap_or(true)
    {
        return Err(BadInput(format!(
            "--output {} exists and is not empty; remove it or choose a new directory",
            out.display()
        ))
        .into());
    }
    Ok(())
}

/// Writes an export's files into a new directory `out`: built beside it, then renamed into
/// place, so a failed run leaves nothing half-written.
fn write_dir(out: &Path, files: &[(String, Vec<u8>)]) -> Result<()> {
    check_new_dir(out)?;
    let name = out.file_name().ok_or_else(|| {
        BadInput(format!(
            "--output {} is not a directory path",
            out.display()
        ))
    })?;
    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let tmp = parent.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let written = (|| -> Result<()> {
        for (rel, bytes) in files {
            let path = tmp.join(rel);
            if let Some(p) = path.parent() {
                std::fs::create_dir_all(p).with_context(|| format!("creating {}", p.display()))?;
            }
            std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
        }
        if out.exists() {
            std::fs::remove_dir(out).with_context(|| format!("replacing {}", out.display()))?;
        }
        std::fs::rename(&tmp, out).with_context(|| format!("renaming into {}", out.display()))
    })();
    if written.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    written
}
