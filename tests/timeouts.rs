//! Time limits against a real `urvc serve` over TCP: a request head that never completes, a
//! body that stalls or crawls, and a shutdown that such clients cannot hold open. Every limit
//! is set short through its `URVC_…` variable; time bounds are margins on those limits only.

mod service_support;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use service_support::{body_of, small_corpus, status_of, tempdir, Server};

/// Longest any read here waits for the server: far past every limit the tests set.
const PATIENCE: Duration = Duration::from_secs(30);

fn connect(server: &Server) -> TcpStream {
    let s = TcpStream::connect(server.base.trim_start_matches("http://")).expect("connect");
    s.set_read_timeout(Some(PATIENCE)).expect("read timeout");
    s
}

/// Reads until the server closes the connection: what came, and whether it closed (false:
/// [`PATIENCE`] passed with the connection still open).
fn read_to_close(s: &mut TcpStream) -> (String, bool) {
    let mut out = Vec::new();
    let mut buf = [0u8; 8192];
    let closed = loop {
        match s.read(&mut buf) {
            Ok(0) => break true,
            Ok(n) => out.extend_from_slice(&buf[..n]),
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                break false
            }
            // A reset is the server closing too.
            Err(_) => break true,
        }
    };
    (String::from_utf8_lossy(&out).into_owned(), closed)
}

/// Reads one answer whose body has a `Content-Length`, leaving the connection open.
fn read_answer(s: &mut TcpStream) -> String {
    let mut out = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        let text = String::from_utf8_lossy(&out).into_owned();
        if let Some((head, body)) = text.split_once("\r\n\r\n") {
            let length = head
                .lines()
                .find_map(|l| {
                    let (k, v) = l.split_once(':')?;
                    k.eq_ignore_ascii_case("content-length")
                        .then(|| v.trim().parse::<usize>().ok())?
                })
                .expect("a content-length");
            if body.len() >= length {
                return text;
            }
        }
        let n = s.read(&mut buf).expect("read an answer");
        assert!(n > 0, "closed mid-answer: {text}");
        out.extend_from_slice(&buf[..n]);
    }
}

/// Asserts `answer` is a 408 `request_timeout` whose message contains each of `names`.
fn assert_408(answer: &str, names: &[&str], what: &str) {
    assert_eq!(status_of(answer), 408, "{what}: {answer}");
    let v = body_of(answer);
    assert_eq!(v["error"]["code"], "request_timeout", "{what}: {v}");
    let m = v["error"]["message"].as_str().unwrap_or_default();
    for n in names {
        assert!(m.contains(n), "{what}: message {m:?} lacks {n:?}");
    }
    assert!(
        answer.to_ascii_lowercase().contains("connection: close"),
        "{what}: the connection is closed after a 408: {answer}"
    );
}

/// A POST head declaring `length` bytes, and the first bytes of its body.
fn stalled_post(server: &Server, path: &str, length: usize, first: &[u8]) -> TcpStream {
    let mut s = connect(server);
    let head = format!(
        "POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {length}\r\n\r\n"
    );
    s.write_all(head.as_bytes()).expect("head");
    s.write_all(first).expect("first bytes");
    s
}

/// 100 bytes of an episode that never ends.
fn json_prefix() -> Vec<u8> {
    let mut b = br#"{"episode_id": "stalled", "embeddings": [[0.25, 0.5"#.to_vec();
    b.resize(100, b' ');
    b
}

/// POSTs a bad body until the answer is 503 (every write slot is held), bounded; a 400/422
/// means a slot was still free.
fn wait_until_overloaded(server: &Server) {
    hold_every_slot(server, &mut [], || unreachable!());
}

/// Keeps `holders` (each made by `open`) until a POST is refused 503, which proves they hold
/// every write slot. A POST of this check takes a slot for a moment itself, and a holder whose
/// head arrives then is refused instead: such a holder is seen answered, and replaced.
fn hold_every_slot(server: &Server, holders: &mut [TcpStream], open: impl Fn() -> TcpStream) {
    let t0 = Instant::now();
    loop {
        for h in holders.iter_mut() {
            if answered(h) {
                *h = open();
            }
        }
        let (s, v) = server.req("POST", "/v1/episodes", "application/json", b"{}");
        if s == 503 {
            return;
        }
        assert!(
            s == 400 || s == 422,
            "a bad body while slots are free: {s} {v}"
        );
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the stalled writes never held every slot; log:\n{}",
            server.log()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Whether the server has answered (or closed) `s`, without waiting.
fn answered(s: &TcpStream) -> bool {
    s.set_nonblocking(true).expect("nonblocking");
    let mut b = [0u8; 1];
    let peeked = s.peek(&mut b);
    s.set_nonblocking(false).expect("blocking");
    !matches!(peeked, Err(e) if e.kind() == std::io::ErrorKind::WouldBlock)
}

/// The files in the data directory's `uploads/`.
fn uploads(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir.join("data/uploads"))
        .map(|d| {
            d.filter_map(Result::ok)
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn half_sent_heads_and_silent_connections_are_closed_after_the_header_timeout() {
    let dir = tempdir();
    let server = Server::start(dir.path(), &[("URVC_HEADER_TIMEOUT_SECS", "1")], &[]);
    let limit = Duration::from_secs(1);
    let t0 = Instant::now();
    let mut silent = connect(&server);
    let mut half = connect(&server);
    half.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        .expect("half a head");
    let (answer, closed) = read_to_close(&mut half);
    assert!(closed, "a half-sent head still open after {PATIENCE:?}");
    assert!(
        answer.is_empty() || status_of(&answer) == 408,
        "a half-sent head gets no answer, or 408: {answer}"
    );
    let (answer, closed) = read_to_close(&mut silent);
    assert!(closed, "a silent connection still open after {PATIENCE:?}");
    assert!(answer.is_empty(), "{answer}");
    assert!(t0.elapsed() >= limit, "closed before the limit passed");
    // A kept-alive connection between two requests is bounded the same way.
    let mut kept = connect(&server);
    kept.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .expect("a request");
    assert_eq!(status_of(&read_answer(&mut kept)), 200);
    let (rest, closed) = read_to_close(&mut kept);
    assert!(
        closed && rest.is_empty(),
        "an idle kept-alive connection: {rest}"
    );
    // The server goes on answering.
    assert_eq!(server.get("/healthz").0, 200);
}

#[test]
fn sigterm_closes_stalled_clients_after_the_grace_exits_0_and_names_them() {
    let dir = tempdir();
    let server = Server::start(
        dir.path(),
        &[
            ("URVC_SHUTDOWN_GRACE_SECS", "1"),
            ("URVC_MAX_QUEUED_WRITES", "1"),
            ("RUST_LOG", "info"),
        ],
        &[],
    );
    let mut half_head = connect(&server);
    half_head
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        .expect("half a head");
    let open = || stalled_post(&server, "/v1/episodes", 1000, b"{");
    let mut half_body = [open()];
    // Neither of these may hold the shutdown: a silent connection and a kept-alive one.
    let _silent = connect(&server);
    let mut kept = connect(&server);
    kept.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .expect("a request");
    assert_eq!(status_of(&read_answer(&mut kept)), 200);
    // The stalled POST is in flight: it holds the only write slot.
    hold_every_slot(&server, &mut half_body, open);
    let [mut half_body] = half_body;
    let t0 = Instant::now();
    let log_path = dir.path().join("server.log");
    assert!(
        server.terminate(),
        "urvc serve did not exit 0 after SIGTERM; log:\n{}",
        std::fs::read_to_string(&log_path).unwrap_or_default()
    );
    let grace = Duration::from_secs(1);
    assert!(
        t0.elapsed() < grace + Duration::from_secs(20),
        "exit took {:?} with a grace of {grace:?}",
        t0.elapsed()
    );
    let log = std::fs::read_to_string(&log_path).unwrap_or_default();
    for want in [
        "shutdown grace of 1 s (server.shutdown_grace_secs) passed",
        "closing 2 connections still open",
        "1 request in flight cut off: POST /v1/episodes",
        "1 connection mid-way through a request head",
        "stopped cleanly",
    ] {
        assert!(log.contains(want), "the log lacks {want:?}:\n{log}");
    }
    for (what, s) in [("half head", &mut half_head), ("half body", &mut half_body)] {
        let (_, closed) = read_to_close(s);
        assert!(closed, "{what}: still open after the exit");
    }
}

#[test]
fn stalled_posts_get_408_after_the_idle_limit_and_free_their_write_slots() {
    let dir = tempdir();
    let server = Server::start(
        dir.path(),
        &[
            ("URVC_MAX_QUEUED_WRITES", "4"),
            ("URVC_BODY_IDLE_TIMEOUT_SECS", "3"),
        ],
        &[],
    );
    let t0 = Instant::now();
    let open = || stalled_post(&server, "/v1/episodes", 50_000, &json_prefix());
    let mut stalled: Vec<TcpStream> = (0..4).map(|_| open()).collect();
    hold_every_slot(&server, &mut stalled, open);
    for (i, s) in stalled.iter_mut().enumerate() {
        let (answer, closed) = read_to_close(s);
        assert!(closed, "stalled POST {i} still open");
        assert_408(
            &answer,
            &["server.body_idle_timeout_secs", "after 100 of 50000 bytes"],
            &format!("stalled POST {i}"),
        );
    }
    assert!(
        t0.elapsed() >= Duration::from_secs(3),
        "answered before the idle limit"
    );
    // Their slots are back: a write and a deletion go through.
    let corpus = small_corpus(3);
    let (s, v) = server.post_one(&corpus[0]);
    assert_eq!(s, 201, "{v}");
    let (s, v) = server.delete(&corpus[0].episode_id);
    assert_eq!(s, 200, "{v}");
    let metrics = service_support::agent()
        .get(&server.url("/metrics"))
        .call()
        .expect("metrics")
        .into_string()
        .expect("metrics text");
    assert!(
        metrics.contains("urvc_errors_total{code=\"request_timeout\"} 4"),
        "{metrics}"
    );
    // Counted once, as what they were.
    assert!(!metrics.contains("code=\"bad_body\""), "{metrics}");
}

#[test]
fn a_stalled_mcap_upload_loses_its_temp_file_and_its_slot() {
    let dir = tempdir();
    let server = Server::start(
        dir.path(),
        &[
            ("URVC_MAX_QUEUED_WRITES", "1"),
            ("URVC_BODY_IDLE_TIMEOUT_SECS", "3"),
        ],
        &[],
    );
    let mut first = b"\x89MCAP0\r\n".to_vec();
    first.resize(1000, 0);
    let mut upload = stalled_post(&server, "/v1/episodes/rig1-0001/mcap", 50_000, &first);
    let t0 = Instant::now();
    while uploads(dir.path()).is_empty() {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "no upload file appeared; log:\n{}",
            server.log()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    wait_until_overloaded(&server);
    let (answer, closed) = read_to_close(&mut upload);
    assert!(closed, "the stalled upload is still open");
    assert_408(
        &answer,
        &["server.body_idle_timeout_secs", "after 1000 of 50000 bytes"],
        "stalled upload",
    );
    let t1 = Instant::now();
    while !uploads(dir.path()).is_empty() {
        assert!(
            t1.elapsed() < Duration::from_secs(10),
            "the upload file is left: {:?}",
            uploads(dir.path())
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let (s, v) = server.post_one(&small_corpus(4)[0]);
    assert_eq!(s, 201, "the slot is back: {v}");
}

/// Sends `body` after its head, one byte every 0.5 s for the first `drip` bytes and the rest
/// at once, stopping when the server has answered; returns the answer.
fn drip(server: &Server, body: &[u8], drip: usize) -> String {
    let mut s = connect(server);
    let head = format!(
        "POST /v1/episodes HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    s.write_all(head.as_bytes()).expect("head");
    // A reader of its own, so that an answer that comes mid-drip is read before the
    // writes that follow it could reset the connection.
    let answered = Arc::new(AtomicBool::new(false));
    let mut reader = s.try_clone().expect("clone the socket");
    let flag = Arc::clone(&answered);
    let read = std::thread::spawn(move || {
        let mut out = Vec::new();
        let mut buf = [0u8; 4096];
        while let Ok(n) = reader.read(&mut buf) {
            if n == 0 {
                break;
            }
            out.extend_from_slice(&buf[..n]);
            flag.store(true, Ordering::Release);
        }
        String::from_utf8_lossy(&out).into_owned()
    });
    let (slow, rest) = body.split_at(drip.min(body.len()));
    for b in slow {
        if answered.load(Ordering::Acquire) || s.write_all(&[*b]).is_err() {
            break;
        }
        std::thread::sleep(Duration::from_millis(500));
    }
    if !answered.load(Ordering::Acquire) {
        let _ = s.write_all(rest);
    }
    read.join().expect("the reader")
}

#[test]
fn a_slow_but_steady_upload_is_not_cut_by_the_idle_limit() {
    let dir = tempdir();
    let server = Server::start(dir.path(), &[("URVC_BODY_IDLE_TIMEOUT_SECS", "1")], &[]);
    let corpus = small_corpus(5);
    let body = serde_json::to_vec(&corpus[0]).expect("json");
    // 8 bytes at 0.5 s: 4 s of body, four times the idle limit, never a 1 s pause.
    let answer = drip(&server, &body, 8);
    assert_eq!(status_of(&answer), 201, "{answer}");
    assert_eq!(server.list(), vec![corpus[0].episode_id.clone()]);
}

#[test]
fn a_slow_but_steady_upload_is_cut_at_the_total_limit() {
    let dir = tempdir();
    let server = Server::start(
        dir.path(),
        &[
            ("URVC_BODY_IDLE_TIMEOUT_SECS", "1"),
            ("URVC_BODY_TIMEOUT_SECS", "3"),
        ],
        &[],
    );
    let corpus = small_corpus(6);
    let body = serde_json::to_vec(&corpus[0]).expect("json");
    let t0 = Instant::now();
    // Up to 20 bytes at 0.5 s: 10 s of body against a 3 s limit.
    let answer = drip(&server, &body, 20);
    assert!(
        t0.elapsed() >= Duration::from_secs(3),
        "cut before the limit"
    );
    assert_408(
        &answer,
        &[
            "within 3 s (server.body_timeout_secs)",
            "URVC_BODY_TIMEOUT_SECS",
        ],
        "a crawling body",
    );
    assert!(server.list().is_empty(), "nothing of it is stored");
    let (s, v) = server.post_one(&corpus[0]);
    assert_eq!(s, 201, "{v}");
}
