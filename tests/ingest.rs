//! Images in: the ONNX encoder against Python onnxruntime, and MCAP recordings
//! written by the real Python writers, decoded into episodes.
//!
//! Needs `python3` with `onnx onnxruntime numpy pillow mcap mcap-ros2-support
//! mcap-protobuf-support foxglove-schemas-protobuf`, and the ONNX Runtime library (from
//! `ORT_DYLIB_PATH`, else the installed onnxruntime wheel). `.ci/run` installs them; on a machine
//! without them these tests say SKIPPED, except under CI (`CI` set), where they fail.

mod ingest_support;
use ingest_support::*;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use urvc::ingest::mcap::episode_from_mcap;
use urvc::ingest::{Encoder, EncoderConfig, IngestError, McapOptions, ResizeFilter};
use urvc::model::EpisodeRecord;

const FIXTURE_FRAMES: u64 = 10;

fn encoder_config(model: &str) -> Option<EncoderConfig> {
    let mut cfg = EncoderConfig::new(data_dir().join(model));
    cfg.ort_lib = Some(ort_lib()?);
    cfg.batch_size = 3; // smaller than the inputs, so batching is exercised
    Some(cfg)
}

/// The fixtures of `tests/data/make_mcap_fixtures.py`, written once per test process into
/// Cargo's scratch directory (stale ones of dead processes are removed).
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
                if let Some(pid) = name.strip_prefix("ingest-fixtures-") {
                    if !Path::new("/proc").join(pid).exists() {
                        let _ = std::fs::remove_dir_all(e.path());
                    }
                }
            }
        }
        let dir = root.join(format!("ingest-fixtures-{}", std::process::id()));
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

/// One encoder per test process (ONNX Runtime's library is loaded once per process anyway).
fn tiny_encoder() -> Option<&'static Encoder> {
    static ENC: OnceLock<Option<Encoder>> = OnceLock::new();
    ENC.get_or_init(|| {
        let cfg = encoder_config("tiny_encoder.onnx")?;
        Some(Encoder::load(&cfg).expect("loading the tiny encoder"))
    })
    .as_ref()
}

fn opts(id: &str) -> McapOptions {
    McapOptions {
        episode_id: Some(id.to_string()),
        ..McapOptions::default()
    }
}

fn embeddings(r: &EpisodeRecord) -> &[Vec<f32>] {
    r.embeddings.as_deref().expect("embeddings")
}

fn max_abs_diff(a: &[Vec<f32>], b: &[Vec<f64>]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .flat_map(|(x, y)| {
            assert_eq!(x.len(), y.len());
            x.iter().zip(y).map(|(p, q)| (f64::from(*p) - q).abs())
        })
        .fold(0.0, f64::max)
}

/// Deterministic test pictures of several shapes: downscaled, upscaled, unchanged, extreme.
fn write_pictures(dir: &Path) -> Vec<PathBuf> {
    [(48u32, 40u32), (17, 29), (32, 32), (100, 7)]
        .iter()
        .enumerate()
        .map(|(n, &(w, h))| {
            let img = image::RgbImage::from_fn(w, h, |x, y| {
                let v = |a: u32, b: u32, c: u32| ((x * a + y * b + c * (n as u32 + 1)) % 256) as u8;
                image::Rgb([v(7, 3, 11), v(2, 13, 5), v((x ^ y) % 5 + 1, 1, 97)])
            });
            let path = dir.join(format!("picture_{n}.png"));
            img.save(&path).expect("writing a test picture");
            path
        })
        .collect()
}

fn python_embeddings(args: &[&str], images: &[PathBuf]) -> Vec<Vec<f64>> {
    let out = Command::new("python3")
        .arg(data_dir().join("reference_embed.py"))
        .args(args)
        .args(images)
        .output()
        .expect("running python3");
    assert!(
        out.status.success(),
        "reference_embed.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("reference JSON");
    serde_json::from_value(v["embeddings"].clone()).expect("embeddings")
}

fn decode_png(path: &Path) -> image::RgbImage {
    image::open(path).expect("reading a picture").into_rgb8()
}

// ---------------------------------------------------------------------------------------------
// The encoder.

#[test]
fn encoder_matches_python_onnxruntime_on_fixed_images() {
    let Some(enc) = tiny_encoder() else { return };
    if !python_ok("onnxruntime, PIL, numpy") {
        return missing("Python onnxruntime").unwrap_or(());
    }
    let dir = tempfile::tempdir().unwrap();
    let paths = write_pictures(dir.path());
    let images: Vec<_> = paths.iter().map(|p| decode_png(p)).collect();
    assert_eq!(enc.input_size(), (32, 32), "size read from the model");
    assert_eq!(enc.dim(), Some(12));
    let ours = enc.embed_images(&images).unwrap();
    let model = data_dir().join("tiny_encoder.onnx");
    let theirs = python_embeddings(&["--model", model.to_str().unwrap()], &paths);
    let diff = max_abs_diff(&ours, &theirs);
    assert!(diff < 1e-5, "max |urvc − onnxruntime| = {diff}");
    for row in &ours {
        let norm: f32 = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5);
    }
}

#[test]
fn dynamic_model_takes_the_configured_size_filter_and_output() {
    let Some(mut cfg) = encoder_config("tiny_encoder_dynamic.onnx") else {
        return;
    };
    if !python_ok("onnxruntime, PIL, numpy") {
        return missing("Python onnxruntime").unwrap_or(());
    }
    cfg.input_size = 24;
    cfg.output_name = Some("features".into());
    cfg.resize = ResizeFilter::Bicubic;
    let enc = Encoder::load(&cfg).unwrap();
    assert_eq!(enc.input_size(), (24, 24));
    let dir = tempfile::tempdir().unwrap();
    let paths = write_pictures(dir.path());
    let images: Vec<_> = paths.iter().map(|p| decode_png(p)).collect();
    let ours = enc.embed_images(&images).unwrap();
    assert_eq!(ours[0].len(), 8);
    let model = data_dir().join("tiny_encoder_dynamic.onnx");
    let args = [
        "--model",
        model.to_str().unwrap(),
        "--size",
        "24",
        "--output",
        "features",
        "--filter",
        "bicubic",
    ];
    let diff = max_abs_diff(&ours, &python_embeddings(&args, &paths));
    assert!(diff < 1e-5, "max |urvc − onnxruntime| = {diff}");
}

#[test]
fn missing_model_is_a_clear_error() {
    let mut cfg = EncoderConfig::new(data_dir().join("no_such_encoder.onnx"));
    cfg.ort_lib = Some(ort_lib().unwrap_or_else(|| "/nonexistent/libonnxruntime.so".into()));
    let err = Encoder::load(&cfg).unwrap_err().to_string();
    assert!(
        err.contains("no_such_encoder.onnx") && err.contains("does not exist"),
        "{err}"
    );
}

#[test]
fn missing_onnx_runtime_library_is_a_clear_error() {
    let mut cfg = EncoderConfig::new(data_dir().join("tiny_encoder.onnx"));
    cfg.ort_lib = Some("/nonexistent/libonnxruntime.so.1.32.0".into());
    let err = Encoder::load(&cfg).unwrap_err().to_string();
    assert!(
        err.contains("/nonexistent/libonnxruntime.so.1.32.0")
            && err.contains("does not exist")
            && err.contains("ORT_DYLIB_PATH"),
        "{err}"
    );
}

#[test]
fn a_file_that_is_not_onnx_runtime_is_refused_by_name() {
    // Not a shared library at all: dlopen fails (or, if this process already loaded the real
    // library, the second path is refused). Either way an error naming the file, no panic.
    let bogus = data_dir().join("make_tiny_encoder.py");
    let mut cfg = EncoderConfig::new(data_dir().join("tiny_encoder.onnx"));
    cfg.ort_lib = Some(bogus);
    let err = Encoder::load(&cfg).unwrap_err().to_string();
    assert!(err.contains("make_tiny_encoder.py"), "{err}");
}

#[test]
fn a_file_that_is_not_a_model_is_refused_by_name() {
    let Some(mut cfg) = encoder_config("tiny_encoder.onnx") else {
        return;
    };
    cfg.model = data_dir().join("reference_embed.py");
    let err = Encoder::load(&cfg).unwrap_err().to_string();
    assert!(
        err.contains("cannot load the encoder model") && err.contains("reference_embed.py"),
        "{err}"
    );
}

// ---------------------------------------------------------------------------------------------
// MCAP recordings.

/// The encoder's embeddings of the fixture pictures `frames`, after `look` (what a lossy or
/// grey encoding does to a picture).
fn picture_embeddings(enc: &Encoder, dir: &Path, frames: &[u64], look: Look) -> Vec<Vec<f64>> {
    let images: Vec<_> = frames
        .iter()
        .map(|i| look(decode_png(&dir.join(format!("frame_{i}.png")))))
        .collect();
    enc.embed_images(&images)
        .unwrap()
        .into_iter()
        .map(|r| r.into_iter().map(f64::from).collect())
        .collect()
}

/// What an encoding does to a fixture picture.
type Look = fn(image::RgbImage) -> image::RgbImage;

fn as_is(img: image::RgbImage) -> image::RgbImage {
    img
}

/// mono8 in the fixtures is the red plane.
fn red_as_grey(mut img: image::RgbImage) -> image::RgbImage {
    for p in img.pixels_mut() {
        *p = image::Rgb([p[0]; 3]);
    }
    img
}

#[test]
fn each_image_encoding_decodes_to_the_expected_frames() {
    let (Some(dir), Some(enc)) = (fixtures(), tiny_encoder()) else {
        return;
    };
    let kept = [0, 2, 4, 6, 8];
    // (file, topic, the pictures it shows, tolerance): lossless encodings must give the PNG
    // files' embeddings; JPEG (quality 95) only close ones.
    let cases: [(&str, Option<&str>, Look, f64); 6] = [
        ("foxglove_json.mcap", None, as_is, 1e-6),
        ("foxglove_protobuf.mcap", None, as_is, 1e-6),
        ("ros2_compressed.mcap", None, as_is, 0.05),
        ("ros2_raw.mcap", None, as_is, 1e-6),
        ("ros2_raw.mcap", Some("/cam_bgr"), as_is, 1e-6),
        ("ros2_raw.mcap", Some("/cam_mono"), red_as_grey, 1e-6),
    ];
    for (file, topic, look, tolerance) in cases {
        let mut o = opts("ep-1");
        o.topics = topic.map(|t| vec![t.to_string()]).unwrap_or_default();
        let r = episode_from_mcap(&dir.join(file), &o, Some(enc))
            .unwrap_or_else(|e| panic!("{file} {topic:?}: {e}"));
        assert_eq!(
            r.frame_index.as_deref(),
            Some(&kept[..]),
            "{file} {topic:?}"
        );
        assert_eq!(r.num_frames, Some(FIXTURE_FRAMES), "{file} {topic:?}");
        let diff = max_abs_diff(embeddings(&r), &picture_embeddings(enc, dir, &kept, look));
        assert!(diff < tolerance, "{file} {topic:?}: max difference {diff}");
        urvc::model::validate(r).expect("a valid episode");
    }
}

#[test]
fn first_image_topic_is_chosen_past_other_topics() {
    let (Some(dir), Some(enc)) = (fixtures(), tiny_encoder()) else {
        return;
    };
    // /joint_states comes first in the file; /camera is the image topic.
    let r = episode_from_mcap(&dir.join("foxglove_json.mcap"), &opts("x"), Some(enc)).unwrap();
    assert_eq!(r.meta.as_ref().unwrap()["mcap"]["topics"][0], "/camera");
    let r = episode_from_mcap(&dir.join("ros2_raw.mcap"), &opts("x"), Some(enc)).unwrap();
    assert_eq!(r.meta.as_ref().unwrap()["mcap"]["topics"][0], "/cam_rgb");
}

#[test]
fn metadata_gives_episode_id_and_task_unless_options_do() {
    let (Some(dir), Some(enc)) = (fixtures(), tiny_encoder()) else {
        return;
    };
    let path = dir.join("foxglove_json.mcap");
    let r = episode_from_mcap(&path, &McapOptions::default(), Some(enc)).unwrap();
    assert_eq!(r.episode_id, "fox-json-1");
    assert_eq!(r.task.as_deref(), Some("fold"));
    let o = McapOptions {
        episode_id: Some("given".into()),
        task: Some("other".into()),
        ..McapOptions::default()
    };
    let r = episode_from_mcap(&path, &o, Some(enc)).unwrap();
    assert_eq!(
        (r.episode_id.as_str(), r.task.as_deref()),
        ("given", Some("other"))
    );
}

/// The fixture script's `embedding(i)`: float64 math, then float32.
fn fixture_embedding(i: u64) -> Vec<f32> {
    (0..6)
        .map(|k| ((k as f64 * 0.7 + i as f64 * 0.3).cos() + 0.1 * i as f64) as f32)
        .collect()
}

#[test]
fn embedding_topics_are_taken_as_they_are_without_the_encoder() {
    let Some(dir) = fixtures() else { return };
    for file in ["ros2_embeddings.mcap", "json_embeddings.mcap"] {
        let r = episode_from_mcap(&dir.join(file), &opts("emb"), None)
            .unwrap_or_else(|e| panic!("{file}: {e}"));
        assert_eq!(
            r.frame_index.as_deref(),
            Some(&[0, 2, 4, 6, 8][..]),
            "{file}"
        );
        assert_eq!(r.num_frames, Some(FIXTURE_FRAMES));
        let want: Vec<Vec<f32>> = [0, 2, 4, 6, 8]
            .iter()
            .map(|&i| fixture_embedding(i))
            .collect();
        assert_eq!(embeddings(&r), &want[..], "{file}");
    }
    let every = McapOptions {
        fps: 0.0,
        ..opts("emb")
    };
    let r = episode_from_mcap(&dir.join("ros2_embeddings.mcap"), &every, None).unwrap();
    assert_eq!(r.frame_index.as_deref().map(<[u64]>::len), Some(10));
}

#[test]
fn several_topics_concatenate_their_unit_embeddings_per_frame() {
    let (Some(dir), Some(enc)) = (fixtures(), tiny_encoder()) else {
        return;
    };
    let kept = [0, 2, 4, 6, 8];
    let o = McapOptions {
        topics: vec!["/cam_rgb".into(), "/cam_bgr".into()],
        ..opts("multi")
    };
    let r = episode_from_mcap(&dir.join("ros2_raw.mcap"), &o, Some(enc)).unwrap();
    assert_eq!(r.frame_index.as_deref(), Some(&kept[..]));
    let want = picture_embeddings(enc, dir, &kept, as_is);
    let rows = embeddings(&r);
    let halves: Vec<Vec<f32>> = rows.iter().map(|x| x[..12].to_vec()).collect();
    assert!(max_abs_diff(&halves, &want) < 1e-6);
    let halves: Vec<Vec<f32>> = rows.iter().map(|x| x[12..].to_vec()).collect();
    assert!(max_abs_diff(&halves, &want) < 1e-6);

    // An embedding topic beside a camera: each part is unit length.
    let o = McapOptions {
        topics: vec!["/embedding".into(), "/cam_rgb".into()],
        ..opts("mixed")
    };
    let r = episode_from_mcap(&dir.join("ros2_embeddings.mcap"), &o, Some(enc)).unwrap();
    for (row, i) in embeddings(&r).iter().zip(kept) {
        assert_eq!(row.len(), 6 + 12);
        let e = fixture_embedding(i);
        let norm = e.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
        for (a, b) in row[..6].iter().zip(&e) {
            assert!((f64::from(*a) - f64::from(*b) / norm).abs() < 1e-6);
        }
    }
    let o = McapOptions {
        topics: vec!["/cam_rgb".into(), "/cam_rgb".into()],
        ..opts("twice")
    };
    let err = episode_from_mcap(&dir.join("ros2_raw.mcap"), &o, Some(enc)).unwrap_err();
    assert_eq!(err.code(), "bad_option");
}

fn ingest_err(file: &str, o: &McapOptions, with_encoder: bool) -> Option<IngestError> {
    let dir = fixtures()?;
    let enc = if with_encoder {
        Some(tiny_encoder()?)
    } else {
        None
    };
    Some(episode_from_mcap(&dir.join(file), o, enc).expect_err("should be refused"))
}

#[test]
fn truncated_mcap_is_refused_as_corrupt() {
    let Some(dir) = fixtures() else { return };
    let whole = std::fs::read(dir.join("ros2_embeddings.mcap")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    for cut in [whole.len() / 2, whole.len() - 3, 5] {
        let path = tmp.path().join("cut.mcap");
        std::fs::write(&path, &whole[..cut]).unwrap();
        let err = episode_from_mcap(&path, &opts("x"), None).unwrap_err();
        assert_eq!(err.code(), "bad_mcap", "cut at {cut}: {err}");
        assert!(err.to_string().contains("cut.mcap") && err.to_string().contains("truncated"));
    }
}

#[test]
fn file_without_image_topic_lists_the_topics_found() {
    let Some(err) = ingest_err("no_image.mcap", &opts("x"), false) else {
        return;
    };
    assert_eq!(err.code(), "no_image_topic");
    assert!(err.to_string().contains("/joint_states"), "{err}");
    let o = McapOptions {
        topics: vec!["/nope".into()],
        ..opts("x")
    };
    let err = ingest_err("no_image.mcap", &o, false).unwrap();
    assert!(err.to_string().contains("\"/nope\"") && err.to_string().contains("/joint_states"));
    let o = McapOptions {
        topics: vec!["/joint_states".into()],
        ..opts("x")
    };
    assert_eq!(
        ingest_err("no_image.mcap", &o, false).unwrap().code(),
        "unsupported_topic"
    );
}

#[test]
fn undecodable_image_names_topic_and_message() {
    let every = McapOptions {
        fps: 0.0,
        ..opts("x")
    };
    let Some(err) = ingest_err("undecodable.mcap", &every, true) else {
        return;
    };
    assert_eq!(err.code(), "undecodable_image");
    assert!(
        err.to_string().contains("topic /camera, message 4"),
        "{err}"
    );
}

#[test]
fn raw_image_of_wrong_size_names_the_message() {
    let Some(err) = ingest_err("raw_wrong_size.mcap", &opts("x"), true) else {
        return;
    };
    assert_eq!(err.code(), "bad_raw_image");
    let msg = err.to_string();
    assert!(
        msg.contains("topic /cam_rgb, message 6") && msg.contains("5760") && msg.contains("5753"),
        "{msg}"
    );
}

#[test]
fn image_topic_without_encoder_or_id_is_refused() {
    let Some(err) = ingest_err("ros2_raw.mcap", &opts("x"), false) else {
        return;
    };
    assert_eq!(err.code(), "no_encoder");
    let Some(err) = ingest_err("json_embeddings.mcap", &McapOptions::default(), false) else {
        return;
    };
    assert_eq!(err.code(), "missing_episode_id");
}

// ---------------------------------------------------------------------------------------------
// The command line.

#[test]
fn embed_command_writes_an_episode_and_exits_2_on_bad_input() {
    let Some(dir) = fixtures() else { return };
    let bin = env!("CARGO_BIN_EXE_urvc");
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("ep.jsonl");
    let run = Command::new(bin)
        .args(["embed", "--input"])
        .arg(dir.join("ros2_embeddings.mcap"))
        .arg("--output")
        .arg(&out)
        .args(["--episode-id", "cli-1", "--task", "t", "--fps", "10"])
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let text = std::fs::read_to_string(&out).unwrap();
    let ep = urvc::model::parse_episode(text.trim()).unwrap();
    assert_eq!(
        (ep.id.as_str(), ep.task.as_str(), ep.len()),
        ("cli-1", "t", 10)
    );

    // No --episode-id: the recording's `urvc.episode_id` metadata, else the file's stem.
    let named = tmp.path().join("rig7-take3.mcap");
    std::fs::copy(dir.join("ros2_embeddings.mcap"), &named).unwrap();
    for (input, want) in [
        (named.clone(), "rig7-take3"),
        (dir.join("foxglove_json.mcap"), "fox-json-1"),
    ] {
        let out = tmp.path().join("by_default.jsonl");
        let mut cmd = Command::new(bin);
        cmd.args(["embed", "--input"])
            .arg(&input)
            .arg("--output")
            .arg(&out);
        if want == "fox-json-1" {
            cmd.arg("--model").arg(data_dir().join("tiny_encoder.onnx"));
        }
        let run = cmd.output().unwrap();
        assert!(
            run.status.success(),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
        let ep = urvc::model::parse_episode(std::fs::read_to_string(&out).unwrap().trim()).unwrap();
        assert_eq!(ep.id, want, "{}", input.display());
    }

    let run = Command::new(bin)
        .args(["embed", "--input"])
        .arg(dir.join("no_image.mcap"))
        .arg("--output")
        .arg(tmp.path().join("never.jsonl"))
        .args(["--episode-id", "x"])
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&run.stderr);
    let last = stderr.lines().last().unwrap_or_default();
    assert!(
        last.starts_with("urvc: error:") && last.contains("no image or embedding topic"),
        "{stderr}"
    );
    assert!(!tmp.path().join("never.jsonl").exists());

    let run = Command::new(bin)
        .args(["embed", "--input"])
        .arg(dir.join("ros2_raw.mcap"))
        .arg("--output")
        .arg(tmp.path().join("never.jsonl"))
        .args(["--episode-id", "x", "--model", "/nonexistent/model.onnx"])
        .args(["--ort-lib", "/nonexistent/libonnxruntime.so"])
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&run.stderr).contains("/nonexistent/model.onnx"));
}

#[test]
fn embedded_recordings_feed_urvc_correct() {
    let Some(dir) = fixtures() else { return };
    let bin = env!("CARGO_BIN_EXE_urvc");
    let tmp = tempfile::tempdir().unwrap();
    let mut corpus = String::new();
    for (n, file) in [
        "ros2_embeddings.mcap",
        "json_embeddings.mcap",
        "ros2_embeddings.mcap",
    ]
    .iter()
    .enumerate()
    {
        let out = tmp.path().join(format!("ep{n}.jsonl"));
        let run = Command::new(bin)
            .args(["embed", "--input"])
            .arg(dir.join(file))
            .arg("--output")
            .arg(&out)
            .args(["--episode-id", &format!("ep-{n}"), "--task", "fold"])
            .output()
            .unwrap();
        assert!(
            run.status.success(),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
        corpus.push_str(&std::fs::read_to_string(&out).unwrap());
    }
    let input = tmp.path().join("corpus.jsonl");
    std::fs::write(&input, corpus).unwrap();
    let labels = tmp.path().join("labels.jsonl");
    let run = Command::new(bin)
        .args(["correct", "--input"])
        .arg(&input)
        .arg("--output")
        .arg(&labels)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let text = std::fs::read_to_string(&labels).unwrap();
    let rows: Vec<urvc::model::Labels> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), 3);
    for l in &rows {
        // g = (idx + 1) / T over the whole recording, though only 5 of 10 frames are kept.
        assert_eq!(l.frame_index[..], [0, 2, 4, 6, 8]);
        assert_eq!(l.g[..], [0.1, 0.3, 0.5, 0.7, 0.9]);
        // Identical episodes: every frame matches its own time in the others.
        for (c, g) in l.corrected.iter().zip(l.g.iter()) {
            assert!((c - g).abs() < 1e-9);
        }
    }
}
