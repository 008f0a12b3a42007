//! The hnsw writer's similarity bounds (`engine.bound_dim`) change no label: a corpus served
//! with them and one without give the same bits, through ingests past the switch to hnsw, a
//! deletion, and a restart from the checkpoint (where the bounds are refitted, on other
//! episodes than at the switch). Nor do the writer's threads (`engine.threads`): one, two or
//! more than the machine has give the same bits. Against the real store in temporary
//! directories.

use std::collections::BTreeMap;
use std::path::Path;

use urvc::corpus::{self, CorpusHandle, CorpusOptions, Startup};
use urvc::index::Engine;
use urvc::index::IndexParams;
use urvc::model::{validate, Episode, Params};
use urvc::store::Store;
use urvc::synth::{generate, SynthConfig};
use urvc::vectors::Precision;

fn options(bound_dim: usize, threads: usize) -> CorpusOptions {
    CorpusOptions {
        params: Params {
            top_m: Some(6),
            ..Params::default()
        },
        threads,
        keep_versions: 2,
        engine: Engine::Hnsw {
            switch_frames: 400,
            index: IndexParams {
                // Fewer nominations than episodes, so the graphs choose the pairs.
                episodes_per_query: 6,
                fit_frames: 400,
                ..IndexParams::default()
            },
        },
        checkpoint_every: 0,
        vectors: Precision::F16,
        bound_dim,
    }
}

fn start(dir: &Path, bound_dim: usize) -> (CorpusHandle, std::thread::JoinHandle<()>, Startup) {
    start_with(dir, bound_dim, 2)
}

fn start_with(
    dir: &Path,
    bound_dim: usize,
    threads: usize,
) -> (CorpusHandle, std::thread::JoinHandle<()>, Startup) {
    let opened = Store::open_at(dir, Precision::F16).expect("store opens");
    corpus::start(opened, options(bound_dim, threads)).expect("corpus starts")
}

/// Every served episode's corrected labels, match counts and advantages, by id.
type Served = BTreeMap<String, (Vec<f64>, Vec<u32>, Vec<f64>)>;

fn served(handle: &CorpusHandle) -> Served {
    handle
        .latest()
        .tasks
        .values()
        .flat_map(|t| t.labels.values())
        .map(|e| {
            let l = &e.labels;
            (
                l.episode_id.clone(),
                (
                    l.corrected.to_vec(),
                    l.num_matches.to_vec(),
                    l.advantage.to_vec(),
                ),
            )
        })
        .collect()
}

fn corpus(seed: u64) -> Vec<Episode> {
    generate(&SynthConfig {
        episodes: 44,
        frames: 30,
        dim: 64,
        seed,
        ..SynthConfig::default()
    })
    .into_iter()
    .map(|r| validate(r).expect("synthetic episodes are valid"))
    .collect()
}

#[test]
fn bounds_change_no_served_label() {
    let episodes = corpus(11);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    let dirs = [
        tempfile::tempdir().expect("tempdir"),
        tempfile::tempdir().expect("tempdir"),
    ];
    let dims = [0, 16];
    let mut running: Vec<_> = dirs
        .iter()
        .zip(dims)
        .map(|(d, b)| start(d.path(), b))
        .collect();
    let ingest = |handle: &CorpusHandle, e: &Episode| {
        rt.block_on(handle.ingest(vec![(e.clone(), None)]))
            .expect("ingested");
    };
    for e in &episodes[..30] {
        for (h, _, _) in &running {
            ingest(h, e);
        }
    }
    let gone = episodes[4].id.clone();
    for (h, _, _) in &running {
        rt.block_on(h.delete(gone.clone())).expect("deleted");
    }
    let (plain, bounded) = (served(&running[0].0), served(&running[1].0));
    assert_eq!(plain.len(), 29);
    assert!(!plain.contains_key(&gone));
    let matched = plain
        .values()
        .filter(|(_, n, _)| n.iter().any(|&k| k > 0))
        .count();
    assert!(matched > 20, "only {matched} episodes have matches");
    for task in running[1].0.latest().tasks.values() {
        assert!(task.stats.index.is_some(), "the task switched to hnsw");
    }
    assert!(
        plain == bounded,
        "labels differ with bounds before the restart"
    );

    // Stop both (each checkpoints), start them again from their checkpoints, go on.
    for (h, w, _) in running.drain(..) {
        drop(h);
        w.join().expect("writer stops");
    }
    let mut running: Vec<_> = dirs
        .iter()
        .zip(dims)
        .map(|(d, b)| start(d.path(), b))
        .collect();
    for (_, _, s) in &running {
        assert!(s.from_checkpoint.is_some(), "started from the checkpoint");
    }
    for e in &episodes[30..] {
        for (h, _, _) in &running {
            ingest(h, e);
        }
    }
    let (plain, bounded) = (served(&running[0].0), served(&running[1].0));
    assert_eq!(plain.len(), 43);
    assert!(
        plain == bounded,
        "labels differ with bounds after the restart"
    );
    for (h, w, _) in running.drain(..) {
        drop(h);
        w.join().expect("writer stops");
    }
}

/// The writer's parallel parts (nominations, pairs, kept lists, relabelling, the graph
/// inserts beside it) run on its own threads: their number changes no bit of what is served,
/// with the bounds on, past the switch to hnsw and through a deletion.
#[test]
fn the_writers_threads_change_no_served_label() {
    let episodes = corpus(12);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    let threads = [1, 2, 3];
    let dirs: Vec<_> = threads
        .iter()
        .map(|_| tempfile::tempdir().expect("tempdir"))
        .collect();
    let running: Vec<_> = dirs
        .iter()
        .zip(threads)
        .map(|(d, t)| start_with(d.path(), 16, t))
        .collect();
    let gone = episodes[7].id.clone();
    for (k, e) in episodes.iter().enumerate() {
        for (h, _, _) in &running {
            rt.block_on(h.ingest(vec![(e.clone(), None)]))
                .expect("ingested");
            if k == 35 {
                rt.block_on(h.delete(gone.clone())).expect("deleted");
            }
        }
    }
    let one = served(&running[0].0);
    assert_eq!(one.len(), 43);
    assert!(!one.contains_key(&gone));
    assert!(
        one.values()
            .filter(|(_, n, _)| n.iter().any(|&k| k > 0))
            .count()
            > 30,
        "most episodes have matches"
    );
    for task in running[0].0.latest().tasks.values() {
        assert!(task.stats.index.is_some(), "the task switched to hnsw");
    }
    for ((h, _, _), t) in running.iter().zip(threads).skip(1) {
        assert!(
            one == served(h),
            "labels differ with {t} threads against one"
        );
    }
    for (h, w, _) in running {
        drop(h);
        w.join().expect("writer stops");
    }
}
