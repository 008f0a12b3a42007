//! End-to-end tests of `urvc serve`: a real process on a free loopback port, driven over HTTP,
//! checked against the batch command (`urvc correct`) on the same corpus in ingest order.

mod service_support;

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rand::seq::{IndexedRandom, SliceRandom};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};
use service_support::*;
use urvc::model::{EpisodeRecord, Labels};

/// POSTs in a random order (singles and NDJSON batches), deletes a few, POSTs some back,
/// re-POSTs an identical one, and checks the served labels against batch.
fn incremental_case(seed: u64, args: &[&str], all: Vec<EpisodeRecord>) {
    let tmp = tempdir();
    let server = Server::start(tmp.path(), &[], args);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut shuffled: Vec<&EpisodeRecord> = all.iter().collect();
    shuffled.shuffle(&mut rng);
    let mut order: Vec<String> = Vec::new();
    let mut i = 0;
    let mut last_version = 0;
    while i < shuffled.len() {
        let take = if rng.random_bool(0.5) {
            1
        } else {
            rng.random_range(2..=4)
        }
        .min(shuffled.len() - i);
        let chunk = &shuffled[i..i + take];
        let (s, v) = if take == 1 {
            server.post_one(chunk[0])
        } else {
            server.post_ndjson(chunk)
        };
        assert_eq!(s, 201, "{v}");
        let version = v["corpus_version"].as_u64().expect("version");
        assert_eq!(version, last_version + 1, "one version per request");
        last_version = version;
        order.extend(chunk.iter().map(|r| r.episode_id.clone()));
        i += take;
    }
    // Delete three, then put two of them back: they join the end of the ingest order.
    let deleted: Vec<String> = order.choose_multiple(&mut rng, 3).cloned().collect();
    for id in &deleted {
        let (s, v) = server.delete(id);
        assert_eq!(s, 200, "{v}");
        order.retain(|x| x != id);
    }
    assert_server_matches_batch(&server, tmp.path(), &all, &order, args);
    let back: Vec<&EpisodeRecord> = deleted[..2]
        .iter()
        .map(|id| all.iter().find(|r| &r.episode_id == id).expect("record"))
        .collect();
    let (s, v) = server.post_ndjson(&back);
    assert_eq!(s, 201, "{v}");
    order.extend(back.iter().map(|r| r.episode_id.clone()));
    // An identical re-POST is a no-op that answers the version holding it.
    let again = all
        .iter()
        .find(|r| r.episode_id == order[0])
        .expect("record");
    let before = server.version();
    let (s, v) = server.post_one(again);
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["episodes"][0]["status"], "unchanged", "{v}");
    assert!(v["corpus_version"].as_u64().expect("v") <= before);
    assert_eq!(server.version(), before);
    assert_server_matches_batch(&server, tmp.path(), &all, &order, args);
}

#[test]
fn incremental_posts_and_deletes_equal_batch_uncapped() {
    incremental_case(1, &[], small_corpus(1));
}

#[test]
fn incremental_posts_and_deletes_equal_batch_with_top_m() {
    incremental_case(2, &["--top-m", "3"], small_corpus(2));
}

/// Components of ±0.25 in 16-d: dot products are exact multiples of 1/16, so similarity
/// ties are everywhere and the cap's tie order (earlier-ingested first) decides the labels.
fn tied_corpus(seed: u64, episodes: usize) -> Vec<EpisodeRecord> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..episodes)
        .map(|e| {
            let n = rng.random_range(3..=12);
            let rows: Vec<Vec<f32>> = (0..n)
                .map(|_| {
                    (0..16)
                        .map(|_| if rng.random_bool(0.5) { 0.25 } else { -0.25 })
                        .collect()
                })
                .collect();
            EpisodeRecord {
                episode_id: format!("tie-{e}"),
                embeddings: Some(rows),
                ..EpisodeRecord::default()
            }
        })
        .collect()
}

#[test]
fn incremental_equals_batch_under_similarity_ties_with_a_cap() {
    incremental_case(
        3,
        &["--top-m", "2", "--rho", "0.25", "--tau", "0.5"],
        tied_corpus(3, 14),
    );
}

#[test]
fn killed_server_keeps_every_acknowledged_episode() {
    let tmp = tempdir();
    let all = urvc::synth::generate(&urvc::synth::SynthConfig {
        episodes: 40,
        frames: 20,
        dim: 16,
        seed: 3,
        task: "fold".into(),
        ..urvc::synth::SynthConfig::default()
    });
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut acked: Vec<String> = Vec::new();
    let mut round = 0;
    loop {
        round += 1;
        let server = Server::start(tmp.path(), &[], &[]);
        let present = server.list();
        eprintln!(
            "round {round}: {} episodes stored, {} were acknowledged",
            present.len(),
            acked.len()
        );
        // Every acknowledged episode survived; nothing unknown appeared.
        for id in &acked {
            assert!(
                present.contains(id),
                "round {round}: acknowledged {id} lost"
            );
        }
        for id in &present {
            assert!(all.iter().any(|r| &r.episode_id == id), "unknown {id}");
        }
        // None is half-present: each has whole labels, equal to batch in the stored order.
        assert_server_matches_batch(&server, tmp.path(), &all, &present, &[]);
        let todo: Vec<EpisodeRecord> = all
            .iter()
            .filter(|r| !present.contains(&r.episode_id))
            .cloned()
            .collect();
        if todo.is_empty() || round > 4 {
            assert!(todo.is_empty(), "not everything was ingested in 4 rounds");
            break;
        }
        acked = present;
        let acks = Arc::new(Mutex::new(Vec::new()));
        let base = server.base.clone();
        let poster = {
            let acks = Arc::clone(&acks);
            std::thread::spawn(move || {
                let agent = agent();
                // Alternate single JSON POSTs and two-episode NDJSON batches.
                let mut i = 0;
                let mut n = 0;
                while i < todo.len() {
                    let take = if n % 2 == 0 { 1 } else { 2.min(todo.len() - i) };
                    let sent = &todo[i..i + take];
                    i += take;
                    n += 1;
                    let (ctype, body) = if take == 1 {
                        (
                            "application/json",
                            serde_json::to_vec(&sent[0]).expect("json"),
                        )
                    } else {
                        let refs: Vec<&EpisodeRecord> = sent.iter().collect();
                        ("application/x-ndjson", ndjson(&refs))
                    };
                    match agent
                        .post(&format!("{base}/v1/episodes"))
                        .set("Content-Type", ctype)
                        .send_bytes(&body)
                    {
                        Ok(r) if r.status() == 201 => {
                            let mut a = acks.lock().expect("acks");
                            a.extend(sent.iter().map(|r| r.episode_id.clone()));
                        }
                        _ => return,
                    }
                }
            })
        };
        // The last round lets the stream finish; the others kill it mid-way.
        if round < 4 {
            std::thread::sleep(Duration::from_millis(rng.random_range(5..80)));
            server.kill9();
            let _ = poster.join();
        } else {
            let _ = poster.join();
            drop(server);
        }
        acked.extend(acks.lock().expect("acks").iter().cloned());
    }
}

#[test]
fn clean_restart_serves_labels_at_once() {
    let tmp = tempdir();
    let all = small_corpus(4);
    let server = Server::start(tmp.path(), &[], &[]);
    let refs: Vec<&EpisodeRecord> = all.iter().collect();
    let (s, v) = server.post_ndjson(&refs);
    assert_eq!(s, 201, "{v}");
    let before: Vec<Labels> = all.iter().map(|r| server.labels(&r.episode_id)).collect();
    let version = server.version();
    assert!(server.terminate(), "SIGTERM must exit 0");
    let server = Server::start(tmp.path(), &[("RUST_LOG", "info")], &[]);
    // The first answers after start are the full labels: derived state is rebuilt before the
    // service listens.
    assert_eq!(server.version(), version);
    for (r, b) in all.iter().zip(&before) {
        let (s, v) = server.get(&format!("/v1/episodes/{}/labels", r.episode_id));
        assert_eq!(s, 200);
        assert_eq!(v["up_to_date"], true);
        let l: Labels = serde_json::from_value(v).expect("labels");
        assert_labels_match(&l, b);
        assert_eq!(l.corpus_version, b.corpus_version);
    }
    assert!(
        server.log().contains("saved at the last clean shutdown"),
        "a clean restart serves the saved labels: {}",
        server.log()
    );
    let (s, v) = server.get("/v1/stats/history?task=fold");
    assert_eq!(s, 200);
    assert!(!v["history"].as_array().expect("history").is_empty());
    // Writes after the restart go through the rebuilt match state and still equal batch.
    let extra = urvc::synth::generate(&urvc::synth::SynthConfig {
        episodes: 2,
        frames: 20,
        dim: 16,
        seed: 99,
        task: "fold".into(),
        ..urvc::synth::SynthConfig::default()
    });
    let extra: Vec<EpisodeRecord> = extra
        .into_iter()
        .map(|mut r| {
            r.episode_id = format!("late-{}", r.episode_id);
            r
        })
        .collect();
    let refs: Vec<&EpisodeRecord> = extra.iter().collect();
    assert_eq!(server.post_ndjson(&refs).0, 201);
    assert_eq!(server.delete(&all[2].episode_id).0, 200);
    let mut everything = all.clone();
    everything.extend(extra.iter().cloned());
    let mut order: Vec<String> = all.iter().map(|r| r.episode_id.clone()).collect();
    order.extend(extra.iter().map(|r| r.episode_id.clone()));
    order.retain(|id| id != &all[2].episode_id);
    assert_server_matches_batch(&server, tmp.path(), &everything, &order, &[]);
    // After a kill -9 the saved labels are stale (older version): the default engine loads
    // its checkpoint from the clean shutdown and adds what the store holds beyond it, before
    // serving.
    server.kill9();
    let server = Server::start(tmp.path(), &[("RUST_LOG", "info")], &[]);
    assert!(
        server
            .log()
            .contains("derived state loaded from the index checkpoint and brought up to the store"),
        "{}",
        server.log()
    );
    assert_server_matches_batch(&server, tmp.path(), &everything, &order, &[]);
    // The exact engine keeps no checkpoint: it recomputes everything from the store.
    server.kill9();
    let server = Server::start(
        tmp.path(),
        &[("RUST_LOG", "info"), ("URVC_ENGINE", "exact")],
        &[],
    );
    assert!(
        server
            .log()
            .contains("derived state recomputed from the store"),
        "{}",
        server.log()
    );
    assert_server_matches_batch(&server, tmp.path(), &everything, &order, &[]);
}

/// Asserts an error answer: status, code, a message naming `culprit`.
fn assert_error(answer: (u16, Value), status: u16, code: &str, culprit: &str) {
    let (s, v) = answer;
    assert_eq!(s, status, "expected {status} {code}, got {s}: {v}");
    assert_eq!(v["error"]["code"], code, "{v}");
    let msg = v["error"]["message"].as_str().expect("message");
    assert!(
        msg.contains(culprit),
        "message {msg:?} should name {culprit:?}"
    );
}

#[test]
fn every_error_class_is_named_and_leaves_the_corpus_unchanged() {
    let tmp = tempdir();
    let server = Server::start(
        tmp.path(),
        &[
            ("URVC_TOKEN", "s3cret"),
            ("URVC_MAX_BODY_BYTES", "65536"),
            ("URVC_KEEP_VERSIONS", "2"),
        ],
        &[],
    );
    let all = small_corpus(5);
    for r in &all[..4] {
        assert_eq!(server.post_one(r).0, 201);
    }
    let version = server.version();
    let count = server.list().len();
    let post = |body: &str| server.req("POST", "/v1/episodes", "application/json", body.as_bytes());
    let nd = |body: &str| {
        server.req(
            "POST",
            "/v1/episodes",
            "application/x-ndjson",
            body.as_bytes(),
        )
    };
    let cases: Vec<((u16, Value), u16, &str, &str)> = vec![
        (post(r#"{"episode_id": "x1", "#), 400, "bad_json", "EOF"),
        (
            post(r#"{"episode_id":"u1","embeddings":[[1,0]],"colour":1}"#),
            422,
            "unknown_field",
            "colour",
        ),
        (post(r#"{"episode_id":"m1"}"#), 422, "missing_field", "embeddings"),
        (
            post(r#"{"episode_id":"a/b","embeddings":[[1,0]]}"#),
            422,
            "bad_id",
            "episode_id",
        ),
        (
            post(r#"{"episode_id":"t1","task":"","embeddings":[[1,0]]}"#),
            422,
            "bad_task",
            "task",
        ),
        (
            post(r#"{"episode_id":"z1","embeddings":[[1,0],[0,1],[0,0]]}"#),
            422,
            "bad_embedding",
            "frame 2",
        ),
        (
            post(r#"{"episode_id":"d1","embeddings":[[1,0],[1,0,0]]}"#),
            422,
            "dimension_mismatch",
            "frame 1",
        ),
        (
            post(r#"{"episode_id":"f1","embeddings":[[1,0],[0,1]],"frame_index":[3,3]}"#),
            422,
            "bad_frame_index",
            "frame_index",
        ),
        (
            post(r#"{"episode_id":"n1","embeddings":[[1,0],[0,1]],"num_frames":1}"#),
            422,
            "bad_num_frames",
            "num_frames",
        ),
        (
            post(r#"{"episode_id":"p1","embeddings":[[1,0],[0,1]],"progress_true":[0.5]}"#),
            422,
            "bad_progress",
            "progress_true",
        ),
        (
            post(r#"{"episode_id":"b1","embeddings_b64":"AAAA","dtype":"f8","dim":1}"#),
            422,
            "bad_encoding",
            "dtype",
        ),
        (
            post(r#"{"episode_id":"e1","embeddings":[]}"#),
            422,
            "empty_episode",
            "e1",
        ),
        (
            nd("{\"episode_id\":\"k1\",\"embeddings\":[[1,0]]}\n{\"episode_id\":\"k1\",\"embeddings\":[[0,1]]}\n"),
            422,
            "duplicate_episode",
            "k1",
        ),
        // A bad second line refuses the whole request: the valid first line is not stored.
        (
            nd("{\"episode_id\":\"ok1\",\"embeddings\":[[1,0]]}\n{\"episode_id\":\"bad2\",\"embeddings\":[[0,0]]}\n"),
            422,
            "bad_embedding",
            "line 2",
        ),
        (
            post(r#"{"episode_id":"w1","task":"fold","embeddings":[[1,0,0,0,0,0,0,0]]}"#),
            422,
            "dimension_mismatch",
            "expected dimension 16",
        ),
        // Refused on its Content-Length, before the body is read (so the body is not sent:
        // a client still writing it would see the early answer as a broken pipe).
        (
            oversize_post(&server, 200_000),
            413,
            "payload_too_large",
            "max_body_bytes",
        ),
        (
            read_with(
                ureq::post(&server.url("/v1/episodes")).set("Content-Type", "application/json"),
                r#"{"episode_id":"na","embeddings":[[1,0]]}"#,
            ),
            401,
            "unauthorized",
            "Bearer",
        ),
        (
            read_with(
                ureq::post(&server.url("/v1/episodes"))
                    .set("Authorization", "Bearer wrong")
                    .set("Content-Type", "application/json"),
                r#"{"episode_id":"na","embeddings":[[1,0]]}"#,
            ),
            401,
            "unauthorized",
            "token",
        ),
        (
            read_with(
                ureq::request("DELETE", &server.url(&format!("/v1/episodes/{}", all[0].episode_id))),
                "",
            ),
            401,
            "unauthorized",
            "Bearer",
        ),
        (
            server.get("/v1/episodes/ghost-7/labels"),
            404,
            "not_found",
            "ghost-7",
        ),
        (server.delete("ghost-8"), 404, "not_found", "ghost-8"),
        (
            server.get("/v1/episodes/ghost-9"),
            404,
            "not_found",
            "ghost-9",
        ),
        ({
            let mut changed = all[1].clone();
            changed.meta = Some(json!({"operator": "someone else"}));
            server.post_one(&changed)
        },
            409,
            "conflict",
            &all[1].episode_id,
        ),
        (
            server.get(&format!("/v1/episodes/{}/labels?version=1", all[0].episode_id)),
            410,
            "version_gone",
            "version 1",
        ),
        (
            server.get(&format!("/v1/episodes/{}/labels?version=999", all[0].episode_id)),
            404,
            "unknown_version",
            "999",
        ),
    ];
    for (answer, status, code, culprit) in cases {
        assert_error(answer, status, code, culprit);
        assert_eq!(
            server.version(),
            version,
            "a refused request moved the version ({code})"
        );
    }
    assert_eq!(server.list().len(), count);
    // A kept past version is still served, marked as not up to date.
    let (s, v) = server.get(&format!(
        "/v1/episodes/{}/labels?version={}",
        all[3].episode_id,
        version - 1
    ));
    assert_eq!(
        s,
        404,
        "episode 4 did not exist at version {}: {v}",
        version - 1
    );
    let (s, v) = server.get(&format!(
        "/v1/episodes/{}/labels?version={}",
        all[0].episode_id,
        version - 1
    ));
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["up_to_date"], false);
    assert_eq!(v["corpus_version"], version - 1);
    // The error counters reached /metrics.
    let text = agent()
        .get(&server.url("/metrics"))
        .call()
        .expect("metrics")
        .into_string()
        .expect("text");
    assert!(
        text.contains("urvc_errors_total{code=\"unauthorized\"} 3"),
        "{text}"
    );
    assert!(text.contains("urvc_recompute_seconds_count 4"), "{text}");
}

/// Sends only the head of a POST announcing `len` body bytes, and reads the answer.
fn oversize_post(server: &Server, len: usize) -> (u16, Value) {
    use std::io::{Read, Write};
    let addr = server.base.trim_start_matches("http://");
    let mut sock = std::net::TcpStream::connect(addr).expect("connect");
    let head = format!(
        "POST /v1/episodes HTTP/1.1\r\nHost: {addr}\r\nAuthorization: Bearer s3cret\r\nContent-Type: application/json\r\nContent-Length: {len}\r\n\r\n"
    );
    sock.write_all(head.as_bytes()).expect("write head");
    sock.set_read_timeout(Some(Duration::from_secs(10)))
        .expect("timeout");
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    while let Ok(n) = sock.read(&mut chunk) {
        if n == 0 {
            break;
        }
        buf.extend_from_slice(&chunk[..n]);
        let text = String::from_utf8_lossy(&buf);
        if let Some(i) = text.find("\r\n\r\n") {
            let body = &text[i + 4..];
            if serde_json::from_str::<Value>(body).is_ok() {
                break;
            }
        }
    }
    let text = String::from_utf8_lossy(&buf).into_owned();
    let status = text
        .split(' ')
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let body = text.split("\r\n\r\n").nth(1).unwrap_or("");
    (
        status,
        serde_json::from_str(body).unwrap_or(Value::String(text.clone())),
    )
}

fn read_with(req: ureq::Request, body: &str) -> (u16, Value) {
    let r = if body.is_empty() {
        req.call()
    } else {
        req.send_string(body)
    };
    match r {
        Ok(resp) => {
            let s = resp.status();
            (s, resp.into_json().unwrap_or(Value::Null))
        }
        Err(ureq::Error::Status(s, resp)) => (s, resp.into_json().unwrap_or(Value::Null)),
        Err(e) => (0, json!(e.to_string())),
    }
}

#[test]
fn etags_answer_304_until_the_task_changes() {
    let tmp = tempdir();
    let server = Server::start(tmp.path(), &[], &[]);
    let all = small_corpus(6);
    for r in &all[..3] {
        assert_eq!(server.post_one(r).0, 201);
    }
    let id = &all[0].episode_id;
    for path in [
        format!("/v1/episodes/{id}/labels"),
        "/v1/stats?task=fold".to_string(),
    ] {
        // Stats carry background diagnostics: take the tag once they have caught up.
        wait_diagnostics_current(&server, "fold");
        let r = agent().get(&server.url(&path)).call().expect("get");
        let etag = r.header("ETag").expect("etag").to_string();
        let again = agent()
            .get(&server.url(&path))
            .set("If-None-Match", &etag)
            .call()
            .expect("get");
        assert_eq!(again.status(), 304, "{path}");
        // A change to another task keeps the tag; a change to this one moves it.
        assert_eq!(server.post_one(&all[all.len() - 1]).0 / 100, 2);
        let same = agent()
            .get(&server.url(&path))
            .set("If-None-Match", &etag)
            .call()
            .expect("get");
        assert_eq!(same.status(), 304, "{path} after another task changed");
        let next = all[3..12]
            .iter()
            .find(|r| !server.list().contains(&r.episode_id))
            .expect("an unposted fold episode");
        assert_eq!(server.post_one(next).0, 201);
        let changed = agent()
            .get(&server.url(&path))
            .set("If-None-Match", &etag)
            .call()
            .expect("get");
        assert_eq!(changed.status(), 200, "{path} after its task changed");
    }
}

#[test]
fn readers_during_ingest_never_see_a_torn_version() {
    let tmp = tempdir();
    let server = Server::start(tmp.path(), &[], &[]);
    let all: Vec<EpisodeRecord> = small_corpus(7)
        .into_iter()
        .filter(|r| r.task.as_deref() == Some("fold"))
        .collect();
    assert_eq!(server.post_one(&all[0]).0, 201);
    let stop = Arc::new(AtomicBool::new(false));
    let seen: Arc<Mutex<Vec<(Labels, Value)>>> = Arc::new(Mutex::new(Vec::new()));
    let readers: Vec<_> = (0..4)
        .map(|t| {
            let base = server.base.clone();
            let stop = Arc::clone(&stop);
            let seen = Arc::clone(&seen);
            let id = all[0].episode_id.clone();
            std::thread::spawn(move || {
                let agent = agent();
                let mut n = 0;
                while !stop.load(Ordering::Relaxed) {
                    let l: Labels = agent
                        .get(&format!("{base}/v1/episodes/{id}/labels"))
                        .call()
                        .expect("labels")
                        .into_json()
                        .expect("json");
                    let s: Value = agent
                        .get(&format!("{base}/v1/stats?task=fold"))
                        .call()
                        .expect("stats")
                        .into_json()
                        .expect("json");
                    n += 1;
                    if n % (t + 2) == 0 {
                        seen.lock().expect("seen").push((l, s));
                    }
                }
            })
        })
        .collect();
    // Version v holds the first v episodes.
    for (i, r) in all.iter().enumerate().skip(1) {
        let (s, v) = server.post_one(r);
        assert_eq!(s, 201);
        assert_eq!(v["corpus_version"], i as u64 + 1);
        std::thread::sleep(Duration::from_millis(15));
    }
    stop.store(true, Ordering::Relaxed);
    for r in readers {
        r.join().expect("reader");
    }
    let seen = seen.lock().expect("seen");
    assert!(seen.len() > 10, "readers made too few requests");
    let mut by_version: HashMap<u64, Labels> = HashMap::new();
    for (l, s) in seen.iter() {
        let v = s["corpus_version"].as_u64().expect("version") as usize;
        // One response, one version: the stats count exactly that version's episodes.
        assert_eq!(s["episodes"], v, "stats {s}");
        let frames: usize = all[..v]
            .iter()
            .map(|r| r.embeddings.as_ref().map_or(0, Vec::len))
            .sum();
        assert_eq!(s["frames"], frames);
        by_version.insert(l.corpus_version, l.clone());
    }
    // And the labels of each version seen equal batch on that version's corpus.
    for (v, l) in by_version {
        let prefix: Vec<&EpisodeRecord> = all[..v as usize].iter().collect();
        let batch = batch_labels(tmp.path(), &prefix, &[]);
        assert_labels_match(&l, &batch[&l.episode_id]);
    }
}

#[test]
fn demo_seeds_a_corpus_through_the_http_ingest_path() {
    let tmp = tempdir();
    let server = Server::start(tmp.path(), &[], &["--demo"]);
    let t0 = std::time::Instant::now();
    while server.get("/healthz").1["episodes"] != 48 {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the demo did not seed 48 episodes: {}",
            server.log()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let l = server.labels("synth-7-00000");
    assert_eq!(l.task, "demo_fold");
    assert!(
        l.num_matches.iter().any(|&n| n > 0),
        "demo episodes match each other"
    );
    // Two verdicts side by side: embeddings that follow progress, and a shared scene.
    for (task, informative) in [("demo_fold", true), ("demo_shared_scene", false)] {
        let t0 = std::time::Instant::now();
        let v = loop {
            let (s, v) = server.get(&format!("/v1/stats?task={task}"));
            assert_eq!(s, 200, "{v}");
            if v["diagnostics_status"] == "current" {
                break v;
            }
            assert!(t0.elapsed() < Duration::from_secs(120), "{task}: {v}");
            std::thread::sleep(Duration::from_millis(100));
        };
        assert_eq!(v["episodes"], 24);
        assert_eq!(
            v["diagnostics"]["informative"],
            serde_json::Value::Bool(informative),
            "{task}: {}",
            v["diagnostics"]
        );
    }
    let (s, _) = server.get("/");
    assert_eq!(s, 200, "the dashboard page");
}
