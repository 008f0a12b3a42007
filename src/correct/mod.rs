//! The UR-VC math, pure and synchronous: nothing here knows of files, HTTP or threads.
//!
//! - [`exact`]: matching two episodes in both directions by blocked GEMM (the reference).
//! - [`matches`]: per-frame match state that grows and shrinks by whole episodes.
//! - [`advantage`]: horizon advantage and the top-`q` positive labels.
//! - [`diagnostics`]: whether a task's correction is informative, and why.
//! - [`refine`]: options beyond the paper that transform embeddings (centring, whitening).
//! - [`metrics`]: SPEC §3's metrics and the ground-truth measures.
//! - [`scaling`]: the scaling study over seeded random subsets.
//!
//! [`correct_corpus`] is the batch entry point; the service reaches the same labels one
//! episode at a time through [`exact::match_pair`] and [`matches::MatchState`].

pub mod advantage;
pub mod bound;
pub mod diagnostics;
pub mod exact;
pub mod kernel;
pub mod matches;
pub mod metrics;
pub mod projection;
pub mod refine;
pub mod scaling;

use std::collections::HashMap;

use crate::model::{Episode, Labels, Params};
use exact::{match_pair_rows, EpisodeView, MatchParams, PairScratch};
use matches::{corrected_weighted, select_matches, MatchState, Slot};
use metrics::TaskStats;

/// Why a corpus cannot be corrected.
#[derive(Debug, thiserror::Error)]
pub enum CorrectError {
    #[error("invalid parameter: {0}")]
    Params(String),
    #[error("task {task:?} mixes embedding dimensions: episode {episode:?} has {found}, expected {expected}")]
    Dimension {
        task: String,
        episode: String,
        expected: usize,
        found: usize,
    },
}

/// What the engine did, for throughput accounting.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Work {
    pub episode_pairs: u64,
    /// In-band frame pairs `{i, j}` of different episodes, each counted once (one product
    /// serves both directions).
    pub band_pairs: u64,
    /// Similarities the GEMMs computed (band plus tile overhang, or everything with `any`).
    pub computed_pairs: u64,
}

/// The corrected results of one task.
#[derive(Debug, Clone)]
pub struct TaskResult {
    pub task: String,
    /// Labels of the task's episodes in ingest order.
    pub labels: Vec<Labels>,
    pub stats: TaskStats,
    pub work: Work,
    /// `used[i][k]`: the matches frame `k` of the `i`-th episode used (in ingest order; slots
    /// are ingest positions). Empty unless [`RunOptions::keep_used`].
    pub used: Vec<Vec<Vec<matches::Match>>>,
}

/// The corrected results of a corpus: one entry per task, in order of first appearance.
#[derive(Debug, Clone)]
pub struct CorpusResult {
    pub tasks: Vec<TaskResult>,
}

impl CorpusResult {
    /// All labels in the order the episodes were given.
    pub fn labels_in_input_order(&self, episodes: &[Episode]) -> Vec<&Labels> {
        let by_id: HashMap<&str, &Labels> = self
            .tasks
            .iter()
            .flat_map(|t| t.labels.iter())
            .map(|l| (l.episode_id.as_str(), l))
            .collect();
        episodes
            .iter()
            .filter_map(|e| by_id.get(e.id.as_str()).copied())
            .collect()
    }
}

/// The episode pairs a batch run matches: `(a, b, rows)` with `a < b` positions in ingest
/// order, `b` matched against `a` on its frames `rows` (`0..usize::MAX`: all of them).
pub type PairList = Vec<(usize, usize, std::ops::Range<usize>)>;

/// Which pairs of a task's episodes a batch run matches: every pair ([`AllPairs`], the exact
/// engine), or those an index nominates (`crate::index::engine`).
pub trait PairSource {
    /// The pairs to match among `views` (in ingest order) under `params`; similarities below
    /// `keep` are never kept.
    fn pairs(&self, views: &[EpisodeView<'_>], params: &Params, keep: f64) -> PairList;
}

/// Every pair of a task's episodes, on all frames: the exact engine.
#[derive(Debug, Clone, Copy, Default)]
pub struct AllPairs;

impl PairSource for AllPairs {
    fn pairs(&self, views: &[EpisodeView<'_>], _: &Params, _: f64) -> PairList {
        let n = views.len();
        (0..n)
            .flat_map(|a| (a + 1..n).map(move |b| (a, b, 0..usize::MAX)))
            .collect()
    }
}

/// Options of a batch run beyond the SPEC parameters.
#[derive(Debug, Clone, Copy, Default)]
pub struct RunOptions {
    /// Compute the band-free best similarity too (`coverage_any`); costs the full product.
    pub coverage_any: bool,
    /// Corpus version written into labels and stats.
    pub corpus_version: u64,
    /// Worker threads for the pair products (0 or 1: this thread only).
    pub threads: usize,
    /// Compute the diagnostics (similarity distributions, specificity, null test, verdict).
    pub diagnostics: bool,
    /// Return the matches each frame used ([`TaskResult::used`]), e.g. to compare engines.
    pub keep_used: bool,
}

/// Corrects every task of a corpus. Episodes are in ingest order. `progress(done, total)` is
/// called after each episode pair.
pub fn correct_corpus(
    episodes: &[Episode],
    params: &Params,
    opts: RunOptions,
    source: &dyn PairSource,
    progress: &mut dyn FnMut(u64, u64),
) -> Result<CorpusResult, CorrectError> {
    params.validate().map_err(CorrectError::Params)?;
    let mut order: Vec<&str> = Vec::new();
    let mut by_task: HashMap<&str, Vec<&Episode>> = HashMap::new();
    for e in episodes {
        let list = by_task.entry(e.task.as_str()).or_insert_with(|| {
            order.push(e.task.as_str());
            Vec::new()
        });
        if let Some(first) = list.first() {
            if first.dim != e.dim {
                return Err(CorrectError::Dimension {
                    task: e.task.clone(),
                    episode: e.id.clone(),
                    expected: first.dim,
                    found: e.dim,
                });
            }
        }
        list.push(e);
    }
    let total: u64 = by_task.values().map(|v| pairs(v.len())).sum();
    let mut done = 0u64;
    let mut tasks = Vec::with_capacity(order.len());
    for task in order {
        let eps = &by_task[task];
        tasks.push(correct_task(task, eps, params, opts, source, &mut |d| {
            progress(done + d, total)
        }));
        done += pairs(eps.len());
    }
    Ok(CorpusResult { tasks })
}

fn pairs(n: usize) -> u64 {
    (n as u64) * (n as u64).saturating_sub(1) / 2
}

/// Corrects one task's episodes (all of one dimension, in ingest order).
pub fn correct_task(
    task: &str,
    episodes: &[&Episode],
    params: &Params,
    opts: RunOptions,
    source: &dyn PairSource,
    progress: &mut dyn FnMut(u64),
) -> TaskResult {
    let g: Vec<Vec<f64>> = episodes.iter().map(|e| e.time_labels()).collect();
    let refine = params.refine;
    let transformed =
        (refine.center || refine.whiten).then(|| refine::transform(episodes, refine.whiten));
    let views: Vec<EpisodeView<'_>> = episodes
        .iter()
        .enumerate()
        .zip(&g)
        .map(|((i, e), g)| EpisodeView {
            embeddings: transformed
                .as_ref()
                .map_or(e.embeddings.view(), |t| crate::vectors::EmbRef::F32(&t[i])),
            g,
            dim: e.dim,
        })
        .collect();
    let mut state = MatchState::default();
    for (s, v) in views.iter().enumerate() {
        state.insert_episode(s as Slot, v.len());
    }
    let mut work = Work::default();
    let mut done = 0u64;
    let mut mp = MatchParams::for_params(params, opts.coverage_any);
    let pair_list = source.pairs(&views, params, mp.keep);
    let total = pair_list.len();
    let pair_at = |k: usize| pair_list[k].clone();
    if refine.rho_quantile.is_some() {
        // ρ is known only once every similarity is: keep everything, scored exactly.
        mp.keep = -1.0;
        mp.exact_scores = true;
    }
    // Similarity samples for the diagnostics and the quantile threshold.
    let sample = opts.diagnostics || refine.rho_quantile.is_some();
    let mut frame_best: Vec<Vec<f32>> = if sample {
        views
            .iter()
            .map(|v| vec![f32::NEG_INFINITY; v.len()])
            .collect()
    } else {
        Vec::new()
    };
    let mut episode_best: Vec<f32> = Vec::new();
    let mut record = |a: usize, b: usize, pair: &exact::PairMatches| {
        if sample {
            for (x, side) in [(a, &pair.a_best_band), (b, &pair.b_best_band)] {
                for (k, &v) in side.iter().enumerate() {
                    if v > f32::NEG_INFINITY {
                        episode_best.push(v);
                        frame_best[x][k] = frame_best[x][k].max(v);
                    }
                }
            }
        }
        work.episode_pairs += 1;
        work.band_pairs += pair.band_pairs;
        work.computed_pairs += pair.computed_pairs;
        state.add_pair(a as Slot, b as Slot, pair);
        done += 1;
        progress(done);
    };
    let threads = opts.threads.clamp(1, total.max(1));
    if threads == 1 {
        let mut scratch = PairScratch::default();
        for k in 0..total {
            let (a, b, rows) = pair_at(k);
            let pair = match_pair_rows(views[a], views[b], rows, &mp, &mut scratch);
            record(a, b, &pair);
        }
    } else {
        // Workers take pairs from a shared counter; this thread folds results into the state.
        // The order results arrive in does not matter: a frame's matches are sorted before use
        // and best similarities are maxima.
        let next = std::sync::atomic::AtomicUsize::new(0);
        let (tx, rx) = std::sync::mpsc::sync_channel(4 * threads);
        std::thread::scope(|s| {
            for _ in 0..threads {
                let tx = tx.clone();
                let (next, views, pair_at, mp) = (&next, &views, &pair_at, &mp);
                s.spawn(move || {
                    let mut scratch = PairScratch::default();
                    loop {
                        let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        if k >= total {
                            break;
                        }
                        let (a, b, rows) = pair_at(k);
                        let pair = match_pair_rows(views[a], views[b], rows, mp, &mut scratch);
                        if tx.send((a, b, pair)).is_err() {
                            break;
                        }
                    }
                });
            }
            drop(tx);
            for (a, b, pair) in rx {
                record(a, b, &pair);
            }
        });
    }
    let slots: Vec<Slot> = (0..views.len() as Slot).collect();
    let mut effective = *params;
    if let Some(q) = refine.rho_quantile {
        // Everything in band was kept and scored in f64: the quantile is over exact scores,
        // so "≥ ρ" keeps exactly the share asked for, ties included.
        let mut sims: Vec<f64> = slots
            .iter()
            .flat_map(|&s| (0..g[s as usize].len()).map(move |k| (s, k)))
            .flat_map(|(s, k)| state.matches(s, k).iter().map(|m| m.sim))
            .collect();
        if !sims.is_empty() {
            let at = metrics::quantile_rank(sims.len(), q);
            let (_, v, _) = sims.select_nth_unstable_by(at, f64::total_cmp);
            effective.rho = *v;
        }
    }
    let (results, used) = label_inner(
        &state,
        &slots,
        &g,
        &effective,
        u64::from,
        opts.diagnostics || opts.keep_used,
    );
    let labels: Vec<Labels> = episodes
        .iter()
        .zip(results)
        .map(|(e, r)| Labels {
            episode_id: e.id.clone(),
            task: task.to_string(),
            corpus_version: opts.corpus_version,
            frame_index: e.frame_index.as_slice().into(),
            g: r.g.into(),
            corrected: r.corrected.into(),
            advantage: r.advantage.into(),
            positive: r.positive.into(),
            num_matches: r.num_matches.into(),
        })
        .collect();
    let best_kept: Vec<Vec<f64>> = (0..episodes.len())
        .map(|s| state.best_kept(s as Slot))
        .collect();
    let metric_views: Vec<metrics::EpisodeView<'_>> = labels
        .iter()
        .zip(episodes)
        .enumerate()
        .map(|(s, (l, e))| metrics::EpisodeView {
            g: &l.g,
            corrected: &l.corrected,
            advantage: &l.advantage,
            num_matches: &l.num_matches,
            best_kept: &best_kept[s],
            best_any: opts.coverage_any.then(|| state.best_any(s as Slot)),
            progress_true: e.progress_true.as_deref(),
        })
        .collect();
    let mut stats = metrics::task_stats(task, &metric_views, params, opts.corpus_version);
    if opts.diagnostics {
        let inputs: Vec<diagnostics::EpisodeInput<'_>> = labels
            .iter()
            .zip(&used)
            .enumerate()
            .map(|(s, (l, u))| diagnostics::EpisodeInput {
                slot: s as Slot,
                g: &l.g,
                corrected: &l.corrected,
                used: u,
            })
            .collect();
        let mut fb: Vec<f32> = frame_best
            .iter()
            .flatten()
            .copied()
            .filter(|v| *v > f32::NEG_INFINITY)
            .collect();
        stats.diagnostics = Some(diagnostics::diagnose(
            &inputs,
            &|s| g.get(s as usize).map(Vec::as_slice),
            params.tau,
            effective.rho,
            &mut fb,
            &mut episode_best,
        ));
    }
    TaskResult {
        task: task.to_string(),
        labels,
        stats,
        work,
        used: if opts.keep_used { used } else { Vec::new() },
    }
}

/// The derived labels of one episode, before they are given an id and a version.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeLabels {
    pub g: Vec<f64>,
    pub corrected: Vec<f64>,
    pub advantage: Vec<f64>,
    pub positive: Vec<bool>,
    pub num_matches: Vec<u32>,
}

/// Labels every episode of a task from its match state: corrected progress (with the cap),
/// advantages, and the task-wide positive ranking. `slots` are in ingest order, `g[i]` is the
/// time labels of `slots[i]`, and `rank(slot)` its ingest position (the cap's tie order).
pub fn label_episodes(
    state: &MatchState,
    slots: &[Slot],
    g: &[Vec<f64>],
    params: &Params,
    rank: impl Fn(Slot) -> u64 + Copy,
) -> Vec<EpisodeLabels> {
    label_inner(state, slots, g, params, rank, false).0
}

/// [`label_episodes`], and with `keep_used` the matches each frame used.
#[allow(clippy::type_complexity)]
fn label_inner(
    state: &MatchState,
    slots: &[Slot],
    g: &[Vec<f64>],
    params: &Params,
    rank: impl Fn(Slot) -> u64 + Copy,
    keep_used: bool,
) -> (Vec<EpisodeLabels>, Vec<Vec<Vec<matches::Match>>>) {
    let max_slot = slots.iter().copied().max().map_or(0, |s| s as usize + 1);
    let mut pos = vec![usize::MAX; max_slot];
    for (i, &s) in slots.iter().enumerate() {
        pos[s as usize] = i;
    }
    let g_of = |s: Slot, k: u32| g[pos[s as usize]][k as usize];
    let mut all_used = Vec::new();
    let mut out: Vec<EpisodeLabels> = slots
        .iter()
        .zip(g)
        .map(|(&s, gs)| {
            let mut c = Vec::with_capacity(gs.len());
            let mut nm = Vec::with_capacity(gs.len());
            let mut ep_used = Vec::new();
            for (k, &gk) in gs.iter().enumerate() {
                let used = select_matches(state.matches(s, k), params, rank);
                c.push(corrected_weighted(
                    gk,
                    &used,
                    params.refine.temperature,
                    g_of,
                ));
                nm.push(used.len() as u32);
                if keep_used {
                    ep_used.push(used);
                }
            }
            all_used.push(ep_used);
            let r = advantage::advantage(&c, params.horizon);
            EpisodeLabels {
                g: gs.clone(),
                corrected: c,
                advantage: r,
                positive: Vec::new(),
                num_matches: nm,
            }
        })
        .collect();
    let adv: Vec<&[f64]> = out.iter().map(|e| e.advantage.as_slice()).collect();
    let positive = advantage::positive_labels(&adv, params.positive_frac);
    for (e, p) in out.iter_mut().zip(positive) {
        e.positive = p;
    }
    (out, all_used)
}
