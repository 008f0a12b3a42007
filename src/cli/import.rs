//! `urvc import lerobot`: a LeRobot dataset's episodes embedded and stored, into a data
//! directory (the service's store, opened as `urvc serve` opens it) or into a running service
//! (`POST /v1/episodes`), through the same ingest path and guarantees either way.
//!
//! Each LeRobot episode becomes one urvc episode, stored as one write once it is whole, with
//! the id `<prefix><episode_index:06>`. Before an episode is decoded its id is looked up: an
//! episode stored by the same import (same `meta.lerobot`) is skipped, so an interrupted
//! import run again stores each episode once and decodes only what is missing.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use base64::Engine as _;
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::Value;

use urvc::ingest::lerobot::{
    embed_episodes, plan_episodes, Dataset, EpisodePlan, ImportOptions, LerobotError, Sampling,
};
use urvc::model::EpisodeRecord;

use super::encoder::EncoderArgs;
use super::BadInput;

#[derive(Subcommand)]
pub enum ImportCommand {
    /// A LeRobot dataset (v3.0 or v2.1): each episode's camera frames decoded at its
    /// timestamps, subsampled, embedded by the ONNX encoder, and stored as one urvc episode
    /// (meta.episode_index and meta.dataset_from_index kept), into a data directory or a
    /// running service. Run again after an interruption: stored episodes are skipped.
    Lerobot(ImportLerobotArgs),
}

/// `urvc import lerobot DATASET_DIR`.
#[derive(Args)]
pub struct ImportLerobotArgs {
    #[command(flatten)]
    pub encoder: EncoderArgs,
    /// The LeRobot dataset's root (the directory holding meta/info.json), v3.0 or v2.1.
    pub dataset: PathBuf,
    /// Store into this data directory (the service's; stop the service first, or use
    /// --server).
    #[arg(long, conflicts_with = "server")]
    pub data_dir: Option<PathBuf>,
    /// Store into the running service at this URL (e.g. http://127.0.0.1:7878).
    #[arg(long)]
    pub server: Option<String>,
    /// The service's write token (for --server).
    #[arg(long, env = "URVC_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// The service's configuration (TOML), for --data-dir: its engine settings, and its
    /// [encoder] section when no --model is given.
    #[arg(long, env = "URVC_CONFIG")]
    pub config: Option<PathBuf>,
    /// A camera (video feature key) to embed; repeat for several (their embeddings are
    /// concatenated). Default: every video feature but depth maps.
    #[arg(long = "camera")]
    pub cameras: Vec<String>,
    /// Frames embedded per second of each episode: the first of each 1/F interval (0: every
    /// frame) [default: 5].
    #[arg(long, conflicts_with = "stride")]
    pub fps: Option<f64>,
    /// Embed every N-th frame instead.
    #[arg(long)]
    pub stride: Option<usize>,
    /// Use this data-file column of precomputed embeddings instead of decoding videos.
    #[arg(long, conflicts_with_all = ["model", "encoder_config"])]
    pub embedding_column: Option<String>,
    /// The urvc task of every episode [default: each episode's own LeRobot task].
    #[arg(long)]
    pub task: Option<String>,
    /// Episode ids are this prefix and the six-digit episode_index [default: the dataset
    /// directory's name and "-ep"].
    #[arg(long)]
    pub id_prefix: Option<String>,
    /// Only these episode indices, comma-separated.
    #[arg(long, value_delimiter = ',')]
    pub episodes: Vec<u64>,
    /// A video frame serves a timestamp only if it is less than this many seconds from it
    /// (LeRobot's tolerance_s).
    #[arg(long, default_value_t = urvc::ingest::lerobot::import::DEFAULT_TOLERANCE_S)]
    pub tolerance_s: f64,
}

/// Where episodes go.
trait Sink {
    /// `meta` of the episode stored under `id`, if one is.
    fn existing(&mut self, id: &str) -> Result<Option<Option<Value>>>;
    /// Stores one episode; `Ok(Err(reason))` when the episode itself was refused.
    fn store(&mut self, record: EpisodeRecord) -> Result<std::result::Result<u64, String>>;
    fn describe(&self) -> String;
    /// Waits for everything to be durable and stops.
    fn finish(self: Box<Self>) -> Result<()>;
}

/// The service's store, opened here as `urvc serve` opens it.
struct DataDirSink {
    dir: PathBuf,
    rt: tokio::runtime::Runtime,
    handle: Option<urvc::corpus::CorpusHandle>,
    writer: Option<std::thread::JoinHandle<()>>,
}

impl DataDirSink {
    fn open(cfg: &urvc::config::Config) -> Result<Self> {
        let dir = cfg.server.data_dir.clone();
        let opts = urvc::corpus::CorpusOptions::from_config(cfg);
        let opened = urvc::store::Store::open_at(&dir, opts.vectors).map_err(|e| {
            anyhow::anyhow!(
                "opening the data directory {}: {e} (if a urvc serve runs on it, import with --server instead)",
                dir.display()
            )
        })?;
        let (handle, writer, _) = urvc::corpus::start(opened, opts)
            .with_context(|| format!("starting the writer on {}", dir.display()))?;
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .context("starting a runtime")?;
        Ok(DataDirSink {
            dir,
            rt,
            handle: Some(handle),
            writer: Some(writer),
        })
    }
}

impl Sink for DataDirSink {
    fn existing(&mut self, id: &str) -> Result<Option<Option<Value>>> {
        let Some(h) = &self.handle else {
            return Ok(None);
        };
        Ok(h.latest().episodes.get(id).map(|e| e.meta.clone()))
    }

    fn store(&mut self, record: EpisodeRecord) -> Result<std::result::Result<u64, String>> {
        let episode = match urvc::model::validate(record) {
            Ok(e) => e,
            Err(e) => return Ok(Err(e.to_string())),
        };
        let Some(h) = &self.handle else {
            anyhow::bail!("the writer has stopped");
        };
        match self.rt.block_on(h.ingest(vec![(episode, None)])) {
            Ok(o) => Ok(Ok(o.corpus_version)),
            Err(
                e @ (urvc::corpus::CorpusError::Input(_)
                | urvc::corpus::CorpusError::Conflict { .. }
                | urvc::corpus::CorpusError::TaskFull { .. }),
            ) => Ok(Err(e.to_string())),
            Err(e) => {
                Err(anyhow::Error::new(e).context(format!("storing into {}", self.dir.display())))
            }
        }
    }

    fn describe(&self) -> String {
        format!("the data directory {}", self.dir.display())
    }

    fn finish(mut self: Box<Self>) -> Result<()> {
        drop(self.handle.take());
        if let Some(w) = self.writer.take() {
            w.join()
                .map_err(|_| anyhow::anyhow!("the writer thread panicked"))?;
        }
        Ok(())
    }
}

/// A running service.
struct ServerSink {
    base: String,
    token: Option<String>,
    agent: ureq::Agent,
}

impl ServerSink {
    fn new(url: &str, token: Option<String>) -> Result<Self> {
        let base = url.trim_end_matches('/').to_string();
        if !(base.starts_with("http://") || base.starts_with("https://")) {
            return Err(BadInput(format!(
                "--server {url:?}: expected an http:// or https:// URL"
            ))
            .into());
        }
        let agent = ureq::AgentBuilder::new()
            .timeout_connect(std::time::Duration::from_secs(10))
            .build();
        let sink = ServerSink { base, token, agent };
        let health = sink.agent.get(&format!("{}/healthz", sink.base)).call();
        if let Err(ureq::Error::Transport(t)) = health {
            anyhow::bail!("cannot reach the service at {}: {t}", sink.base);
        }
        Ok(sink)
    }

    fn authorized(&self, r: ureq::Request) -> ureq::Request {
        match &self.token {
            Some(t) => r.set("Authorization", &format!("Bearer {t}")),
            None => r,
        }
    }
}

/// The `message` of the service's error body, else the body.
fn error_message(r: ureq::Response) -> String {
    let text = r.into_string().unwrap_or_default();
    serde_json::from_str::<Value>(&text)
        .ok()
        .and_then(|v| v["error"]["message"].as_str().map(str::to_string))
        .unwrap_or(text)
}

impl Sink for ServerSink {
    fn existing(&mut self, id: &str) -> Result<Option<Option<Value>>> {
        let r = self.authorized(self.agent.get(&format!("{}/v1/episodes/{id}", self.base)));
        match r.call() {
            Ok(resp) => {
                let v: Value = resp.into_json().context("reading GET /v1/episodes/{id}")?;
                Ok(Some(v.get("meta").cloned()))
            }
            Err(ureq::Error::Status(404, _)) => Ok(None),
            Err(ureq::Error::Status(code, resp)) => {
                anyhow::bail!(
                    "GET /v1/episodes/{id} answered {code}: {}",
                    error_message(resp)
                )
            }
            Err(e) => {
                Err(anyhow::Error::new(e).context(format!("GET {}/v1/episodes/{id}", self.base)))
            }
        }
    }

    fn store(&mut self, record: EpisodeRecord) -> Result<std::result::Result<u64, String>> {
        let body = serde_json::to_vec(&as_b64(record)).context("encoding the episode")?;
        // A busy service answers 503 with Retry-After (its write queue is full): wait and
        // send again, for up to a minute, rather than give the episode up.
        let mut waited = std::time::Duration::ZERO;
        loop {
            let r = self
                .authorized(self.agent.post(&format!("{}/v1/episodes", self.base)))
                .set("Content-Type", "application/json");
            match r.send_bytes(&body) {
                Ok(resp) => {
                    let v: Value = resp.into_json().context("reading the ingest answer")?;
                    return Ok(Ok(v["corpus_version"].as_u64().unwrap_or_default()));
                }
                Err(ureq::Error::Status(503, resp)) if waited.as_secs() < 60 => {
                    let secs = resp
                        .header("Retry-After")
                        .and_then(|v| v.parse::<u64>().ok())
                        .unwrap_or(1)
                        .clamp(1, 10);
                    let pause = std::time::Duration::from_secs(secs);
                    std::thread::sleep(pause);
                    waited += pause;
                }
                Err(ureq::Error::Status(code @ (400 | 409 | 413 | 422), resp)) => {
                    return Ok(Err(format!(
                        "the service refused it ({code}): {}",
                        error_message(resp)
                    )))
                }
                Err(ureq::Error::Status(code, resp)) => {
                    anyhow::bail!("POST /v1/episodes answered {code}: {}", error_message(resp))
                }
                Err(e) => {
                    return Err(
                        anyhow::Error::new(e).context(format!("POST {}/v1/episodes", self.base))
                    )
                }
            }
        }
    }

    fn describe(&self) -> String {
        format!("the service at {}", self.base)
    }

    fn finish(self: Box<Self>) -> Result<()> {
        Ok(())
    }
}

/// The record with its embeddings as base64 little-endian f32 (exact, and a third of the
/// JSON numbers' size).
fn as_b64(mut r: EpisodeRecord) -> EpisodeRecord {
    if let Some(rows) = r.embeddings.take() {
        let dim = rows.first().map_or(0, Vec::len);
        let mut bytes = Vec::with_capacity(rows.len() * dim * 4);
        for x in rows.iter().flatten() {
            bytes.extend_from_slice(&x.to_le_bytes());
        }
        r.embeddings_b64 = Some(base64::engine::general_purpose::STANDARD.encode(bytes));
        r.dtype = Some("f32".into());
        r.dim = Some(dim);
    }
    r
}

fn bad_lerobot(e: LerobotError) -> anyhow::Error {
    BadInput(e.to_string()).into()
}

/// Runs the import; the list of skipped episodes is printed and makes the exit status 2.
pub fn run(a: ImportLerobotArgs) -> Result<()> {
    let dataset = Dataset::open(&a.dataset).map_err(bad_lerobot)?;
    // Everything that can be refused is checked before the store is opened or the service
    // called: a refused import creates nothing.
    let config = match (&a.data_dir, &a.server) {
        (Some(dir), None) => {
            let flags = urvc::config::Overrides {
                data_dir: Some(dir.clone()),
                ..urvc::config::Overrides::default()
            };
            Some(
                urvc::config::Config::load(a.config.as_deref(), |k| std::env::var(k).ok(), &flags)
                    .map_err(|e| BadInput(e.to_string()))?,
            )
        }
        (None, Some(_)) => None,
        _ => {
            return Err(BadInput(
                "say where the episodes go: --data-dir DIR (the service's data directory) or --server URL (a running urvc serve)".into(),
            )
            .into())
        }
    };
    let mut opts = ImportOptions::new(&dataset);
    opts.cameras = a.cameras.clone();
    opts.sampling = match (a.fps, a.stride) {
        (_, Some(n)) => Sampling::Stride(n),
        (Some(0.0), None) => Sampling::All,
        (Some(f), None) => Sampling::Fps(f),
        (None, None) => opts.sampling,
    };
    opts.embedding_column = a.embedding_column.clone();
    opts.tolerance_s = a.tolerance_s;
    opts.task = a.task.clone();
    if let Some(p) = &a.id_prefix {
        opts.id_prefix = p.clone();
    }
    if !a.episodes.is_empty() {
        opts.episodes = Some(a.episodes.clone());
    }
    let encoder = if a.embedding_column.is_some() {
        None
    } else {
        a.encoder
            .load(config.as_ref().and_then(|c| c.encoder.clone()))?
    };
    if opts.embedding_column.is_none() && encoder.is_none() {
        return Err(BadInput(
            "embedding the dataset's cameras needs an image encoder: pass --model ENCODER.onnx (or --encoder-config, or a config with an [encoder] section), or --embedding-column KEY for precomputed embeddings".into(),
        )
        .into());
    }
    opts.encoder_name = encoder
        .as_ref()
        .and_then(|e| e.model_path().file_name())
        .map(|n| n.to_string_lossy().into_owned());
    let (cameras, plans) = plan_episodes(&dataset, &opts).map_err(bad_lerobot)?;
    let mut sink: Box<dyn Sink> = match (&config, &a.server) {
        (Some(cfg), _) => Box::new(DataDirSink::open(cfg)?),
        (None, Some(url)) => Box::new(ServerSink::new(url, a.token.clone())?),
        (None, None) => return Err(BadInput("pass --data-dir DIR or --server URL".into()).into()),
    };

    // What is already there: the same import is skipped, another under the same id refused.
    let mut todo: Vec<EpisodePlan> = Vec::new();
    let mut already = 0usize;
    let mut skipped: Vec<(u64, String)> = Vec::new();
    for p in plans {
        match sink.existing(&p.id)? {
            None => todo.push(p),
            Some(meta) => {
                let same = meta
                    .as_ref()
                    .and_then(|m| m.get("lerobot"))
                    .is_some_and(|s| *s == p.source);
                if same {
                    already += 1;
                } else {
                    skipped.push((
                        p.episode.episode_index,
                        format!(
                            "an episode {:?} is already stored, from another import (other cameras, sampling, encoder or dataset); delete it or pass another --id-prefix",
                            p.id
                        ),
                    ));
                }
            }
        }
    }
    let source = match &opts.embedding_column {
        Some(c) => format!("column {c:?}"),
        None => format!("camera(s) {}", cameras.join(", ")),
    };
    eprintln!(
        "urvc: {} ({}, {} fps): {} episodes to import from {source}{}",
        dataset.root.display(),
        dataset.codebase_version,
        dataset.fps,
        todo.len(),
        if already > 0 {
            format!(", {already} already stored")
        } else {
            String::new()
        }
    );

    let bar = if std::io::stderr().is_terminal() {
        ProgressBar::new(todo.len() as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} episodes, eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message("importing");
    let t0 = Instant::now();
    let mut stored = 0usize;
    let mut frames = 0usize;
    let mut last_version = None;
    let mut fatal: Option<anyhow::Error> = None;
    let embedded = embed_episodes(
        &dataset,
        &cameras,
        &todo,
        &opts,
        encoder.as_ref(),
        &mut |plan, result| {
            if fatal.is_some() {
                return;
            }
            match result {
                Err(e) => skipped.push((plan.episode.episode_index, e.to_string())),
                Ok(record) => {
                    let n = record.frame_index.as_ref().map_or(0, Vec::len);
                    match sink.store(record) {
                        Ok(Ok(v)) => {
                            stored += 1;
                            frames += n;
                            last_version = Some(v);
                        }
                        Ok(Err(reason)) => skipped.push((plan.episode.episode_index, reason)),
                        Err(e) => fatal = Some(e),
                    }
                }
            }
        },
        &mut |p| {
            bar.set_position(p.episodes as u64);
            let secs = t0.elapsed().as_secs_f64().max(1e-9);
            bar.set_message(format!(
                "importing: {} frames embedded, {:.1} frames/s",
                p.frames,
                p.frames as f64 / secs
            ));
        },
    );
    bar.finish_and_clear();
    let target = sink.describe();
    let finished = sink.finish();
    if let Some(e) = fatal {
        return Err(e.context(format!(
            "the import stopped after storing {stored} episodes; run it again to go on"
        )));
    }
    embedded.map_err(bad_lerobot)?;
    finished?;
    let secs = t0.elapsed().as_secs_f64();
    eprintln!(
        "urvc: stored {stored} episodes ({frames} frames) into {target} in {secs:.1} s{}",
        last_version.map_or(String::new(), |v| format!("; corpus version {v}"))
    );
    if skipped.is_empty() {
        return Ok(());
    }
    skipped.sort_by_key(|s| s.0);
    eprintln!("urvc: skipped {} episodes:", skipped.len());
    for (i, why) in &skipped {
        eprintln!("  episode {i}: {why}");
    }
    Err(BadInput(format!(
        "{} of the dataset's episodes were not imported (listed above); nothing of them was stored",
        skipped.len()
    ))
    .into())
}
