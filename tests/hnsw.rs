//! The hnsw engine (issue 4): agreement with exact within a stated bound, exactness where
//! it must be exact, and the service's engine switch, equality with batch and deletions —
//! against a real `urvc serve` over HTTP.

mod service_support;

use service_support::*;
use urvc::correct::{correct_corpus, correct_task, Engine, RunOptions, TaskResult};
use urvc::index::IndexParams;
use urvc::model::{validate, Episode, Params};
use urvc::synth::{generate, SynthConfig};

fn corpus(episodes: usize, frames: usize, dim: usize, seed: u64) -> Vec<Episode> {
    generate(&SynthConfig {
        episodes,
        frames,
        dim,
        seed,
        ..SynthConfig::default()
    })
    .into_iter()
    .map(|r| validate(r).expect("valid synthetic episode"))
    .collect()
}

fn run(episodes: &[Episode], params: &Params, engine: Engine) -> TaskResult {
    let refs: Vec<&Episode> = episodes.iter().collect();
    let opts = RunOptions {
        engine,
        threads: 2,
        keep_used: true,
        ..RunOptions::default()
    };
    correct_task("t", &refs, params, opts, &mut |_| {})
}

fn small_index() -> IndexParams {
    IndexParams {
        episodes_per_query: 10,
        fit_frames: 400,
        ..IndexParams::default()
    }
}

/// The bound this test states (issue 4's targets): on an informative synthetic corpus where
/// the graphs skip a real share of the pairs, at least 95% of the matches exact uses are
/// found, the mean label error is at most 0.005, and no label leaves its band.
#[test]
fn hnsw_labels_agree_with_exact_within_the_stated_bound() {
    let eps = corpus(120, 40, 48, 7);
    let params = Params {
        top_m: Some(6),
        ..Params::default()
    };
    let exact = run(&eps, &params, Engine::Exact);
    let ip = small_index();
    let hnsw = run(
        &eps,
        &params,
        Engine::Hnsw {
            index: ip,
            switch_frames: ip.fit_frames,
        },
    );
    assert!(
        hnsw.work.episode_pairs < exact.work.episode_pairs * 3 / 4,
        "the graphs must skip pairs for this test to mean anything: {} of {}",
        hnsw.work.episode_pairs,
        exact.work.episode_pairs
    );
    let (recall, mae, _p99, _max, _pos) = urvc::bench_index::agreement(&exact, &hnsw);
    assert!(recall >= 0.95, "recall of representatives {recall}");
    assert!(mae <= 0.005, "mean absolute label error {mae}");
    for l in &hnsw.labels {
        for (g, c) in l.g.iter().zip(&l.corrected) {
            assert!((c - g).abs() <= params.tau + 1e-12);
        }
        assert!(l.num_matches.iter().all(|&n| n <= 6));
    }
}

/// While a task has fewer episodes than a query nominates, every pair is matched: the
/// labels are the exact engine's, bit for bit.
#[test]
fn hnsw_with_fewer_episodes_than_nominated_is_exact() {
    let eps = corpus(9, 30, 32, 3);
    let params = Params {
        top_m: Some(4),
        ..Params::default()
    };
    let exact = run(&eps, &params, Engine::Exact);
    let ip = IndexParams {
        fit_frames: 1,
        ..small_index()
    };
    let hnsw = run(
        &eps,
        &params,
        Engine::Hnsw {
            index: ip,
            switch_frames: 1,
        },
    );
    assert_eq!(hnsw.work.episode_pairs, exact.work.episode_pairs);
    for (a, b) in exact.labels.iter().zip(&hnsw.labels) {
        assert_eq!(a.corrected, b.corrected);
        assert_eq!(a.positive, b.positive);
    }
}

#[test]
fn hnsw_without_a_cap_is_refused() {
    let eps = corpus(3, 10, 8, 1);
    let opts = RunOptions {
        engine: Engine::Hnsw {
            index: IndexParams::default(),
            switch_frames: 1,
        },
        ..RunOptions::default()
    };
    let err = correct_corpus(&eps, &Params::default(), opts, &mut |_, _| {})
        .expect_err("no cap must be an error");
    assert!(err.to_string().contains("top_m"), "{err}");
}

/// The same corpus twice gives the same labels: graphs are built deterministically.
#[test]
fn hnsw_is_deterministic() {
    let eps = corpus(40, 30, 32, 11);
    let params = Params {
        top_m: Some(5),
        ..Params::default()
    };
    let ip = small_index();
    let engine = Engine::Hnsw {
        index: ip,
        switch_frames: 200,
    };
    let a = run(&eps, &params, engine);
    let b = run(&eps, &params, engine);
    assert_eq!(a.work.episode_pairs, b.work.episode_pairs);
    for (x, y) in a.labels.iter().zip(&b.labels) {
        assert_eq!(x.corrected, y.corrected);
    }
}

const SERVE_CONFIG: &str = "[engine]\nkind = \"hnsw\"\ntop_m = 4\n[engine.index]\nfit_frames = 300\nepisodes_per_query = 6\nrebuild_dead_share = 0.001\n";
const BATCH_ARGS: &[&str] = &[
    "--engine",
    "hnsw",
    "--top-m",
    "4",
    "--index-fit-frames",
    "300",
    "--index-episodes-per-query",
    "6",
];

fn serve_corpus() -> Vec<urvc::model::EpisodeRecord> {
    generate(&SynthConfig {
        episodes: 36,
        frames: 20,
        dim: 24,
        seed: 5,
        ..SynthConfig::default()
    })
}

fn engine_of(server: &Server) -> String {
    let (s, v) = server.get("/v1/stats?task=default");
    assert_eq!(s, 200, "{v}");
    let stats = if v.is_array() { v[0].clone() } else { v };
    stats["engine"].as_str().unwrap_or("missing").to_string()
}

/// The service switches to hnsw once the task holds `index.fit_frames` frames, reports it in
/// `/v1/stats`, serves the labels `urvc correct --engine hnsw` gives on the same episodes in
/// the same order, and a deleted episode leaves no trace: the labels are those from before
/// it was ingested.
#[test]
fn served_hnsw_labels_equal_batch_and_deletion_leaves_no_trace() {
    let tmp = tempdir();
    let cfg = tmp.path().join("urvc.toml");
    std::fs::write(&cfg, SERVE_CONFIG).expect("config");
    let cfg_arg = cfg.to_string_lossy().to_string();
    let server = Server::start(tmp.path(), &[], &["--config", &cfg_arg]);
    let all = serve_corpus();
    let (s, v) = server.post_ndjson(&all[..4].iter().collect::<Vec<_>>());
    assert_eq!(s, 201, "{v}");
    assert_eq!(engine_of(&server), "exact", "below the switch size");
    for r in &all[4..35] {
        let (s, v) = server.post_one(r);
        assert_eq!(s, 201, "{v}");
    }
    assert_eq!(engine_of(&server), "hnsw", "past the switch size");
    let order: Vec<String> = all[..35].iter().map(|r| r.episode_id.clone()).collect();
    {
        let recs: Vec<_> = all[..35].iter().collect();
        let batch = batch_labels(tmp.path(), &recs, BATCH_ARGS);
        let mut bad = Vec::new();
        for id in &order {
            let s = server.labels(id);
            if s.corrected != batch[id].corrected {
                bad.push((
                    id.clone(),
                    s.num_matches.clone(),
                    batch[id].num_matches.clone(),
                ));
            }
        }
        assert!(bad.is_empty(), "{bad:?}");
    }
    assert_server_matches_batch(&server, tmp.path(), &all, &order, BATCH_ARGS);
    let before: Vec<_> = order.iter().map(|id| server.labels(id)).collect();
    // The last episode in, then out again.
    let (s, v) = server.post_one(&all[35]);
    assert_eq!(s, 201, "{v}");
    let (s, v) = server.delete(&all[35].episode_id);
    assert_eq!(s, 200, "{v}");
    for b in &before {
        let after = server.labels(&b.episode_id);
        assert_eq!(after.corrected, b.corrected, "{}", b.episode_id);
        assert_eq!(after.num_matches, b.num_matches, "{}", b.episode_id);
        assert_eq!(after.positive, b.positive, "{}", b.episode_id);
    }
    let (s, _) = server.get(&format!("/v1/episodes/{}/labels", all[35].episode_id));
    assert_eq!(s, 404);
    // A restart rebuilds the same graphs from the store: the same labels.
    assert!(server.terminate(), "clean shutdown");
    let server = Server::start(tmp.path(), &[], &["--config", &cfg_arg]);
    for b in &before {
        assert_eq!(server.labels(&b.episode_id).corrected, b.corrected);
    }
}

/// `auto` stays exact below `engine.auto_switch_frames` and switches at it.
#[test]
fn auto_switches_at_the_configured_size() {
    let tmp = tempdir();
    let cfg = tmp.path().join("urvc.toml");
    std::fs::write(
        &cfg,
        "[engine]\nkind = \"auto\"\nauto_switch_frames = 250\n[engine.index]\nproj_dim = 16\n",
    )
    .expect("config");
    let cfg_arg = cfg.to_string_lossy().to_string();
    let server = Server::start(
        tmp.path(),
        &[("RUST_LOG", "info,hnsw_rs=warn")],
        &["--config", &cfg_arg],
    );
    let all = serve_corpus();
    let mut frames = 0usize;
    for r in &all {
        let (s, v) = server.post_one(r);
        assert_eq!(s, 201, "{v}");
        frames += r.embeddings.as_ref().map_or(0, Vec::len);
        let want = if frames >= 250 { "hnsw" } else { "exact" };
        assert_eq!(engine_of(&server), want, "at {frames} frames");
        if frames >= 300 {
            break;
        }
    }
    assert!(frames >= 250, "the corpus must pass the switch size");
    assert!(
        server
            .log()
            .contains("switched from the exact engine to hnsw"),
        "the switch is logged"
    );
}
