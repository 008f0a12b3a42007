//! Measurements behind `urvc-bench …`. Every speed is reported beside a baseline run in the
//! same process, as a ratio, because these machines are shared and noisy.

use std::time::Instant;

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
use serde::Serialize;

use urvc::correct::{correct_task, RunOptions};
use urvc::model::{validate, Episode, Params};
use urvc::synth::{generate, SynthConfig};

/// Parameters of `urvc-bench exact`.
#[derive(Debug, Clone)]
pub struct ExactBenchConfig {
    pub episodes: usize,
    pub frames: usize,
    pub dim: usize,
    pub seed: u64,
    /// Episodes in the subset the plain O(N²) loop is timed on.
    pub naive_episodes: usize,
    pub params: Params,
    /// Threads of the second, threaded run.
    pub threads: usize,
}

/// What `urvc-bench exact` measured.
#[derive(Debug, Clone, Serialize)]
pub struct ExactBenchReport {
    pub episodes: usize,
    pub frames: usize,
    pub dim: usize,
    pub correction_seconds: f64,
    /// In-band pairs × 2·D over the correction's wall time.
    pub correction_gflops: f64,
    /// Similarities computed (band + tile overhang) per in-band pair.
    pub overhang: f64,
    pub gemm_shape: (usize, usize, usize),
    pub gemm_repeats: usize,
    pub gemm_gflops: f64,
    /// correction_gflops / gemm_gflops (both on one thread).
    pub ratio: f64,
    pub threads: usize,
    pub threaded_seconds: f64,
    pub threaded_gflops: f64,
    /// The same plain GEMM on `threads` threads.
    pub gemm_threaded_gflops: f64,
    /// threaded_gflops / gemm_threaded_gflops.
    pub threaded_ratio: f64,
    /// Whether the threaded run gave bit-identical labels.
    pub threaded_labels_identical: bool,
    /// The pair products' implementation that ran (`Avx512` or `Gemm`).
    pub kernel: String,
    /// The 1-thread ratio again, from the time the benchmarking thread spent on a CPU rather
    /// than wall time (Linux; absent elsewhere): it does not move when other processes take
    /// turns on the core, which wall time on a shared machine does.
    pub cpu_ratio: Option<f64>,
    pub naive_episodes: usize,
    pub naive_seconds: f64,
    /// The naive loop's time scaled to the full corpus by the count of in-band pairs.
    pub naive_scaled_seconds: f64,
    /// naive_scaled_seconds / correction_seconds.
    pub speedup_over_naive: f64,
}

/// Builds a validated synthetic corpus for the benchmarks.
pub fn synth_corpus(episodes: usize, frames: usize, dim: usize, seed: u64) -> Vec<Episode> {
    let cfg = SynthConfig {
        episodes,
        frames,
        dim,
        seed,
        speed_jitter: 0.0,
        ..SynthConfig::default()
    };
    generate(&cfg)
        .into_iter()
        .filter_map(|r| validate(r).ok())
        .collect()
}

/// The plain reference loop: for every frame, every other episode, every in-band frame.
/// Returns the corrected labels per episode; its time is the baseline the engine is held to.
pub fn naive_correct(episodes: &[&Episode], params: &Params) -> Vec<Vec<f64>> {
    let g: Vec<Vec<f64>> = episodes.iter().map(|e| e.time_labels()).collect();
    let mut out = Vec::with_capacity(episodes.len());
    for (a, ea) in episodes.iter().enumerate() {
        let mut corrected = Vec::with_capacity(ea.len());
        for i in 0..ea.len() {
            let (mut sum, mut count) = (0.0, 0usize);
            for (b, eb) in episodes.iter().enumerate() {
                if a == b {
                    continue;
                }
                let mut best: Option<(f64, f64, usize)> = None;
                for j in 0..eb.len() {
                    let dg = (g[b][j] - g[a][i]).abs();
                    if dg > params.tau {
                        continue;
                    }
                    let s: f64 = ea
                        .frame(i)
                        .iter()
                        .zip(eb.frame(j).iter())
                        .map(|(x, y)| f64::from(*x) * f64::from(*y))
                        .sum();
                    if best.is_none_or(|(bs, bdg, _)| s > bs || (s == bs && dg < bdg)) {
                        best = Some((s, dg, j));
                    }
                }
                if let Some((s, _, j)) = best {
                    if s >= params.rho {
                        sum += g[b][j];
                        count += 1;
                    }
                }
            }
            corrected.push(if count == 0 {
                g[a][i]
            } else {
                sum / count as f64
            });
        }
        out.push(corrected);
    }
    out
}

/// Seconds the calling thread has spent on a CPU, where the OS reports it
/// (`/proc/thread-self/schedstat`, nanoseconds).
fn thread_cpu_seconds() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: f64 = s.split_whitespace().next()?.parse().ok()?;
    Some(ns / 1e9)
}

/// GFLOP/s of a plain faer GEMM `(m×k)·(k×n)`, repeated: by wall time, and (single-threaded
/// only) by the calling thread's CPU time.
fn plain_gemm_timed(m: usize, n: usize, k: usize, repeats: usize, par: Par) -> (f64, Option<f64>) {
    let a = Mat::<f32>::from_fn(m, k, |i, j| ((i * 7 + j * 3) % 17) as f32 * 0.01);
    let b = Mat::<f32>::from_fn(k, n, |i, j| ((i * 5 + j * 11) % 13) as f32 * 0.01);
    let mut c = Mat::<f32>::zeros(m, n);
    matmul(&mut c, Accum::Replace, &a, &b, 1.0f32, par); // warm-up
    let (t, cpu) = (Instant::now(), thread_cpu_seconds());
    for _ in 0..repeats {
        matmul(&mut c, Accum::Replace, &a, &b, 1.0f32, par);
    }
    let secs = t.elapsed().as_secs_f64();
    let cpu_secs = cpu.zip(thread_cpu_seconds()).map(|(a, b)| b - a);
    let flops = 2.0 * (m * n * k) as f64 * repeats as f64;
    (flops / secs / 1e9, cpu_secs.map(|c| flops / c / 1e9))
}

/// GFLOP/s of a plain single-threaded faer GEMM `(m×k)·(k×n)`, repeated.
pub fn plain_gemm_gflops(m: usize, n: usize, k: usize, repeats: usize, par: Par) -> f64 {
    let a = Mat::<f32>::from_fn(m, k, |i, j| ((i * 7 + j * 3) % 17) as f32 * 0.01);
    let b = Mat::<f32>::from_fn(k, n, |i, j| ((i * 5 + j * 11) % 13) as f32 * 0.01);
    let mut c = Mat::<f32>::zeros(m, n);
    matmul(&mut c, Accum::Replace, &a, &b, 1.0f32, par); // warm-up
    let t = Instant::now();
    for _ in 0..repeats {
        matmul(&mut c, Accum::Replace, &a, &b, 1.0f32, par);
    }
    let secs = t.elapsed().as_secs_f64();
    (2.0 * (m * n * k) as f64 * repeats as f64) / secs / 1e9
}

/// Runs `urvc-bench exact`.
pub fn bench_exact(cfg: &ExactBenchConfig) -> ExactBenchReport {
    let corpus = synth_corpus(cfg.episodes, cfg.frames, cfg.dim, cfg.seed);
    let refs: Vec<&Episode> = corpus.iter().collect();
    let frames: usize = corpus.iter().map(Episode::len).sum();

    // The baseline: one GEMM shape the size of a large tile, repeated to the same FLOP count
    // as the correction, half before and half after it, so both see the same machine.
    let flops = refs
        .iter()
        .enumerate()
        .flat_map(|(a, ea)| refs[a + 1..].iter().map(move |eb| (ea, eb)))
        .map(|(ea, eb)| {
            urvc::correct::exact::band_pair_count(
                &ea.time_labels(),
                &eb.time_labels(),
                cfg.params.tau,
            )
        })
        .sum::<u64>() as f64
        * 2.0
        * cfg.dim as f64;
    let (m, n, k) = (1024, 1024, cfg.dim);
    let repeats = ((flops / (2.0 * (m * n * k) as f64)).round() as usize).clamp(2, 400);
    let bracket = |par: Par| plain_gemm_gflops(m, n, k, repeats / 2, par);
    let timed = |opts: RunOptions| {
        let t = Instant::now();
        let r = correct_task(
            "bench",
            &refs,
            &cfg.params,
            opts,
            &urvc::correct::AllPairs,
            &mut |_| {},
        );
        (t.elapsed().as_secs_f64(), r)
    };

    let before = plain_gemm_timed(m, n, k, repeats / 2, Par::Seq);
    // One thread: the pairs are matched on this very thread, so its CPU time is theirs.
    let cpu = thread_cpu_seconds();
    let (correction_seconds, res) = timed(RunOptions::default());
    let correction_cpu = cpu.zip(thread_cpu_seconds()).map(|(a, b)| b - a);
    let after = plain_gemm_timed(m, n, k, repeats / 2, Par::Seq);
    let gemm_gflops = (before.0 + after.0) / 2.0;
    let correction_gflops = flops / correction_seconds / 1e9;
    let cpu_ratio = match (correction_cpu, before.1, after.1) {
        (Some(c), Some(x), Some(y)) => Some(flops / c / 1e9 / ((x + y) / 2.0)),
        _ => None,
    };

    let par = Par::rayon(cfg.threads);
    let before = bracket(par);
    let (threaded_seconds, res_t) = timed(RunOptions {
        threads: cfg.threads,
        ..RunOptions::default()
    });
    let gemm_threaded_gflops = (before + bracket(par)) / 2.0;
    let same = res_t.labels == res.labels;
    let threaded_gflops = flops / threaded_seconds / 1e9;

    let sub = &refs[..cfg.naive_episodes.min(refs.len())];
    let t = Instant::now();
    let _ = naive_correct(sub, &cfg.params);
    let naive_seconds = t.elapsed().as_secs_f64();
    let sub_res = correct_task(
        "bench",
        sub,
        &cfg.params,
        RunOptions::default(),
        &urvc::correct::AllPairs,
        &mut |_| {},
    );
    let scale = res.work.band_pairs as f64 / sub_res.work.band_pairs.max(1) as f64;
    let naive_scaled_seconds = naive_seconds * scale;

    ExactBenchReport {
        episodes: cfg.episodes,
        frames,
        dim: cfg.dim,
        correction_seconds,
        correction_gflops,
        overhang: res.work.computed_pairs as f64 / res.work.band_pairs.max(1) as f64,
        gemm_shape: (m, n, k),
        gemm_repeats: repeats,
        gemm_gflops,
        ratio: correction_gflops / gemm_gflops,
        threads: cfg.threads,
        threaded_seconds,
        threaded_gflops,
        gemm_threaded_gflops,
        threaded_ratio: threaded_gflops / gemm_threaded_gflops,
        threaded_labels_identical: same,
        kernel: format!("{:?}", urvc::correct::kernel::Kernel::detect()),
        cpu_ratio,
        naive_episodes: sub.len(),
        naive_seconds,
        naive_scaled_seconds,
        speedup_over_naive: naive_scaled_seconds / correction_seconds,
    }
}
