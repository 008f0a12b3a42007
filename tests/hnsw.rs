//! The hnsw engine: agreement with exact within a stated bound, exactness where
//! it must be exact, and the service's engine switch, equality with batch and deletions —
//! against a real `urvc serve` over HTTP.

mod service_support;

use service_support::*;
use urvc::correct::{RunOptions, TaskResult};
use urvc::index::IndexParams;
use urvc::index::{correct_corpus, correct_task, Engine};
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
        threads: 2,
        keep_used: true,
        ..RunOptions::default()
    };
    correct_task("t", &refs, params, engine, opts, &mut |_| {})
}

fn small_index() -> IndexParams {
    IndexParams {
        episodes_per_query: 12,
        fit_frames: 400,
        ..IndexParams::default()
    }
}

/// The bound this test states (the engine's targets): on an informative synthetic corpus where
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
    // Every 3rd frame indexed: these episodes have 40 frames, and the default (every 8th,
    // for 150-frame recordings) would leave 6 points per episode.
    let ip = IndexParams {
        insert_stride: 3,
        ..small_index()
    };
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
    let a = urvc::index::agreement::agreement(&exact, &hnsw);
    let (recall, mae) = (a.recall, a.mae);
    assert!(recall >= 0.95, "recall of representatives {recall}");
    assert!(mae <= 0.005, "mean absolute label error {mae}");
    for l in &hnsw.labels {
        for (g, c) in l.g.iter().zip(l.corrected.iter()) {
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
    let engine = Engine::Hnsw {
        index: IndexParams::default(),
        switch_frames: 1,
    };
    let err = correct_corpus(
        &eps,
        &Params::default(),
        engine,
        RunOptions::default(),
        &mut |_, _| {},
    )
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
    for r in &all[4..31] {
        let (s, v) = server.post_one(r);
        assert_eq!(s, 201, "{v}");
    }
    assert_eq!(engine_of(&server), "hnsw", "past the switch size");
    // A write of several episodes: each must be in the graphs before the next is matched
    // (a write's inserts are deferred to run beside its relabelling), as in batch.
    let (s, v) = server.post_ndjson(&all[31..35].iter().collect::<Vec<_>>());
    assert_eq!(s, 201, "{v}");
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

/// A server on `config` that has taken the first 30 episodes of [`serve_corpus`] one at a
/// time, past the switch to hnsw.
fn serve_thirty(config: &str) -> (tempfile::TempDir, Server, Vec<urvc::model::EpisodeRecord>) {
    let tmp = tempdir();
    let cfg = tmp.path().join("urvc.toml");
    std::fs::write(&cfg, config).expect("config");
    let cfg_arg = cfg.to_string_lossy().to_string();
    let server = Server::start(tmp.path(), &[], &["--config", &cfg_arg]);
    let all = serve_corpus();
    for r in &all[..30] {
        let (s, v) = server.post_one(r);
        assert_eq!(s, 201, "{v}");
    }
    assert_eq!(engine_of(&server), "hnsw");
    (tmp, server, all)
}

/// With `index.match_radius` below 1, each nominated pair is matched on the new episode's
/// window only: the service still serves what batch computes with the same radius, and the
/// radius is in effect (batch on whole episodes gives other labels).
#[test]
fn a_match_radius_matches_windows_in_the_service_as_in_batch() {
    let (tmp, server, all) = serve_thirty(&format!("{SERVE_CONFIG}match_radius = 0.15\n"));
    let order: Vec<String> = all[..30].iter().map(|r| r.episode_id.clone()).collect();
    let mut args = BATCH_ARGS.to_vec();
    args.extend(["--index-match-radius", "0.15"]);
    assert_server_matches_batch(&server, tmp.path(), &all, &order, &args);
    let recs: Vec<_> = all[..30].iter().collect();
    let whole = batch_labels(tmp.path(), &recs, BATCH_ARGS);
    assert!(
        order
            .iter()
            .any(|id| server.labels(id).corrected != whole[id].corrected),
        "a radius of 0.15 changed no label: the windows are not in effect"
    );
}

/// `auto` (the default engine) is the exact engine, uncapped, below
/// `engine.auto_switch_frames`: its labels are `urvc correct`'s. At the switch it is capped
/// at m = 24 and matched by the graphs from then on: its labels are then
/// `urvc correct --engine hnsw --top-m 24` switching at the same size. The switch is logged
/// and reported in `/v1/stats`.
#[test]
fn auto_is_exact_below_the_switch_and_capped_hnsw_past_it() {
    let tmp = tempdir();
    let cfg = tmp.path().join("urvc.toml");
    // 20-frame episodes: the switch at 30 episodes, past the cap of 24 other episodes.
    std::fs::write(
        &cfg,
        "[engine]\nauto_switch_frames = 600\n[engine.index]\nfit_frames = 600\nepisodes_per_query = 6\n",
    )
    .expect("config");
    let cfg_arg = cfg.to_string_lossy().to_string();
    let server = Server::start(
        tmp.path(),
        &[("RUST_LOG", "info,hnsw_rs=warn")],
        &["--config", &cfg_arg],
    );
    let all = serve_corpus();
    let (s, v) = server.post_ndjson(&all[..29].iter().collect::<Vec<_>>());
    assert_eq!(s, 201, "{v}");
    assert_eq!(engine_of(&server), "exact", "below the switch size");
    let (_, stats) = server.get("/v1/stats?task=default");
    assert_eq!(stats["switch_frames"], 600, "{stats}");
    let order: Vec<String> = all.iter().map(|r| r.episode_id.clone()).collect();
    assert_server_matches_batch(&server, tmp.path(), &all, &order[..29], &[]);
    // The cap would have changed labels here: the exact phase is uncapped.
    let recs: Vec<_> = all[..29].iter().collect();
    let capped = batch_labels(tmp.path(), &recs, &["--top-m", "24"]);
    assert!(
        order[..29]
            .iter()
            .any(|id| server.labels(id).corrected != capped[id].corrected),
        "no label differs under a cap of 24: the test cannot tell uncapped from capped"
    );
    assert!(!server.log().contains("switched from the exact engine"));
    let (s, v) = server.post_one(&all[29]);
    assert_eq!(s, 201, "{v}");
    assert_eq!(engine_of(&server), "hnsw", "at the switch size");
    assert!(
        server
            .log()
            .contains("switched from the exact engine to hnsw"),
        "the switch is logged"
    );
    let hnsw_args = [
        "--engine",
        "hnsw",
        "--top-m",
        "24",
        "--index-fit-frames",
        "600",
        "--index-episodes-per-query",
        "6",
    ];
    assert_server_matches_batch(&server, tmp.path(), &all, &order[..30], &hnsw_args);
    for r in &all[30..] {
        let (s, v) = server.post_one(r);
        assert_eq!(s, 201, "{v}");
    }
    assert_server_matches_batch(&server, tmp.path(), &all, &order, &hnsw_args);
    let (_, stats) = server.get("/v1/stats?task=default");
    assert_eq!(stats["params"]["top_m"], 24, "{stats}");
}

fn index_stats(server: &Server) -> serde_json::Value {
    let (s, v) = server.get("/v1/stats?task=default");
    assert_eq!(s, 200, "{v}");
    let stats = if v.is_array() { v[0].clone() } else { v };
    stats["index"].clone()
}

/// The log written since `from` bytes.
fn log_since(server: &Server, from: usize) -> String {
    server.log().get(from..).unwrap_or_default().to_string()
}

/// The current checkpoint directory of a data directory.
fn checkpoint_dir(data: &std::path::Path) -> std::path::PathBuf {
    let name = std::fs::read_to_string(data.join("index/CURRENT")).expect("index/CURRENT");
    data.join("index").join(name.trim())
}

fn same_labels(server: &Server, before: &[urvc::model::Labels], what: &str) {
    for b in before {
        let a = server.labels(&b.episode_id);
        assert_eq!(a.corrected, b.corrected, "{what}: {}", b.episode_id);
        assert_eq!(a.num_matches, b.num_matches, "{what}: {}", b.episode_id);
        assert_eq!(a.advantage, b.advantage, "{what}: {}", b.episode_id);
        assert_eq!(a.positive, b.positive, "{what}: {}", b.episode_id);
    }
}

/// Persistence of the hnsw state: a clean shutdown checkpoints the graphs and the match
/// state; the next start loads them (no graph rebuilt, no replay) and serves the same labels
/// computed from them; damaged or missing graph files are rebuilt from the store with a log
/// line; a damaged state file makes the start rebuild everything from the store; after a
/// kill -9 the start loads the last checkpoint and adds the episodes acknowledged since.
#[test]
fn the_hnsw_state_survives_restarts_and_damaged_files_are_rebuilt() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let cfg = tmp.path().join("urvc.toml");
    std::fs::write(&cfg, SERVE_CONFIG).expect("config");
    let cfg_arg = cfg.to_string_lossy().to_string();
    let env = [("RUST_LOG", "info,hnsw_rs=warn")];
    let args = ["--config", cfg_arg.as_str()];
    let all = serve_corpus();
    let server = Server::start(tmp.path(), &env, &args);
    for r in &all[..30] {
        let (s, v) = server.post_one(r);
        assert_eq!(s, 201, "{v}");
    }
    assert_eq!(engine_of(&server), "hnsw");
    let ids: Vec<String> = all[..30].iter().map(|r| r.episode_id.clone()).collect();
    let before: Vec<_> = ids.iter().map(|id| server.labels(id)).collect();
    let built = index_stats(&server);
    assert_eq!(built["bands_loaded"], 0, "{built}");
    assert!(built["points"].as_u64().unwrap_or(0) > 0, "{built}");
    assert!(server.terminate(), "clean shutdown");
    assert!(checkpoint_dir(&data).join("manifest.json").is_file());

    // 1. Loaded, not rebuilt; labels recomputed from the loaded state (the labels file a
    // clean shutdown also leaves is removed, so it cannot be what is served).
    std::fs::remove_file(data.join("labels-at-shutdown.json")).expect("saved labels");
    let mark = server_log_len(tmp.path());
    let server = Server::start(tmp.path(), &env, &args);
    same_labels(&server, &before, "after a clean restart");
    let loaded = index_stats(&server);
    assert_eq!(loaded["bands_rebuilt"], 0, "{loaded}");
    assert_eq!(loaded["bands_loaded"], built["bands"], "{loaded}");
    assert_eq!(loaded["points"], built["points"], "{loaded}");
    let log = log_since(&server, mark);
    assert!(
        log.contains("hnsw state loaded from the index checkpoint"),
        "{log}"
    );
    assert!(!log.contains("switched from the exact engine"), "{log}");
    // The loaded graphs keep nominating: a new episode is matched and labelled.
    let (s, v) = server.post_one(&all[30]);
    assert_eq!(s, 201, "{v}");
    let fresh = server.labels(&all[30].episode_id);
    assert!(fresh.num_matches.iter().any(|&n| n > 0), "{fresh:?}");
    let before: Vec<_> = all[..31]
        .iter()
        .map(|r| server.labels(&r.episode_id))
        .collect();
    assert!(server.terminate(), "clean shutdown");

    // 2. One graph file damaged, another missing: those bands are rebuilt from the store.
    let dir = checkpoint_dir(&data);
    let mut graphs: Vec<_> = std::fs::read_dir(&dir)
        .expect("checkpoint dir")
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.to_string_lossy().ends_with(".hnsw.graph"))
        .collect();
    graphs.sort();
    assert!(graphs.len() >= 2, "{graphs:?}");
    let mut bytes = std::fs::read(&graphs[0]).expect("graph file");
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x5a;
    std::fs::write(&graphs[0], &bytes).expect("damage");
    let data_file = graphs[1]
        .to_string_lossy()
        .replace(".hnsw.graph", ".hnsw.data");
    std::fs::remove_file(&data_file).expect("remove a data file");
    std::fs::remove_file(data.join("labels-at-shutdown.json")).expect("saved labels");
    let mark = server_log_len(tmp.path());
    let server = Server::start(tmp.path(), &env, &args);
    same_labels(&server, &before, "after damaged graph files");
    let st = index_stats(&server);
    assert_eq!(st["bands_rebuilt"], 2, "{st}");
    let log = log_since(&server, mark);
    assert!(log.contains("band graph not loadable"), "{log}");
    let (s, v) = server.post_one(&all[31]);
    assert_eq!(s, 201, "{v}");

    // 3. Episodes acknowledged after the last checkpoint survive a kill -9: the start loads
    // the checkpoint and adds them.
    let (s, v) = server.post_one(&all[32]);
    assert_eq!(s, 201, "{v}");
    let (s, v) = server.delete(&all[0].episode_id);
    assert_eq!(s, 200, "{v}");
    let version = server.version();
    server.kill9();
    let mark = server_log_len(tmp.path());
    let server = Server::start(tmp.path(), &env, &args);
    assert_eq!(server.version(), version);
    let log = log_since(&server, mark);
    assert!(
        log.contains("hnsw state loaded from the index checkpoint"),
        "{log}"
    );
    assert!(log.contains("added_since=2"), "{log}");
    assert!(log.contains("deleted_since=1"), "{log}");
    // The graphs hold frame keys, not vectors: the deleted episode's vectors left with it,
    // so the bands holding its points are rebuilt without them instead of loaded.
    assert!(
        log.contains("tombstones of episodes whose vectors are gone"),
        "{log}"
    );
    let st = index_stats(&server);
    assert!(st["bands_rebuilt"].as_u64().unwrap_or(0) >= 1, "{st}");
    assert_eq!(st["dead"], 0, "{st}");
    let mut listed = server.list();
    listed.sort();
    let mut want: Vec<String> = all[1..33].iter().map(|r| r.episode_id.clone()).collect();
    want.sort();
    assert_eq!(listed, want);
    for id in &want {
        let l = server.labels(id);
        assert!(l.num_matches.iter().any(|&n| n > 0), "{id}: {l:?}");
    }
    assert!(server.terminate(), "clean shutdown");

    // 4. A damaged state file: the checkpoint is not used, everything is rebuilt from the
    // store, with a log line, and the service still serves every episode.
    let dir = checkpoint_dir(&data);
    let state = std::fs::read_dir(&dir)
        .expect("checkpoint dir")
        .flatten()
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|x| x == "state"))
        .expect("a state file");
    let mut bytes = std::fs::read(&state).expect("state file");
    let last = bytes.len() - 1;
    bytes[last] ^= 0xff;
    std::fs::write(&state, &bytes).expect("damage");
    std::fs::remove_file(data.join("labels-at-shutdown.json")).expect("saved labels");
    let mark = server_log_len(tmp.path());
    let server = Server::start(tmp.path(), &env, &args);
    let log = log_since(&server, mark);
    assert!(log.contains("index checkpoint not used"), "{log}");
    assert!(log.contains("switched from the exact engine"), "{log}");
    assert_eq!(server.list().len(), want.len());
}

/// A data directory whose checkpoint format 1 wrote (each frame's kept representatives as
/// `(sim, slot, k)` lists, before they became rows of frame ids; tests/data/checkpoint-v1,
/// made by 0d707f1, with a deleted episode) is loaded, not rebuilt, and serves the labels
/// that build served; the next clean shutdown writes the current format, which loads to the
/// same labels again.
#[test]
fn a_format_1_checkpoint_is_still_loaded_with_the_labels_it_served() {
    an_older_checkpoint_is_loaded_with_the_labels_it_served("checkpoint-v1");
}

/// The same for format 3 (rows with f32 keys only, before capped rows held 16-bit codes;
/// tests/data/checkpoint-v3, made by 608290e the same way): its rows keep their f32 keys,
/// the new episode's get codes, and both serve the same labels after the next restart.
#[test]
fn a_format_3_checkpoint_is_still_loaded_with_the_labels_it_served() {
    an_older_checkpoint_is_loaded_with_the_labels_it_served("checkpoint-v3");
}

fn an_older_checkpoint_is_loaded_with_the_labels_it_served(name: &str) {
    let fixture = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name);
    let tmp = tempdir();
    copy_dir(&fixture.join("data"), &tmp.path().join("data"));
    let cfg = fixture.join("urvc.toml").to_string_lossy().to_string();
    let env = [("RUST_LOG", "info,hnsw_rs=warn")];
    let args = ["--config", cfg.as_str()];
    let served: Vec<urvc::model::Labels> = std::fs::read_to_string(fixture.join("labels.jsonl"))
        .expect("fixture labels")
        .lines()
        .map(|l| serde_json::from_str(l).expect("a labels line"))
        .collect();
    assert_eq!(served.len(), 29);
    let server = Server::start(tmp.path(), &env, &args);
    let log = log_since(&server, 0);
    assert!(
        log.contains("hnsw state loaded from the index checkpoint"),
        "{log}"
    );
    assert!(!log.contains("index checkpoint not used"), "{log}");
    same_labels(&server, &served, &format!("from {name}"));
    // It keeps matching: a new episode is labelled from the loaded lists.
    let all = serve_corpus();
    let (s, v) = server.post_one(&all[30]);
    assert_eq!(s, 201, "{v}");
    let after: Vec<_> = served
        .iter()
        .map(|b| b.episode_id.clone())
        .chain([all[30].episode_id.clone()])
        .map(|id| server.labels(&id))
        .collect();
    assert!(
        after[29].num_matches.iter().any(|&n| n > 0),
        "{:?}",
        after[29]
    );
    assert!(server.terminate(), "clean shutdown");
    let manifest =
        std::fs::read_to_string(checkpoint_dir(&tmp.path().join("data")).join("manifest.json"))
            .expect("manifest");
    assert!(manifest.contains("\"format\": 4"), "{manifest}");
    std::fs::remove_file(tmp.path().join("data/labels-at-shutdown.json")).expect("saved labels");
    let mark = server_log_len(tmp.path());
    let server = Server::start(tmp.path(), &env, &args);
    assert!(log_since(&server, mark).contains("hnsw state loaded from the index checkpoint"));
    same_labels(
        &server,
        &after,
        &format!("from the format-4 checkpoint written after {name}"),
    );
}

fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).expect("mkdir");
    for e in std::fs::read_dir(from).expect("fixture dir").flatten() {
        let (src, dst) = (e.path(), to.join(e.file_name()));
        if src.is_dir() {
            copy_dir(&src, &dst);
        } else {
            std::fs::copy(&src, &dst).expect("copy");
        }
    }
}

fn server_log_len(dir: &std::path::Path) -> usize {
    std::fs::read_to_string(dir.join("server.log"))
        .map(|s| s.len())
        .unwrap_or(0)
}

/// `engine.checkpoint_every`: the writer checkpoints every n versions, so a kill -9 leaves
/// at most n − 1 episodes for the next start to add on top of the last checkpoint.
#[test]
fn periodic_checkpoints_bound_what_a_crash_replays() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let cfg = tmp.path().join("urvc.toml");
    std::fs::write(
        &cfg,
        SERVE_CONFIG.replace("[engine]\n", "[engine]\ncheckpoint_every = 4\n"),
    )
    .expect("config");
    let cfg_arg = cfg.to_string_lossy().to_string();
    let env = [("RUST_LOG", "info,hnsw_rs=warn")];
    let args = ["--config", cfg_arg.as_str()];
    let all = serve_corpus();
    let server = Server::start(tmp.path(), &env, &args);
    // 22 versions: checkpoints at 4, 8, ..., 20; versions 21 and 22 come after the last.
    for r in &all[..22] {
        let (s, v) = server.post_one(r);
        assert_eq!(s, 201, "{v}");
    }
    assert_eq!(server.version(), 22);
    let current = std::fs::read_to_string(data.join("index/CURRENT")).expect("CURRENT");
    assert_eq!(current.trim(), "v000000000020");
    let older: Vec<_> = std::fs::read_dir(data.join("index"))
        .expect("index dir")
        .flatten()
        .filter(|e| e.path().is_dir())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect();
    assert_eq!(
        older,
        vec!["v000000000020".to_string()],
        "superseded ones removed"
    );
    let ids: Vec<String> = all[..22].iter().map(|r| r.episode_id.clone()).collect();
    server.kill9();
    let mark = server_log_len(tmp.path());
    let server = Server::start(tmp.path(), &env, &args);
    let log = log_since(&server, mark);
    assert!(log.contains("checkpoint_version=20"), "{log}");
    assert!(log.contains("added_since=2"), "{log}");
    let mut listed = server.list();
    listed.sort();
    let mut want = ids.clone();
    want.sort();
    assert_eq!(listed, want);
    assert_eq!(engine_of(&server), "hnsw");
}

/// `urvc export --format jsonl` of the data directory under `tmp` (at `version`, or the
/// latest), read back.
fn export_jsonl(tmp: &std::path::Path, version: Option<u64>) -> Vec<urvc::model::Labels> {
    let out = tmp.join(format!("export-{version:?}.jsonl"));
    let mut cmd = std::process::Command::new(BIN);
    cmd.args(["export", "--format", "jsonl", "--data-dir"])
        .arg(tmp.join("data"))
        .arg("--output")
        .arg(&out);
    if let Some(v) = version {
        cmd.args(["--version", &v.to_string()]);
    }
    let st = cmd.output().expect("run urvc export");
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let text = std::fs::read_to_string(&out).expect("export");
    text.lines()
        .map(|l| serde_json::from_str(l).expect("labels line"))
        .collect()
}

/// An export of a past version of an hnsw task recomputes its labels with the hnsw engine and
/// the graph settings recorded with its stats: the labels the service published then (not
/// exact's, which differ, and which at 10^4 episodes would take hours).
#[test]
fn exports_of_past_hnsw_versions_recompute_what_was_served() {
    let (tmp, server, all) = serve_thirty(SERVE_CONFIG);
    let v30 = server.version();
    let served: Vec<_> = all[..30]
        .iter()
        .map(|r| server.labels(&r.episode_id))
        .collect();
    for r in &all[30..33] {
        let (s, v) = server.post_one(r);
        assert_eq!(s, 201, "{v}");
    }
    let exported = export_jsonl(tmp.path(), Some(v30));
    assert_eq!(exported.len(), 30);
    let mut differs_from_exact = false;
    let exact = batch_labels(
        tmp.path(),
        &all[..30].iter().collect::<Vec<_>>(),
        &["--top-m", "4"],
    );
    for (e, s) in exported.iter().zip(&served) {
        assert_eq!(e.episode_id, s.episode_id);
        assert_eq!(e.corrected, s.corrected, "{}", e.episode_id);
        assert_eq!(e.positive, s.positive, "{}", e.episode_id);
        differs_from_exact |= exact[&e.episode_id].corrected != e.corrected;
    }
    assert!(
        differs_from_exact,
        "on this corpus hnsw and exact differ, so the test tells them apart"
    );
}

/// With `engine.vectors = "f16"` the service holds every episode rounded to f16 and serves
/// what `urvc correct --vectors f16` computes; the labels stay within a small distance of
/// f32's, `/v1/stats` says how the vectors are held, an export recomputes what was served,
/// and the store keeps the rounded values: a restart at f32 refuses the f16 checkpoint (with
/// a log line) and, recomputing from the store, serves the same labels again.
#[test]
fn vectors_held_in_f16_serve_what_batch_computes_at_f16() {
    let config = SERVE_CONFIG.replacen("[engine]\n", "[engine]\nvectors = \"f16\"\n", 1);
    let (tmp, server, all) = serve_thirty(&config);
    let order: Vec<String> = all[..30].iter().map(|r| r.episode_id.clone()).collect();
    let mut f16_args = BATCH_ARGS.to_vec();
    f16_args.extend(["--vectors", "f16"]);
    assert_server_matches_batch(&server, tmp.path(), &all, &order, &f16_args);
    let (s, v) = server.get("/v1/stats?task=default");
    assert_eq!(s, 200, "{v}");
    let stats = if v.is_array() { v[0].clone() } else { v };
    assert_eq!(stats["vectors"], "f16", "{stats}");

    let recs: Vec<_> = all[..30].iter().collect();
    let f32_labels = batch_labels(tmp.path(), &recs, BATCH_ARGS);
    let served: Vec<_> = order.iter().map(|id| server.labels(id)).collect();
    let (mut sum, mut n, mut worst) = (0.0f64, 0usize, 0.0f64);
    for l in &served {
        for (a, b) in l
            .corrected
            .iter()
            .zip(f32_labels[&l.episode_id].corrected.iter())
        {
            let d = (a - b).abs();
            sum += d;
            n += 1;
            worst = worst.max(d);
        }
    }
    let mae = sum / n as f64;
    assert!(
        mae < 0.01,
        "f16 moved the labels by {mae} on average (worst {worst})"
    );

    let exported = export_jsonl(tmp.path(), None);
    assert_eq!(exported.len(), served.len());
    for (e, s) in exported.iter().zip(&served) {
        assert_eq!(e.episode_id, s.episode_id);
        assert_eq!(e.corrected, s.corrected, "{}", e.episode_id);
    }

    assert!(server.terminate(), "clean shutdown");
    let from = server_log_len(tmp.path());
    let cfg = tmp.path().join("urvc.toml");
    std::fs::write(&cfg, SERVE_CONFIG).expect("config");
    let cfg_arg = cfg.to_string_lossy().to_string();
    let server = Server::start(tmp.path(), &[], &["--config", &cfg_arg]);
    let log = log_since(&server, from);
    assert!(
        log.contains("made with vectors held in f16, this run holds them in f32"),
        "{log}"
    );
    same_labels(&server, &served, "restarted at f32 on the rounded store");
}

/// `urvc audit` on a stopped service's data directory. With every episode audited, its errors
/// are those of the served labels against `urvc correct --engine exact` on the same episodes
/// in the same order; with a sample, those of the sampled episodes alone; where the service
/// runs exact, they are zero. A task that does not exist is refused by name.
#[test]
fn audit_measures_the_served_labels_against_exact() {
    let (tmp, server, all) = serve_thirty(SERVE_CONFIG);
    let served: Vec<urvc::model::Labels> = all[..30]
        .iter()
        .map(|r| server.labels(&r.episode_id))
        .collect();
    assert!(server.terminate(), "clean shutdown");
    let recs: Vec<_> = all[..30].iter().collect();
    let exact = batch_labels(tmp.path(), &recs, &["--engine", "exact", "--top-m", "4"]);
    let errors = |which: &[usize]| -> Vec<f64> {
        which
            .iter()
            .flat_map(|&i| {
                let s = &served[i];
                let e = &exact[&s.episode_id];
                s.corrected
                    .iter()
                    .zip(e.corrected.iter())
                    .map(|(a, b)| (a - b).abs())
                    .collect::<Vec<_>>()
            })
            .collect()
    };
    let cfg = tmp.path().join("urvc.toml");
    let audit = |extra: &[&str]| -> std::process::Output {
        std::process::Command::new(BIN)
            .arg("audit")
            .arg("--config")
            .arg(&cfg)
            .arg("--data-dir")
            .arg(tmp.path().join("data"))
            .args(extra)
            .env("RUST_LOG", "warn")
            .output()
            .expect("run urvc audit")
    };
    let report = |extra: &[&str]| -> serde_json::Value {
        let out = audit(extra);
        assert!(
            out.status.success(),
            "urvc audit {extra:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("audit JSON");
        assert_eq!(v.as_array().map(Vec::len), Some(1), "{v}");
        v[0].clone()
    };
    let check = |v: &serde_json::Value, want: &[f64]| {
        let mean = want.iter().sum::<f64>() / want.len() as f64;
        let max = want.iter().copied().fold(0.0, f64::max);
        assert_eq!(v["frames_audited"], want.len(), "{v}");
        assert!(
            (v["mae"].as_f64().unwrap_or(-1.0) - mean).abs() < 1e-12,
            "{v} vs {mean}"
        );
        assert!(
            (v["max_abs_error"].as_f64().unwrap_or(-1.0) - max).abs() < 1e-12,
            "{v}"
        );
    };
    let everything: Vec<usize> = (0..30).collect();
    let whole = errors(&everything);
    assert!(
        whole.iter().any(|&e| e > 0.0),
        "at 6 nominations per query some label must differ from exact for this test to mean anything"
    );
    let v = report(&["--episodes", "30"]);
    assert_eq!(v["engine"], "hnsw", "{v}");
    assert_eq!(v["episodes"], 30, "{v}");
    check(&v, &whole);
    let sampled = urvc::audit::spread(30, 5);
    assert_eq!(sampled.len(), 5);
    let v = report(&["--episodes", "5"]);
    assert_eq!(v["episodes_audited"], 5, "{v}");
    check(&v, &errors(&sampled));
    let v = report(&["--episodes", "30", "--engine", "exact"]);
    assert_eq!(v["engine"], "exact", "{v}");
    check(&v, &vec![0.0; whole.len()]);
    let out = audit(&["--task", "no-such-task"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no-such-task") && err.contains("default"),
        "{err}"
    );
}
