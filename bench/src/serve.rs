//! `urvc-bench serve`: the service measured over loopback, bounded in count and time.
//!
//! An in-process `urvc serve` on a fresh data directory is fed synthetic 768-d episodes
//! (b64 f32, as a rig would send them). At each target corpus size it times `probe` single
//! POSTs — the answer comes only after the new version is published, so a POST's latency
//! is POST→labels-updated — then runs `connections` keep-alive clients doing
//! `GET /v1/episodes/{id}/labels` on random ids for `get_secs`. Load generator and server
//! share the machine's cores, so the GET figures are a lower bound for a remote client.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use axum::body::Bytes;
use base64::Engine as _;
use rand::{Rng, SeedableRng};
use serde::Serialize;
use urvc::correct::metrics::quantile;

use urvc::api::client::Client;
use urvc::config::Config;
use urvc::model::EpisodeRecord;
use urvc::synth::{generate, SynthConfig};

/// The benchmark's knobs.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchServeArgs {
    /// Corpus sizes in frames at which to measure (ascending, comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "10000,100000")]
    pub sizes: Vec<usize>,
    /// Mean stored frames per episode.
    #[arg(long, default_value_t = 300)]
    pub frames: usize,
    /// Embedding dimension.
    #[arg(long, default_value_t = 768)]
    pub dim: usize,
    /// Single POSTs timed at each size.
    #[arg(long, default_value_t = 10)]
    pub probe: usize,
    /// Concurrent keep-alive connections of the GET phase.
    #[arg(long, default_value_t = 64)]
    pub connections: usize,
    /// Length of each GET phase in seconds.
    #[arg(long, default_value_t = 5.0)]
    pub get_secs: f64,
    /// Give up (reporting what was measured) after this many seconds in all.
    #[arg(long, default_value_t = 900.0)]
    pub max_secs: f64,
    /// Engine worker threads of the server [default: the machine's cores].
    #[arg(long)]
    pub threads: Option<usize>,
    /// Seed of the synthetic corpus.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Why the benchmark could not run.
#[derive(Debug, thiserror::Error)]
pub enum BenchServeError {
    #[error("{0}")]
    Io(#[from] std::io::Error),
    #[error("server: {0}")]
    Serve(String),
    #[error("client: {0}")]
    Client(#[from] urvc::api::client::ClientError),
    #[error("unexpected answer {status}: {body}")]
    Answer { status: u16, body: String },
}

/// The figures at one corpus size.
#[derive(Debug, Clone, Serialize)]
pub struct SizeReport {
    pub frames: usize,
    pub episodes: usize,
    pub dim: usize,
    /// POST→labels-updated latency of single-episode POSTs at this size.
    pub post_n: usize,
    pub post_p50_ms: f64,
    pub post_p95_ms: f64,
    pub post_max_ms: f64,
    pub get_connections: usize,
    pub get_requests: u64,
    pub get_rps: f64,
    pub get_p50_ms: f64,
    pub get_p99_ms: f64,
}

/// The whole run.
#[derive(Debug, Clone, Serialize)]
pub struct BenchServeReport {
    pub sizes: Vec<SizeReport>,
    /// Set when the time bound stopped the run before the last size.
    pub stopped_early: Option<String>,
    pub total_secs: f64,
}

fn b64_body(r: &EpisodeRecord) -> Vec<u8> {
    let rows = r.embeddings.as_deref().unwrap_or_default();
    let dim = rows.first().map_or(0, Vec::len);
    let bytes: Vec<u8> = rows
        .iter()
        .flatten()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let rec = EpisodeRecord {
        embeddings: None,
        embeddings_b64: Some(base64::engine::general_purpose::STANDARD.encode(bytes)),
        dtype: Some("f32".into()),
        dim: Some(dim),
        ..r.clone()
    };
    serde_json::to_vec(&rec).unwrap_or_default()
}

/// Runs the benchmark and returns its figures (progress goes to stderr).
pub fn run(args: &BenchServeArgs) -> Result<BenchServeReport, BenchServeError> {
    let t_start = Instant::now();
    let data_dir: PathBuf = std::env::temp_dir().join(format!(
        "urvc-bench-serve-{}-{}",
        std::process::id(),
        t_start.elapsed().as_nanos()
    ));
    let mut cfg = Config::default();
    cfg.server.listen = "127.0.0.1:0".into();
    cfg.server.data_dir = data_dir.clone();
    cfg.server.token = Some("bench".into());
    cfg.engine.threads = args.threads.unwrap_or(0);
    let (ready_tx, ready_rx) = tokio::sync::oneshot::channel();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = std::thread::spawn(move || -> Result<(), String> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .build()
            .map_err(|e| e.to_string())?;
        rt.block_on(urvc::api::serve(
            cfg,
            false,
            async {
                let _ = stop_rx.await;
            },
            Some(ready_tx),
        ))
        .map_err(|e| e.to_string())
    });
    let client_rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let result = client_rt.block_on(async {
        let addr = ready_rx
            .await
            .map_err(|_| BenchServeError::Serve("the server did not start".into()))?;
        drive(args, addr, t_start).await
    });
    let _ = stop_tx.send(());
    let served = server
        .join()
        .map_err(|_| BenchServeError::Serve("server thread panicked".into()))?;
    let _ = std::fs::remove_dir_all(&data_dir);
    served.map_err(BenchServeError::Serve)?;
    result
}

async fn drive(
    args: &BenchServeArgs,
    addr: SocketAddr,
    t_start: Instant,
) -> Result<BenchServeReport, BenchServeError> {
    let max_frames = args.sizes.iter().copied().max().unwrap_or(0);
    let n_eps = max_frames / args.frames.max(1) + args.probe + 2;
    eprintln!(
        "bench serve: generating up to {n_eps} synthetic episodes of ~{} frames × {}-d…",
        args.frames, args.dim
    );
    let records = generate(&SynthConfig {
        episodes: n_eps,
        frames: args.frames,
        dim: args.dim,
        seed: args.seed,
        task: "bench".into(),
        ..SynthConfig::default()
    });
    let deadline = t_start + Duration::from_secs_f64(args.max_secs);
    let mut client = Client::connect(addr, Some("bench".into())).await?;
    let mut next = 0usize;
    let mut frames = 0usize;
    let mut ids: Vec<String> = Vec::new();
    let mut sizes = Vec::new();
    let mut stopped_early = None;
    'sizes: for &target in &args.sizes {
        let fill_to = target.saturating_sub(args.probe * args.frames);
        let t_fill = Instant::now();
        while frames < fill_to && next < records.len() {
            if Instant::now() > deadline {
                stopped_early = Some(format!(
                    "time bound reached while filling to {target} frames"
                ));
                break 'sizes;
            }
            let r = &records[next];
            post(&mut client, r).await?;
            frames += r.embeddings.as_ref().map_or(0, Vec::len);
            ids.push(r.episode_id.clone());
            next += 1;
        }
        eprintln!(
            "bench serve: filled to {frames} frames ({} episodes) in {:.1} s",
            ids.len(),
            t_fill.elapsed().as_secs_f64()
        );
        let mut lat = Vec::with_capacity(args.probe);
        for _ in 0..args.probe {
            let Some(r) = records.get(next) else { break };
            let t0 = Instant::now();
            post(&mut client, r).await?;
            lat.push(t0.elapsed().as_secs_f64() * 1e3);
            frames += r.embeddings.as_ref().map_or(0, Vec::len);
            ids.push(r.episode_id.clone());
            next += 1;
        }
        lat.sort_by(f64::total_cmp);
        let (get_requests, get_rps, get_lat) = get_phase(args, addr, &ids).await?;
        let rep = SizeReport {
            frames,
            episodes: ids.len(),
            dim: args.dim,
            post_n: lat.len(),
            post_p50_ms: quantile(&lat, 0.5).unwrap_or(f64::NAN),
            post_p95_ms: quantile(&lat, 0.95).unwrap_or(f64::NAN),
            post_max_ms: lat.last().copied().unwrap_or(f64::NAN),
            get_connections: args.connections,
            get_requests,
            get_rps,
            get_p50_ms: quantile(&get_lat, 0.5).unwrap_or(f64::NAN),
            get_p99_ms: quantile(&get_lat, 0.99).unwrap_or(f64::NAN),
        };
        eprintln!(
            "bench serve: {} frames: POST→labels p50 {:.1} ms p95 {:.1} ms (n={}); GET labels {:.0} req/s p50 {:.2} ms p99 {:.2} ms ({} conns)",
            rep.frames, rep.post_p50_ms, rep.post_p95_ms, rep.post_n, rep.get_rps, rep.get_p50_ms, rep.get_p99_ms, rep.get_connections
        );
        sizes.push(rep);
    }
    Ok(BenchServeReport {
        sizes,
        stopped_early,
        total_secs: t_start.elapsed().as_secs_f64(),
    })
}

async fn post(client: &mut Client, r: &EpisodeRecord) -> Result<(), BenchServeError> {
    let body = Bytes::from(b64_body(r));
    let (status, answer) = client
        .send("POST", "/v1/episodes", Some("application/json"), body)
        .await?;
    if status >= 300 {
        return Err(BenchServeError::Answer {
            status,
            body: String::from_utf8_lossy(&answer).into_owned(),
        });
    }
    Ok(())
}

/// `connections` clients GETting random episodes' labels for `get_secs`.
async fn get_phase(
    args: &BenchServeArgs,
    addr: SocketAddr,
    ids: &[String],
) -> Result<(u64, f64, Vec<f64>), BenchServeError> {
    let end = Instant::now() + Duration::from_secs_f64(args.get_secs);
    let paths: std::sync::Arc<Vec<String>> = std::sync::Arc::new(
        ids.iter()
            .map(|id| format!("/v1/episodes/{id}/labels"))
            .collect(),
    );
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    for c in 0..args.connections {
        let paths = std::sync::Arc::clone(&paths);
        let seed = args.seed ^ (c as u64).wrapping_mul(0x9e37_79b9);
        tasks.push(tokio::spawn(async move {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let mut client = Client::connect(addr, None).await?;
            let mut lat = Vec::new();
            while Instant::now() < end {
                let p = &paths[rng.random_range(0..paths.len())];
                let t = Instant::now();
                let (status, body) = client.get(p).await?;
                if status != 200 {
                    return Err(BenchServeError::Answer {
                        status,
                        body: String::from_utf8_lossy(&body).into_owned(),
                    });
                }
                lat.push(t.elapsed().as_secs_f64() * 1e3);
            }
            Ok::<_, BenchServeError>(lat)
        }));
    }
    let mut all = Vec::new();
    for t in tasks {
        let lat = t
            .await
            .map_err(|e| BenchServeError::Serve(format!("GET client task: {e}")))??;
        all.extend(lat);
    }
    let secs = t0.elapsed().as_secs_f64();
    all.sort_by(f64::total_cmp);
    let n = all.len() as u64;
    Ok((n, n as f64 / secs, all))
}
