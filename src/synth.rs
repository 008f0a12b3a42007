//! Synthetic corpora with known ground-truth progress, seeded and deterministic.
//!
//! Each episode has a latent progress curve `p(t)` from 0 to 1 that mostly rises but sometimes
//! stalls (flat stretches) and slips (a drop that must be redone), at its own speed (so its
//! length varies). A frame's embedding is
//!
//! ```text
//! f = normalise( w · φ(p) + a · A_e + c · C + σ · ε )
//! ```
//!
//! where `φ` is a smooth random curve through embedding space shared by the task (a sum of a
//! few random sinusoids in `p`, of unit mean square), `A_e` a per-episode appearance offset
//! (lighting, garment colour), `C` a unit vector common to the task (the scene), `ε` per-frame
//! noise, and `w`, `a`, `c`, `σ` the knobs [`SynthConfig::progress_weight`],
//! [`SynthConfig::appearance`], [`SynthConfig::shared`], [`SynthConfig::noise`].
//!
//! How to get the regime you want:
//! - *time is a good proxy*: `slip_rate = 0`, `stall_rate = 0`, `speed_jitter = 0`: progress is
//!   then `g` up to subsampling, and UR-VC should change little.
//! - *time is a bad proxy*: raise `slip_rate`, `stall_rate` and `speed_jitter` (the defaults
//!   already do): `g` keeps rising through slips and stalls, and speeds differ.
//! - *embeddings informative of progress*: `progress_weight` large against `appearance` and
//!   `noise` (the default 1.0 vs 0.25 and 0.15 gives same-progress cross-episode cosine ≈ 0.92).
//! - *embeddings uninformative*: `progress_weight = 0`: similarity then says nothing of
//!   progress. With a large `shared` (e.g. 3) every pair of frames is also above ρ, the
//!   failure the diagnostics exist for: coverage near 100%, and the correction averages
//!   time labels.
//! - *weakly informative*: a large `shared` with a small `progress_weight` (e.g. 3 and 0.3):
//!   cosine ≥ 0.95 everywhere, with progress a small part of it (a cube a few pixels wide).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::model::EpisodeRecord;

/// The knobs of a synthetic corpus. Every field has a documented default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SynthConfig {
    /// Number of episodes (default 50).
    pub episodes: usize,
    /// Mean stored frames per episode at nominal speed (default 150).
    pub frames: usize,
    /// Embedding dimension (default 768, SigLIP-2 base).
    pub dim: usize,
    /// Seed: the same config and seed give the same corpus, bit for bit (default 0).
    pub seed: u64,
    /// Task name written into every episode (default "default").
    pub task: String,
    /// Episode speed varies uniformly in `[1 − j, 1 + j]`; slower episodes have more frames
    /// (default 0.3).
    pub speed_jitter: f64,
    /// Expected slips per episode: progress drops and is redone (default 0.8).
    pub slip_rate: f64,
    /// Mean size of a slip, in progress units (default 0.15).
    pub slip_size: f64,
    /// Expected stalls per episode: progress stays flat (default 0.8).
    pub stall_rate: f64,
    /// Mean stall length as a share of the episode (default 0.08).
    pub stall_len: f64,
    /// Weight `w` of the progress-driven part of the embedding (default 1.0).
    pub progress_weight: f64,
    /// Scale `a` of the per-episode appearance offset (default 0.25).
    pub appearance: f64,
    /// Scale `σ` of per-frame noise (default 0.15).
    pub noise: f64,
    /// Weight `c` of a unit vector shared by every frame of the task (a common scene;
    /// default 0). Large values make every pair of frames similar whatever their progress.
    pub shared: f64,
    /// Keep every `s`-th recorded frame; `frame_index` and `num_frames` describe the
    /// recording (default 1).
    pub frame_step: usize,
    /// Write `progress_true` into each episode (default true).
    pub with_truth: bool,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            episodes: 50,
            frames: 150,
            dim: 768,
            seed: 0,
            task: crate::model::DEFAULT_TASK.to_string(),
            speed_jitter: 0.3,
            slip_rate: 0.8,
            slip_size: 0.15,
            stall_rate: 0.8,
            stall_len: 0.08,
            progress_weight: 1.0,
            appearance: 0.25,
            noise: 0.15,
            shared: 0.0,
            frame_step: 1,
            with_truth: true,
        }
    }
}

/// Number of sinusoid pairs in the progress curve `φ`.
const COMPONENTS: usize = 6;

/// The task's shared curve `φ(p)`: `Σ_c cos(ω_c p + θ_c) u_c + sin(ω_c p + θ_c) v_c`.
struct ProgressCurve {
    omega: Vec<f64>,
    phase: Vec<f64>,
    u: Vec<Vec<f64>>,
    v: Vec<Vec<f64>>,
}

impl ProgressCurve {
    fn new(rng: &mut ChaCha8Rng, dim: usize) -> Self {
        let scale = 1.0 / ((COMPONENTS * dim) as f64).sqrt();
        let gauss = |rng: &mut ChaCha8Rng| -> Vec<f64> {
            (0..dim)
                .map(|_| StandardNormal.sample(rng))
                .map(|x: f64| x * scale)
                .collect()
        };
        let u = (0..COMPONENTS).map(|_| gauss(rng)).collect();
        let v = (0..COMPONENTS).map(|_| gauss(rng)).collect();
        ProgressCurve {
            omega: (0..COMPONENTS)
                .map(|_| rng.random_range(1.5..4.5) * std::f64::consts::PI)
                .collect(),
            phase: (0..COMPONENTS)
                .map(|_| rng.random_range(0.0..std::f64::consts::TAU))
                .collect(),
            u,
            v,
        }
    }

    fn at(&self, p: f64, out: &mut [f64]) {
        out.iter_mut().for_each(|x| *x = 0.0);
        for c in 0..COMPONENTS {
            let t = self.omega[c] * p + self.phase[c];
            let (s, co) = t.sin_cos();
            for (d, x) in out.iter_mut().enumerate() {
                *x += co * self.u[c][d] + s * self.v[c][d];
            }
        }
    }
}

/// A latent progress curve of `n` recorded frames: rising, with stalls and slips, ending at 1.
fn progress_curve(rng: &mut ChaCha8Rng, n: usize, cfg: &SynthConfig) -> Vec<f64> {
    let n = n.max(1);
    let mut rate = vec![1.0f64; n];
    for r in rate.iter_mut() {
        *r = rng.random_range(0.5..1.5);
    }
    // Stalls: flat stretches.
    let stalls = poisson(rng, cfg.stall_rate);
    for _ in 0..stalls {
        let len = ((cfg.stall_len * rng.random_range(0.5..1.5)) * n as f64).round() as usize;
        let start = rng.random_range(0..n);
        for r in rate.iter_mut().skip(start).take(len) {
            *r = 0.0;
        }
    }
    let total: f64 = rate.iter().sum::<f64>().max(1e-9);
    let mut inc: Vec<f64> = rate.iter().map(|r| r / total).collect();
    // Slips: a drop over a few frames, whose loss is made up by faster progress afterwards.
    let slips = poisson(rng, cfg.slip_rate);
    for _ in 0..slips {
        if n < 8 {
            break;
        }
        let size = cfg.slip_size * rng.random_range(0.5..1.5);
        let start = rng.random_range(n / 8..n - n / 8);
        let len = (n / 40).max(1);
        for x in &mut inc[start..(start + len).min(n)] {
            *x -= size / len as f64;
        }
        let after = n - (start + len).min(n);
        if after > 0 {
            for x in inc.iter_mut().skip(start + len) {
                *x += size / after as f64;
            }
        }
    }
    let mut p = Vec::with_capacity(n);
    let mut acc = 0.0f64;
    for x in inc {
        acc = (acc + x).clamp(0.0, 1.0);
        p.push(acc);
    }
    if let Some(last) = p.last_mut() {
        *last = 1.0;
    }
    p
}

fn poisson(rng: &mut ChaCha8Rng, mean: f64) -> usize {
    if mean <= 0.0 {
        return 0;
    }
    // Knuth's method: means here are small.
    let l = (-mean).exp();
    let (mut k, mut p) = (0usize, 1.0f64);
    loop {
        p *= rng.random::<f64>();
        if p <= l {
            return k;
        }
        k += 1;
    }
}

/// Generates a corpus. Episode ids are `synth-<seed>-<index>`.
pub fn generate(cfg: &SynthConfig) -> Vec<EpisodeRecord> {
    generate_iter(cfg).collect()
}

/// [`generate`], one episode at a time (the same episodes, for corpora too big to hold).
pub fn generate_iter(cfg: &SynthConfig) -> impl Iterator<Item = EpisodeRecord> {
    let cfg = cfg.clone();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let dim = cfg.dim.max(1);
    let curve = ProgressCurve::new(&mut rng, dim);
    let shared: Vec<f64> = {
        let v: Vec<f64> = (0..dim).map(|_| StandardNormal.sample(&mut rng)).collect();
        let n = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
        v.into_iter().map(|x| cfg.shared * x / n).collect()
    };
    let step = cfg.frame_step.max(1);
    let mut phi = vec![0.0f64; dim];
    (0..cfg.episodes).map(move |e| {
        let cfg = &cfg;
        let speed = 1.0 + cfg.speed_jitter * rng.random_range(-1.0..=1.0);
        let stored = ((cfg.frames.max(1) as f64) / speed.max(0.05)).round() as usize;
        let recorded = stored.max(1) * step;
        let p = progress_curve(&mut rng, recorded, cfg);
        let app_scale = cfg.appearance / (dim as f64).sqrt();
        let appearance: Vec<f64> = (0..dim)
            .map(|_| StandardNormal.sample(&mut rng))
            .map(|x: f64| x * app_scale)
            .collect();
        let noise_scale = cfg.noise / (dim as f64).sqrt();
        let frame_index: Vec<u64> = (0..recorded).step_by(step).map(|k| k as u64).collect();
        let mut embeddings = Vec::with_capacity(frame_index.len());
        let mut truth = Vec::with_capacity(frame_index.len());
        for &k in &frame_index {
            let pk = p[k as usize];
            curve.at(pk, &mut phi);
            let row: Vec<f32> = (0..dim)
                .map(|d| {
                    let n: f64 = StandardNormal.sample(&mut rng);
                    (cfg.progress_weight * phi[d] + appearance[d] + shared[d] + noise_scale * n)
                        as f32
                })
                .collect();
            embeddings.push(row);
            truth.push(pk);
        }
        EpisodeRecord {
            episode_id: format!("synth-{}-{e:05}", cfg.seed),
            task: Some(cfg.task.clone()),
            embeddings: Some(embeddings),
            frame_index: (step > 1).then_some(frame_index),
            num_frames: (step > 1).then_some(recorded as u64),
            progress_true: cfg.with_truth.then_some(truth),
            meta: Some(serde_json::json!({ "synth_speed": speed })),
            ..EpisodeRecord::default()
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_corpus() {
        let cfg = SynthConfig {
            episodes: 3,
            frames: 10,
            dim: 8,
            ..SynthConfig::default()
        };
        let a = serde_json::to_string(&generate(&cfg)).unwrap();
        let b = serde_json::to_string(&generate(&cfg)).unwrap();
        assert_eq!(a, b);
        let c = serde_json::to_string(&generate(&SynthConfig { seed: 1, ..cfg })).unwrap();
        assert_ne!(a, c);
    }

    #[test]
    fn progress_starts_low_ends_at_one_and_stays_in_unit_range() {
        let cfg = SynthConfig {
            episodes: 20,
            frames: 60,
            dim: 4,
            slip_rate: 3.0,
            ..SynthConfig::default()
        };
        for r in generate(&cfg) {
            let p = r.progress_true.unwrap();
            assert_eq!(*p.last().unwrap(), 1.0);
            assert!(p[0] < 0.2);
            assert!(p.iter().all(|x| (0.0..=1.0).contains(x)));
        }
    }
}
