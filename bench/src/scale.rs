//! `urvc-bench scale`: streams a synthetic corpus through the service's own write path (the
//! store, the single writer, the engine, the published snapshots), in process, one episode
//! per write as rigs send them, and reports the per-episode update time as the corpus grows,
//! the total wall time and the peak memory against the raw f16 size of the vectors.
//!
//! In process rather than over HTTP: the HTTP layer adds a constant per request (measured by
//! `urvc-bench serve`) and would double the memory of a 1.5 M-frame corpus in the generator.

use std::time::Instant;

use serde::Serialize;
use urvc::correct::metrics::quantile;

use urvc::corpus::{self, CorpusOptions};
use urvc::index::Engine;
use urvc::model::{validate, Params};
use urvc::store::Store;
use urvc::synth::{generate_iter, SynthConfig};

/// Parameters of `urvc-bench scale`.
#[derive(Debug, Clone)]
pub struct ScaleConfig {
    pub episodes: usize,
    pub frames: usize,
    pub dim: usize,
    pub seed: u64,
    pub params: Params,
    pub engine: Engine,
    pub threads: usize,
    /// Corpus sizes (episodes) at which a point of the curve is taken.
    pub checkpoints: Vec<usize>,
    /// Updates per curve point (the last ones before each checkpoint).
    pub window: usize,
    /// Published versions the corpus keeps (`server.keep_versions`).
    pub keep_versions: usize,
    /// How the corpus holds its embeddings (`engine.vectors`).
    pub vectors: urvc::vectors::Precision,
    /// Directions of the similarity bounds (`engine.bound_dim`).
    pub bound_dim: usize,
    pub data_dir: std::path::PathBuf,
    /// Episodes whose served labels are audited against exact ones at the end (0: none).
    pub audit: usize,
}

/// One point of the curve.
#[derive(Debug, Clone, Serialize)]
pub struct ScalePoint {
    pub episodes: usize,
    pub frames: usize,
    pub elapsed_seconds: f64,
    pub update_p50_ms: f64,
    pub update_p95_ms: f64,
    pub update_max_ms: f64,
    pub engine: String,
    pub peak_rss_mib: f64,
    pub raw_f16_mib: f64,
}

/// What `urvc-bench scale` measured.
#[derive(Debug, Clone, Serialize)]
pub struct ScaleReport {
    pub episodes: usize,
    pub frames: usize,
    pub dim: usize,
    pub total_seconds: f64,
    pub points: Vec<ScalePoint>,
    pub peak_rss_mib: f64,
    pub raw_f16_mib: f64,
    /// peak RSS / raw f16 vectors.
    pub memory_ratio: f64,
    /// Stopping the writer: finishing the queue and writing the shutdown checkpoint (hnsw).
    pub shutdown_seconds: f64,
    /// A restart on the same directory until labels can be served, with the saved labels
    /// file removed so that the hnsw state must be loaded from the checkpoint (or, with the
    /// exact engine, recomputed from the store).
    pub restart_seconds: f64,
    /// The resident peak of the restart alone, MiB: from after the shutdown (the peak reset,
    /// see [`reset_peak_rss`]) until the restarted corpus can serve. `None` where the kernel
    /// would not reset the peak. It includes what was still resident when the restart began
    /// (`rss_before_restart_mib`): what the allocator kept of the first corpus, and the
    /// process's own code and stacks.
    pub restart_peak_rss_mib: Option<f64>,
    /// The resident set after the shutdown, before the restart (VmRSS), MiB.
    pub rss_before_restart_mib: f64,
    /// The restarted corpus's labels against exact ones on a sample of episodes
    /// ([`urvc::audit`]), after the peak was read.
    pub audit: Option<urvc::audit::TaskAudit>,
}

/// The process's peak resident set (VmHWM), MiB; 0 where /proc is not readable.
pub fn peak_rss_mib() -> f64 {
    status_mib("VmHWM:")
}

/// The process's resident set now (VmRSS), MiB; 0 where /proc is not readable.
pub fn rss_mib() -> f64 {
    status_mib("VmRSS:")
}

/// A `kB` line of `/proc/self/status`, in MiB (0 where it cannot be read).
fn status_mib(key: &str) -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with(key))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// Resets the process's peak resident set to what is resident now (Linux ≥ 4.0: `5` written
/// to `/proc/self/clear_refs`); false where that is refused.
pub fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// Runs the stream. `progress(done)` after each episode.
pub fn bench_scale(
    cfg: &ScaleConfig,
    progress: &mut dyn FnMut(usize),
) -> Result<ScaleReport, String> {
    let opened = Store::open_at(&cfg.data_dir, cfg.vectors).map_err(|e| e.to_string())?;
    if !opened.episodes.is_empty() {
        return Err(format!(
            "{} is not empty: bench scale needs a fresh data directory",
            cfg.data_dir.display()
        ));
    }
    let opts = CorpusOptions {
        params: cfg.params,
        threads: cfg.threads,
        keep_versions: cfg.keep_versions,
        engine: cfg.engine,
        checkpoint_every: 0,
        vectors: cfg.vectors,
        bound_dim: cfg.bound_dim,
    };
    let (handle, writer, _) = corpus::start(opened, opts).map_err(|e| e.to_string())?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| e.to_string())?;
    let synth = SynthConfig {
        episodes: cfg.episodes,
        frames: cfg.frames,
        dim: cfg.dim,
        seed: cfg.seed,
        speed_jitter: 0.0,
        ..SynthConfig::default()
    };
    // The episodes are generated and validated on a thread of their own, one ahead of the
    // writer, as rigs produce theirs while the service works: the stream's wall time is then
    // the service's, not the generator's.
    let (tx, rx) = std::sync::mpsc::sync_channel(1);
    let producer = std::thread::spawn(move || {
        for rec in generate_iter(&synth) {
            if tx.send(validate(rec).map_err(|e| e.to_string())).is_err() {
                break;
            }
        }
    });
    let t0 = Instant::now();
    let mut times: Vec<f64> = Vec::with_capacity(cfg.episodes);
    let mut frames = 0usize;
    let mut points = Vec::new();
    for (i, made) in rx.iter().enumerate() {
        let e = made?;
        frames += e.len();
        let t = Instant::now();
        rt.block_on(handle.ingest(vec![(e, None)]))
            .map_err(|e| e.to_string())?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
        let done = i + 1;
        progress(done);
        if cfg.checkpoints.contains(&done) || done == cfg.episodes {
            let from = done.saturating_sub(cfg.window.max(1));
            let mut w: Vec<f64> = times[from..].to_vec();
            w.sort_by(f64::total_cmp);
            let snap = handle.latest();
            let engine = snap
                .tasks
                .values()
                .next()
                .and_then(|t| t.stats.engine.clone())
                .unwrap_or_default();
            let point = ScalePoint {
                episodes: done,
                frames,
                elapsed_seconds: t0.elapsed().as_secs_f64(),
                update_p50_ms: quantile(&w, 0.5).unwrap_or(0.0),
                update_p95_ms: quantile(&w, 0.95).unwrap_or(0.0),
                update_max_ms: w.last().copied().unwrap_or(0.0),
                engine,
                peak_rss_mib: peak_rss_mib(),
                raw_f16_mib: (frames * cfg.dim * 2) as f64 / (1024.0 * 1024.0),
            };
            tracing::info!(
                episodes = point.episodes,
                elapsed_s = format!("{:.0}", point.elapsed_seconds),
                p50_ms = format!("{:.0}", point.update_p50_ms),
                p95_ms = format!("{:.0}", point.update_p95_ms),
                rss_mib = format!("{:.0}", point.peak_rss_mib),
                engine = %point.engine,
                "bench scale checkpoint"
            );
            points.push(point);
        }
    }
    let total_seconds = t0.elapsed().as_secs_f64();
    if producer.join().is_err() {
        return Err("the episode generator panicked".into());
    }
    let t = Instant::now();
    drop(handle);
    let _ = writer.join();
    let shutdown_seconds = t.elapsed().as_secs_f64();
    let peak = peak_rss_mib();
    let _ = std::fs::remove_file(cfg.data_dir.join("labels-at-shutdown.json"));
    let rss_before_restart_mib = rss_mib();
    let reset = reset_peak_rss();
    let t = Instant::now();
    let opened = Store::open_at(&cfg.data_dir, cfg.vectors).map_err(|e| e.to_string())?;
    let (handle, writer, _) = corpus::start(opened, opts).map_err(|e| e.to_string())?;
    let restart_seconds = t.elapsed().as_secs_f64();
    let restart_peak_rss_mib = reset.then(peak_rss_mib);
    let audit = if cfg.audit > 0 {
        let snap = handle.latest();
        snap.tasks
            .values()
            .next()
            .map(|t| urvc::audit::audit_task(t, &t.stats.task.params, cfg.audit, cfg.threads))
            .transpose()
            .map_err(|e| e.to_string())?
    } else {
        None
    };
    drop(handle);
    let _ = writer.join();
    let raw = (frames * cfg.dim * 2) as f64 / (1024.0 * 1024.0);
    Ok(ScaleReport {
        episodes: cfg.episodes,
        frames,
        dim: cfg.dim,
        total_seconds,
        points,
        peak_rss_mib: peak,
        raw_f16_mib: raw,
        memory_ratio: peak / raw.max(1e-9),
        shutdown_seconds,
        restart_seconds,
        restart_peak_rss_mib,
        rss_before_restart_mib,
        audit,
    })
}
