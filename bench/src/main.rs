//! `urvc-bench`: the measurements behind bench/RESULTS.md. Each speed is reported as a ratio
//! against a baseline run in the same process or the same script, because the machines these
//! run on are shared and noisy. Not part of the `urvc` binary: it depends on the product,
//! never the reverse.

use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use urvc::model::Params;

mod agreement;
mod embed;
mod exact;
mod import;
mod options;
mod scale;
mod serve;

use embed::{bench_embed, EmbedBenchConfig};
use exact::{bench_exact, ExactBenchConfig};
use import::{bench_import, ImportBenchConfig};
use options::bench_options;

// The same allocator and settings as the `urvc` binary: `bench scale` measures the writer's
// peak memory, which depends on them.
#[cfg(not(feature = "system-alloc"))]
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "urvc-bench",
    about = "urvc's benchmarks: each speed a ratio against a baseline in the same run"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// A bad argument: exit status 2.
#[derive(Debug)]
struct BadInput(String);

impl std::fmt::Display for BadInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for BadInput {}

#[derive(Subcommand)]
enum Command {
    /// Time, the paper's default and each option beyond it, side by side, on synthetic corpora
    /// with known progress where embeddings are informative, weakly so, or not at all.
    Options {
        #[arg(long, default_value_t = 60)]
        episodes: usize,
        #[arg(long, default_value_t = 100)]
        frames: usize,
        #[arg(long, default_value_t = 128)]
        dim: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// The hnsw engine against exact with the same cap m on one synthetic corpus: recall of
    /// representatives, label error (mean, p99), positive labels that differ, and time, for a
    /// grid of index settings.
    Agreement {
        #[arg(long, default_value_t = 1000)]
        episodes: usize,
        #[arg(long, default_value_t = 150)]
        frames: usize,
        #[arg(long, default_value_t = 768)]
        dim: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The cap m both engines use.
        #[arg(long, default_value_t = urvc::index::DEFAULT_HNSW_TOP_M)]
        top_m: usize,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Only the default index settings (and their f16 row), not the whole grid.
        #[arg(long)]
        quick: bool,
        /// Rows to run instead of the grid, each `NAME:key=value,...` over the default index
        /// settings (`[engine.index]` keys, and `f16=true` to round vectors to f16 first),
        /// e.g. `--variant "radius 0.05:match_radius=0.05"`. Repeatable.
        #[arg(long = "variant")]
        variants: Vec<String>,
    },
    /// Streams a synthetic corpus through the service's write path (in process, one episode
    /// per write): per-episode update time as the corpus grows, total time, peak memory.
    Scale {
        #[arg(long, default_value_t = 10_000)]
        episodes: usize,
        #[arg(long, default_value_t = 150)]
        frames: usize,
        #[arg(long, default_value_t = 768)]
        dim: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// exact, hnsw or auto (as `engine.kind`).
        #[arg(long, value_enum, default_value_t = urvc::index::EngineKind::Hnsw)]
        engine: urvc::index::EngineKind,
        /// The cap m [default: as `engine.top_m`: hnsw 24, auto uncapped until a task
        /// switches, then 24].
        #[arg(long)]
        top_m: Option<usize>,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Components of the graphs' projection.
        #[arg(long, default_value_t = urvc::index::IndexParams::default().proj_dim)]
        proj_dim: usize,
        /// Candidate episodes per query frame.
        #[arg(long, default_value_t = urvc::index::IndexParams::default().episodes_per_query)]
        episodes_per_query: usize,
        /// Every n-th frame of a new episode queries the graphs.
        #[arg(long, default_value_t = urvc::index::IndexParams::default().query_stride)]
        query_stride: usize,
        /// Normalised time around a nominating query frame a pair is matched on (1 = all).
        #[arg(long, default_value_t = urvc::index::IndexParams::default().match_radius)]
        match_radius: f64,
        /// Published versions kept in memory (as `server.keep_versions`; part of the peak).
        #[arg(long, default_value_t = urvc::config::ServerConfig::default().keep_versions)]
        keep_versions: usize,
        /// How the corpus holds its embeddings (`engine.vectors`: f32 or f16).
        #[arg(long, default_value = "f32")]
        vectors: urvc::vectors::Precision,
        /// Further `[engine.index]` keys, `key=value,...` (e.g. `insert_stride=3,links=8`),
        /// applied after the flags above.
        #[arg(long)]
        index: Option<String>,
        /// Directions of the similarity bounds that skip products (`engine.bound_dim`; 0: none).
        #[arg(long, default_value_t = urvc::config::DEFAULT_BOUND_DIM)]
        bound_dim: usize,
        /// A fresh data directory [default: a temporary one, removed after].
        #[arg(long)]
        data_dir: Option<PathBuf>,
        /// Episodes whose labels are audited against exact ones at the end (as `urvc
        /// audit`; 0: none).
        #[arg(long, default_value_t = 16)]
        audit: usize,
    },
    /// The exact engine's GFLOP/s against a plain faer GEMM, and against the O(N²) loop.
    Exact {
        #[arg(long, default_value_t = 150)]
        episodes: usize,
        #[arg(long, default_value_t = 300)]
        frames: usize,
        #[arg(long, default_value_t = 768)]
        dim: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Episodes in the subset the O(N²) loop is timed on (then scaled).
        #[arg(long, default_value_t = 10)]
        naive_episodes: usize,
        /// Threads of the second, threaded run (and of its GEMM baseline).
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    /// A LeRobot dataset's frames decoded and embedded by the import pipeline, against Python
    /// (PyAV decode + onnxruntime, same model, same frames) in the same run: images/s as a
    /// ratio, the decode share, and how busy the cores were.
    Import {
        /// The dataset; default a v3.0 one with one AV1 camera, written for the run.
        #[arg(long)]
        dataset: Option<PathBuf>,
        #[arg(long, default_value_t = 8)]
        episodes: usize,
        /// Frames per episode of the written dataset (at 30 fps).
        #[arg(long, default_value_t = 150)]
        length: usize,
        #[arg(long, default_value_t = 640)]
        width: u32,
        #[arg(long, default_value_t = 480)]
        height: u32,
        /// Frames embedded per second of each episode (0: all).
        #[arg(long, default_value_t = 5.0)]
        fps: f64,
        /// The model; default a ViT-shaped one with random weights (bench/embed/).
        #[arg(long)]
        model: Option<PathBuf>,
        #[arg(long, env = "ORT_DYLIB_PATH")]
        ort_lib: Option<PathBuf>,
        #[arg(long, default_value_t = 16)]
        batch_size: usize,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        #[arg(long, default_value_t = 3)]
        repeats: usize,
    },
    /// The service over loopback: POST→labels-updated latency at growing corpus sizes, and
    /// GET labels throughput and p99 at many connections.
    Serve(serve::BenchServeArgs),
    /// Images/s through the ONNX encoder against Python onnxruntime on the same model and
    /// images (ratio), and the share of decode + resize.
    Embed {
        /// The model; default a ViT-shaped one with random weights (bench/embed/).
        #[arg(long)]
        model: Option<PathBuf>,
        #[arg(long, env = "ORT_DYLIB_PATH")]
        ort_lib: Option<PathBuf>,
        #[arg(long, default_value_t = 64)]
        images: usize,
        #[arg(long, default_value_t = 640)]
        width: u32,
        #[arg(long, default_value_t = 480)]
        height: u32,
        #[arg(long, default_value_t = 16)]
        batch_size: usize,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        #[arg(long, default_value_t = 3)]
        repeats: usize,
    },
}

fn main() -> std::process::ExitCode {
    #[cfg(not(feature = "system-alloc"))]
    urvc::alloc::set_defaults();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
                tracing_subscriber::EnvFilter::new("info,ort=warn,hnsw_rs=warn")
            }),
        )
        .init();
    match run(Cli::parse().command) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            let bad = e.downcast_ref::<BadInput>().is_some();
            eprintln!("urvc-bench: error: {e:#}");
            std::process::ExitCode::from(if bad { 2 } else { 1 })
        }
    }
}

/// Scripts and peers beside this crate (`bench/embed`) and the tests' (`tests/data`).
fn scripts(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

fn run(command: Command) -> Result<()> {
    match command {
        Command::Embed {
            model,
            ort_lib,
            images,
            width,
            height,
            batch_size,
            threads,
            repeats,
        } => {
            let cfg = EmbedBenchConfig {
                model,
                ort_lib,
                images,
                width,
                height,
                batch_size,
                threads,
                repeats,
                scripts: scripts("embed"),
            };
            eprintln!("bench embed: {images} JPEG frames {width}×{height}, batch {batch_size}, {threads} threads …");
            let r = bench_embed(&cfg).map_err(BadInput)?;
            println!("{}", serde_json::to_string_pretty(&r)?);
            eprintln!(
                "model only: urvc {:.1} images/s vs Python onnxruntime {:.1}: ratio {:.2}; end to end {:.1} vs {:.1} images/s (ratio {:.2}), decode + resize {:.0}% of urvc's time",
                r.urvc_model_images_per_s, r.python_model_images_per_s, r.model_ratio,
                r.urvc_end_to_end_images_per_s, r.python_end_to_end_images_per_s, r.end_to_end_ratio,
                100.0 * r.decode_resize_share
            );
            Ok(())
        }
        Command::Import {
            dataset,
            episodes,
            length,
            width,
            height,
            fps,
            model,
            ort_lib,
            batch_size,
            threads,
            repeats,
        } => {
            let cfg = ImportBenchConfig {
                dataset,
                episodes,
                length,
                width,
                height,
                fps,
                model,
                ort_lib,
                batch_size,
                threads,
                repeats,
                embed_scripts: scripts("embed"),
                peer_scripts: scripts("../tests/data"),
            };
            let r = bench_import(&cfg).map_err(BadInput)?;
            println!("{}", serde_json::to_string_pretty(&r)?);
            eprintln!(
                "{} images from {} episodes: urvc {:.1} images/s vs Python (PyAV + onnxruntime) {:.1}: ratio {:.2}; decode + preprocess {:.0}% of urvc's work ({:.0} images/s alone), {:.0}% of Python's; {:.2} cores busy",
                r.images, r.episodes, r.urvc_images_per_s, r.python_images_per_s, r.ratio,
                100.0 * r.urvc_decode_share, r.urvc_decode_images_per_s,
                100.0 * r.python_decode_share, r.urvc_cores_busy
            );
            Ok(())
        }
        Command::Serve(args) => {
            let report = serve::run(&args)?;
            println!("{}", serde_json::to_string_pretty(&report)?);
            Ok(())
        }
        Command::Options {
            episodes,
            frames,
            dim,
            seed,
        } => {
            let rows = bench_options(episodes, frames, dim, seed);
            let f = |x: Option<f64>| x.map_or("–".to_string(), |v| format!("{v:.3}"));
            println!("| regime | variant | Spearman(·, p) | VOC | MAE | neg-adv precision | neg-adv recall | verdict |");
            println!("| --- | --- | --- | --- | --- | --- | --- | --- |");
            for r in &rows {
                println!(
                    "| {} | {} | {} | {} | {:.3} | {} | {} | {} |",
                    r.regime,
                    r.variant,
                    f(r.spearman),
                    f(r.voc),
                    r.mae,
                    f(r.regression_precision),
                    f(r.regression_recall),
                    r.informative.map_or("–".to_string(), |b| {
                        if b { "informative" } else { "not informative" }.to_string()
                    })
                );
            }
            Ok(())
        }
        Command::Agreement {
            episodes,
            frames,
            dim,
            seed,
            top_m,
            threads,
            quick,
            variants: given,
        } => {
            let mut variants = agreement::default_variants();
            if quick {
                variants.truncate(2);
            }
            if !given.is_empty() {
                variants = given
                    .iter()
                    .map(|v| agreement::parse_variant(v))
                    .collect::<Result<_, _>>()
                    .map_err(|e| anyhow::anyhow!("--variant: {e}"))?;
            }
            let cfg = agreement::AgreementConfig {
                episodes,
                frames,
                dim,
                seed,
                params: Params {
                    top_m: Some(top_m),
                    ..Params::default()
                },
                threads,
                variants,
            };
            let r = agreement::bench_agreement(&cfg, &mut |what| {
                eprintln!("bench agreement: {episodes} episodes × {frames} frames × {dim}-d, m = {top_m}: {what} …");
            });
            println!("{}", serde_json::to_string_pretty(&r)?);
            eprintln!(
                "exact: {:.1} s, {} episode pairs",
                r.exact_seconds, r.exact_pairs
            );
            eprintln!("| variant | time vs exact | pairs matched | recall of representatives | MAE | p99 |Δĝ| | max |Δĝ| | positive labels differing |");
            eprintln!("| --- | --- | --- | --- | --- | --- | --- | --- |");
            for row in &r.rows {
                eprintln!(
                    "| {} | {:.3} | {:.3} | {:.4} | {:.5} | {:.4} | {:.4} | {:.4} |",
                    row.variant,
                    row.time_ratio,
                    row.pairs_share,
                    row.recall,
                    row.mae,
                    row.p99_abs_error,
                    row.max_abs_error,
                    row.positive_differs
                );
            }
            Ok(())
        }
        Command::Scale {
            episodes,
            frames,
            dim,
            seed,
            engine,
            top_m,
            threads,
            proj_dim,
            episodes_per_query,
            query_stride,
            match_radius,
            keep_versions,
            vectors,
            index,
            bound_dim,
            data_dir,
            audit,
        } => {
            let mut ec = urvc::config::EngineConfig {
                kind: engine,
                top_m,
                ..urvc::config::EngineConfig::default()
            };
            ec.index.proj_dim = proj_dim;
            ec.index.episodes_per_query = episodes_per_query;
            ec.index.query_stride = query_stride;
            ec.index.match_radius = match_radius;
            if let Some(extra) = index {
                let (over, f16) = agreement::apply_settings(ec.index, &extra)
                    .map_err(|e| BadInput(format!("--index: {e}")))?;
                if f16 {
                    return Err(BadInput(
                        "--index: use --vectors f16 to hold vectors in f16".into(),
                    )
                    .into());
                }
                ec.index = over;
            }
            let tmp;
            let a_data_dir_was_given = data_dir.is_some();
            let dir = match data_dir {
                Some(d) => d,
                None => {
                    tmp = std::env::temp_dir()
                        .join(format!("urvc-bench-scale-{}", std::process::id()));
                    tmp.clone()
                }
            };
            let cfg = scale::ScaleConfig {
                episodes,
                frames,
                dim,
                seed,
                params: ec.params(),
                engine: ec.engine(),
                threads,
                checkpoints: vec![100, 300, 1000, 2000, 3000, 5000, 10_000, 30_000],
                window: 50,
                keep_versions: keep_versions.max(1),
                vectors,
                bound_dim,
                data_dir: dir.clone(),
                audit,
            };
            let bar = ProgressBar::new(episodes as u64).with_style(
                ProgressStyle::with_template(
                    "bench scale [{bar:30}] {pos}/{len} episodes, {elapsed} elapsed, eta {eta}",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            let r = scale::bench_scale(&cfg, &mut |d| bar.set_position(d as u64));
            bar.finish_and_clear();
            // Only the directory made here; one the user named is theirs to keep.
            if a_data_dir_was_given {
                eprintln!("urvc: the corpus stays in {}", dir.display());
            } else {
                let _ = std::fs::remove_dir_all(&dir);
            }
            let r = r.map_err(BadInput)?;
            println!("{}", serde_json::to_string_pretty(&r)?);
            eprintln!("| episodes | frames | engine | elapsed (s) | update p50 (ms) | p95 (ms) | max (ms) | peak RSS (MiB) | raw f16 (MiB) |");
            eprintln!("| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
            for p in &r.points {
                eprintln!(
                    "| {} | {} | {} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} |",
                    p.episodes,
                    p.frames,
                    p.engine,
                    p.elapsed_seconds,
                    p.update_p50_ms,
                    p.update_p95_ms,
                    p.update_max_ms,
                    p.peak_rss_mib,
                    p.raw_f16_mib
                );
            }
            eprintln!(
                "total {:.0} s; peak RSS {:.0} MiB = {:.2} × the raw f16 vectors; shutdown {:.1} s, restart {:.1} s",
                r.total_seconds, r.peak_rss_mib, r.memory_ratio, r.shutdown_seconds, r.restart_seconds
            );
            if let Some(p) = r.restart_peak_rss_mib {
                eprintln!(
                    "restart peak RSS {p:.0} MiB = {:.2} × the raw f16 vectors ({:.0} MiB resident when it began)",
                    p / r.raw_f16_mib.max(1e-9),
                    r.rss_before_restart_mib
                );
            }
            if let Some(a) = &r.audit {
                eprintln!(
                    "audit ({} episodes, {} frames, {:.0} s): |served − exact| mean {:.5}, p99 {:.4}, max {:.4}, share > 0.01 {:.4}",
                    a.episodes_audited, a.frames_audited, a.seconds, a.mae, a.p99_abs_error, a.max_abs_error, a.share_over_0_01
                );
            }
            Ok(())
        }
        Command::Exact {
            episodes,
            frames,
            dim,
            seed,
            naive_episodes,
            threads,
        } => {
            let cfg = ExactBenchConfig {
                episodes,
                frames,
                dim,
                seed,
                naive_episodes,
                params: Params::default(),
                threads,
            };
            eprintln!("bench exact: {episodes} episodes × {frames} frames × {dim}-d …");
            let r = bench_exact(&cfg);
            println!("{}", serde_json::to_string_pretty(&r)?);
            eprintln!(
                "1 thread: correction {:.1} GFLOP/s (in-band only) vs plain GEMM {:.1} GFLOP/s: ratio {:.2}; {:.0}× faster than the O(N²) loop",
                r.correction_gflops, r.gemm_gflops, r.ratio, r.speedup_over_naive
            );
            eprintln!(
                "{} threads: correction {:.1} GFLOP/s vs plain GEMM {:.1} GFLOP/s: ratio {:.2} (labels identical: {})",
                r.threads, r.threaded_gflops, r.gemm_threaded_gflops, r.threaded_ratio, r.threaded_labels_identical
            );
            Ok(())
        }
    }
}
