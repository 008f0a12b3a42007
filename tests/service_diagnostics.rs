//! The diagnostics of `/v1/stats` (the service's part): a real `urvc serve` over HTTP gives
//! the verdict and diagnostics `urvc stats` gives on the same episodes in ingest order.

mod service_support;

use std::time::{Duration, Instant};

use serde_json::Value;
use service_support::*;
use urvc::model::EpisodeRecord;
use urvc::synth::{generate, SynthConfig};

fn corpus(task: &str, progress_weight: f64, shared: f64, seed: u64) -> Vec<EpisodeRecord> {
    generate(&SynthConfig {
        episodes: 12,
        frames: 30,
        dim: 24,
        seed,
        task: task.into(),
        progress_weight,
        shared,
        ..SynthConfig::default()
    })
}

/// Polls `/v1/stats?task=` until its diagnostics belong to the task's current version (the
/// background computation is asynchronous by design); returns the stats object.
fn settled_stats(server: &Server, task: &str) -> Value {
    let t0 = Instant::now();
    let mut seen_not_current = Vec::new();
    loop {
        let (s, v) = server.get(&format!("/v1/stats?task={task}"));
        assert_eq!(s, 200, "{v}");
        let status = v["diagnostics_status"]
            .as_str()
            .expect("status")
            .to_string();
        match status.as_str() {
            "current" => {
                assert_eq!(
                    v["diagnostics_version"], v["corpus_version"],
                    "current diagnostics belong to the stats' version: {v}"
                );
                return v;
            }
            "pending" => assert!(v["diagnostics"].is_null(), "{v}"),
            "stale" => assert!(
                v["diagnostics_version"].as_u64() < v["corpus_version"].as_u64(),
                "{v}"
            ),
            other => panic!("unknown diagnostics_status {other:?}: {v}"),
        }
        seen_not_current.push(status);
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "diagnostics never became current ({seen_not_current:?}); log:\n{}",
            server.log()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn stats_carry_the_verdict_and_diagnostics_of_urvc_stats() {
    let tmp = tempdir();
    let server = Server::start(tmp.path(), &[], &[]);
    // One task whose embeddings ignore progress (a shared scene vector dominates), one whose
    // embeddings follow it.
    let flat = corpus("flat", 0.0, 3.0, 5);
    let good = corpus("good", 1.0, 0.0, 6);
    let (s, v) = server.post_ndjson(&flat[..6].iter().collect::<Vec<_>>());
    assert_eq!(s, 201, "{v}");
    let (s, v) = server.post_ndjson(&good.iter().collect::<Vec<_>>());
    assert_eq!(s, 201, "{v}");
    for r in &flat[6..] {
        let (s, v) = server.post_one(r);
        assert_eq!(s, 201, "{v}");
    }
    let flat_order: Vec<&EpisodeRecord> = flat.iter().collect();
    let good_order: Vec<&EpisodeRecord> = good.iter().collect();
    for (task, order, informative) in [("flat", &flat_order, false), ("good", &good_order, true)] {
        let served = settled_stats(&server, task);
        let d = &served["diagnostics"];
        assert_eq!(
            d["informative"],
            Value::Bool(informative),
            "task {task}: {d}"
        );
        assert!(
            d["reason"].as_str().is_some_and(|r| r.len() > 10),
            "task {task}: a reason in words: {d}"
        );
        let cli = batch_stats(tmp.path(), order, &[]);
        assert_eq!(cli.len(), 1);
        assert_eq!(
            d, &cli[0]["diagnostics"],
            "task {task}: served diagnostics equal urvc stats on the same episodes"
        );
        // An episode's labels say whether its task's correction is informative.
        let (s, labels) = server.get(&format!("/v1/episodes/{}/labels", order[0].episode_id));
        assert_eq!(s, 200, "{labels}");
        assert_eq!(
            labels["informative"],
            Value::Bool(informative),
            "task {task}"
        );
        assert_eq!(labels["diagnostics_status"], "current", "task {task}");
        // `urvc correct` says the same on stderr, in words, with what to try when not.
        let input = tmp.path().join(format!("{task}.jsonl"));
        std::fs::write(&input, service_support::ndjson(order)).expect("write");
        let o = std::process::Command::new(service_support::BIN)
            .args(["correct", "--input"])
            .arg(&input)
            .arg("--output")
            .arg(tmp.path().join(format!("{task}-labels.jsonl")))
            .output()
            .expect("urvc correct");
        assert!(o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        let verdict = if informative {
            "informative"
        } else {
            "NOT informative"
        };
        let line = format!(
            "urvc: task {task:?}: {verdict}: {}",
            d["reason"].as_str().unwrap_or("")
        );
        assert!(err.lines().any(|l| l == line), "{line:?} not in: {err}");
        assert_eq!(err.contains("try better embeddings"), !informative, "{err}");
    }
    // The all-tasks answer carries them too.
    let (s, all) = server.get("/v1/stats");
    assert_eq!(s, 200);
    let tasks = all["tasks"].as_array().expect("tasks");
    assert_eq!(tasks.len(), 2);
    for t in tasks {
        assert_eq!(t["diagnostics_status"], "current", "{t}");
        assert_eq!(
            t["diagnostics"]["informative"],
            Value::Bool(t["task"] == "good"),
            "{t}"
        );
    }
}

#[test]
fn diagnostics_follow_the_corpus_after_a_deletion() {
    let tmp = tempdir();
    let server = Server::start(tmp.path(), &[], &[]);
    let good = corpus("good", 1.0, 0.0, 9);
    let (s, v) = server.post_ndjson(&good.iter().collect::<Vec<_>>());
    assert_eq!(s, 201, "{v}");
    let before = settled_stats(&server, "good");
    // An unchanged corpus answers 304 to a client holding the ETag.
    let etag = agent()
        .get(&server.url("/v1/stats?task=good"))
        .call()
        .expect("stats")
        .header("ETag")
        .expect("etag")
        .to_string();
    let r = agent()
        .get(&server.url("/v1/stats?task=good"))
        .set("If-None-Match", &etag)
        .call()
        .expect("stats");
    assert_eq!(r.status(), 304);
    let deleted = &good[3].episode_id;
    let (s, v) = server.delete(deleted);
    assert_eq!(s, 200, "{v}");
    let after = settled_stats(&server, "good");
    assert!(after["corpus_version"].as_u64() > before["corpus_version"].as_u64());
    let rest: Vec<&EpisodeRecord> = good.iter().filter(|r| &r.episode_id != deleted).collect();
    let cli = batch_stats(tmp.path(), &rest, &[]);
    assert_eq!(after["diagnostics"], cli[0]["diagnostics"]);
    assert_ne!(
        after["diagnostics"], before["diagnostics"],
        "one episode fewer changes the similarity samples"
    );
}

#[test]
fn diagnostics_switched_off_are_answered_as_off() {
    let tmp = tempdir();
    let server = Server::start(tmp.path(), &[("URVC_DIAGNOSTICS", "false")], &[]);
    let good = corpus("good", 1.0, 0.0, 3);
    let (s, v) = server.post_ndjson(&good.iter().collect::<Vec<_>>());
    assert_eq!(s, 201, "{v}");
    let (s, v) = server.get("/v1/stats?task=good");
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["diagnostics_status"], "off", "{v}");
    assert!(v["diagnostics"].is_null() && v["diagnostics_version"].is_null());
    let (_, labels) = server.get(&format!("/v1/episodes/{}/labels", good[0].episode_id));
    assert!(labels["informative"].is_null(), "{labels}");
    assert_eq!(labels["diagnostics_status"], "off", "{labels}");
    assert_eq!(v["episodes"], 12, "the stats themselves are there");
}

/// Past `server.diagnostics_max_episodes` a task is judged on that many episodes, evenly
/// spaced in ingest order (first and last included): the answer says so, and it is what
/// `urvc stats` gives on those episodes.
#[test]
fn a_large_task_is_judged_on_an_even_sample_and_says_so() {
    let tmp = tempdir();
    let server = Server::start(tmp.path(), &[("URVC_DIAGNOSTICS_MAX_EPISODES", "5")], &[]);
    let good = corpus("good", 1.0, 0.0, 6);
    let (s, v) = server.post_ndjson(&good.iter().collect::<Vec<_>>());
    assert_eq!(s, 201, "{v}");
    let served = settled_stats(&server, "good");
    assert_eq!(
        served["diagnostics_sample"],
        serde_json::json!({"episodes": 5, "of": good.len()}),
        "{served}"
    );
    // 12 episodes, 5 evenly spaced: positions 0, 2, 5, 8, 11.
    let sample: Vec<&EpisodeRecord> = [0, 2, 5, 8, 11].iter().map(|&i| &good[i]).collect();
    let cli = batch_stats(tmp.path(), &sample, &[]);
    assert_eq!(served["diagnostics"], cli[0]["diagnostics"]);
    // Below the cap: every episode, and no sample reported.
    let server2_dir = tempdir();
    let server2 = Server::start(server2_dir.path(), &[], &[]);
    let (s, v) = server2.post_ndjson(&good.iter().collect::<Vec<_>>());
    assert_eq!(s, 201, "{v}");
    let all = settled_stats(&server2, "good");
    assert!(all["diagnostics_sample"].is_null(), "{all}");
}
