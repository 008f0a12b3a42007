//! Careless clients against a real `urvc serve`: integers at the edges of their ranges,
//! type errors that must name the field, LeRobot places two episodes claim, and the HTTP
//! header semantics clients rely on (`If-None-Match`, `Content-Encoding`, `Authorization`,
//! `limit=0`). Every refusal leaves the corpus, its labels and its stats as they were.

mod service_support;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::Duration;

use serde_json::{json, Value};
use service_support::{body_of, small_corpus, status_of, tempdir, Server, BIN};

/// What must not move when a request is refused: the version, the ids, one episode's labels
/// and both tasks' stats (without the verdict fields, which a background task fills in), as
/// one string so that a failure prints it once.
fn state(server: &Server) -> String {
    let settled = |path: &str| {
        let mut v = server.get(path).1;
        if let Some(o) = v.as_object_mut() {
            o.retain(|k, _| !k.starts_with("diagnostics") && k != "informative");
        }
        v
    };
    json!([
        server.version(),
        server.list(),
        settled("/v1/episodes/synth-3-00003/labels"),
        settled("/v1/stats?task=fold"),
        settled("/v1/stats?task=pour")
    ])
    .to_string()
}

/// A valid 3-frame episode of task `fold` (16-d, the task's dimension) as JSON, to be broken.
fn base(id: &str) -> Value {
    let row = |k: usize| -> Vec<f32> {
        (0..16)
            .map(|c| ((c * 7 + k * 3) % 11) as f32 - 5.0)
            .collect()
    };
    json!({
        "episode_id": id,
        "task": "fold",
        "embeddings": [row(0), row(1), row(2)],
    })
}

fn post(server: &Server, body: &Value) -> (u16, Value) {
    server.req(
        "POST",
        "/v1/episodes",
        "application/json",
        body.to_string().as_bytes(),
    )
}

/// A raw HTTP/1.1 request on a fresh connection (`Connection: close`): status and body.
fn raw(server: &Server, request: &str, body: &[u8]) -> (u16, String) {
    let addr = server.base.trim_start_matches("http://");
    let mut s = TcpStream::connect(addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(30))).ok();
    s.write_all(request.as_bytes()).expect("head");
    s.write_all(body).expect("body");
    let mut out = Vec::new();
    let _ = s.read_to_end(&mut out);
    let text = String::from_utf8_lossy(&out).into_owned();
    (status_of(&text), body_of(&text).to_string())
}

fn started() -> (tempfile::TempDir, Server) {
    let dir = tempdir();
    let server = Server::start(dir.path(), &[], &[]);
    let corpus = small_corpus(3);
    let refs: Vec<_> = corpus.iter().collect();
    let (s, v) = server.post_ndjson(&refs);
    assert_eq!(s, 201, "{v}");
    (dir, server)
}

/// Integers past SPEC's ranges are refused at ingest naming the field and the episode, and
/// nothing of the corpus changes; the same episodes at the edge inside the ranges are taken.
#[test]
fn integers_past_their_ranges_are_refused_naming_the_field() {
    let (_dir, server) = started();
    let before = state(&server);
    let max53 = (1u64 << 53) - 1;
    let cases: Vec<(&str, Value, &str, &str)> = vec![
        // frame_index ending at 2^64 − 1 with no num_frames: num_frames would wrap to 0.
        (
            "fi-max",
            json!({"frame_index": [0, 1, u64::MAX]}),
            "bad_frame_index",
            "frame_index",
        ),
        (
            "fi-2e63",
            json!({"frame_index": [0, 1, 1u64 << 63]}),
            "bad_frame_index",
            "frame_index",
        ),
        (
            "fi-2e24",
            json!({"frame_index": [0, 1, 1u64 << 24]}),
            "bad_frame_index",
            "frame_index",
        ),
        (
            "nf-max",
            json!({"num_frames": u64::MAX}),
            "bad_num_frames",
            "num_frames",
        ),
        (
            "nf-2e24",
            json!({"num_frames": (1u64 << 24) + 1}),
            "bad_num_frames",
            "num_frames",
        ),
        (
            "ei-max",
            json!({"meta": {"episode_index": u64::MAX}}),
            "bad_meta",
            "meta.episode_index",
        ),
        (
            "ei-neg",
            json!({"meta": {"episode_index": -1}}),
            "bad_meta",
            "meta.episode_index",
        ),
        (
            "ei-str",
            json!({"meta": {"episode_index": "3"}}),
            "bad_meta",
            "meta.episode_index",
        ),
        (
            "ei-float",
            json!({"meta": {"episode_index": 1.5}}),
            "bad_meta",
            "meta.episode_index",
        ),
        (
            "ei-2e53",
            json!({"meta": {"episode_index": max53 + 1}}),
            "bad_meta",
            "meta.episode_index",
        ),
        (
            "from-wrap",
            json!({"meta": {"dataset_from_index": 18_446_744_073_709_551_610u64}}),
            "bad_meta",
            "meta.dataset_from_index",
        ),
        (
            "from-past53",
            json!({"num_frames": 10, "meta": {"dataset_from_index": max53 - 8}}),
            "bad_meta",
            "meta.dataset_from_index",
        ),
    ];
    for (id, patch, code, field) in &cases {
        let mut body = base(id);
        for (k, v) in patch.as_object().expect("patch") {
            body[k] = v.clone();
        }
        let (s, v) = post(&server, &body);
        assert_eq!(s, 422, "{id}: {v}");
        assert_eq!(v["error"]["code"], *code, "{id}: {v}");
        assert_eq!(v["error"]["field"], *field, "{id}: {v}");
        assert_eq!(v["error"]["episode_id"], *id, "{id}: {v}");
    }
    // An embedding longer than 65,536 values (nested rows carry no `dim`).
    let mut wide = base("too-wide");
    wide["task"] = json!("wide");
    wide["embeddings"] = json!([vec![0.5f32; 65_537]]);
    let (s, v) = post(&server, &wide);
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (422, Some("bad_embedding")),
        "{v}"
    );
    assert_eq!(v["error"]["field"], "embeddings");
    assert!(
        v["error"]["message"]
            .as_str()
            .is_some_and(|m| m.contains("65536")),
        "{v}"
    );
    assert_eq!(
        state(&server),
        before,
        "a refused episode changed the corpus"
    );

    // At the edges, inside: accepted, and every label and stat stays a number.
    let mut last_frame = base("edge-frames");
    last_frame["frame_index"] = json!([0, 1, (1u64 << 24) - 1]);
    let mut last_index = base("edge-index");
    last_index["num_frames"] = json!(10);
    last_index["meta"] = json!({"episode_index": max53, "dataset_from_index": max53 + 1 - 10});
    for body in [&last_frame, &last_index] {
        let (s, v) = post(&server, body);
        assert_eq!(s, 201, "{v}");
    }
    let (s, stats) = server.get("/v1/stats?task=fold");
    assert_eq!(s, 200);
    for key in ["roughness", "mean_abs_correction", "corr_time"] {
        assert!(stats[key].is_number(), "{key}: {stats}");
    }
    let labels = server.get("/v1/episodes/edge-frames/labels").1;
    assert!(
        labels["corrected"]
            .as_array()
            .expect("corrected")
            .iter()
            .all(Value::is_number),
        "{labels}"
    );
}

/// `urvc correct` refuses the same input, naming line, episode and field, and writes nothing.
#[test]
fn the_batch_command_refuses_the_same_integers() {
    let dir = tempdir();
    let input = dir.path().join("in.jsonl");
    let out = dir.path().join("labels.jsonl");
    let mut bad = base("wraps");
    bad["frame_index"] = json!([0, 1, u64::MAX]);
    let text = format!("{}\n{}\n", base("fine"), bad);
    std::fs::write(&input, text).expect("write");
    let o = std::process::Command::new(BIN)
        .args(["correct", "--input"])
        .arg(&input)
        .arg("--output")
        .arg(&out)
        .output()
        .expect("run urvc correct");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    for words in ["line 2", "\"wraps\"", "frame_index", "2^24"] {
        assert!(err.contains(words), "{words:?} missing from: {err}");
    }
    assert!(!out.exists() || std::fs::read(&out).map_or(true, |b| b.is_empty()));
}

/// Every type error names the field (and the frame of a per-frame array, the line of an
/// NDJSON body, the episode when its id is readable), in the shape of the other refusals.
#[test]
fn type_errors_name_the_field() {
    let (_dir, server) = started();
    let before = state(&server);
    let cases: Vec<(Value, &str, Option<u64>)> = vec![
        (json!({"num_frames": "40"}), "num_frames", None),
        (json!({"num_frames": -3}), "num_frames", None),
        (json!({"task": 5}), "task", None),
        (json!({"embeddings": "abc"}), "embeddings", None),
        (json!({"frame_index": "0,1,2"}), "frame_index", None),
        (json!({"frame_index": [0, -1, 2]}), "frame_index", Some(1)),
        (json!({"frame_index": [0, 1.5, 2]}), "frame_index", Some(1)),
        (
            json!({"dim": -1, "dtype": "f32", "embeddings_b64": "AAAA"}),
            "dim",
            None,
        ),
        (json!({"progress_true": "half"}), "progress_true", None),
        (
            json!({"progress_true": [0.0, "NaN", 1.0]}),
            "progress_true",
            Some(1),
        ),
    ];
    for (patch, field, frame) in &cases {
        let mut body = base("typed");
        let obj = patch.as_object().expect("patch");
        if obj.contains_key("embeddings_b64") {
            body.as_object_mut().expect("obj").remove("embeddings");
        }
        for (k, v) in obj {
            body[k] = v.clone();
        }
        let (s, v) = post(&server, &body);
        assert_eq!(s, 400, "{patch}: {v}");
        assert_eq!(v["error"]["code"], "bad_json", "{patch}: {v}");
        assert_eq!(v["error"]["field"], *field, "{patch}: {v}");
        assert_eq!(v["error"]["episode_id"], "typed", "{patch}: {v}");
        assert_eq!(v["error"]["frame"].as_u64(), *frame, "{patch}: {v}");
        let msg = v["error"]["message"].as_str().expect("message");
        assert!(msg.contains(&format!("field `{field}`")), "{msg}");
        assert!(
            !msg.contains(" column "),
            "a column is no help to a person: {msg}"
        );
    }
    // 2^64 does not fit any integer: named too.
    let text = base("big").to_string().replace(
        "\"task\":\"fold\"",
        "\"task\":\"fold\",\"frame_index\":[0,1,18446744073709551616]",
    );
    let (s, v) = server.req("POST", "/v1/episodes", "application/json", text.as_bytes());
    assert_eq!(
        (s, v["error"]["field"].as_str()),
        (400, Some("frame_index")),
        "{v}"
    );
    // An id that is not a string is named as the field; there is no episode to name.
    for id in [json!(123), Value::Null] {
        let mut body = base("x");
        body["episode_id"] = id;
        let (s, v) = post(&server, &body);
        assert_eq!(
            (s, v["error"]["field"].as_str()),
            (400, Some("episode_id")),
            "{v}"
        );
    }
    // NDJSON: the line too.
    let mut second = base("second");
    second["num_frames"] = json!("40");
    let nd = format!("{}\n{}\n", base("first"), second);
    let (s, v) = server.req(
        "POST",
        "/v1/episodes",
        "application/x-ndjson",
        nd.as_bytes(),
    );
    assert_eq!(s, 400, "{v}");
    assert_eq!(v["error"]["line"], 2, "{v}");
    assert_eq!(v["error"]["field"], "num_frames", "{v}");
    assert_eq!(v["error"]["episode_id"], "second", "{v}");
    assert_eq!(
        state(&server),
        before,
        "a refused request changed the corpus"
    );
}

/// A LeRobot place another episode of the task holds is refused at ingest, naming both; in
/// another task it is free; the corpus stays exportable.
#[test]
fn a_taken_lerobot_place_is_refused_naming_the_holder() {
    let (_dir, server) = started();
    let mut a = base("place-a");
    a["num_frames"] = json!(100);
    a["meta"] = json!({"episode_index": 900, "dataset_from_index": 50_000});
    assert_eq!(post(&server, &a).0, 201);
    let before = state(&server);

    let mut same_index = base("place-b");
    same_index["meta"] = json!({"episode_index": 900});
    let (s, v) = post(&server, &same_index);
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (422, Some("episode_index_taken")),
        "{v}"
    );
    assert_eq!(v["error"]["field"], "meta.episode_index");
    let msg = v["error"]["message"].as_str().expect("message");
    assert!(
        msg.contains("\"place-b\"") && msg.contains("\"place-a\""),
        "{msg}"
    );

    let mut overlapping = base("place-c");
    overlapping["num_frames"] = json!(10);
    overlapping["meta"] = json!({"episode_index": 901, "dataset_from_index": 50_095});
    let (s, v) = post(&server, &overlapping);
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (422, Some("dataset_index_overlap")),
        "{v}"
    );
    let msg = v["error"]["message"].as_str().expect("message");
    assert!(
        msg.contains("\"place-a\"") && msg.contains("50000..50100"),
        "{msg}"
    );

    // Two in one NDJSON request clash with each other.
    let mut x = base("place-x");
    x["meta"] = json!({"episode_index": 950});
    let mut y = base("place-y");
    y["meta"] = json!({"episode_index": 950});
    let nd = format!("{x}\n{y}\n");
    let (s, v) = server.req(
        "POST",
        "/v1/episodes",
        "application/x-ndjson",
        nd.as_bytes(),
    );
    assert_eq!((s, v["error"]["line"].as_u64()), (422, Some(2)), "{v}");
    assert_eq!(
        state(&server),
        before,
        "a refused request changed the corpus"
    );

    // Right after the other episode's range, and the same index in another task: taken.
    let mut after = base("place-d");
    after["num_frames"] = json!(10);
    after["meta"] = json!({"episode_index": 901, "dataset_from_index": 50_100});
    assert_eq!(post(&server, &after).0, 201);
    let mut other_task = base("place-e");
    other_task["task"] = json!("stack");
    other_task["meta"] = json!({"episode_index": 900});
    assert_eq!(post(&server, &other_task).0, 201);
    for format in ["lerobot", "openpi"] {
        let (s, v) = server.req(
            "GET",
            &format!("/v1/export?format={format}&task=fold"),
            "",
            b"",
        );
        assert_eq!(s, 200, "{format}: {v}");
    }
}

/// A retry of the same episode is "unchanged", including one whose vectors the rig had
/// normalised already (urvc's own normalisation then moves them by a unit in the last
/// place); a different recording under the same id is still 409.
#[test]
fn a_normalised_retry_is_unchanged_and_a_different_episode_conflicts() {
    let (_dir, server) = started();
    let raw_rows: Vec<Vec<f32>> = (0..5)
        .map(|k| {
            (0..16)
                .map(|c| ((c * 13 + k * 5) % 17) as f32 * 0.37 - 2.9)
                .collect()
        })
        .collect();
    let normalised: Vec<Vec<f32>> = raw_rows
        .iter()
        .map(|r| {
            let n = r
                .iter()
                .map(|&x| f64::from(x) * f64::from(x))
                .sum::<f64>()
                .sqrt();
            r.iter().map(|&x| (f64::from(x) / n) as f32).collect()
        })
        .collect();
    let first = json!({"episode_id": "retry", "task": "fold", "embeddings": raw_rows});
    let (s, v) = post(&server, &first);
    assert_eq!(s, 201, "{v}");
    let version = server.version();
    let again = json!({"episode_id": "retry", "task": "fold", "embeddings": normalised});
    let (s, v) = post(&server, &again);
    assert_eq!(
        (s, v["episodes"][0]["status"].as_str()),
        (200, Some("unchanged")),
        "{v}"
    );
    assert_eq!(server.version(), version);
    let mut other = normalised.clone();
    other[2][3] += 1e-3;
    let (s, v) = post(
        &server,
        &json!({"episode_id": "retry", "task": "fold", "embeddings": other}),
    );
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (409, Some("conflict")),
        "{v}"
    );
    assert_eq!(v["error"]["episode_id"], "retry");
}

/// `If-None-Match` by RFC 9110's weak comparison, over lists and several header lines.
#[test]
fn if_none_match_compares_weakly_over_lists() {
    let (_dir, server) = started();
    let path = "/v1/episodes/synth-3-00003/labels";
    // The labels' ETag covers their task's verdict: wait until the background one is in.
    let t0 = std::time::Instant::now();
    while server.get(path).1["diagnostics_status"] != "current" {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "diagnostics never came"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let r = service_support::agent()
        .get(&server.url(path))
        .call()
        .expect("labels");
    let etag = r.header("ETag").expect("etag").to_string();
    for inm in [
        etag.clone(),
        format!("W/{etag}"),
        format!("\"x\", {etag}"),
        format!("\"x\",W/{etag} , \"y\""),
        "*".to_string(),
    ] {
        let head = format!(
            "GET {path} HTTP/1.1\r\nHost: x\r\nIf-None-Match: {inm}\r\nConnection: close\r\n\r\n"
        );
        assert_eq!(raw(&server, &head, b"").0, 304, "If-None-Match: {inm}");
    }
    let two_lines = format!("GET {path} HTTP/1.1\r\nHost: x\r\nIf-None-Match: \"x\"\r\nIf-None-Match: {etag}\r\nConnection: close\r\n\r\n");
    assert_eq!(raw(&server, &two_lines, b"").0, 304);
    let other = format!("GET {path} HTTP/1.1\r\nHost: x\r\nIf-None-Match: \"x\", W/\"y\"\r\nConnection: close\r\n\r\n");
    assert_eq!(raw(&server, &other, b"").0, 200);
    // The dashboard's JSON routes (ETag from the body) compare the same way.
    let r = service_support::agent()
        .get(&server.url("/v1/ui/overview"))
        .call()
        .expect("overview");
    let etag = r.header("ETag").expect("etag").to_string();
    let head = format!("GET /v1/ui/overview HTTP/1.1\r\nHost: x\r\nIf-None-Match: \"x\", W/{etag}\r\nConnection: close\r\n\r\n");
    assert_eq!(raw(&server, &head, b"").0, 304);
}

/// `limit=0` answers the count with no episodes; the next page starts where it was asked.
#[test]
fn limit_zero_returns_no_episodes() {
    let (_dir, server) = started();
    let (s, v) = server.get("/v1/episodes?limit=0&offset=2");
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["episodes"].as_array().map(Vec::len), Some(0), "{v}");
    assert_eq!(v["total"], 18);
    assert_eq!(v["next_offset"], 2);
    let (_, v) = server.get("/v1/episodes?limit=0&offset=18");
    assert_eq!(v["next_offset"], Value::Null, "{v}");
}

/// A gzip (or deflate, zstd) body is decoded; a coding urvc cannot decode is 415 with
/// `Accept-Encoding`; plain JSON that claims to be brotli is refused, not read as JSON.
#[test]
fn content_encoding_is_decoded_or_refused() {
    let (_dir, server) = started();
    let body = base("gzipped").to_string();
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    gz.write_all(body.as_bytes()).expect("gzip");
    let gz = gz.finish().expect("gzip");
    let head = |enc: &str, len: usize| {
        format!("POST /v1/episodes HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Encoding: {enc}\r\nContent-Length: {len}\r\nConnection: close\r\n\r\n")
    };
    let (s, b) = raw(&server, &head("gzip", gz.len()), &gz);
    assert_eq!(s, 201, "{b}");
    assert!(server.list().contains(&"gzipped".to_string()));
    let mut zl = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
    zl.write_all(base("deflated").to_string().as_bytes())
        .expect("deflate");
    let zl = zl.finish().expect("deflate");
    assert_eq!(raw(&server, &head("deflate", zl.len()), &zl).0, 201);

    let before = state(&server);
    let plain = base("claims-br").to_string();
    let (s, b) = raw(&server, &head("br", plain.len()), plain.as_bytes());
    assert_eq!(s, 400, "plain JSON sent as brotli: {b}");
    let (s, b) = raw(&server, &head("compress", plain.len()), plain.as_bytes());
    assert_eq!(s, 415, "{b}");
    assert!(b.contains("unsupported_encoding"), "{b}");
    let (s, b) = raw(&server, &head("gzip, gzip", gz.len()), &gz);
    assert_eq!(s, 415, "stacked codings: {b}");
    assert_eq!(state(&server), before);

    // A gzip bomb is held to the body limit in decoded bytes.
    let mut bomb = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    let zeros = vec![b' '; 1 << 20];
    for _ in 0..80 {
        bomb.write_all(&zeros).expect("bomb");
    }
    let bomb = bomb.finish().expect("bomb");
    assert!(bomb.len() < 1 << 20);
    let (s, b) = raw(&server, &head("gzip", bomb.len()), &bomb);
    assert_eq!(s, 413, "{b}");
}

/// With a token configured, a request with two `Authorization` headers is refused whatever
/// their order, before the body is read.
#[test]
fn two_authorization_headers_are_refused() {
    let dir = tempdir();
    let server = Server::start(dir.path(), &[("URVC_TOKEN", "s3cret")], &[]);
    let body = base("auth").to_string();
    for (first, second) in [
        ("Bearer s3cret", "Bearer wrong"),
        ("Bearer wrong", "Bearer s3cret"),
    ] {
        let head = format!("POST /v1/episodes HTTP/1.1\r\nHost: x\r\nAuthorization: {first}\r\nAuthorization: {second}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n", body.len());
        let (s, b) = raw(&server, &head, body.as_bytes());
        assert_eq!(s, 400, "{b}");
        assert!(b.contains("ambiguous_authorization"), "{b}");
    }
    assert_eq!(server.version(), 0);
    let head = format!("POST /v1/episodes HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer s3cret\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n", body.len());
    assert_eq!(raw(&server, &head, body.as_bytes()).0, 201);
}
