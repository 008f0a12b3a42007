//! Helpers of the service tests: a real `urvc serve` process on a free loopback port, a
//! blocking HTTP client, synthetic corpora, and the batch oracle (`urvc correct`).
#![allow(dead_code)]

use std::collections::HashMap;
use std::io::Write;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;
use urvc::model::{EpisodeRecord, Labels};
use urvc::synth::{generate, SynthConfig};

pub const BIN: &str = env!("CARGO_BIN_EXE_urvc");

/// A running `urvc serve`, killed when dropped.
pub struct Server {
    pub child: Child,
    pub base: String,
    pub dir: PathBuf,
    pub token: Option<String>,
}

/// A free loopback port that no other server of this test process was given. The kernel can
/// hand a port it just released to the next `bind(0)`, and the tests of one file start their
/// servers on parallel threads: two could be told the same port, and the one that fails to
/// bind would leave its test talking to the other's server.
fn free_port() -> u16 {
    static GIVEN: std::sync::Mutex<Vec<u16>> = std::sync::Mutex::new(Vec::new());
    let mut given = GIVEN.lock().unwrap_or_else(|p| p.into_inner());
    loop {
        let port = TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map(|a| a.port())
            .expect("a free loopback port");
        if !given.contains(&port) {
            given.push(port);
            return port;
        }
    }
}

impl Server {
    /// Starts a server on `dir` with extra environment and flags; waits until it answers.
    pub fn start(dir: &Path, env: &[(&str, &str)], args: &[&str]) -> Server {
        Server::start_via(dir, env, args, &[])
    }

    /// [`Server::start`] through a `launcher` command that ends by exec'ing its arguments
    /// (e.g. `sh -c 'ulimit -S -n 256 && exec "$0" "$@"'`), so the child is the server itself.
    pub fn start_via(dir: &Path, env: &[(&str, &str)], args: &[&str], launcher: &[&str]) -> Server {
        let port = free_port();
        let listen = format!("127.0.0.1:{port}");
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(dir.join("server.log"))
            .expect("server log");
        let mut cmd = match launcher.split_first() {
            Some((program, rest)) => {
                let mut c = Command::new(program);
                c.args(rest).arg(BIN);
                c
            }
            None => Command::new(BIN),
        };
        cmd.args(["serve", "--listen", &listen, "--data-dir"])
            .arg(dir.join("data"))
            .args(args)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::from(log));
        for (k, _) in std::env::vars() {
            if k.starts_with("URVC_") {
                cmd.env_remove(k);
            }
        }
        let mut token = None;
        for (k, v) in env {
            cmd.env(k, v);
            if *k == "URVC_TOKEN" {
                token = Some(v.to_string());
            }
        }
        let child = cmd.spawn().expect("spawn urvc serve");
        let server = Server {
            child,
            base: format!("http://{listen}"),
            dir: dir.to_path_buf(),
            token,
        };
        let t0 = Instant::now();
        let mut server = server;
        loop {
            if let Ok(Some(status)) = server.child.try_wait() {
                panic!(
                    "urvc serve exited ({status}) before answering; log:\n{}",
                    std::fs::read_to_string(dir.join("server.log")).unwrap_or_default()
                );
            }
            if let Ok(r) = agent().get(&format!("{}/healthz", server.base)).call() {
                if r.status() == 200 {
                    return server;
                }
            }
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "server did not come up; log:\n{}",
                std::fs::read_to_string(dir.join("server.log")).unwrap_or_default()
            );
            std::thread::sleep(Duration::from_millis(30));
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// SIGKILL, no chance to flush.
    pub fn kill9(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGTERM and wait for a clean exit; returns whether it exited 0.
    pub fn terminate(mut self) -> bool {
        let pid = self.child.id().to_string();
        let _ = Command::new("kill").args(["-TERM", &pid]).status();
        let t0 = Instant::now();
        loop {
            if let Ok(Some(st)) = self.child.try_wait() {
                return st.success();
            }
            if t0.elapsed() > Duration::from_secs(30) {
                let _ = self.child.kill();
                return false;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// A request with the server's token (when it has one): status and JSON body.
    pub fn req(&self, method: &str, path: &str, ctype: &str, body: &[u8]) -> (u16, Value) {
        let mut r = agent()
            .request(method, &self.url(path))
            .set("Content-Type", ctype);
        if let Some(t) = &self.token {
            r = r.set("Authorization", &format!("Bearer {t}"));
        }
        read(if body.is_empty() && method != "POST" {
            r.call()
        } else {
            r.send_bytes(body)
        })
    }

    pub fn get(&self, path: &str) -> (u16, Value) {
        read(agent().get(&self.url(path)).call())
    }

    /// POSTs one episode as JSON.
    pub fn post_one(&self, r: &EpisodeRecord) -> (u16, Value) {
        let body = serde_json::to_vec(r).expect("json");
        self.req("POST", "/v1/episodes", "application/json", &body)
    }

    /// POSTs episodes as one NDJSON request.
    pub fn post_ndjson(&self, rs: &[&EpisodeRecord]) -> (u16, Value) {
        self.req("POST", "/v1/episodes", "application/x-ndjson", &ndjson(rs))
    }

    pub fn delete(&self, id: &str) -> (u16, Value) {
        self.req(
            "DELETE",
            &format!("/v1/episodes/{id}"),
            "application/json",
            b"",
        )
    }

    pub fn version(&self) -> u64 {
        let (s, v) = self.get("/healthz");
        assert_eq!(s, 200);
        v["corpus_version"].as_u64().expect("version")
    }

    /// Every stored episode id in ingest order (walking the pages).
    pub fn list(&self) -> Vec<String> {
        let mut out = Vec::new();
        let mut offset = 0;
        loop {
            let (s, v) = self.get(&format!("/v1/episodes?offset={offset}&limit=7"));
            assert_eq!(s, 200, "{v}");
            for e in v["episodes"].as_array().expect("episodes") {
                out.push(e["episode_id"].as_str().expect("id").to_string());
            }
            match v["next_offset"].as_u64() {
                Some(n) => offset = n as usize,
                None => return out,
            }
        }
    }

    /// The served labels of `id`.
    pub fn labels(&self, id: &str) -> Labels {
        let (s, v) = self.get(&format!("/v1/episodes/{id}/labels"));
        assert_eq!(s, 200, "labels of {id}: {v}");
        serde_json::from_value(v).expect("labels body")
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(self.dir.join("server.log")).unwrap_or_default()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn agent() -> ureq::Agent {
    ureq::AgentBuilder::new()
        .timeout(Duration::from_secs(60))
        .build()
}

fn read(r: Result<ureq::Response, ureq::Error>) -> (u16, Value) {
    match r {
        Ok(resp) => {
            let s = resp.status();
            let text = resp.into_string().unwrap_or_default();
            (
                s,
                serde_json::from_str(&text).unwrap_or(Value::String(text)),
            )
        }
        Err(ureq::Error::Status(s, resp)) => {
            let text = resp.into_string().unwrap_or_default();
            (
                s,
                serde_json::from_str(&text).unwrap_or(Value::String(text)),
            )
        }
        Err(e) => (0, Value::String(e.to_string())),
    }
}

pub fn ndjson(rs: &[&EpisodeRecord]) -> Vec<u8> {
    let mut out = Vec::new();
    for r in rs {
        serde_json::to_writer(&mut out, r).expect("json");
        out.push(b'\n');
    }
    out
}

/// A small two-task corpus: 12 episodes of ~20 frames, 16-d, and 6 of another task, 8-d.
pub fn small_corpus(seed: u64) -> Vec<EpisodeRecord> {
    let mut a = generate(&SynthConfig {
        episodes: 12,
        frames: 20,
        dim: 16,
        seed,
        task: "fold".into(),
        ..SynthConfig::default()
    });
    let b = generate(&SynthConfig {
        episodes: 6,
        frames: 15,
        dim: 8,
        seed: seed + 1000,
        task: "pour".into(),
        ..SynthConfig::default()
    });
    a.extend(b);
    a
}

/// Batch labels (`urvc correct` with `engine_args`, the same flags the server was given) of
/// `records` in this ingest order, by episode id.
pub fn batch_labels(
    tmp: &Path,
    records: &[&EpisodeRecord],
    engine_args: &[&str],
) -> HashMap<String, Labels> {
    if records.is_empty() {
        return HashMap::new();
    }
    let input = tmp.join("batch-in.jsonl");
    let output = tmp.join("batch-out.jsonl");
    std::fs::File::create(&input)
        .and_then(|mut f| f.write_all(&ndjson(records)))
        .expect("write batch input");
    let mut cmd = Command::new(BIN);
    cmd.args(["correct", "--input"])
        .arg(&input)
        .arg("--output")
        .arg(&output);
    cmd.args(engine_args);
    let out = cmd.output().expect("run urvc correct");
    assert!(
        out.status.success(),
        "urvc correct failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    std::fs::read_to_string(&output)
        .expect("batch output")
        .lines()
        .map(|l| {
            let lab: Labels = serde_json::from_str(l).expect("labels line");
            (lab.episode_id.clone(), lab)
        })
        .collect()
}

/// Asserts served labels equal batch labels within 1e-6 (positives and counts exactly).
pub fn assert_labels_match(served: &Labels, batch: &Labels) {
    let id = &served.episode_id;
    assert_eq!(served.task, batch.task, "{id}: task");
    assert_eq!(served.frame_index, batch.frame_index, "{id}: frame_index");
    let close = |name: &str, a: &[f64], b: &[f64]| {
        assert_eq!(a.len(), b.len(), "{id}: {name} length");
        for (k, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(
                (x - y).abs() <= 1e-6,
                "{id}: {name}[{k}] served {x} batch {y}"
            );
        }
    };
    close("g", &served.g, &batch.g);
    close("corrected", &served.corrected, &batch.corrected);
    close("advantage", &served.advantage, &batch.advantage);
    assert_eq!(served.num_matches, batch.num_matches, "{id}: num_matches");
    assert_eq!(served.positive, batch.positive, "{id}: positive");
}

/// Asserts every stored episode's served labels equal batch on `order` (ingest order).
pub fn assert_server_matches_batch(
    server: &Server,
    tmp: &Path,
    all: &[EpisodeRecord],
    order: &[String],
    engine_args: &[&str],
) {
    let by_id: HashMap<&str, &EpisodeRecord> =
        all.iter().map(|r| (r.episode_id.as_str(), r)).collect();
    let records: Vec<&EpisodeRecord> = order.iter().map(|id| by_id[id.as_str()]).collect();
    let batch = batch_labels(tmp, &records, engine_args);
    assert_eq!(server.list(), order, "the server's ingest order");
    for id in order {
        let served = server.labels(id);
        assert_labels_match(&served, &batch[id]);
    }
    assert_stats_match_batch(server, tmp, &records, engine_args);
}

/// `urvc stats` on `records` (in this order) with `engine_args`: each task's stats object.
pub fn batch_stats(tmp: &Path, records: &[&EpisodeRecord], engine_args: &[&str]) -> Vec<Value> {
    let input = tmp.join("stats-in.jsonl");
    std::fs::write(&input, ndjson(records)).expect("write stats input");
    let out = Command::new(BIN)
        .args(["stats", "--input"])
        .arg(&input)
        .args(engine_args)
        .output()
        .expect("run urvc stats");
    assert!(
        out.status.success(),
        "urvc stats failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("stats line"))
        .collect()
}

/// The §3 metrics (and ground-truth measures) each task's `/v1/stats` serves equal what
/// `urvc stats` prints for the same episodes in ingest order: the service keeps per-episode
/// sums and updates only those whose labels changed, batch sums them all.
pub fn assert_stats_match_batch(
    server: &Server,
    tmp: &Path,
    records: &[&EpisodeRecord],
    engine_args: &[&str],
) {
    if records.is_empty() {
        return;
    }
    for batch in batch_stats(tmp, records, engine_args) {
        let task = batch["task"].as_str().expect("task");
        let (s, served) = server.get(&format!("/v1/stats?task={task}"));
        assert_eq!(s, 200, "{served}");
        let keys: Vec<&String> = batch
            .as_object()
            .expect("stats object")
            .keys()
            // Not the run's bookkeeping, nor `coverage_any` (the service never computes the
            // unbanded products it needs).
            .filter(|k| {
                !matches!(
                    k.as_str(),
                    "corpus_version" | "params" | "diagnostics" | "engine" | "index"
                ) && !k.starts_with("coverage_any@")
            })
            .collect();
        for k in keys {
            assert_eq!(served[k], batch[k], "task {task}: {k}");
        }
    }
}

/// A fresh temporary directory for one test.
pub fn tempdir() -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix("urvc-service-")
        .tempdir()
        .expect("tempdir")
}

/// Waits (bounded) until the background diagnostics of `task` belong to its current version,
/// so that a stats answer stays the same until the corpus changes.
pub fn wait_diagnostics_current(server: &Server, task: &str) {
    let t0 = Instant::now();
    loop {
        let (s, v) = server.get(&format!("/v1/stats?task={task}"));
        assert_eq!(s, 200, "{v}");
        if matches!(v["diagnostics_status"].as_str(), Some("current" | "off")) {
            return;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "diagnostics of {task} never became current: {v}"
        );
        std::thread::sleep(Duration::from_millis(30));
    }
}

/// The status of a raw HTTP/1.1 answer (0 when there is none).
pub fn status_of(answer: &str) -> u16 {
    answer
        .strip_prefix("HTTP/1.1 ")
        .and_then(|r| r.get(..3))
        .and_then(|c| c.parse().ok())
        .unwrap_or(0)
}

/// The JSON body of a raw answer (without chunked encoding: the service sends lengths), or
/// its text as a JSON string.
pub fn body_of(answer: &str) -> Value {
    let body = answer.split_once("\r\n\r\n").map_or("", |(_, b)| b);
    serde_json::from_str(body).unwrap_or(Value::String(body.to_string()))
}
