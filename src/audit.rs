//! `urvc audit`: how far a corpus's served labels are from the exact engine's, measured on a
//! sample of its episodes.
//!
//! The hnsw engine's only error is an episode that should have been among a frame's top `m`
//! and was not nominated (README, "The hnsw engine"); `urvc-bench agreement` measures it on
//! synthetic corpora small enough to label exactly. On a real corpus of 10^4 episodes the
//! exact labels of every frame cost hours, but those of a few episodes do not: a frame's
//! representatives depend only on its own episode and each other one, so matching `s`
//! sampled episodes against all the others (`s · N` pairs instead of `N² / 2`) gives their
//! exact labels — the same pairs, the same pair engine and the same selection as
//! `urvc correct --engine exact` — to compare with what the service serves.

use std::collections::HashSet;

use serde::Serialize;

use crate::config::Config;
use crate::corpus::{self, CorpusOptions, TaskSnapshot};
use crate::correct::exact::{match_pair, EpisodeView, MatchParams, PairScratch};
use crate::correct::label_episodes;
use crate::correct::matches::{MatchState, Slot};
use crate::model::Params;

/// Why a task could not be audited.
#[derive(Debug, thiserror::Error)]
pub enum AuditError {
    #[error("the audit compares plain similarities: refine options center, whiten and rho_quantile are not supported")]
    Refine,
    #[error("cannot start {0} audit threads: {1}")]
    Threads(usize, String),
    #[error("{0}")]
    Corpus(#[from] crate::corpus::CorpusError),
    #[error("{0}")]
    Store(#[from] crate::store::StoreError),
    #[error("{dir}: no episodes are stored there")]
    Empty { dir: String },
    #[error("{dir}: no such data directory (the audit reads a corpus and creates none)")]
    NoDir { dir: String },
    #[error("no task {task:?}; the corpus holds {known}")]
    NoTask { task: String, known: String },
}

/// One task's audit.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TaskAudit {
    pub task: String,
    /// `engine` of the task's stats (`exact` or `hnsw`).
    pub engine: Option<String>,
    pub corpus_version: u64,
    pub episodes: usize,
    /// Episodes whose exact labels were computed (evenly spaced in ingest order).
    pub episodes_audited: usize,
    pub frames_audited: usize,
    /// Episode pairs matched for the reference.
    pub pairs: u64,
    /// |served − exact| corrected progress over the audited frames.
    pub mae: f64,
    pub p99_abs_error: f64,
    pub max_abs_error: f64,
    /// Share of audited frames whose served label differs from the exact one by more than 0.01.
    pub share_over_0_01: f64,
    /// The audited episode with the largest mean error, and that error.
    pub worst_episode: Option<(String, f64)>,
    pub seconds: f64,
}

/// `count` indices spread evenly over `0..n` (all of them when `count >= n`).
pub fn spread(n: usize, count: usize) -> Vec<usize> {
    if count >= n {
        return (0..n).collect();
    }
    let mut out: Vec<usize> = (0..count).map(|i| (2 * i + 1) * n / (2 * count)).collect();
    out.dedup();
    out
}

/// Audits one published task: the exact labels of `sample` of its episodes (evenly spaced in
/// ingest order) against the served ones, with `params` (those the task was labelled with) on `threads` threads.
pub fn audit_task(
    task: &TaskSnapshot,
    params: &Params,
    sample: usize,
    threads: usize,
) -> Result<TaskAudit, AuditError> {
    let t0 = std::time::Instant::now();
    let r = params.refine;
    if r.center || r.whiten || r.rho_quantile.is_some() {
        return Err(AuditError::Refine);
    }
    let mut entries: Vec<_> = task.labels.values().collect();
    entries.sort_by_key(|e| e.seq);
    // One dimension per task: ingest refuses a second (`check_task_dim`), and the corpus
    // has matched every pair of these episodes before its snapshot exists.
    let n = entries.len();
    let g: Vec<Vec<f64>> = entries.iter().map(|e| e.episode.time_labels()).collect();
    let views: Vec<EpisodeView<'_>> = entries
        .iter()
        .zip(&g)
        .map(|(e, g)| EpisodeView::of(&e.episode, g))
        .collect();
    let audited = spread(n, sample);
    let is_audited: HashSet<usize> = audited.iter().copied().collect();
    // Every pair with an audited episode, once, the earlier-ingested episode first (as the
    // batch engine matches it: the f32 products are then the same bit for bit).
    let pairs: Vec<(usize, usize)> = audited
        .iter()
        .flat_map(|&a| {
            let is_audited = &is_audited;
            (0..n)
                .filter(move |&b| b != a && !(is_audited.contains(&b) && b < a))
                .map(move |b| (a.min(b), a.max(b)))
        })
        .collect();
    let mut state = MatchState::default();
    for (s, v) in views.iter().enumerate() {
        state.insert_episode(s as Slot, v.len());
    }
    let mp = MatchParams::for_params(params, false);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .build()
        .map_err(|e| AuditError::Threads(threads, e.to_string()))?;
    // In chunks, so that only a chunk's pair results are held at once.
    for chunk in pairs.chunks(1024) {
        use rayon::prelude::*;
        let done: Vec<_> = pool.install(|| {
            chunk
                .par_iter()
                .map_init(PairScratch::default, |scratch, &(a, b)| {
                    (a, b, match_pair(views[a], views[b], &mp, scratch))
                })
                .collect()
        });
        for (a, b, pair) in &done {
            state.add_pair(*a as Slot, *b as Slot, pair);
        }
    }
    // Slots are ingest positions: the cap's tie order is the service's.
    let slots: Vec<Slot> = (0..n as Slot).collect();
    let exact = label_episodes(&state, &slots, &g, params, u64::from);
    let mut err: Vec<f64> = Vec::new();
    let mut worst: Option<(String, f64)> = None;
    for &a in &audited {
        let served = &entries[a].labels.corrected;
        let e: Vec<f64> = served
            .iter()
            .zip(&exact[a].corrected)
            .map(|(x, y)| (x - y).abs())
            .collect();
        let mean = e.iter().sum::<f64>() / e.len().max(1) as f64;
        if worst.as_ref().is_none_or(|w| mean > w.1) {
            worst = Some((entries[a].episode.id.clone(), mean));
        }
        err.extend(e);
    }
    err.sort_by(f64::total_cmp);
    let frames = err.len();
    Ok(TaskAudit {
        task: task.task.clone(),
        engine: task.stats.engine.clone(),
        corpus_version: task.version,
        episodes: n,
        episodes_audited: audited.len(),
        frames_audited: frames,
        pairs: pairs.len() as u64,
        mae: err.iter().sum::<f64>() / frames.max(1) as f64,
        p99_abs_error: crate::correct::metrics::quantile(&err, 0.99).unwrap_or(0.0),
        max_abs_error: err.last().copied().unwrap_or(0.0),
        share_over_0_01: err.iter().filter(|&&x| x > 0.01).count() as f64 / frames.max(1) as f64,
        worst_episode: worst,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// Opens the corpus of `config`'s data directory as `urvc serve` would (its checkpoint, or a
/// recomputation where the configuration differs from the one it was made with), and audits
/// each task, or only `task`, on `sample` episodes. Takes the directory's lock: the service
/// must not be running on it. Nothing stored is changed (a clean stop may write the
/// checkpoint, as the service's does).
pub fn audit_data_dir(
    config: &Config,
    task: Option<&str>,
    sample: usize,
) -> Result<Vec<TaskAudit>, AuditError> {
    let opts = CorpusOptions::from_config(config);
    let dir = &config.server.data_dir;
    // Opening a store creates it: a mistyped path would leave an empty one behind.
    if !dir.is_dir() {
        return Err(AuditError::NoDir {
            dir: dir.display().to_string(),
        });
    }
    let opened = crate::store::Store::open_at(dir, opts.vectors)?;
    if opened.episodes.is_empty() {
        return Err(AuditError::Empty {
            dir: dir.display().to_string(),
        });
    }
    let (handle, writer, _) = corpus::start(opened, opts)?;
    let snap = handle.latest();
    let out = match task {
        Some(t) => match snap.tasks.get(t) {
            Some(ts) => {
                audit_task(ts, &ts.stats.task.params, sample, opts.threads).map(|a| vec![a])
            }
            None => Err(AuditError::NoTask {
                task: t.to_string(),
                known: snap.tasks.keys().cloned().collect::<Vec<_>>().join(", "),
            }),
        },
        None => snap
            .tasks
            .values()
            // Each task with the parameters it was labelled with (its cap once switched).
            .map(|t| audit_task(t, &t.stats.task.params, sample, opts.threads))
            .collect(),
    };
    drop(snap);
    drop(handle);
    let _ = writer.join();
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{validate, Episode, Refine};
    use crate::store::{content_hash, Store};
    use crate::synth::{generate, SynthConfig};

    /// A published task of `n` synthetic episodes served by the exact engine, from a store
    /// in a fresh directory (kept alive by the returned guard).
    fn exact_task(n: usize) -> (tempfile::TempDir, std::sync::Arc<TaskSnapshot>) {
        let tmp = tempfile::tempdir().expect("tempdir");
        let episodes: Vec<Episode> = generate(&SynthConfig {
            episodes: n,
            frames: 10,
            dim: 8,
            seed: 7,
            ..SynthConfig::default()
        })
        .into_iter()
        .map(|r| validate(r).expect("valid synthetic episode"))
        .collect();
        {
            let mut s = Store::open(tmp.path()).expect("open store").store;
            let batch: Vec<(&Episode, u64)> =
                episodes.iter().map(|e| (e, content_hash(e))).collect();
            s.ingest(&batch, 1).expect("store episodes");
        }
        let opts = CorpusOptions::from_config(&Config::default());
        let opened = Store::open(tmp.path()).expect("reopen store");
        let (handle, writer, _) = corpus::start(opened, opts).expect("start corpus");
        let task = std::sync::Arc::clone(&handle.latest().tasks["default"]);
        drop(handle);
        let _ = writer.join();
        (tmp, task)
    }

    #[test]
    fn audit_of_exact_labels_finds_no_error() {
        let (_tmp, task) = exact_task(5);
        let params = CorpusOptions::from_config(&Config::default()).params;
        let a = audit_task(&task, &params, 2, 1).expect("audit");
        assert_eq!((a.episodes, a.episodes_audited), (5, 2));
        // Each audited episode against the 4 others, the pair of the two audited once.
        assert_eq!(a.pairs, 7);
        assert!(a.frames_audited > 0);
        assert_eq!((a.mae, a.p99_abs_error, a.max_abs_error), (0.0, 0.0, 0.0));
    }

    #[test]
    fn audit_refuses_refine_options() {
        let (_tmp, task) = exact_task(2);
        let plain = CorpusOptions::from_config(&Config::default()).params;
        let refined = [
            Refine {
                center: true,
                ..Refine::default()
            },
            Refine {
                whiten: true,
                ..Refine::default()
            },
            Refine {
                rho_quantile: Some(0.9),
                ..Refine::default()
            },
        ];
        for refine in refined {
            let params = Params { refine, ..plain };
            assert!(
                matches!(audit_task(&task, &params, 2, 1), Err(AuditError::Refine)),
                "{refine:?}"
            );
        }
    }

    #[test]
    fn spread_is_even_and_takes_all_when_asked_for_more() {
        assert_eq!(spread(30, 5), vec![3, 9, 15, 21, 27]);
        assert_eq!(spread(3, 16), vec![0, 1, 2]);
        assert_eq!(spread(4, 2), vec![1, 3]);
    }
}
