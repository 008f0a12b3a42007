//! Shared test helpers: building episodes by hand, seeded random corpora, and an independent
//! O(N²) oracle of SPEC §2 written plainly from the definitions.
#![allow(dead_code)]

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use urvc::model::{validate, Episode, EpisodeRecord, Params};

/// An episode from explicit rows, frame indices and recording length.
pub fn episode(id: &str, rows: &[Vec<f32>], frame_index: &[u64], num_frames: u64) -> Episode {
    validate(EpisodeRecord {
        episode_id: id.into(),
        embeddings: Some(rows.to_vec()),
        frame_index: Some(frame_index.to_vec()),
        num_frames: Some(num_frames),
        ..EpisodeRecord::default()
    })
    .expect("test episode is valid")
}

/// A task-tagged copy.
pub fn with_task(mut e: Episode, task: &str) -> Episode {
    e.task = task.into();
    e
}

/// A random corpus: `n_eps` episodes of 1..=max_frames frames, random gaps in frame_index.
/// With `quantised`, components are ±0.25 in 16-d (unit norm exactly, dot products exact), so
/// similarity ties are common and the tie rules are exercised.
pub fn random_corpus(seed: u64, n_eps: usize, max_frames: usize, quantised: bool) -> Vec<Episode> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let dim = if quantised { 16 } else { 8 };
    // A few prototypes so that cross-episode similarities reach typical thresholds.
    let protos: Vec<Vec<f32>> = (0..4)
        .map(|_| (0..dim).map(|_| rng.random_range(-1.0f32..1.0)).collect())
        .collect();
    (0..n_eps)
        .map(|e| {
            let n = rng.random_range(1..=max_frames);
            let mut idx = Vec::with_capacity(n);
            let mut cur = rng.random_range(0..3u64);
            for _ in 0..n {
                idx.push(cur);
                cur += rng.random_range(1..4u64);
            }
            let t = cur + rng.random_range(0..3u64);
            let rows: Vec<Vec<f32>> = (0..n)
                .map(|k| {
                    if quantised {
                        (0..dim)
                            .map(|_| if rng.random_bool(0.5) { 0.25 } else { -0.25 })
                            .collect()
                    } else {
                        let p = &protos[(k * 4 / n.max(1)).min(3)];
                        p.iter()
                            .map(|&x| x + rng.random_range(-0.3f32..0.3))
                            .collect()
                    }
                })
                .collect();
            episode(&format!("ep{seed}-{e}"), &rows, &idx, t)
        })
        .collect()
}

fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| f64::from(*x) * f64::from(*y))
        .sum()
}

/// SPEC §2 by its letter: for each frame, each other episode, each candidate.
/// Returns corrected progress and match counts per episode (episodes in ingest order).
pub fn oracle(episodes: &[Episode], p: &Params) -> Vec<(Vec<f64>, Vec<u32>)> {
    let g: Vec<Vec<f64>> = episodes.iter().map(Episode::time_labels).collect();
    let mut out = Vec::new();
    for (a, ea) in episodes.iter().enumerate() {
        let mut c = Vec::new();
        let mut nm = Vec::new();
        for i in 0..ea.len() {
            // (sim, ingest position, g of representative)
            let mut kept: Vec<(f64, usize, f64)> = Vec::new();
            for (b, eb) in episodes.iter().enumerate() {
                if b == a || eb.task != ea.task {
                    continue;
                }
                let mut best: Option<(f64, f64, usize)> = None;
                for j in 0..eb.len() {
                    let dg = (g[b][j] - g[a][i]).abs();
                    if dg > p.tau {
                        continue;
                    }
                    let s = dot(&ea.frame(i), &eb.frame(j));
                    let better = match best {
                        None => true,
                        Some((bs, bdg, _)) => s > bs || (s == bs && dg < bdg),
                    };
                    if better {
                        best = Some((s, dg, j));
                    }
                }
                if let Some((s, _, j)) = best {
                    if s >= p.rho {
                        kept.push((s, b, g[b][j]));
                    }
                }
            }
            kept.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
            if let Some(m) = p.top_m {
                kept.truncate(m);
            }
            nm.push(kept.len() as u32);
            c.push(if kept.is_empty() {
                g[a][i]
            } else {
                kept.iter().map(|k| k.2).sum::<f64>() / kept.len() as f64
            });
        }
        out.push((c, nm));
    }
    out
}
