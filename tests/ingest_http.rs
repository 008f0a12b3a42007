//! Images in over HTTP: MCAP recordings written by the real Python writers, POSTed to
//! a real `urvc serve` with the tiny ONNX encoder of `tests/data/`, end as the episodes
//! `urvc embed` makes of them offline (bit for bit: same content hash), with the labels of
//! `urvc correct` and a thumbnail per frame; bad recordings are refused by name and change
//! nothing; a missing model or library stops the start with a message naming the file.
//!
//! Prerequisites as in `tests/ingest.rs` (`.ci/run` installs them): a loud skip outside CI,
//! a failure under CI.

mod service_support;

mod ingest_support;
use ingest_support::*;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use serde_json::Value;
use service_support::*;
use urvc::model::{validate, EpisodeRecord};

/// The fixtures of `tests/data/make_mcap_fixtures.py`, written once per test process.
fn fixtures() -> Option<&'static Path> {
    static DIR: OnceLock<Option<PathBuf>> = OnceLock::new();
    DIR.get_or_init(|| {
        if !python_ok("mcap, mcap_ros2, mcap_protobuf, foxglove_schemas_protobuf, numpy, PIL") {
            return None;
        }
        let root = Path::new(env!("CARGO_TARGET_TMPDIR"));
        if let Ok(entries) = std::fs::read_dir(root) {
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().to_string();
                if let Some(pid) = name.strip_prefix("ingest-http-fixtures-") {
                    if !Path::new("/proc").join(pid).exists() {
                        let _ = std::fs::remove_dir_all(e.path());
                    }
                }
            }
        }
        let dir = root.join(format!("ingest-http-fixtures-{}", std::process::id()));
        let status = Command::new("python3")
            .arg(data_dir().join("make_mcap_fixtures.py"))
            .arg(&dir)
            .status()
            .expect("running python3");
        assert!(status.success(), "make_mcap_fixtures.py failed");
        Some(dir)
    })
    .as_deref()
    .or_else(|| missing("the Python MCAP writers").and(None))
}

fn model() -> PathBuf {
    data_dir().join("tiny_encoder.onnx")
}

/// A config file with an `[encoder]` section (one ONNX Runtime thread, so urvc serve and
/// urvc embed compute alike) and `extra` lines.
fn encoder_config(dir: &Path, lib: &Path, extra: &str) -> PathBuf {
    let path = dir.join("urvc.toml");
    std::fs::write(
        &path,
        format!(
            "{extra}\n[encoder]\nmodel = {:?}\nort_lib = {:?}\nintra_threads = 1\n",
            model().display().to_string(),
            lib.display().to_string()
        ),
    )
    .expect("write config");
    path
}

/// `urvc embed` of `file` with the server's encoder settings: the episode it writes.
fn offline_embed(tmp: &Path, file: &Path, id: &str, lib: &Path, args: &[&str]) -> EpisodeRecord {
    let out = tmp.join(format!("{id}.jsonl"));
    let run = Command::new(BIN)
        .arg("embed")
        .arg("--input")
        .arg(file)
        .arg("--output")
        .arg(&out)
        .arg("--model")
        .arg(model())
        .arg("--ort-lib")
        .arg(lib)
        .args(["--threads", "1", "--episode-id", id])
        .args(args)
        .output()
        .expect("run urvc embed");
    assert!(
        run.status.success(),
        "urvc embed failed: {}",
        String::from_utf8_lossy(&run.stderr)
    );
    serde_json::from_str(std::fs::read_to_string(&out).expect("embed output").trim())
        .expect("episode line")
}

/// POSTs a recording's bytes to `/v1/episodes/{id}/mcap?query`.
fn post_mcap(server: &Server, id: &str, query: &str, body: &[u8]) -> (u16, Value) {
    let path = if query.is_empty() {
        format!("/v1/episodes/{id}/mcap")
    } else {
        format!("/v1/episodes/{id}/mcap?{query}")
    };
    server.req("POST", &path, "application/octet-stream", body)
}

/// GETs a thumbnail: status, content type and bytes.
fn thumbnail(server: &Server, id: &str, k: usize) -> (u16, String, Vec<u8>) {
    let url = server.url(&format!("/v1/episodes/{id}/frames/{k}/thumbnail"));
    let resp = match agent().get(&url).call() {
        Ok(r) => r,
        Err(ureq::Error::Status(_, r)) => r,
        Err(e) => panic!("GET {url}: {e}"),
    };
    let status = resp.status();
    let ctype = resp.content_type().to_string();
    let mut bytes = Vec::new();
    std::io::Read::read_to_end(&mut resp.into_reader(), &mut bytes).expect("thumbnail body");
    (status, ctype, bytes)
}

fn read_png(path: &Path) -> image::RgbImage {
    image::open(path).expect("fixture picture").into_rgb8()
}

fn mean_abs_diff(a: &image::RgbImage, b: &image::RgbImage) -> f64 {
    assert_eq!(a.dimensions(), b.dimensions());
    let sum: u64 = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(x, y)| u64::from(x.abs_diff(*y)))
        .sum();
    sum as f64 / a.as_raw().len() as f64
}

/// Checks every stored frame of `id` has a JPEG thumbnail of `size` that shows its own
/// picture (`pictures[frame_index]`, downscaled alike) better than any other.
fn assert_thumbnails(
    server: &Server,
    id: &str,
    frame_index: &[u64],
    pictures: &[image::RgbImage],
    size: (u32, u32),
) {
    let expected: Vec<image::RgbImage> = pictures
        .iter()
        .map(|p| {
            if p.dimensions() == size {
                p.clone()
            } else {
                image::imageops::thumbnail(p, size.0, size.1)
            }
        })
        .collect();
    for (k, &f) in frame_index.iter().enumerate() {
        let (status, ctype, bytes) = thumbnail(server, id, k);
        assert_eq!(status, 200, "{id} frame {k}");
        assert_eq!(ctype, "image/jpeg");
        let img = image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg)
            .expect("a decodable JPEG")
            .into_rgb8();
        assert_eq!(img.dimensions(), size, "{id} frame {k}");
        let diffs: Vec<f64> = expected.iter().map(|e| mean_abs_diff(&img, e)).collect();
        let own = diffs[f as usize];
        assert!(
            own < 12.0,
            "{id} frame {k}: mean |thumbnail − picture| = {own}"
        );
        for (j, d) in diffs.iter().enumerate() {
            assert!(
                j == f as usize || *d > own,
                "{id} frame {k} (recording frame {f}) looks more like picture {j}: {diffs:?}"
            );
        }
    }
}

fn episode_info(server: &Server, id: &str) -> Value {
    let (s, v) = server.get(&format!("/v1/episodes/{id}"));
    assert_eq!(s, 200, "{v}");
    v
}

/// Waits (bounded) until `cond` holds; the sweeper runs in the background by design.
fn eventually(what: &str, mut cond: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !cond() {
        assert!(t0.elapsed() < Duration::from_secs(60), "never: {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn thumbnail_files(server: &Server) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(server.dir.join("data/thumbnails"))
        .map(|d| {
            d.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    names.sort();
    names
}

fn uploads_left(server: &Server) -> usize {
    std::fs::read_dir(server.dir.join("data/uploads")).map_or(0, |d| d.count())
}

#[test]
fn each_recording_layout_ingests_as_urvc_embed_and_corrects_as_urvc_correct() {
    let (Some(fx), Some(lib)) = (fixtures(), ort_lib()) else {
        return;
    };
    let tmp = tempdir();
    let cfg = encoder_config(tmp.path(), &lib, "");
    let server = Server::start(tmp.path(), &[], &["--config", cfg.to_str().unwrap()]);
    // (file, episode id, query, the same as urvc embed flags, frames expected)
    let cases: [(&str, &str, &str, &[&str], usize); 5] = [
        // Task and id from the query and path; the metadata's id is overridden by the path.
        ("foxglove_json.mcap", "fox-json", "", &["--task", "fold"], 5),
        (
            "foxglove_protobuf.mcap",
            "fox-proto",
            "task=fold&fps=0",
            &["--task", "fold", "--fps", "0"],
            10,
        ),
        (
            "ros2_compressed.mcap",
            "ros2-jpeg",
            "task=fold&fps=2",
            &["--task", "fold", "--fps", "2"],
            2,
        ),
        (
            "ros2_raw.mcap",
            "ros2-bgr",
            "task=fold&topic=/cam_bgr&fps=0",
            &["--task", "fold", "--topic", "/cam_bgr", "--fps", "0"],
            10,
        ),
        (
            "ros2_raw.mcap",
            "ros2-two-cams",
            // Two cameras: 24-d frames, so a task of their own.
            "task=fold2&topic=/cam_rgb&topic=/cam_mono",
            &[
                "--task",
                "fold2",
                "--topic",
                "/cam_rgb",
                "--topic",
                "/cam_mono",
            ],
            5,
        ),
    ];
    let mut offline = Vec::new();
    let mut version = server.version();
    for (file, id, query, flags, frames) in cases {
        let body = std::fs::read(fx.join(file)).expect("fixture");
        let (s, v) = post_mcap(&server, id, query, &body);
        assert_eq!(s, 201, "{file}: {v}");
        assert_eq!(v["episodes"][0]["episode_id"], id);
        assert_eq!(v["episodes"][0]["status"], "created");
        let answered = v["corpus_version"].as_u64().expect("version");
        assert_eq!(answered, version + 1, "{file}: one version per upload");
        version = answered;
        let record = offline_embed(tmp.path(), &fx.join(file), id, &lib, flags);
        let info = episode_info(&server, id);
        assert_eq!(info["frames"], frames, "{file}: {info}");
        assert_eq!(info["num_frames"], 10, "{file}: the recording's length");
        let ep = validate(record.clone()).expect("offline episode");
        assert_eq!(info["task"], ep.task);
        assert_eq!(ep.len(), frames);
        let dim = if id == "ros2-two-cams" { 24 } else { 12 };
        assert_eq!(info["dim"], dim, "{file}");
        assert_eq!(
            info["content_hash"],
            format!("{:016x}", urvc::store::content_hash(&ep)),
            "{file}: the stored episode is bit for bit urvc embed's (embeddings, frames, meta)"
        );
        offline.push(record);
    }
    // Labels equal urvc correct on the same embeddings, in ingest order.
    let order: Vec<&EpisodeRecord> = offline.iter().collect();
    let batch = batch_labels(tmp.path(), &order, &[]);
    let mut matched = 0;
    for r in &offline {
        let served = server.labels(&r.episode_id);
        assert_labels_match(&served, &batch[&r.episode_id]);
        matched += served.num_matches.iter().filter(|&&m| m > 0).count();
    }
    assert!(matched > 0, "the recordings match each other's frames");
    // A thumbnail per stored frame, of the frame it belongs to (48×40: never upscaled).
    let pictures: Vec<image::RgbImage> = (0..10)
        .map(|i| read_png(&fx.join(format!("frame_{i}.png"))))
        .collect();
    for r in &offline[..4] {
        let idx = r.frame_index.as_deref().expect("frame_index");
        assert_thumbnails(&server, &r.episode_id, idx, &pictures, (48, 40));
    }
    // Larger frames are downscaled to a longest side of 128 (240×150 → 128×80).
    let body = std::fs::read(fx.join("large_frames.mcap")).expect("fixture");
    let (s, v) = post_mcap(&server, "large", "task=big&fps=0", &body);
    assert_eq!(s, 201, "{v}");
    let large: Vec<image::RgbImage> = (0..4)
        .map(|i| read_png(&fx.join(format!("large_{i}.png"))))
        .collect();
    assert_thumbnails(&server, "large", &[0, 1, 2, 3], &large, (128, 80));
    assert_eq!(uploads_left(&server), 0, "temporary uploads are removed");
    assert_eq!(thumbnail_files(&server).len(), 6);
}

#[test]
fn thumbnails_are_served_only_while_the_episode_is_stored() {
    let (Some(fx), Some(lib)) = (fixtures(), ort_lib()) else {
        return;
    };
    let tmp = tempdir();
    let cfg = encoder_config(tmp.path(), &lib, "");
    let server = Server::start(tmp.path(), &[], &["--config", cfg.to_str().unwrap()]);
    let body = std::fs::read(fx.join("foxglove_protobuf.mcap")).expect("fixture");
    let (s, v) = post_mcap(&server, "cam-1", "", &body);
    assert_eq!(s, 201, "{v}");
    assert_eq!(thumbnail(&server, "cam-1", 4).0, 200);
    // Bad frame numbers and unknown episodes are 404 with the SPEC error body.
    for (path, code) in [
        ("/v1/episodes/cam-1/frames/5/thumbnail", "no_frame"),
        ("/v1/episodes/cam-1/frames/x/thumbnail", "no_frame"),
        ("/v1/episodes/nobody/frames/0/thumbnail", "not_found"),
    ] {
        let (s, v) = server.get(path);
        assert_eq!(s, 404, "{path}: {v}");
        assert_eq!(v["error"]["code"], code, "{path}: {v}");
    }
    // An episode whose recording carried embeddings has no thumbnails.
    let emb = std::fs::read(fx.join("ros2_embeddings.mcap")).expect("fixture");
    let (s, v) = post_mcap(&server, "emb-1", "task=emb", &emb);
    assert_eq!(s, 201, "{v}");
    let (s, v) = server.get("/v1/episodes/emb-1/frames/0/thumbnail");
    assert_eq!(s, 404, "{v}");
    assert_eq!(v["error"]["code"], "no_thumbnail", "{v}");
    // The ETag lets a viewer revalidate without a download.
    let resp = agent()
        .get(&server.url("/v1/episodes/cam-1/frames/0/thumbnail"))
        .call()
        .expect("thumbnail");
    let etag = resp.header("ETag").expect("etag").to_string();
    let again = agent()
        .get(&server.url("/v1/episodes/cam-1/frames/0/thumbnail"))
        .set("If-None-Match", &etag)
        .call()
        .expect("thumbnail");
    assert_eq!(again.status(), 304);
    // Deleted: no longer served, and the file goes.
    let (s, v) = server.delete("cam-1");
    assert_eq!(s, 200, "{v}");
    let (s, v) = server.get("/v1/episodes/cam-1/frames/0/thumbnail");
    assert_eq!(s, 404, "{v}");
    assert_eq!(v["error"]["code"], "not_found");
    eventually("the deleted episode's thumbnails are removed", || {
        thumbnail_files(&server).is_empty()
    });
    // Re-ingested (other fps: other content): served again, from the new recording's frames.
    let (s, v) = post_mcap(&server, "cam-1", "fps=0", &body);
    assert_eq!(s, 201, "{v}");
    assert_eq!(thumbnail(&server, "cam-1", 9).0, 200);
    // They survive a restart (kill -9), as the episode does.
    let dir = server.dir.clone();
    server.kill9();
    let server = Server::start(&dir, &[], &["--config", cfg.to_str().unwrap()]);
    let (s, _, bytes) = thumbnail(&server, "cam-1", 9);
    assert_eq!(s, 200);
    assert!(image::load_from_memory(&bytes).is_ok());
    assert_eq!(thumbnail_files(&server).len(), 1);
    // And a clean restart (labels served from the file saved at shutdown).
    assert!(server.terminate(), "clean stop");
    let server = Server::start(&dir, &[], &["--config", cfg.to_str().unwrap()]);
    let (s, _, again) = thumbnail(&server, "cam-1", 9);
    assert_eq!(s, 200);
    assert_eq!(again, bytes);
    assert_eq!(thumbnail_files(&server).len(), 1);
}

/// The listing and version a refused request must leave as they were.
fn corpus_state(server: &Server) -> (u64, Vec<String>) {
    (server.version(), server.list())
}

#[test]
fn bad_recordings_are_refused_by_name_and_change_nothing() {
    let (Some(fx), Some(lib)) = (fixtures(), ort_lib()) else {
        return;
    };
    let tmp = tempdir();
    let cfg = encoder_config(tmp.path(), &lib, "");
    let server = Server::start(tmp.path(), &[], &["--config", cfg.to_str().unwrap()]);
    let good = std::fs::read(fx.join("foxglove_json.mcap")).expect("fixture");
    let (s, v) = post_mcap(&server, "ok-1", "", &good);
    assert_eq!(s, 201, "{v}");
    let before = corpus_state(&server);
    let files_before = thumbnail_files(&server);
    let whole = std::fs::read(fx.join("ros2_raw.mcap")).expect("fixture");
    let truncated = whole[..whole.len() / 2].to_vec();
    let read = |f: &str| std::fs::read(fx.join(f)).expect("fixture");
    /// (body, query, status, code, words the message must hold)
    type Case<'a> = (Vec<u8>, &'a str, u16, &'a str, Vec<&'a str>);
    let cases: Vec<Case> = vec![
        (truncated, "", 422, "bad_mcap", vec!["truncated"]),
        (
            b"not an mcap file at all".to_vec(),
            "",
            422,
            "bad_mcap",
            vec!["MCAP"],
        ),
        (
            read("no_image.mcap"),
            "",
            422,
            "no_image_topic",
            vec!["/joint_states"],
        ),
        (
            read("undecodable.mcap"),
            "fps=0",
            422,
            "undecodable_image",
            vec!["/camera", "message 4"],
        ),
        (
            read("raw_wrong_size.mcap"),
            "fps=0",
            422,
            "bad_raw_image",
            vec!["/cam_rgb", "message 6"],
        ),
        (
            read("ros2_raw.mcap"),
            "topic=/nope",
            422,
            "topic_not_found",
            vec!["/nope", "/cam_rgb"],
        ),
        (good.clone(), "fps=fast", 400, "bad_query", vec!["fps"]),
        (good.clone(), "fps=-1", 400, "bad_query", vec!["fps"]),
        (
            good.clone(),
            "camera=/x",
            400,
            "bad_query",
            vec!["camera", "topic"],
        ),
        (Vec::new(), "", 400, "empty_body", vec!["MCAP"]),
    ];
    for (body, query, status, code, words) in cases {
        let (s, v) = post_mcap(&server, "bad-1", query, &body);
        assert_eq!(s, status, "{code}: {v}");
        assert_eq!(v["error"]["code"], code, "{v}");
        let msg = v["error"]["message"].as_str().expect("message");
        for w in words {
            assert!(msg.contains(w), "{code}: {msg:?} should name {w:?}");
        }
        assert_eq!(corpus_state(&server), before, "{code}: corpus unchanged");
        assert_eq!(
            thumbnail_files(&server),
            files_before,
            "{code}: no thumbnails kept"
        );
        assert_eq!(uploads_left(&server), 0, "{code}: upload removed");
    }
    // A bad id in the path, and the same id with other content (409).
    let (s, v) = post_mcap(&server, "bad%20id", "", &good);
    assert_eq!(s, 422, "{v}");
    assert_eq!(v["error"]["code"], "bad_id");
    let (s, v) = post_mcap(&server, "ok-1", "fps=0", &good);
    assert_eq!(s, 409, "{v}");
    assert_eq!(corpus_state(&server), before);
    assert_eq!(
        thumbnail_files(&server),
        files_before,
        "the refused copy's thumbnails go"
    );
    // An identical re-upload is a no-op.
    let (s, v) = post_mcap(&server, "ok-1", "", &good);
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["episodes"][0]["status"], "unchanged");
    assert_eq!(corpus_state(&server), before);
    assert_eq!(thumbnail(&server, "ok-1", 0).0, 200);
    // Writes need the token when one is set.
    drop(server);
    let server = Server::start(
        tmp.path(),
        &[("URVC_TOKEN", "s3cret")],
        &["--config", cfg.to_str().unwrap()],
    );
    // (A short body: the refusal comes before the body is read.)
    let r = agent()
        .post(&server.url("/v1/episodes/x/mcap"))
        .send_bytes(b"MCAP");
    assert!(matches!(r, Err(ureq::Error::Status(401, _))));
    assert_eq!(corpus_state(&server), before);
}

#[test]
fn without_an_encoder_images_are_refused_and_embeddings_accepted_within_the_limit() {
    let Some(fx) = fixtures() else { return };
    let tmp = tempdir();
    let emb = std::fs::read(fx.join("ros2_embeddings.mcap")).expect("fixture");
    let limit = emb.len() + 10;
    let limit_s = limit.to_string();
    let server = Server::start(tmp.path(), &[("URVC_MAX_RECORDING_BYTES", &limit_s)], &[]);
    // Images need the encoder: 422 naming what to configure.
    let raw = std::fs::read(fx.join("foxglove_json.mcap")).expect("fixture");
    assert!(raw.len() < limit);
    let (s, v) = post_mcap(&server, "img-1", "", &raw);
    assert_eq!(s, 422, "{v}");
    assert_eq!(v["error"]["code"], "encoder_not_configured", "{v}");
    let msg = v["error"]["message"].as_str().unwrap();
    assert!(
        msg.contains("[encoder]") && msg.contains("URVC_MODEL") && msg.contains("/camera"),
        "{msg}"
    );
    assert_eq!(server.list(), Vec::<String>::new());
    // A recording carrying embeddings needs none: its vectors are taken as they are.
    let (s, v) = post_mcap(&server, "emb-1", "fps=0", &emb);
    assert_eq!(s, 201, "{v}");
    assert_eq!(episode_info(&server, "emb-1")["frames"], 10);
    assert_eq!(episode_info(&server, "emb-1")["dim"], 6);
    let before = corpus_state(&server);
    // Past the recording limit: 413 naming it, with a declared length or streamed (chunked).
    let mut big = emb.clone();
    big.extend(std::iter::repeat_n(0u8, 64));
    // Refused on its declared length before the body is read (so it is not sent: a client
    // still writing would see the early answer as a broken pipe).
    let (s, v) = raw_post(
        &server,
        "emb-2",
        &format!("Content-Length: {}", big.len()),
        &[],
    );
    assert_eq!(s, 413, "{v}");
    assert_eq!(v["error"]["code"], "recording_too_large");
    assert!(v["error"]["message"].as_str().unwrap().contains(&limit_s));
    // Streamed without a length: refused once the bytes received pass the limit.
    let mut chunked = format!("{:x}\r\n", big.len()).into_bytes();
    chunked.extend_from_slice(&big);
    chunked.extend_from_slice(b"\r\n");
    let (s, v) = raw_post(&server, "emb-2", "Transfer-Encoding: chunked", &chunked);
    assert_eq!(s, 413, "{v}");
    assert_eq!(v["error"]["code"], "recording_too_large");
    assert_eq!(corpus_state(&server), before);
    assert_eq!(uploads_left(&server), 0);
}

/// A POST to `/v1/episodes/{id}/mcap` over a plain socket with the header `framing` and `body`
/// (written as is): the status and JSON body of the answer.
fn raw_post(server: &Server, id: &str, framing: &str, body: &[u8]) -> (u16, Value) {
    use std::io::{Read, Write};
    let addr = server.base.trim_start_matches("http://");
    let mut sock = std::net::TcpStream::connect(addr).expect("connect");
    let head = format!("POST /v1/episodes/{id}/mcap HTTP/1.1\r\nHost: {addr}\r\n{framing}\r\n\r\n");
    sock.write_all(head.as_bytes()).expect("write head");
    let _ = sock.write_all(body);
    sock.set_read_timeout(Some(Duration::from_secs(30)))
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
            if serde_json::from_str::<Value>(&text[i + 4..]).is_ok() {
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
    let body = text.find("\r\n\r\n").map_or("", |i| &text[i + 4..]);
    (
        status,
        serde_json::from_str(body).unwrap_or(Value::String(text.clone())),
    )
}

/// Runs `urvc serve` expecting it to stop at start: its exit status and stderr.
fn failed_start(tmp: &Path, env: &[(&str, &str)]) -> (Option<i32>, String) {
    let mut cmd = Command::new(BIN);
    cmd.args(["serve", "--listen", "127.0.0.1:0", "--data-dir"])
        .arg(tmp.join("data"))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    for (k, _) in std::env::vars() {
        if k.starts_with("URVC_") {
            cmd.env_remove(k);
        }
    }
    for (k, v) in env {
        cmd.env(k, v);
    }
    let mut child = cmd.spawn().expect("spawn urvc serve");
    let t0 = Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().expect("wait") {
            break st;
        }
        if t0.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            panic!("urvc serve did not stop at start");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut err = String::new();
    if let Some(mut e) = child.stderr.take() {
        let _ = std::io::Read::read_to_string(&mut e, &mut err);
    }
    (status.code(), err)
}

#[test]
fn a_missing_model_or_library_stops_the_start_naming_the_file() {
    let Some(lib) = ort_lib() else { return };
    let tmp = tempdir();
    let lib_s = lib.to_str().unwrap();
    let (code, err) = failed_start(
        tmp.path(),
        &[
            ("URVC_MODEL", "/nonexistent/encoder.onnx"),
            ("URVC_ORT_LIB", lib_s),
        ],
    );
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("/nonexistent/encoder.onnx") && err.contains("does not exist"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    let model_s = model().display().to_string();
    let (code, err) = failed_start(
        tmp.path(),
        &[
            ("URVC_MODEL", &model_s),
            ("URVC_ORT_LIB", "/nonexistent/libonnxruntime.so"),
        ],
    );
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("/nonexistent/libonnxruntime.so") && err.contains("ONNX Runtime"),
        "{err}"
    );
    // A file that is not a model.
    let junk = tmp.path().join("junk.onnx");
    std::fs::write(&junk, b"not a model").unwrap();
    let (code, err) = failed_start(
        tmp.path(),
        &[
            ("URVC_MODEL", junk.to_str().unwrap()),
            ("URVC_ORT_LIB", lib_s),
        ],
    );
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("junk.onnx"), "{err}");
}
