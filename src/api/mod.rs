//! The HTTP service of SPEC §5: thin axum handlers over [`crate::corpus`].
//!
//! - [`error`]: the JSON error body every refusal uses.
//! - [`routes`]: the handlers and ETags.
//! - [`auth`]: the bearer-token checks of writes (and of reads with `server.auth_read`).
//! - [`limits`]: the cap on writes in progress (503 + Retry-After) and opt-in CORS.
//! - [`timeouts`]: the idle and total time limits of request bodies (408).
//! - [`connections`]: the accept loop, the limit on a request head's time, and the shutdown
//!   grace after which open connections are closed.
//! - [`openapi`]: the OpenAPI document served at `/v1/openapi.json`.
//! - [`metrics`]: the Prometheus text of `/metrics`.
//! - [`mcap`]: recordings in (`POST /v1/episodes/{id}/mcap`) and frame thumbnails.
//! - [`diagnostics`]: the informativeness diagnostics of `/v1/stats`, computed in the background.
//! - [`client`]: a small HTTP client for the demo and the load generator.
//! - [`ui`]: the dashboard's routes, the retrieval view, and `/v1/export`.
//!
//! [`serve`] wires it together: open the store, rebuild the derived state, listen, and on
//! SIGINT/SIGTERM stop accepting, let in-flight requests finish (for at most
//! `server.shutdown_grace_secs`), drain the writer, exit.

pub mod auth;
pub mod client;
pub mod connections;
pub mod diagnostics;
pub mod error;
pub mod limits;
pub mod mcap;
pub mod metrics;
pub mod openapi;
pub mod routes;
pub mod timeouts;
pub mod ui;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use crate::config::Config;
use crate::corpus::{self, CorpusError, CorpusHandle, CorpusOptions};
use crate::store::{HistoryReader, Store, StoreError};

/// Why the service could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("opening the store: {0}")]
    Store(#[from] StoreError),
    #[error("starting the corpus: {0}")]
    Corpus(#[from] CorpusError),
    #[error("cannot listen on {addr}: {source} (is another process using it? pick another with --listen)")]
    Bind {
        addr: String,
        source: std::io::Error,
    },
    #[error("{0}")]
    Io(#[from] std::io::Error),
    #[error("demo: {0}")]
    Demo(String),
    /// Not a `source`: the message already holds it, and `{:#}` would print it twice.
    #[error("starting the image encoder ([encoder] in the config): {0}")]
    Encoder(crate::ingest::EncoderError),
}

/// The state every handler takes: the service's [`AppState`], shared.
pub(crate) type Shared = axum::extract::State<Arc<AppState>>;

/// What every handler shares.
pub struct AppState {
    pub corpus: CorpusHandle,
    pub token: Option<String>,
    /// Largest accepted request body (also enforced by the body limit layer).
    pub max_body_bytes: usize,
    pub history: Mutex<HistoryReader>,
    pub started: Instant,
    /// The encoder, defaults and thumbnails of `POST /v1/episodes/{id}/mcap`.
    pub recordings: Arc<mcap::Recordings>,
    /// The background diagnostics of `/v1/stats`.
    pub diagnostics: diagnostics::DiagnosticsCache,
    /// The data directory (exports of versions no longer in memory read its store).
    pub data_dir: std::path::PathBuf,
    /// The matching engine, as configured (shown by the dashboard).
    pub engine: crate::index::EngineKind,
    /// `server.auth_read`: reads need the token too.
    pub auth_read: bool,
    /// The write slots of `server.max_queued_writes`.
    pub writes: limits::WriteAdmission,
    /// `server.cors_origins`.
    pub cors_origins: Vec<String>,
}

/// Runs the service until SIGINT or SIGTERM, on a runtime of its own (the binary's entry).
pub fn run(config: Config, demo: bool) -> Result<(), ServeError> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("urvc-http")
        .build()?;
    rt.block_on(serve(config, demo, shutdown_signal(), None))
}

/// Resolves on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {},
        () = term => {},
    }
    tracing::info!("shutdown requested: finishing in-flight requests and writes");
}

/// Serves until `shutdown` resolves. `ready` receives the bound address once listening.
pub async fn serve(
    config: Config,
    demo: bool,
    shutdown: impl Future<Output = ()> + Send + 'static,
    ready: Option<tokio::sync::oneshot::Sender<SocketAddr>>,
) -> Result<(), ServeError> {
    tracing::info!("effective configuration:\n{}", config.masked());
    // The encoder first: a missing model or ONNX Runtime library stops the start with a
    // message naming the file, before anything else is opened.
    let encoder = match config.encoder.clone() {
        Some(cfg) => {
            let enc = tokio::task::spawn_blocking(move || crate::ingest::Encoder::load(&cfg))
                .await
                .map_err(|e| ServeError::Io(std::io::Error::other(e)))?
                .map_err(ServeError::Encoder)?;
            tracing::info!("image encoder loaded: {enc:?}");
            Some(Arc::new(enc))
        }
        None => None,
    };
    let data_dir = config.server.data_dir.clone();
    let opts = CorpusOptions::from_config(&config);
    let (corpus, writer, startup) = tokio::task::spawn_blocking(move || {
        let opened = Store::open_at(&data_dir, opts.vectors)?;
        if opened.orphan_bytes > 0 {
            tracing::warn!(
                bytes = opened.orphan_bytes,
                "dropped orphan vectors left by an interrupted ingest (never acknowledged)"
            );
        }
        corpus::start(opened, opts).map_err(ServeError::from)
    })
    .await
    .map_err(|e| ServeError::Io(std::io::Error::other(e)))??;
    if startup.from_saved_labels {
        tracing::info!(
            episodes = startup.episodes,
            frames = startup.frames,
            corpus_version = startup.version,
            secs = format!("{:.3}", startup.rebuild_secs),
            "labels served from the file saved at the last clean shutdown; the match state is rebuilt in the background"
        );
    } else {
        tracing::info!(
            episodes = startup.episodes,
            frames = startup.frames,
            corpus_version = startup.version,
            secs = format!("{:.3}", startup.rebuild_secs),
            "{}",
            match startup.from_checkpoint {
                Some(_) =>
                    "derived state loaded from the index checkpoint and brought up to the store",
                None => "derived state recomputed from the store",
            }
        );
    }
    let history = HistoryReader::open(&config.server.data_dir)?;
    let recordings = {
        let config = config.clone();
        let snap = corpus.latest();
        tokio::task::spawn_blocking(move || {
            let r = mcap::Recordings::open(&config, encoder)?;
            r.thumbnails.adopt(&snap)?;
            Ok::<_, StoreError>(r)
        })
        .await
        .map_err(|e| ServeError::Io(std::io::Error::other(e)))??
    };
    if config.server.token.is_none() {
        tracing::warn!(
            "NO WRITE TOKEN IS CONFIGURED: anyone who can reach {} can POST and DELETE episodes. Set URVC_TOKEN (or server.token) to require `Authorization: Bearer <token>`.",
            config.server.listen
        );
    }
    let state = Arc::new(AppState {
        corpus: corpus.clone(),
        token: config.server.token.clone(),
        max_body_bytes: config.server.max_body_bytes,
        history: Mutex::new(history),
        started: Instant::now(),
        recordings: Arc::new(recordings),
        diagnostics: diagnostics::DiagnosticsCache::start(
            config.server.diagnostics,
            config.server.diagnostics_max_episodes,
        )?,
        data_dir: config.server.data_dir.clone(),
        engine: config.engine.kind,
        auth_read: config.server.auth_read,
        writes: limits::WriteAdmission::new(config.server.max_queued_writes),
        cors_origins: config.server.cors_origins.clone(),
    });
    mcap::spawn_sweeper(&state);
    let app = routes::router(Arc::clone(&state), config.server.max_body_bytes);
    let app = timeouts::with_body_deadlines(
        app,
        timeouts::BodyDeadlines::from_config(&config.server),
        Arc::clone(&state),
    );
    let in_flight = connections::InFlight::default();
    let app = in_flight.track(app);
    let listener = tokio::net::TcpListener::bind(&config.server.listen)
        .await
        .map_err(|source| ServeError::Bind {
            addr: config.server.listen.clone(),
            source,
        })?;
    let addr = listener.local_addr()?;
    tracing::info!(
        "listening on http://{addr} (data in {})",
        config.server.data_dir.display()
    );
    if let Some(tx) = ready {
        let _ = tx.send(addr);
    }
    if demo {
        let token = config.server.token.clone();
        tokio::spawn(async move {
            if let Err(e) = seed_demo(addr, token).await {
                tracing::error!("demo seeding failed: {e}");
            }
        });
    }
    connections::serve(
        listener,
        app,
        shutdown,
        connections::ConnectionLimits::from_config(&config.server),
        &in_flight,
    )
    .await;
    // Every connection is closed; dropping the last handles ends the writer after it has
    // finished the writes it holds (also those of requests the grace cut off).
    drop(state);
    drop(corpus);
    tokio::task::spawn_blocking(move || writer.join())
        .await
        .map_err(|e| ServeError::Io(std::io::Error::other(e)))?
        .map_err(|_| ServeError::Io(std::io::Error::other("the writer thread panicked")))?;
    tracing::info!("stopped cleanly");
    Ok(())
}

/// Seeds a small synthetic corpus through the HTTP ingest path, as a rig would, and prints
/// where to look. Idempotent: on a data directory that already holds it, every POST is a
/// no-op.
async fn seed_demo(addr: SocketAddr, token: Option<String>) -> Result<(), ServeError> {
    use crate::synth::{generate, SynthConfig};
    // Two tasks side by side: one whose embeddings follow progress (the correction is
    // informative), one whose frames all look alike because a shared scene dominates them
    // (`synth --shared`; it is not), so the dashboard shows both verdicts.
    let cfg = SynthConfig {
        episodes: 24,
        frames: 80,
        dim: 64,
        seed: 7,
        task: "demo_fold".into(),
        ..SynthConfig::default()
    };
    let shared = SynthConfig {
        seed: 8,
        task: "demo_shared_scene".into(),
        progress_weight: 0.0,
        shared: 3.0,
        ..cfg.clone()
    };
    let mut records = generate(&cfg);
    records.extend(generate(&shared));
    let mut client = client::Client::connect(addr, token)
        .await
        .map_err(|e| ServeError::Demo(e.to_string()))?;
    let mut version = 0;
    for chunk in records.chunks(8) {
        let mut body = Vec::new();
        for r in chunk {
            serde_json::to_writer(&mut body, r).map_err(|e| ServeError::Demo(e.to_string()))?;
            body.push(b'\n');
        }
        let (status, answer) = client
            .send(
                "POST",
                "/v1/episodes",
                Some("application/x-ndjson"),
                body.into(),
            )
            .await
            .map_err(|e| ServeError::Demo(e.to_string()))?;
        if status >= 300 {
            return Err(ServeError::Demo(format!(
                "POST answered {status}: {}",
                String::from_utf8_lossy(&answer)
            )));
        }
        if let Ok(v) = serde_json::from_slice::<serde_json::Value>(&answer) {
            version = v["corpus_version"].as_u64().unwrap_or(version);
        }
    }
    let first = records.first().map_or("", |r| r.episode_id.as_str());
    println!(
        "\nurvc demo: {} synthetic episodes of tasks {:?} (embeddings that follow progress) and {:?} (a shared scene dominates every frame) ingested through POST /v1/episodes (corpus version {version}).\n\
         Look at them:\n  \
         curl http://{addr}/v1/stats?task={}\n  \
         curl http://{addr}/v1/episodes\n  \
         curl http://{addr}/v1/episodes/{first}/labels\n  \
         open http://{addr}/ for the dashboard: the first is informative, the second is not\n",
        records.len(),
        cfg.task,
        shared.task,
        cfg.task
    );
    Ok(())
}
