//! LeRobot datasets in and out, against the real peers: fixture datasets written at test time
//! by pyarrow, pandas and PyAV's AV1 (libsvtav1) and H.264 (libx264) encoders, in both layouts
//! (`tests/data/make_lerobot_fixtures.py`); `urvc import lerobot` into a data directory and
//! into a running `urvc serve`; the embeddings held to Python onnxruntime on the same frames
//! decoded by PyAV (`tests/data/reference_lerobot_embed.py`); the exports read back by pyarrow
//! and, where `.ci/run` installed them, by LeRobot's own code (`RABCWeights` on the sidecar,
//! `LeRobotDataset` on the relabelled copies: lerobot 0.4.4 for v3.0, 0.3.3 for v2.1).
//!
//! Needs `python3` with `pyarrow pandas av numpy onnxruntime pillow`, and for the LeRobot
//! peers `URVC_LEROBOT_PYTHON` (a Python with lerobot 0.4.4) and `URVC_LEROBOT_V21_PATH` (a
//! PYTHONPATH holding lerobot 0.3.3 and its datasets). Without them these tests say SKIPPED,
//! except under CI (`CI` set), where they fail.

mod ingest_support;
mod service_support;

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use ingest_support::{data_dir, missing, ort_lib, python_ok};
use serde_json::{json, Value};
use service_support::{Server, BIN};
use urvc::store::{Store, StoredEpisode};

/// The fixture datasets, written once per test process.
fn fixtures() -> Option<&'static Path> {
    static DIR: OnceLock<Option<PathBuf>> = OnceLock::new();
    DIR.get_or_init(|| {
        if !python_ok("pyarrow, pandas, av, numpy") {
            return None;
        }
        let root = Path::new(env!("CARGO_TARGET_TMPDIR"));
        if let Ok(entries) = std::fs::read_dir(root) {
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().to_string();
                if let Some(pid) = name.strip_prefix("lerobot-fixtures-") {
                    if !Path::new("/proc").join(pid).exists() {
                        let _ = std::fs::remove_dir_all(e.path());
                    }
                }
            }
        }
        let dir = root.join(format!("lerobot-fixtures-{}", std::process::id()));
        let out = Command::new("python3")
            .arg(data_dir().join("make_lerobot_fixtures.py"))
            .arg(&dir)
            .output()
            .expect("running python3");
        assert!(
            out.status.success(),
            "make_lerobot_fixtures.py failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        Some(dir)
    })
    .as_deref()
    .or_else(|| {
        missing("python3 with pyarrow, pandas, av, numpy (the LeRobot fixture writers)").and(None)
    })
}

/// A fresh copy of fixture `name` (for tests that damage it).
fn copy_fixture(name: &str, into: &Path) -> PathBuf {
    let src = fixtures().expect("fixtures").join(name);
    let dst = into.join(name);
    let st = Command::new("cp")
        .arg("-r")
        .arg(&src)
        .arg(&dst)
        .status()
        .expect("cp");
    assert!(st.success());
    dst
}

fn tiny_model() -> PathBuf {
    data_dir().join("tiny_encoder.onnx")
}

/// `urvc` with `args` (ORT_DYLIB_PATH set, URVC_ variables cleared).
fn urvc(args: &[&str]) -> Output {
    let mut cmd = Command::new(BIN);
    cmd.args(args).env("RUST_LOG", "warn");
    for (k, _) in std::env::vars() {
        if k.starts_with("URVC_") {
            cmd.env_remove(k);
        }
    }
    if let Some(lib) = ort_lib() {
        cmd.env("ORT_DYLIB_PATH", lib);
    }
    cmd.output().expect("run urvc")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn assert_ok(o: &Output, what: &str) {
    assert!(
        o.status.success(),
        "{what} failed ({}): {}",
        o.status,
        stderr(o)
    );
}

/// Imports `dataset` into the data directory `data` with `extra` flags.
fn import_into_dir(dataset: &Path, data: &Path, extra: &[&str]) -> Output {
    let model = tiny_model();
    let mut args = vec![
        "import",
        "lerobot",
        dataset.to_str().expect("path"),
        "--data-dir",
        data.to_str().expect("path"),
        "--model",
        model.to_str().expect("path"),
    ];
    args.extend_from_slice(extra);
    urvc(&args)
}

/// The episodes stored in a data directory (opened with the store itself, after the import
/// has released it).
fn stored(data: &Path) -> Vec<StoredEpisode> {
    Store::open(data).expect("open the store").episodes
}

fn rows(e: &StoredEpisode) -> Vec<Vec<f32>> {
    let d = e.episode.dim;
    e.episode
        .embeddings
        .view()
        .f32()
        .chunks(d)
        .map(<[f32]>::to_vec)
        .collect()
}

/// Python onnxruntime's embeddings of the same frames, decoded by PyAV.
fn reference_embeddings(
    dataset: &Path,
    cameras: &[&str],
    frames: &BTreeMap<u64, Vec<u64>>,
    tmp: &Path,
) -> HashMap<u64, Vec<Vec<f64>>> {
    let spec = tmp.join("frames.json");
    let m: serde_json::Map<String, Value> = frames
        .iter()
        .map(|(e, f)| (e.to_string(), json!(f)))
        .collect();
    std::fs::write(&spec, Value::Object(m).to_string()).expect("frames.json");
    let mut cmd = Command::new("python3");
    cmd.arg(data_dir().join("reference_lerobot_embed.py"))
        .arg("--dataset")
        .arg(dataset)
        .arg("--model")
        .arg(tiny_model())
        .arg("--frames")
        .arg(&spec);
    for c in cameras {
        cmd.args(["--camera", c]);
    }
    let out = cmd.output().expect("python3");
    assert!(
        out.status.success(),
        "reference_lerobot_embed.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).expect("json");
    v["episodes"]
        .as_object()
        .expect("episodes")
        .iter()
        .map(|(k, rows)| {
            let rows = rows
                .as_array()
                .expect("rows")
                .iter()
                .map(|r| {
                    r.as_array()
                        .expect("row")
                        .iter()
                        .map(|x| x.as_f64().expect("f"))
                        .collect()
                })
                .collect();
            (k.parse().expect("index"), rows)
        })
        .collect()
}

/// The largest |ours − theirs| over every component.
fn max_diff(ours: &[Vec<f32>], theirs: &[Vec<f64>]) -> f64 {
    assert_eq!(ours.len(), theirs.len(), "frame counts");
    ours.iter()
        .zip(theirs)
        .flat_map(|(a, b)| {
            assert_eq!(a.len(), b.len(), "dimensions");
            a.iter().zip(b).map(|(x, y)| (f64::from(*x) - y).abs())
        })
        .fold(0.0, f64::max)
}

/// Tolerance of imported embeddings against the Python peer, the one tests/ingest.rs holds
/// the encoder to on equal pixels: AV1 and H.264 decoding are bit-exact by their standards
/// (libdav1d and FFmpeg's H.264 decoder on both sides), and both convert YUV → RGB24 with
/// libswscale's bilinear path, so the frames are the same pixels; what is left is f32
/// rounding in the resize and in ONNX Runtime (measured: 3e-8).
const EMBEDDING_TOLERANCE: f64 = 1e-5;

fn lerobot_python() -> Option<String> {
    match std::env::var("URVC_LEROBOT_PYTHON") {
        Ok(p) if !p.is_empty() => Some(p),
        _ => missing("URVC_LEROBOT_PYTHON (a Python with lerobot==0.4.4; .ci/run makes one)")
            .and(None),
    }
}

fn lerobot_v21_path() -> Option<String> {
    match std::env::var("URVC_LEROBOT_V21_PATH") {
        Ok(p) if !p.is_empty() => Some(p),
        _ => missing("URVC_LEROBOT_V21_PATH (a PYTHONPATH with lerobot==0.3.3; .ci/run makes one)")
            .and(None),
    }
}

/// Runs `script` with LeRobot's Python (and `pythonpath` first on its path): its JSON output.
fn run_lerobot(python: &str, pythonpath: Option<&str>, script: &str, args: &[&str]) -> Value {
    let mut cmd = Command::new(python);
    cmd.arg("-c").arg(script).args(args);
    if let Some(p) = pythonpath {
        cmd.env("PYTHONPATH", p);
    }
    cmd.env("HF_HUB_OFFLINE", "1")
        .env("HF_DATASETS_OFFLINE", "1");
    let out = cmd.output().expect("run LeRobot's python");
    assert!(
        out.status.success(),
        "LeRobot's code refused it: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let last = text.lines().last().unwrap_or_default();
    serde_json::from_str(last).unwrap_or_else(|e| panic!("{e}: {text}"))
}

fn tree_digest(dir: &Path) -> BTreeMap<String, (u64, u64)> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<String, (u64, u64)>) {
        for e in std::fs::read_dir(dir).expect("read_dir").flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                let bytes = std::fs::read(&p).expect("read");
                let h = bytes.iter().fold(0xcbf29ce484222325u64, |h, &b| {
                    (h ^ u64::from(b)).wrapping_mul(0x100000001b3)
                });
                out.insert(
                    p.strip_prefix(root).expect("rel").display().to_string(),
                    (bytes.len() as u64, h),
                );
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

#[test]
fn v30_av1_import_stores_each_episode_with_pyav_onnxruntime_embeddings() {
    let (Some(fx), Some(_)) = (fixtures(), ort_lib()) else {
        return;
    };
    if !python_ok("onnxruntime, PIL") {
        missing("python3 with onnxruntime and pillow");
        return;
    }
    let tmp = tempfile::tempdir().expect("tmp");
    let data = tmp.path().join("data");
    let ds = fx.join("v30_av1");
    let out = import_into_dir(&ds, &data, &["--fps", "5"]);
    assert_ok(&out, "urvc import lerobot (v3.0, AV1)");
    let eps = stored(&data);
    assert_eq!(eps.len(), 5, "one urvc episode per LeRobot episode");
    let info: Value =
        serde_json::from_str(&std::fs::read_to_string(ds.join("meta/info.json")).expect("info"))
            .expect("json");
    assert_eq!(info["total_frames"].as_u64().map(|n| n > 0), Some(true));
    let mut frames = BTreeMap::new();
    let mut from = 0u64;
    for (i, e) in eps.iter().enumerate() {
        let ep = &e.episode;
        assert_eq!(ep.id, format!("v30_av1-ep{i:06}"));
        let meta = ep.meta.as_ref().expect("meta");
        assert_eq!(meta["episode_index"], json!(i));
        assert_eq!(meta["dataset_from_index"], json!(from), "episode {i}");
        assert_eq!(meta["lerobot"]["codebase_version"], "v3.0");
        assert_eq!(
            meta["lerobot"]["cameras"],
            json!(["observation.images.top", "observation.images.wrist"])
        );
        // 5 fps of a 10 fps dataset: every other frame, from frame 0.
        let want: Vec<u64> = (0..ep.num_frames).step_by(2).collect();
        assert_eq!(ep.frame_index, want, "episode {i}");
        assert_eq!(
            ep.task,
            if i % 2 == 1 {
                "stack the cups"
            } else {
                "fold the towel"
            }
        );
        frames.insert(i as u64, ep.frame_index.clone());
        from += ep.num_frames;
    }
    assert_eq!(Some(from), info["total_frames"].as_u64());
    let theirs = reference_embeddings(
        &ds,
        &["observation.images.top", "observation.images.wrist"],
        &frames,
        tmp.path(),
    );
    let mut worst = 0.0f64;
    for (i, e) in eps.iter().enumerate() {
        worst = worst.max(max_diff(&rows(e), &theirs[&(i as u64)]));
    }
    eprintln!("v3.0 AV1: largest |urvc − PyAV+onnxruntime| = {worst:.2e}");
    assert!(worst < EMBEDDING_TOLERANCE, "embeddings differ by {worst}");
}

#[test]
fn v21_h264_import_into_a_running_service_is_resumable_and_matches_batch() {
    let (Some(fx), Some(_)) = (fixtures(), ort_lib()) else {
        return;
    };
    if !python_ok("onnxruntime, PIL") {
        missing("python3 with onnxruntime and pillow");
        return;
    }
    let tmp = tempfile::tempdir().expect("tmp");
    let server = Server::start(tmp.path(), &[("URVC_TOKEN", "s3cret")], &[]);
    let ds = fx.join("v21_h264");
    let model = tiny_model();
    let import = |extra: &[&str]| {
        let mut args = vec![
            "import",
            "lerobot",
            ds.to_str().expect("path"),
            "--server",
            &server.base,
            "--token",
            "s3cret",
            "--model",
            model.to_str().expect("path"),
            "--fps",
            "0",
        ];
        args.extend_from_slice(extra);
        urvc(&args)
    };
    // A first run that stops after two episodes (as an interrupted one leaves the store).
    assert_ok(&import(&["--episodes", "0,2"]), "partial import");
    assert_eq!(
        server.list(),
        vec!["v21_h264-ep000000", "v21_h264-ep000002"]
    );
    let v_partial = server.version();
    let again = import(&[]);
    assert_ok(&again, "resumed import");
    assert!(
        stderr(&again).contains("2 already stored"),
        "{}",
        stderr(&again)
    );
    let ids = server.list();
    assert_eq!(ids.len(), 4, "each episode once: {ids:?}");
    assert!(server.version() > v_partial);
    // A third run changes nothing.
    let v = server.version();
    assert_ok(&import(&[]), "repeated import");
    assert_eq!(server.version(), v, "nothing new to store");
    // Without the token the service refuses, and the import says so.
    let refused = urvc(&[
        "import",
        "lerobot",
        ds.to_str().expect("path"),
        "--server",
        &server.base,
        "--model",
        model.to_str().expect("path"),
        "--id-prefix",
        "other-",
    ]);
    assert!(!refused.status.success());
    assert!(stderr(&refused).contains("401"), "{}", stderr(&refused));
    // Every frame of the H.264 videos, equal to PyAV + onnxruntime; the labels served, equal
    // to `urvc correct` on the stored episodes in ingest order.
    drop(server);
    let eps = stored(&tmp.path().join("data"));
    let records: Vec<urvc::model::EpisodeRecord> =
        eps.iter().map(|e| e.episode.to_record()).collect();
    let order: Vec<String> = records.iter().map(|r| r.episode_id.clone()).collect();
    let server = Server::start(tmp.path(), &[], &[]);
    service_support::assert_server_matches_batch(&server, tmp.path(), &records, &order, &[]);
    drop(server);
    let frames: BTreeMap<u64, Vec<u64>> = eps
        .iter()
        .map(|e| {
            (
                e.episode.lerobot_index().expect("index"),
                e.episode.frame_index.clone(),
            )
        })
        .collect();
    for e in &eps {
        assert_eq!(
            e.episode.frame_index.len() as u64,
            e.episode.num_frames,
            "--fps 0 keeps every frame"
        );
    }
    let theirs = reference_embeddings(&ds, &["observation.images.top"], &frames, tmp.path());
    let worst = eps
        .iter()
        .map(|e| {
            max_diff(
                &rows(e),
                &theirs[&e.episode.lerobot_index().expect("index")],
            )
        })
        .fold(0.0, f64::max);
    eprintln!("v2.1 H.264: largest |urvc − PyAV+onnxruntime| = {worst:.2e}");
    assert!(worst < EMBEDDING_TOLERANCE, "embeddings differ by {worst}");
}

#[test]
fn an_import_killed_midway_and_run_again_stores_every_episode_once() {
    let (Some(fx), Some(_)) = (fixtures(), ort_lib()) else {
        return;
    };
    let tmp = tempfile::tempdir().expect("tmp");
    let server = Server::start(tmp.path(), &[], &[]);
    let ds = fx.join("v30_av1");
    let model = tiny_model();
    let args = [
        "import",
        "lerobot",
        ds.to_str().expect("path"),
        "--server",
        &server.base,
        "--model",
        model.to_str().expect("path"),
        "--fps",
        "0",
    ];
    let mut child = Command::new(BIN)
        .args(args)
        .env("ORT_DYLIB_PATH", ort_lib().expect("ort"))
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("spawn");
    let t0 = std::time::Instant::now();
    while server.list().is_empty() && t0.elapsed().as_secs() < 60 {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let _ = child.kill();
    let _ = child.wait();
    let partial = server.list().len();
    assert!(
        (1..5).contains(&partial),
        "the kill should land mid-import, after {partial} of 5 episodes"
    );
    assert_ok(&urvc(&args), "the import run again");
    let ids = server.list();
    assert_eq!(
        ids.len(),
        5,
        "{partial} stored before the kill; now {ids:?}"
    );
    let mut sorted = ids.clone();
    sorted.sort();
    sorted.dedup();
    assert_eq!(sorted.len(), 5, "no episode twice");
}

#[test]
fn precomputed_embedding_column_needs_no_video_or_model() {
    let Some(fx) = fixtures() else { return };
    let tmp = tempfile::tempdir().expect("tmp");
    let ds = copy_fixture("v30_av1", tmp.path());
    // No videos at all: the column is enough.
    std::fs::remove_dir_all(ds.join("videos")).expect("rm videos");
    let data = tmp.path().join("data");
    let out = urvc(&[
        "import",
        "lerobot",
        ds.to_str().expect("path"),
        "--data-dir",
        data.to_str().expect("path"),
        "--embedding-column",
        "observation.embedding",
        "--stride",
        "3",
    ]);
    assert_ok(&out, "import --embedding-column");
    let eps = stored(&data);
    assert_eq!(eps.len(), 5);
    // The column as pyarrow reads it, row for row.
    let py = Command::new("python3")
        .args([
            "-c",
            "import sys, json, pyarrow.parquet as pq, glob\n\
             rows = []\n\
             for p in sorted(glob.glob(sys.argv[1] + '/data/*/*.parquet')):\n\
             \x20   t = pq.read_table(p)\n\
             \x20   rows += [[e, f, v] for e, f, v in zip(t['episode_index'].to_pylist(), t['frame_index'].to_pylist(), t['observation.embedding'].to_pylist())]\n\
             print(json.dumps(rows))",
        ])
        .arg(&ds)
        .output()
        .expect("python3");
    assert!(
        py.status.success(),
        "{}",
        String::from_utf8_lossy(&py.stderr)
    );
    let col: Vec<(u64, u64, Vec<f64>)> = serde_json::from_slice(&py.stdout).expect("json");
    let col: HashMap<(u64, u64), Vec<f64>> = col.into_iter().map(|(e, f, v)| ((e, f), v)).collect();
    let _ = fx;
    for e in &eps {
        let i = e.episode.lerobot_index().expect("index");
        assert_eq!(
            e.episode.frame_index,
            (0..e.episode.num_frames).step_by(3).collect::<Vec<_>>()
        );
        for (k, row) in e.episode.frame_index.iter().zip(rows(e)) {
            let v = &col[&(i, *k)];
            let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
            for (a, b) in row.iter().zip(v) {
                assert!(
                    (f64::from(*a) - b / norm).abs() < 1e-6,
                    "episode {i} frame {k}"
                );
            }
        }
        assert_eq!(
            e.episode.meta.as_ref().expect("meta")["lerobot"]["embedding_column"],
            "observation.embedding"
        );
    }
}

/// Runs a refused import; asserts it failed naming `needle` and stored nothing at all.
fn assert_refused_before_storing(dataset: &Path, extra: &[&str], needle: &str) {
    let tmp = tempfile::tempdir().expect("tmp");
    let data = tmp.path().join("data");
    let out = import_into_dir(dataset, &data, extra);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    let err = stderr(&out);
    assert!(
        err.contains(needle),
        "the error should name {needle:?}: {err}"
    );
    assert!(!data.exists(), "nothing may be created: {}", data.display());
}

#[test]
fn dataset_level_errors_name_the_file_or_key_and_store_nothing() {
    let Some(_) = fixtures() else { return };
    let tmp = tempfile::tempdir().expect("tmp");
    // No meta/info.json.
    let ds = copy_fixture("v21_h264", tmp.path());
    std::fs::remove_file(ds.join("meta/info.json")).expect("rm");
    assert_refused_before_storing(&ds, &[], "meta/info.json");
    // An unknown codebase_version.
    let ds2 = tmp.path().join("v16");
    std::fs::create_dir_all(&ds2).expect("mkdir");
    let ds2 = {
        let c = copy_fixture("v30_av1", &ds2);
        let p = c.join("meta/info.json");
        let text = std::fs::read_to_string(&p)
            .expect("info")
            .replace("\"v3.0\"", "\"v1.6\"");
        std::fs::write(&p, text).expect("write");
        c
    };
    assert_refused_before_storing(&ds2, &[], "\"v1.6\"");
    // A camera that is not a video feature, naming the ones that are.
    let fx = fixtures().expect("fixtures");
    assert_refused_before_storing(
        &fx.join("v30_av1"),
        &["--camera", "observation.images.side"],
        "observation.images.wrist",
    );
    // An embedding column that is not there.
    let data = tmp.path().join("data-nope");
    let out = urvc(&[
        "import",
        "lerobot",
        fx.join("v30_av1").to_str().expect("p"),
        "--data-dir",
        data.to_str().expect("p"),
        "--embedding-column",
        "nope",
    ]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("\"nope\"") && stderr(&out).contains("observation.embedding"),
        "{}",
        stderr(&out)
    );
    assert!(!data.exists());
}

#[test]
fn a_failing_episode_is_skipped_whole_named_and_the_rest_stored() {
    let (Some(_), Some(_)) = (fixtures(), ort_lib()) else {
        return;
    };
    let tmp = tempfile::tempdir().expect("tmp");
    let ds = copy_fixture("v21_h264", tmp.path());
    let eps: Vec<Value> = std::fs::read_to_string(ds.join("meta/episodes.jsonl"))
        .expect("episodes")
        .lines()
        .map(|l| serde_json::from_str(l).expect("json"))
        .collect();
    let len = |i: usize| eps[i]["length"].as_u64().expect("length");
    let (short, long) = (0..eps.len())
        .flat_map(|a| (0..eps.len()).map(move |b| (a, b)))
        .find(|&(a, b)| len(a) < len(b))
        .expect("two episodes of different lengths");
    let video = |i: usize| {
        ds.join(format!(
            "videos/chunk-000/observation.images.top/episode_{i:06}.mp4"
        ))
    };
    // The longer episode's video replaced by the shorter one's: shorter than its episode.
    std::fs::copy(video(short), video(long)).expect("copy");
    // Another episode's video replaced by bytes that are no video at all.
    let garbage = (0..eps.len())
        .find(|&i| i != short && i != long)
        .expect("a third episode");
    std::fs::write(
        video(garbage),
        b"\x00\x00\x00\x18ftypmp42 this is not a video stream",
    )
    .expect("write");
    // And the metadata of the remaining one claims more frames than its data file holds.
    let lying = (0..eps.len())
        .find(|&i| i != short && i != long && i != garbage)
        .expect("a fourth");
    let text: String = eps
        .iter()
        .enumerate()
        .map(|(i, e)| {
            let mut e = e.clone();
            if i == lying {
                e["length"] = json!(len(i) + 5);
            }
            format!("{e}\n")
        })
        .collect();
    std::fs::write(ds.join("meta/episodes.jsonl"), text).expect("write");

    let data = tmp.path().join("data");
    let out = import_into_dir(&ds, &data, &[]);
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("skipped 3 episodes"), "{err}");
    assert!(
        err.contains(&format!("episode {long}:")) && err.contains("shorter than its episode"),
        "{err}"
    );
    assert!(
        err.contains(&format!("episode_{long:06}.mp4")),
        "names the file: {err}"
    );
    assert!(
        err.contains(&format!("episode {garbage}:"))
            && err.contains(&format!("episode_{garbage:06}.mp4")),
        "{err}"
    );
    assert!(
        err.contains(&format!("episode {lying}:")) && err.contains("length"),
        "{err}"
    );
    let kept = stored(&data);
    let ids: Vec<&str> = kept.iter().map(|e| e.episode.id.as_str()).collect();
    assert_eq!(
        ids,
        vec![format!("v21_h264-ep{short:06}")],
        "only the sound episode is stored"
    );
}

/// The sidecar of `data` as pyarrow reads it: schema, metadata and columns.
fn read_sidecar(path: &Path) -> Value {
    let out = Command::new("python3")
        .args([
            "-c",
            "import json, sys, pyarrow.parquet as pq\n\
             t = pq.read_table(sys.argv[1])\n\
             md = {k.decode(): v.decode() for k, v in (t.schema.metadata or {}).items()}\n\
             print(json.dumps({'schema': [[f.name, str(f.type), f.nullable] for f in t.schema], 'metadata': md,\n\
             \x20 'columns': {n: t.column(n).to_pylist() for n in t.column_names}}))",
        ])
        .arg(path)
        .output()
        .expect("python3");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("json")
}

fn column<'a>(v: &'a Value, name: &str) -> &'a Vec<Value> {
    v["columns"][name]
        .as_array()
        .unwrap_or_else(|| panic!("column {name}"))
}

/// RA-BC's loader on the sidecar: how many frames it looked up, and the weights of a batch.
const RABC: &str = r#"
import json, sys, torch
from lerobot.utils.rabc import RABCWeights
w = RABCWeights(sys.argv[1], chunk_size=int(sys.argv[2]), head_mode="sparse", device=torch.device("cpu"))
idx = torch.tensor([int(i) for i in sys.argv[3].split(",")])
weights, stats = w.compute_batch_weights({"index": idx})
print(json.dumps({"num_frames": w.get_stats()["num_frames"], "weights": weights.tolist(),
                  "progress": [w.progress_lookup[int(i)] for i in idx]}))
"#;

/// LeRobotDataset on a dataset: per frame its index, episode, frame, task_index and task.
const LOAD_DATASET: &str = r#"
import json, sys
from lerobot.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("local/relabelled", root=sys.argv[1], video_backend="pyav")
rows = []
for i in range(len(ds)):
    it = ds[i]
    rows.append([int(it["index"]), int(it["episode_index"]), int(it["frame_index"]), int(it["task_index"]), it["task"]])
cam = ds.meta.video_keys[0]
print(json.dumps({"codebase_version": ds.meta.info["codebase_version"], "total_tasks": ds.meta.total_tasks,
                  "rows": rows, "frame_shape": list(ds[0][cam].shape)}))
"#;

#[test]
fn exports_at_dataset_resolution_load_in_lerobot_unchanged() {
    let (Some(fx), Some(_)) = (fixtures(), ort_lib()) else {
        return;
    };
    let tmp = tempfile::tempdir().expect("tmp");
    for (name, layout) in [("v30_av1", "v3.0"), ("v21_h264", "v2.1")] {
        let ds = fx.join(name);
        let before = tree_digest(&ds);
        let data = tmp.path().join(format!("data-{name}"));
        assert_ok(
            &import_into_dir(&ds, &data, &["--fps", "2.5", "--task", "chores"]),
            "import",
        );
        let eps = stored(&data);
        let total: u64 = eps.iter().map(|e| e.episode.num_frames).sum();
        let measured: usize = eps.iter().map(|e| e.episode.frame_index.len()).sum();
        assert!((measured as u64) < total, "the import subsampled");

        // The sidecar: one row per dataset frame, the frame-signal metadata.
        let sidecar = tmp.path().join(format!("{name}-progress.parquet"));
        let out = urvc(&[
            "export",
            "--data-dir",
            data.to_str().expect("p"),
            "--format",
            "lerobot",
            "--output",
            sidecar.to_str().expect("p"),
        ]);
        assert_ok(&out, "export --format lerobot");
        let v = read_sidecar(&sidecar);
        let index = column(&v, "index");
        assert_eq!(index.len() as u64, total, "{layout}: every dataset frame");
        let idx: Vec<u64> = index.iter().map(|x| x.as_u64().expect("int")).collect();
        assert_eq!(
            idx,
            (0..total).collect::<Vec<_>>(),
            "{layout}: the dataset's own index"
        );
        let md = &v["metadata"];
        assert_eq!(md["lerobot.reward_scoring.format"], "lerobot.frame_signals");
        assert_eq!(md["lerobot.reward_scoring.schema_version"], "1");
        let descriptors: Value = serde_json::from_str(
            md["lerobot.reward_scoring.descriptors"]
                .as_str()
                .expect("d"),
        )
        .expect("json");
        let signal_columns: Vec<&str> = v["schema"]
            .as_array()
            .expect("schema")
            .iter()
            .map(|f| f[0].as_str().expect("name"))
            .filter(|n| !["index", "episode_index", "frame_index"].contains(n))
            .collect();
        for c in &signal_columns {
            assert!(descriptors.get(*c).is_some(), "{c} has a descriptor");
        }
        assert_eq!(
            descriptors.as_object().expect("o").len(),
            signal_columns.len()
        );
        for f in v["schema"].as_array().expect("schema") {
            assert_eq!(f[2], false, "{f}: non-null");
        }
        let n_measured = column(&v, "measured")
            .iter()
            .filter(|m| m.as_bool() == Some(true))
            .count();
        assert_eq!(n_measured, measured);
        let positives = column(&v, "advantage_positive")
            .iter()
            .filter(|m| m.as_bool() == Some(true))
            .count();
        assert_eq!(
            positives as u64,
            (total as f64 * 0.2).ceil() as u64,
            "ceil(q · N) over dataset frames"
        );
        let progress = column(&v, "progress_sparse");
        for p in progress {
            let p = p.as_f64().expect("f");
            assert!(p > 0.0 && p <= 1.0, "{p}");
        }

        // The relabelled copy.
        let copy = tmp.path().join(format!("{name}-relabelled"));
        let out = urvc(&[
            "export",
            "--data-dir",
            data.to_str().expect("p"),
            "--format",
            "lerobot-dataset",
            "--dataset",
            ds.to_str().expect("p"),
            "--output",
            copy.to_str().expect("p"),
        ]);
        assert_ok(&out, "export --format lerobot-dataset");
        assert_eq!(
            tree_digest(&ds),
            before,
            "{layout}: the original is untouched"
        );

        // LeRobot's own code on both, where installed.
        let Some(py) = lerobot_python() else { continue };
        let chunk = "5";
        let probe: Vec<String> = (0..total).step_by(7).map(|i| i.to_string()).collect();
        let r = run_lerobot(
            &py,
            None,
            RABC,
            &[sidecar.to_str().expect("p"), chunk, &probe.join(",")],
        );
        assert_eq!(
            r["num_frames"].as_u64(),
            Some(total),
            "RA-BC finds progress for every frame"
        );
        for (k, i) in probe.iter().enumerate() {
            let ours = progress[i.parse::<usize>().expect("i")]
                .as_f64()
                .expect("f");
            assert!((r["progress"][k].as_f64().expect("f") - ours).abs() < 1e-12);
        }
        assert!(r["weights"]
            .as_array()
            .expect("w")
            .iter()
            .all(|w| w.as_f64().is_some_and(f64::is_finite)));

        let pythonpath = match layout {
            "v2.1" => match lerobot_v21_path() {
                Some(p) => Some(p),
                None => continue,
            },
            _ => None,
        };
        let loaded = run_lerobot(
            &py,
            pythonpath.as_deref(),
            LOAD_DATASET,
            &[copy.to_str().expect("p")],
        );
        assert_eq!(loaded["codebase_version"], layout);
        let rows = loaded["rows"].as_array().expect("rows");
        assert_eq!(rows.len() as u64, total);
        let pos = column(&v, "advantage_positive");
        let tasks: Vec<String> = read_tasks(&ds);
        assert_eq!(loaded["total_tasks"].as_u64(), Some(2 * tasks.len() as u64));
        for row in rows {
            let i = row[0].as_u64().expect("index") as usize;
            let positive = pos[i].as_bool().expect("bool");
            let task = row[4].as_str().expect("task");
            let (orig, word) = task
                .rsplit_once(", Advantage: ")
                .expect("an advantage prompt");
            assert!(tasks.iter().any(|t| t == orig), "{task}");
            assert_eq!(
                word,
                if positive { "positive" } else { "negative" },
                "frame {i}"
            );
            assert_eq!(
                row[3].as_u64().expect("ti") % 2,
                u64::from(positive),
                "task_index parity"
            );
        }
    }
}

/// The original task strings of a dataset, as pyarrow / the JSON lines hold them.
fn read_tasks(ds: &Path) -> Vec<String> {
    let jsonl = ds.join("meta/tasks.jsonl");
    if jsonl.is_file() {
        return std::fs::read_to_string(jsonl)
            .expect("tasks")
            .lines()
            .map(|l| {
                serde_json::from_str::<Value>(l).expect("json")["task"]
                    .as_str()
                    .expect("task")
                    .to_string()
            })
            .collect();
    }
    let out = Command::new("python3")
        .args([
            "-c",
            "import sys, json, pandas as pd\nt = pd.read_parquet(sys.argv[1])\nprint(json.dumps(list(t.sort_values('task_index').index)))",
        ])
        .arg(ds.join("meta/tasks.parquet"))
        .output()
        .expect("python3");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("json")
}

#[test]
fn the_service_exports_imported_episodes_at_dataset_resolution() {
    let (Some(fx), Some(_)) = (fixtures(), ort_lib()) else {
        return;
    };
    let tmp = tempfile::tempdir().expect("tmp");
    let ds = fx.join("v21_h264");
    let data = tmp.path().join("data");
    assert_ok(&import_into_dir(&ds, &data, &["--stride", "4"]), "import");
    let cli = tmp.path().join("cli.parquet");
    assert_ok(
        &urvc(&[
            "export",
            "--data-dir",
            data.to_str().expect("p"),
            "--format",
            "lerobot",
            "--output",
            cli.to_str().expect("p"),
        ]),
        "export",
    );
    let server = Server::start(tmp.path(), &[], &[]);
    let r = service_support::agent()
        .get(&server.url("/v1/export?format=lerobot"))
        .call()
        .expect("GET /v1/export");
    let mut body = Vec::new();
    std::io::Read::read_to_end(&mut r.into_reader(), &mut body).expect("body");
    assert_eq!(
        body,
        std::fs::read(&cli).expect("cli file"),
        "the same bytes as urvc export"
    );
    let (status, v) = server.get("/v1/export?format=lerobot-dataset");
    assert_eq!(status, 400, "{v}");
    assert_eq!(v["error"]["code"], "needs_dataset");
}

#[test]
fn a_relabelled_copy_needs_every_episode_and_leaves_nothing_when_refused() {
    let (Some(fx), Some(_)) = (fixtures(), ort_lib()) else {
        return;
    };
    let tmp = tempfile::tempdir().expect("tmp");
    let ds = fx.join("v21_h264");
    let data = tmp.path().join("data");
    assert_ok(
        &import_into_dir(&ds, &data, &["--episodes", "0,2"]),
        "partial import",
    );
    let copy = tmp.path().join("copy");
    let out = urvc(&[
        "export",
        "--data-dir",
        data.to_str().expect("p"),
        "--format",
        "lerobot-dataset",
        "--dataset",
        ds.to_str().expect("p"),
        "--output",
        copy.to_str().expect("p"),
    ]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("2 dataset episode(s) have no labels in the store: 1, 3"),
        "{}",
        stderr(&out)
    );
    assert!(!copy.exists(), "nothing written");
    let leftovers: Vec<_> = std::fs::read_dir(tmp.path())
        .expect("tmp")
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(".copy"))
        .collect();
    assert!(leftovers.is_empty(), "no half-built copy is left behind");
    // Without --dataset the format is refused by name.
    let out = urvc(&[
        "export",
        "--data-dir",
        data.to_str().expect("p"),
        "--format",
        "lerobot-dataset",
        "--output",
        copy.to_str().expect("p"),
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("--dataset"), "{}", stderr(&out));
}
