//! Hardening against a real `urvc serve`: auth on reads, the cap on writes in progress, CORS
//! off by default, the OpenAPI document against the router, and HTTP faults (bodies cut off,
//! slow and oversized requests, many connections, malformed UTF-8, path tricks, duplicate
//! keys) — each refused cleanly, nothing stored, the server still answering.

mod service_support;

use std::io::{Read, Write};
use std::net::{Shutdown, TcpStream};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;
use service_support::{agent, body_of, small_corpus, status_of, tempdir, Server, BIN};

/// `host:port` of a server.
fn addr(server: &Server) -> String {
    server.base.trim_start_matches("http://").to_string()
}

/// Sends `request` as raw bytes on a new connection and returns all it reads until the
/// server closes (requests here say `Connection: close`, or are ones the server drops).
fn raw(server: &Server, request: &[u8]) -> String {
    let mut s = TcpStream::connect(addr(server)).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(30))).ok();
    // The server may close before reading everything (an oversized head): ignore write errors.
    let _ = s.write_all(request);
    read_all(&mut s)
}

/// [`raw`], half-closing after the request (hyper then drops the connection at once).
fn raw_half_closed(server: &Server, request: &[u8]) -> String {
    let mut s = TcpStream::connect(addr(server)).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(30))).ok();
    let _ = s.write_all(request);
    let _ = s.shutdown(Shutdown::Write);
    read_all(&mut s)
}

fn read_all(s: &mut TcpStream) -> String {
    let mut out = Vec::new();
    let mut buf = [0u8; 8192];
    loop {
        match s.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => out.extend_from_slice(&buf[..n]),
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// What the corpus holds: ids in ingest order and the version.
fn state(server: &Server) -> (Vec<String>, u64) {
    (server.list(), server.version())
}

/// Asserts the corpus is as `before` and the server still answers `/healthz`.
fn assert_unchanged(server: &Server, before: &(Vec<String>, u64), what: &str) {
    let (s, _) = server.get("/healthz");
    assert_eq!(s, 200, "{what}: /healthz after it");
    assert_eq!(&state(server), before, "{what}: the corpus changed");
}

/// Asserts a SPEC §5 error body with `code` whose message mentions `culprit`.
fn assert_error_body(v: &Value, code: &str, culprit: &str, what: &str) {
    assert_eq!(v["error"]["code"], code, "{what}: {v}");
    let m = v["error"]["message"].as_str().unwrap_or_default();
    assert!(
        m.contains(culprit),
        "{what}: message {m:?} lacks {culprit:?}"
    );
}

fn json_post(body: &[u8], ctype: &str) -> Vec<u8> {
    let mut r = format!(
        "POST /v1/episodes HTTP/1.1\r\nHost: x\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    )
    .into_bytes();
    r.extend_from_slice(body);
    r
}

/// A request with optional token and extra headers: status, headers asked for, JSON body.
fn call(
    method: &str,
    url: &str,
    token: Option<&str>,
    headers: &[(&str, &str)],
    body: Option<&[u8]>,
) -> (u16, ureq::Response) {
    let mut r = agent().request(method, url);
    if let Some(t) = token {
        r = r.set("Authorization", &format!("Bearer {t}"));
    }
    for (k, v) in headers {
        r = r.set(k, v);
    }
    let res = match body {
        Some(b) => r.send_bytes(b),
        None => r.call(),
    };
    match res {
        Ok(resp) => (resp.status(), resp),
        Err(ureq::Error::Status(s, resp)) => (s, resp),
        Err(e) => panic!("{method} {url}: {e}"),
    }
}

fn json_of(resp: ureq::Response) -> Value {
    resp.into_json().unwrap_or(Value::Null)
}

#[test]
fn reads_need_the_token_with_auth_read_but_healthz_does_not() {
    let dir = tempdir();
    let server = Server::start(
        dir.path(),
        &[("URVC_TOKEN", "tok-123"), ("URVC_AUTH_READ", "true")],
        &[],
    );
    let corpus = small_corpus(3);
    let (s, v) = server.post_one(&corpus[0]);
    assert_eq!(s, 201, "{v}");
    for path in [
        "/v1/episodes",
        "/v1/stats",
        "/metrics",
        "/",
        "/v1/openapi.json",
        &format!("/v1/episodes/{}/labels", corpus[0].episode_id),
    ] {
        let url = server.url(path);
        let (s, r) = call("GET", &url, None, &[], None);
        assert_eq!(s, 401, "GET {path} without a token");
        assert_eq!(r.header("WWW-Authenticate"), Some("Bearer"), "{path}");
        assert_error_body(&json_of(r), "unauthorized", "auth_read", path);
        let (s, r) = call("GET", &url, Some("tok-12"), &[], None);
        assert_eq!(s, 401, "GET {path} with a wrong token");
        assert_error_body(&json_of(r), "unauthorized", "wrong", path);
        let (s, _) = call("GET", &url, Some("tok-123"), &[], None);
        assert_eq!(s, 200, "GET {path} with the token");
    }
    // The scheme is case-insensitive.
    let (s, _) = call(
        "GET",
        &server.url("/v1/episodes"),
        None,
        &[("Authorization", "bearer tok-123")],
        None,
    );
    assert_eq!(s, 200);
    let (s, _) = call("GET", &server.url("/healthz"), None, &[], None);
    assert_eq!(s, 200, "/healthz stays open");
    // Writes still need it.
    let body = serde_json::to_vec(&corpus[1]).expect("json");
    let (s, r) = call("POST", &server.url("/v1/episodes"), None, &[], Some(&body));
    assert_eq!(s, 401);
    assert_error_body(&json_of(r), "unauthorized", "write", "POST without a token");
}

#[test]
fn auth_read_without_a_token_is_a_startup_error() {
    let dir = tempdir();
    let mut child = Command::new(BIN)
        .args(["serve", "--listen", "127.0.0.1:0", "--data-dir"])
        .arg(dir.path().join("data"))
        .env("URVC_AUTH_READ", "true")
        .env_remove("URVC_TOKEN")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn");
    let t0 = Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().expect("wait") {
            break st;
        }
        if t0.elapsed() > Duration::from_secs(30) {
            let _ = child.kill();
            panic!("urvc serve started with auth_read and no token");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut err = String::new();
    child
        .stderr
        .take()
        .expect("stderr")
        .read_to_string(&mut err)
        .ok();
    assert!(!status.success());
    assert!(err.contains("auth_read") && err.contains("token"), "{err}");
}

/// A client that declared a body and sends it slowly: it holds a write slot while connected.
fn hold_slot(server: &Server) -> TcpStream {
    let mut holder = TcpStream::connect(addr(server)).expect("connect");
    holder
        .write_all(
            b"POST /v1/episodes HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 100000\r\n\r\n{\"episode_id\":",
        )
        .expect("write");
    holder
}

/// Takes the only write slot with [`hold_slot`] and POSTs `body` until the answer is 503
/// (the holder's headers have reached the server); returns the holder and that answer. A
/// holder not admitted within ~2 s (seen when the tests of this file run in parallel on a
/// loaded machine) is replaced, up to five times.
fn post_until_overloaded(server: &Server, body: &[u8]) -> (TcpStream, ureq::Response) {
    for _ in 0..5 {
        let holder = hold_slot(server);
        for _ in 0..200 {
            let (s, r) = call("POST", &server.url("/v1/episodes"), None, &[], Some(body));
            if s == 503 {
                return (holder, r);
            }
            assert!(
                s == 400 || s == 422,
                "a bad body is refused while slots are free: {s}"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    panic!(
        "no 503 while the only write slot was held; log:\n{}",
        server.log()
    );
}

#[test]
fn writes_past_the_cap_get_503_with_retry_after_and_nothing_is_stored() {
    let dir = tempdir();
    let server = Server::start(dir.path(), &[("URVC_MAX_QUEUED_WRITES", "1")], &[]);
    let corpus = small_corpus(5);
    let (s, v) = server.post_one(&corpus[0]);
    assert_eq!(s, 201, "{v}");
    let before = state(&server);
    // A client that declared a body and sends it slowly holds the only slot.
    let (holder, r) = post_until_overloaded(&server, b"{}");
    assert_eq!(r.header("Retry-After"), Some("1"));
    assert_error_body(&json_of(r), "overloaded", "max_queued_writes", "503");
    // A valid episode and a deletion are refused too, and nothing is stored.
    let body = serde_json::to_vec(&corpus[1]).expect("json");
    let (s, r) = call("POST", &server.url("/v1/episodes"), None, &[], Some(&body));
    assert_eq!(s, 503);
    assert!(r.header("Retry-After").is_some());
    let (s, _) = server.delete(&corpus[0].episode_id);
    assert_eq!(s, 503);
    assert_unchanged(&server, &before, "writes past the cap");
    // Reads are not capped.
    assert_eq!(server.get("/v1/stats").0, 200);
    // The holder leaves: its slot comes back and the write goes through.
    drop(holder);
    let mut stored = false;
    for _ in 0..1000 {
        let (s, _) = call("POST", &server.url("/v1/episodes"), None, &[], Some(&body));
        if s == 201 {
            stored = true;
            break;
        }
        assert_eq!(s, 503);
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(stored, "the slot was not given back");
    assert_eq!(server.list().len(), 2);
}

#[test]
fn no_cors_headers_by_default_and_only_for_configured_origins() {
    let dir = tempdir();
    let plain = Server::start(dir.path(), &[], &[]);
    let origin = [("Origin", "https://lab.example")];
    let (s, r) = call("GET", &plain.url("/v1/episodes"), None, &origin, None);
    assert_eq!(s, 200);
    assert!(r.header("Access-Control-Allow-Origin").is_none());
    let (_, r) = call(
        "OPTIONS",
        &plain.url("/v1/episodes"),
        None,
        &[
            ("Origin", "https://lab.example"),
            ("Access-Control-Request-Method", "POST"),
        ],
        None,
    );
    assert!(r.header("Access-Control-Allow-Origin").is_none());
    drop(plain);

    let dir = tempdir();
    let cors = Server::start(
        dir.path(),
        &[(
            "URVC_CORS_ORIGINS",
            "https://lab.example, http://127.0.0.1:9000",
        )],
        &[],
    );
    let (s, r) = call("GET", &cors.url("/v1/episodes"), None, &origin, None);
    assert_eq!(s, 200);
    assert_eq!(
        r.header("Access-Control-Allow-Origin"),
        Some("https://lab.example")
    );
    let (s, r) = call(
        "OPTIONS",
        &cors.url("/v1/episodes"),
        None,
        &[
            ("Origin", "https://lab.example"),
            ("Access-Control-Request-Method", "POST"),
            (
                "Access-Control-Request-Headers",
                "authorization,content-type",
            ),
        ],
        None,
    );
    assert_eq!(s, 200, "preflight");
    let methods = r.header("Access-Control-Allow-Methods").unwrap_or_default();
    assert!(methods.contains("POST"), "{methods}");
    let (_, r) = call(
        "GET",
        &cors.url("/v1/episodes"),
        None,
        &[("Origin", "https://evil.example")],
        None,
    );
    assert!(r.header("Access-Control-Allow-Origin").is_none());
}

/// Every (method, path) of the router tables: src/api/routes.rs and the modules it merges.
fn router_routes() -> Vec<(String, String)> {
    let src = [
        include_str!("../src/api/routes.rs"),
        include_str!("../src/api/ui.rs"),
        include_str!("../src/api/mcap.rs"),
    ]
    .concat();
    let mut out = Vec::new();
    for chunk in src.split(".route(\"").skip(1) {
        let Some((path, rest)) = chunk.split_once('"') else {
            continue;
        };
        // The methods of this route: up to the next builder call.
        let end = rest.find("\n        .").unwrap_or(rest.len());
        let handlers = &rest[..end];
        for m in ["get", "post", "delete", "put", "patch"] {
            let call = format!("{m}(");
            let found = handlers.match_indices(&call).any(|(i, _)| {
                i == 0 || {
                    let b = handlers.as_bytes()[i - 1];
                    !(b.is_ascii_alphanumeric() || b == b'_')
                }
            });
            if found {
                out.push((m.to_string(), path.to_string()));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn openapi_document_lists_exactly_the_routes_and_the_error_schema() {
    let routes = router_routes();
    assert!(routes.len() >= 10, "the route table parsed: {routes:?}");
    let dir = tempdir();
    let server = Server::start(dir.path(), &[], &[]);
    let (s, doc) = server.get("/v1/openapi.json");
    assert_eq!(s, 200);
    assert_eq!(doc["openapi"], "3.1.0");
    let mut documented = Vec::new();
    for (path, item) in doc["paths"].as_object().expect("paths") {
        for method in item.as_object().expect("path item").keys() {
            documented.push((method.clone(), path.clone()));
        }
    }
    documented.sort();
    assert_eq!(documented, routes, "openapi.json paths vs the router");
    // Every operation's refusals use the SPEC §5 error body.
    let err = &doc["components"]["schemas"]["Error"];
    assert_eq!(err["required"], serde_json::json!(["error"]));
    assert_eq!(
        err["properties"]["error"]["required"],
        serde_json::json!(["code", "message"])
    );
    // Every $ref resolves.
    let text = doc.to_string();
    for piece in text.split("\"$ref\":\"#/").skip(1) {
        let target = piece.split('"').next().unwrap_or_default();
        let mut node = &doc;
        for part in target.split('/') {
            node = &node[part];
        }
        assert!(!node.is_null(), "dangling $ref #/{target}");
    }
    // The served error bodies have that shape.
    let (s, v) = server.get("/v1/nothing");
    assert_eq!(s, 404);
    assert!(v["error"]["code"].is_string() && v["error"]["message"].is_string());
}

/// One server for the HTTP faults: a small body limit so oversize is cheap to provoke.
fn fault_server(dir: &std::path::Path) -> (Server, (Vec<String>, u64)) {
    let server = Server::start(dir, &[("URVC_MAX_BODY_BYTES", "65536")], &[]);
    let corpus = small_corpus(11);
    let refs: Vec<_> = corpus.iter().take(4).collect();
    let (s, v) = server.post_ndjson(&refs);
    assert_eq!(s, 201, "{v}");
    let before = state(&server);
    (server, before)
}

#[test]
fn bodies_cut_off_mid_stream_store_nothing() {
    let dir = tempdir();
    let (server, before) = fault_server(dir.path());
    let episode = serde_json::to_vec(&small_corpus(12)[0]).expect("json");
    let half = &episode[..episode.len() / 2];
    let head = format!(
        "POST /v1/episodes HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        episode.len()
    );
    // Half-closed after half the body: the answer, if the client can still read one, is a
    // body error.
    let mut req = head.clone().into_bytes();
    req.extend_from_slice(half);
    let answer = raw_half_closed(&server, &req);
    if status_of(&answer) != 0 {
        assert_eq!(status_of(&answer), 400, "{answer}");
        assert_eq!(body_of(&answer)["error"]["code"], "bad_body", "{answer}");
    }
    assert_unchanged(&server, &before, "half-closed body");
    // Closed outright.
    let mut s = TcpStream::connect(addr(&server)).expect("connect");
    s.write_all(head.as_bytes()).expect("head");
    s.write_all(half).expect("half");
    drop(s);
    // A chunked body that stops before its last chunk.
    let mut s = TcpStream::connect(addr(&server)).expect("connect");
    let mut req = b"POST /v1/episodes HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n".to_vec();
    req.extend_from_slice(format!("{:x}\r\n", half.len()).as_bytes());
    req.extend_from_slice(half);
    req.extend_from_slice(b"\r\n");
    s.write_all(&req).expect("chunked");
    drop(s);
    // The server notices both; nothing is stored either way.
    assert_unchanged(&server, &before, "closed mid-body");
    // The complete episode still goes in afterwards (no half-state blocks it).
    let (s, v) = server.req("POST", "/v1/episodes", "application/json", &episode);
    assert_eq!(s, 201, "{v}");
}

#[test]
fn a_slow_client_does_not_stall_the_others() {
    let dir = tempdir();
    let (server, before) = fault_server(dir.path());
    let mut slow = TcpStream::connect(addr(&server)).expect("connect");
    slow.set_read_timeout(Some(Duration::from_secs(30))).ok();
    let request = b"GET /v1/episodes?limit=2 HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n";
    let (first, rest) = request.split_at(30);
    for b in first {
        slow.write_all(&[*b]).expect("byte");
        slow.flush().ok();
        std::thread::sleep(Duration::from_millis(2));
    }
    // With the slow client stuck mid-headers, others are served.
    for _ in 0..20 {
        assert_eq!(server.get("/v1/episodes").0, 200);
        assert_eq!(server.get("/healthz").0, 200);
    }
    let (s, v) = server.post_one(&small_corpus(13)[0]);
    assert_eq!(s, 201, "a write beside the slow client: {v}");
    for b in rest {
        slow.write_all(&[*b]).expect("byte");
    }
    let answer = read_all(&mut slow);
    assert_eq!(status_of(&answer), 200, "{answer}");
    assert_eq!(
        body_of(&answer)["episodes"].as_array().map(Vec::len),
        Some(2)
    );
    assert_eq!(server.list().len(), before.0.len() + 1);
}

#[test]
fn oversized_headers_and_bodies_are_refused_cleanly() {
    let dir = tempdir();
    let (server, before) = fault_server(dir.path());
    // One huge header.
    let mut req = b"GET /v1/episodes HTTP/1.1\r\nHost: x\r\nX-Big: ".to_vec();
    req.extend(std::iter::repeat_n(b'a', 1 << 20));
    req.extend_from_slice(b"\r\n\r\n");
    let answer = raw(&server, &req);
    assert!(
        status_of(&answer) == 431 || answer.is_empty(),
        "a 1 MiB header: {answer:.200}"
    );
    assert_unchanged(&server, &before, "1 MiB header");
    // Thousands of small headers.
    let mut req = b"GET /v1/episodes HTTP/1.1\r\nHost: x\r\n".to_vec();
    for i in 0..5000 {
        req.extend_from_slice(format!("X-H{i}: v\r\n").as_bytes());
    }
    req.extend_from_slice(b"\r\n");
    let answer = raw(&server, &req);
    assert!(
        status_of(&answer) == 431 || answer.is_empty(),
        "5000 headers: {answer:.200}"
    );
    assert_unchanged(&server, &before, "5000 headers");
    // A declared body over the limit: 413 before any of it is read.
    let answer = raw(
        &server,
        b"POST /v1/episodes HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 10000000\r\nConnection: close\r\n\r\n{",
    );
    assert_eq!(status_of(&answer), 413, "{answer:.300}");
    assert_error_body(
        &body_of(&answer),
        "payload_too_large",
        "max_body_bytes",
        "413",
    );
    // A chunked body (no length) that grows past the limit.
    let mut req = b"POST /v1/episodes HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\nConnection: close\r\n\r\n".to_vec();
    let chunk = vec![b' '; 16384];
    for _ in 0..8 {
        req.extend_from_slice(format!("{:x}\r\n", chunk.len()).as_bytes());
        req.extend_from_slice(&chunk);
        req.extend_from_slice(b"\r\n");
    }
    req.extend_from_slice(b"0\r\n\r\n");
    let answer = raw(&server, &req);
    let status = status_of(&answer);
    assert_eq!(status, 413, "chunked over the limit: {answer:.300}");
    assert_unchanged(&server, &before, "oversized bodies");
}

/// Raises this process's soft open-file limit to its hard limit (the test holds a thousand
/// client sockets; many systems default to a soft limit of 1024) and returns it.
fn raise_open_file_limit() -> u64 {
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit writes one `rlimit` into the valid, exclusively borrowed `lim`.
    assert_eq!(unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) }, 0);
    let target = lim.rlim_max.min(1 << 20);
    if lim.rlim_cur < target {
        let raised = libc::rlimit {
            rlim_cur: target,
            rlim_max: lim.rlim_max,
        };
        // SAFETY: setrlimit only reads the valid `raised`.
        if unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &raised) } == 0 {
            return target;
        }
    }
    lim.rlim_cur
}

/// Reads one HTTP/1.1 answer with a `Content-Length` (the service sends lengths) from a
/// kept-alive connection: its status and body.
fn read_answer(s: &mut TcpStream) -> (u16, String) {
    let mut head = Vec::new();
    let mut byte = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        match s.read(&mut byte) {
            Ok(1) => head.push(byte[0]),
            _ => return (0, String::from_utf8_lossy(&head).into_owned()),
        }
    }
    let head = String::from_utf8_lossy(&head).into_owned();
    let len: usize = head
        .lines()
        .find_map(|l| {
            let (k, v) = l.split_once(':')?;
            k.eq_ignore_ascii_case("content-length")
                .then(|| v.trim().parse().ok())
                .flatten()
        })
        .unwrap_or(0);
    let mut body = vec![0u8; len];
    if s.read_exact(&mut body).is_err() {
        return (0, head);
    }
    (
        status_of(&head),
        String::from_utf8_lossy(&body).into_owned(),
    )
}

#[test]
fn a_thousand_concurrent_connections_are_all_answered() {
    let n: usize = 1000;
    let limit = raise_open_file_limit();
    assert!(
        limit >= n as u64 + 64,
        "this process may open only {limit} files: raise the hard limit (ulimit -Hn) above {n}"
    );
    let dir = tempdir();
    // The server starts with a soft limit far below n, as under a default systemd or shell
    // limit: it must raise its own, or the connections past it would never be accepted.
    let server = Server::start_via(
        dir.path(),
        &[],
        &[],
        &["sh", "-c", "ulimit -S -n 256 && exec \"$0\" \"$@\""],
    );
    let corpus = small_corpus(11);
    let refs: Vec<_> = corpus.iter().take(4).collect();
    let (s, v) = server.post_ndjson(&refs);
    assert_eq!(s, 201, "{v}");
    let before = state(&server);
    // Open them all first, so they are concurrent; each is kept alive and asked twice, so
    // all n are open at the server at once.
    let mut conns: Vec<TcpStream> = (0..n)
        .map(|i| TcpStream::connect(addr(&server)).unwrap_or_else(|e| panic!("connect {i}: {e}")))
        .collect();
    for round in 0..2 {
        for (i, c) in conns.iter_mut().enumerate() {
            c.set_read_timeout(Some(Duration::from_secs(60))).ok();
            let path = if i % 2 == 0 {
                "/healthz"
            } else {
                "/v1/episodes?limit=1"
            };
            c.write_all(format!("GET {path} HTTP/1.1\r\nHost: x\r\n\r\n").as_bytes())
                .unwrap_or_else(|e| panic!("round {round}, connection {i}: {e}"));
        }
        for (i, c) in conns.iter_mut().enumerate() {
            let (status, body) = read_answer(c);
            assert_eq!(status, 200, "round {round}, connection {i}: {body:.200}");
            let v: Value = serde_json::from_str(&body).expect("JSON body");
            if i % 2 == 0 {
                assert_eq!(v["corpus_version"], before.1, "connection {i}: {v}");
            } else {
                assert_eq!(v["episodes"][0]["episode_id"], before.0[0].as_str());
            }
        }
    }
    drop(conns);
    assert_unchanged(&server, &before, "1,000 connections");
}

#[test]
fn malformed_utf8_and_duplicate_keys_are_refused() {
    let dir = tempdir();
    let (server, before) = fault_server(dir.path());
    let good = serde_json::to_string(&small_corpus(14)[0]).expect("json");
    // Malformed UTF-8 inside a string value, as JSON and as NDJSON.
    let bad = good.replacen("\"episode_id\":\"", "\"episode_id\":\"\u{1}", 1);
    let mut bytes = bad.into_bytes();
    let at = bytes.iter().position(|&b| b == 1).expect("marker");
    bytes[at] = 0xff;
    for ctype in ["application/json", "application/x-ndjson"] {
        let answer = raw(&server, &json_post(&bytes, ctype));
        assert_eq!(status_of(&answer), 400, "{ctype}: {answer:.300}");
        assert_error_body(&body_of(&answer), "bad_json", "UTF-8", ctype);
    }
    // An overlong encoding of '/' and a lone surrogate escape.
    let overlong = good.replacen("\"task\":\"", "\"task\":\"\u{1}", 1);
    let mut bytes = overlong.into_bytes();
    let at = bytes.iter().position(|&b| b == 1).expect("marker");
    bytes.splice(at..=at, [0xc0, 0xaf]);
    let answer = raw(&server, &json_post(&bytes, "application/json"));
    assert_eq!(status_of(&answer), 400, "{answer:.300}");
    let surrogate = good.replacen("\"task\":\"", "\"task\":\"\\udc00", 1);
    let answer = raw(
        &server,
        &json_post(surrogate.as_bytes(), "application/json"),
    );
    assert_eq!(status_of(&answer), 400, "{answer:.300}");
    assert_eq!(body_of(&answer)["error"]["code"], "bad_json");
    // Duplicate keys: at the top level, and a duplicate id that would pick another episode.
    let dup = good.replacen('{', "{\"episode_id\":\"other-id\",", 1);
    let answer = raw(&server, &json_post(dup.as_bytes(), "application/json"));
    assert_eq!(status_of(&answer), 400, "{answer:.300}");
    assert_error_body(
        &body_of(&answer),
        "bad_json",
        "duplicate field `episode_id`",
        "dup id",
    );
    let dup = good.replacen('{', "{\"embeddings\":[[1.0]],", 1);
    let answer = raw(&server, &json_post(dup.as_bytes(), "application/x-ndjson"));
    assert_eq!(status_of(&answer), 400, "{answer:.300}");
    assert_error_body(
        &body_of(&answer),
        "bad_json",
        "duplicate field `embeddings`",
        "dup emb",
    );
    assert_unchanged(&server, &before, "bad UTF-8 and duplicate keys");
}

#[test]
fn ids_with_path_tricks_are_refused() {
    let dir = tempdir();
    let (server, before) = fault_server(dir.path());
    let stored = before.0[0].clone();
    let long = "a".repeat(4000);
    // Raw request targets, so no client normalises them.
    for (method, target) in [
        ("DELETE", "/v1/episodes/.."),
        ("DELETE", "/v1/episodes/%2E%2E"),
        ("DELETE", &format!("/v1/episodes/..%2F{stored}")),
        ("DELETE", &format!("/v1/episodes/{stored}%2F..")),
        ("DELETE", "/v1/episodes/%2Fetc%2Fpasswd"),
        ("DELETE", &format!("/v1/episodes/{long}")),
        ("GET", "/v1/episodes/../labels"),
        ("GET", "/v1/episodes/%2E%2E/labels"),
        ("GET", &format!("/v1/episodes/x%2F..%2F{stored}/labels")),
        ("GET", &format!("/v1/episodes/{long}/labels")),
        ("GET", "/v1/episodes/%00/labels"),
    ] {
        let answer = raw(
            &server,
            format!("{method} {target} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
                .as_bytes(),
        );
        assert_eq!(
            status_of(&answer),
            404,
            "{method} {target:.80}: {answer:.300}"
        );
        let code = body_of(&answer)["error"]["code"].clone();
        assert!(
            code == "not_found" || code == "no_route",
            "{target:.80}: {code}"
        );
    }
    // `/v1/episodes/a/b` is no route, and `..` segments are not resolved against others.
    let answer = raw(
        &server,
        format!(
            "DELETE /v1/episodes/x/../{stored} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
        )
        .as_bytes(),
    );
    assert_eq!(status_of(&answer), 404, "{answer:.300}");
    // Such ids in a body are refused by name.
    let mut rec = small_corpus(15).remove(0);
    for bad in ["..", "../x", "a/b", "a%2Fb", "a\\b", &long, ""] {
        rec.episode_id = bad.to_string();
        let body = serde_json::to_vec(&rec).expect("json");
        let answer = raw(&server, &json_post(&body, "application/json"));
        assert_eq!(status_of(&answer), 422, "id {bad:.40}: {answer:.300}");
        assert_error_body(&body_of(&answer), "bad_id", "episode_id", bad);
    }
    assert_unchanged(&server, &before, "path tricks");
}

#[test]
fn an_unusable_data_dir_is_a_clear_startup_error() {
    // A data directory under a regular file cannot be created, even by root (which chmod
    // would not stop): the service must say so and exit, not listen without storage.
    let dir = tempdir();
    let file = dir.path().join("not-a-dir");
    std::fs::write(&file, b"x").expect("file");
    let data = file.join("data");
    let out = Command::new(BIN)
        .args(["serve", "--listen", "127.0.0.1:0", "--data-dir"])
        .arg(&data)
        .env("RUST_LOG", "error")
        .stdin(Stdio::null())
        .output()
        .expect("run urvc serve");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("opening the store") && err.contains(&*data.to_string_lossy()),
        "{err}"
    );
}
