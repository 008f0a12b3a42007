//! Fuzz-style robustness: proptest-driven byte mutation of valid seeds for every
//! decoder that takes outside bytes — episode JSON and NDJSON (nested and base64 f16/f32
//! embeddings), the config file, MCAP recordings, the CDR / protobuf / JSON message layouts
//! and compressed images. The property: no panic; either an error or a value that holds the
//! decoder's own invariants. Bounded (`FUZZ_CASES`, default 256 per target) so CI stays quick;
//! `FUZZ_CASES=100000 cargo test --release --test fuzz` is the longer run.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::Path;

use base64::Engine as _;
use proptest::prelude::*;
use proptest::test_runner::{Config as PtConfig, TestRunner};
use urvc::config::{Config, Overrides};
use urvc::ingest::decode::{self, ImagePayload};
use urvc::ingest::mcap::episode_from_mcap_bytes;
use urvc::ingest::{episode_from_mcap, McapOptions};
use urvc::model::{parse_episode, read_jsonl, Episode, EpisodeRecord};
use urvc::synth::{generate, SynthConfig};

fn cases() -> u32 {
    std::env::var("FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(256)
}

fn runner() -> TestRunner {
    TestRunner::new(PtConfig {
        cases: cases(),
        failure_persistence: None,
        ..PtConfig::default()
    })
}

/// One edit of a byte string.
#[derive(Debug, Clone)]
enum Mutation {
    Flip { at: usize, bit: u8 },
    Set { at: usize, byte: u8 },
    Insert { at: usize, bytes: Vec<u8> },
    Delete { at: usize, len: usize },
    Duplicate { at: usize, len: usize, to: usize },
    Truncate { at: usize },
}

/// Bytes that matter to the formats here, so a mutation often stays almost valid.
fn interesting_byte() -> impl Strategy<Value = u8> {
    prop_oneof![
        any::<u8>(),
        prop::sample::select(b"{}[]\",:0123456789.-+eE\\ntfu\n \x00\xff\x7f\x80=/AQ".to_vec()),
    ]
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let at = any::<usize>();
    prop_oneof![
        (at, 0u8..8).prop_map(|(at, bit)| Mutation::Flip { at, bit }),
        (at, interesting_byte()).prop_map(|(at, byte)| Mutation::Set { at, byte }),
        (at, prop::collection::vec(interesting_byte(), 1..8))
            .prop_map(|(at, bytes)| Mutation::Insert { at, bytes }),
        (at, 1usize..64).prop_map(|(at, len)| Mutation::Delete { at, len }),
        (at, 1usize..64, any::<usize>()).prop_map(|(at, len, to)| Mutation::Duplicate {
            at,
            len,
            to
        }),
        at.prop_map(|at| Mutation::Truncate { at }),
    ]
}

fn apply(seed: &[u8], edits: &[Mutation]) -> Vec<u8> {
    let mut b = seed.to_vec();
    for m in edits {
        let n = b.len().max(1);
        match *m {
            Mutation::Flip { at, bit } => {
                if let Some(x) = b.get_mut(at % n) {
                    *x ^= 1 << bit;
                }
            }
            Mutation::Set { at, byte } => {
                if let Some(x) = b.get_mut(at % n) {
                    *x = byte;
                }
            }
            Mutation::Insert { at, ref bytes } => {
                let at = at % (b.len() + 1);
                b.splice(at..at, bytes.iter().copied());
            }
            Mutation::Delete { at, len } => {
                let at = at % n;
                let end = (at + len).min(b.len());
                if at < end {
                    b.drain(at..end);
                }
            }
            Mutation::Duplicate { at, len, to } => {
                let at = at % n;
                let end = (at + len).min(b.len());
                if at < end {
                    let piece = b[at..end].to_vec();
                    let to = to % (b.len() + 1);
                    b.splice(to..to, piece);
                }
            }
            Mutation::Truncate { at } => b.truncate(at % n),
        }
    }
    b
}

/// A seed index and up to 6 edits.
fn mutated(seeds: usize) -> impl Strategy<Value = (usize, Vec<Mutation>)> {
    (0..seeds, prop::collection::vec(mutation(), 1..6))
}

/// The invariants of a validated episode (SPEC §2).
fn assert_valid_episode(e: &Episode) {
    if let Err(why) = e.check_invariants() {
        panic!("accepted an episode that breaks an invariant: {why}");
    }
}

fn synth(episodes: usize, frames: usize, dim: usize, seed: u64) -> Vec<EpisodeRecord> {
    generate(&SynthConfig {
        episodes,
        frames,
        dim,
        seed,
        ..SynthConfig::default()
    })
}

/// `r` with its embeddings as base64 little-endian rows of `dtype`.
fn as_b64(r: &EpisodeRecord, dtype: &str) -> EpisodeRecord {
    let rows = r.embeddings.clone().unwrap_or_default();
    let dim = rows.first().map_or(1, Vec::len);
    let mut bytes = Vec::new();
    for x in rows.iter().flatten() {
        if dtype == "f16" {
            bytes.extend_from_slice(&half::f16::from_f32(*x).to_le_bytes());
        } else {
            bytes.extend_from_slice(&x.to_le_bytes());
        }
    }
    EpisodeRecord {
        embeddings: None,
        embeddings_b64: Some(base64::engine::general_purpose::STANDARD.encode(bytes)),
        dtype: Some(dtype.into()),
        dim: Some(dim),
        ..r.clone()
    }
}

fn episode_seeds() -> Vec<Vec<u8>> {
    let rs = synth(3, 6, 4, 21);
    let mut seeds = Vec::new();
    for r in &rs {
        seeds.push(serde_json::to_vec(r).expect("json"));
    }
    seeds.push(serde_json::to_vec(&as_b64(&rs[0], "f16")).expect("json"));
    seeds.push(serde_json::to_vec(&as_b64(&rs[1], "f32")).expect("json"));
    let mut with_meta = rs[2].clone();
    with_meta.meta = Some(serde_json::json!({"operator": "a", "episode_index": 3}));
    let n = with_meta.embeddings.as_ref().map_or(0, Vec::len) as u64;
    with_meta.frame_index = Some((0..n).map(|k| k * 3).collect());
    with_meta.num_frames = Some(3 * n + 1);
    with_meta.progress_true = Some((0..n).map(|k| k as f64 / n as f64).collect());
    seeds.push(serde_json::to_vec(&with_meta).expect("json"));
    seeds
}

/// An MCAP recording in memory, read as the upload route reads it, without progress or
/// thumbnail hooks.
fn read_mcap(
    bytes: &[u8],
    name: &str,
    opts: &McapOptions,
) -> Result<EpisodeRecord, urvc::ingest::IngestError> {
    episode_from_mcap_bytes(
        bytes,
        name,
        opts,
        None,
        urvc::ingest::mcap::McapHooks {
            progress: &mut |_, _| {},
            frame_image: None,
            name: None,
        },
    )
}

#[test]
fn seeds_are_valid() {
    for s in episode_seeds() {
        let text = std::str::from_utf8(&s).expect("utf-8");
        assert_valid_episode(&parse_episode(text).expect("a seed parses"));
    }
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/urvc.toml");
    assert!(Config::load(Some(&path), |_| None, &Overrides::default()).is_ok());
    let rec =
        read_mcap(&mcap_seed(false), "seed", &McapOptions::default()).expect("the MCAP seed reads");
    assert_eq!(rec.episode_id, "fuzz-ep");
    let rec = read_mcap(&mcap_seed(true), "seed", &McapOptions::default())
        .expect("the CDR MCAP seed reads");
    assert!(rec.embeddings.is_some_and(|e| e.len() == 8));
}

#[test]
fn mutated_episode_json_never_panics() {
    let seeds = episode_seeds();
    runner()
        .run(&mutated(seeds.len()), |(i, edits)| {
            let bytes = apply(&seeds[i], &edits);
            // The HTTP layer refuses non-UTF-8 first; the lossy text reaches the parser too.
            let text = String::from_utf8_lossy(&bytes);
            if let Ok(e) = parse_episode(&text) {
                assert_valid_episode(&e);
            }
            Ok(())
        })
        .expect("episode JSON");
}

/// Integers at and past the edges of SPEC §4's ranges (0, 2^24 − 1, 2^24, 2^53 − 1, 2^53,
/// 2^63, 2^64 − 1, 2^64, negative, fractional) in every integer field: each episode is refused
/// naming that field, or accepted holding every invariant, ranges included.
#[test]
fn integers_at_the_edges_are_refused_by_field_or_in_range() {
    let edges = [
        "0",
        "1",
        "16777215",
        "16777216",
        "16777217",
        "9007199254740991",
        "9007199254740992",
        "9223372036854775808",
        "18446744073709551615",
        "18446744073709551616",
        "-1",
        "1.5",
        "1e3",
        "\"7\"",
        "null",
    ];
    let pick = || proptest::sample::select(edges.to_vec());
    runner()
        .run(
            &(pick(), pick(), pick(), pick(), pick(), 0usize..5),
            |(last_frame, num_frames, episode_index, from, dim, which)| {
                let row = "[0.5, -0.25, 0.125, 1.0]";
                // One field at an edge at a time (the others valid), then all at once.
                let field = ["frame_index", "num_frames", "meta.episode_index", "meta.dataset_from_index", "dim"];
                let fi = if which == 0 { last_frame } else { "2" };
                let nf = if which == 1 { num_frames } else { "40" };
                let ei = if which == 2 { episode_index } else { "3" };
                let fr = if which == 3 { from } else { "100" };
                let text = if which == 4 {
                    format!(
                        r#"{{"episode_id": "edge", "embeddings_b64": "AAAAPwAAgL4AAAA+AACAPw==", "dtype": "f32", "dim": {dim}}}"#
                    )
                } else {
                    format!(
                        r#"{{"episode_id": "edge", "embeddings": [{row}, {row}, {row}], "frame_index": [0, 1, {fi}], "num_frames": {nf}, "meta": {{"episode_index": {ei}, "dataset_from_index": {fr}}}}}"#
                    )
                };
                match parse_episode(&text) {
                    Ok(e) => assert_valid_episode(&e),
                    Err(err) => {
                        let named = err.field.as_deref().unwrap_or("");
                        // `frame_index` [0, 1, 0] or [0, 1, 1] is refused as not increasing,
                        // `num_frames` ≤ 2 as too small for frame 2: the field is named either way.
                        let want = field[which];
                        let ok = named == want
                            || (which == 0 && named == "num_frames")
                            || (which == 3 && named == "meta.dataset_from_index");
                        prop_assert!(ok, "{text}: refused naming {named:?}, not {want}: {err}");
                    }
                }
                Ok(())
            },
        )
        .expect("integers at the edges");
}

#[test]
fn mutated_ndjson_never_panics() {
    let seeds = episode_seeds();
    let mut file = Vec::new();
    for s in &seeds {
        file.extend_from_slice(s);
        file.push(b'\n');
    }
    runner()
        .run(&prop::collection::vec(mutation(), 1..8), |edits| {
            let bytes = apply(&file, &edits);
            if let Ok(eps) = read_jsonl(Cursor::new(&bytes)) {
                eps.iter().for_each(assert_valid_episode);
            }
            Ok(())
        })
        .expect("NDJSON");
}

#[test]
fn arbitrary_base64_embeddings_never_panic() {
    let strategy = (
        prop::collection::vec(any::<u8>(), 0..96),
        prop::sample::select(vec!["f16", "f32", "f64", ""]),
        prop_oneof![
            Just(None),
            (0usize..40).prop_map(Some),
            Just(Some(usize::MAX))
        ],
        prop::collection::vec(mutation(), 0..3),
    );
    runner()
        .run(&strategy, |(raw, dtype, dim, edits)| {
            let b64 = base64::engine::general_purpose::STANDARD.encode(&raw);
            let b64 = String::from_utf8_lossy(&apply(b64.as_bytes(), &edits)).into_owned();
            let rec = EpisodeRecord {
                episode_id: "b64".into(),
                embeddings_b64: Some(b64),
                dtype: (!dtype.is_empty()).then(|| dtype.to_string()),
                dim,
                ..EpisodeRecord::default()
            };
            let json = serde_json::to_string(&rec).expect("json");
            if let Ok(e) = parse_episode(&json) {
                assert_valid_episode(&e);
                if edits.is_empty() {
                    let width = if dtype == "f16" { 2 } else { 4 };
                    assert_eq!(e.embeddings.len() * width, raw.len(), "{rec:?}");
                }
            }
            Ok(())
        })
        .expect("base64 embeddings");
}

#[test]
fn mutated_config_files_and_env_values_never_panic() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/urvc.toml");
    let seed = std::fs::read(&path).expect("config/urvc.toml");
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("c.toml");
    runner()
        .run(&prop::collection::vec(mutation(), 1..6), |edits| {
            std::fs::write(&file, apply(&seed, &edits)).expect("write");
            let _ = Config::load(Some(&file), |_| None, &Overrides::default());
            Ok(())
        })
        .expect("config file");
    let vars = [
        "URVC_MAX_BODY_BYTES",
        "URVC_KEEP_VERSIONS",
        "URVC_AUTH_READ",
        "URVC_MAX_QUEUED_WRITES",
        "URVC_CORS_ORIGINS",
        "URVC_ENGINE",
        "URVC_TAU",
        "URVC_RHO",
        "URVC_TOP_M",
        "URVC_HORIZON",
        "URVC_POSITIVE_FRAC",
        "URVC_THREADS",
        "URVC_AUTO_SWITCH_FRAMES",
    ];
    let strategy = (
        prop::sample::select(vars.to_vec()),
        prop_oneof![
            "[ -~]{0,12}",
            Just("NaN".to_string()),
            Just("-1".to_string()),
            Just("1e308".to_string())
        ],
    );
    runner()
        .run(&strategy, |(var, value)| {
            let _ = Config::load(
                None,
                |k| (k == var).then(|| value.clone()),
                &Overrides::default(),
            );
            Ok(())
        })
        .expect("config env");
}

/// A CDR `std_msgs/msg/Float32MultiArray` (little endian, empty layout) of `data`.
fn cdr_f32_array(data: &[f32]) -> Vec<u8> {
    let mut b = vec![0x00, 0x01, 0x00, 0x00];
    b.extend_from_slice(&0u32.to_le_bytes()); // layout.dim: empty sequence
    b.extend_from_slice(&0u32.to_le_bytes()); // layout.data_offset
    b.extend_from_slice(&(data.len() as u32).to_le_bytes());
    for x in data {
        b.extend_from_slice(&x.to_le_bytes());
    }
    b
}

/// CDR header of a ROS 2 message with a `std_msgs/Header` (stamp, frame_id "cam").
fn cdr_header() -> Vec<u8> {
    let mut b = vec![0x00, 0x01, 0x00, 0x00];
    b.extend_from_slice(&7i32.to_le_bytes());
    b.extend_from_slice(&9u32.to_le_bytes());
    b.extend_from_slice(&4u32.to_le_bytes());
    b.extend_from_slice(b"cam\0");
    b
}

fn cdr_string(b: &mut Vec<u8>, s: &str) {
    while !b.len().is_multiple_of(4) {
        b.push(0);
    }
    b.extend_from_slice(&(s.len() as u32 + 1).to_le_bytes());
    b.extend_from_slice(s.as_bytes());
    b.push(0);
}

fn cdr_u32(b: &mut Vec<u8>, v: u32) {
    while !(b.len() - 4).is_multiple_of(4) {
        b.push(0);
    }
    b.extend_from_slice(&v.to_le_bytes());
}

/// A `sensor_msgs/msg/Image` of 2 × 3 rgb8 pixels.
fn cdr_raw_image() -> Vec<u8> {
    let mut b = cdr_header();
    cdr_u32(&mut b, 2);
    cdr_u32(&mut b, 3);
    cdr_string(&mut b, "rgb8");
    b.push(0); // is_bigendian
    cdr_u32(&mut b, 9);
    cdr_u32(&mut b, 18);
    b.extend((0..18u8).map(|x| x * 13));
    b
}

/// A `sensor_msgs/msg/CompressedImage` holding `data`.
fn cdr_compressed_image(data: &[u8]) -> Vec<u8> {
    let mut b = cdr_header();
    cdr_string(&mut b, "png");
    cdr_u32(&mut b, data.len() as u32);
    b.extend_from_slice(data);
    b
}

fn png_seed() -> Vec<u8> {
    let img = image::RgbImage::from_fn(5, 4, |x, y| image::Rgb([x as u8 * 40, y as u8 * 60, 7]));
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)
        .expect("png");
    out.into_inner()
}

fn jpeg_seed() -> Vec<u8> {
    let img = image::RgbImage::from_fn(8, 8, |x, y| image::Rgb([x as u8 * 30, y as u8 * 30, 90]));
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Jpeg)
        .expect("jpeg");
    out.into_inner()
}

/// A foxglove `CompressedImage` in protobuf: data (2) and format (3).
fn protobuf_image(data: &[u8]) -> Vec<u8> {
    let mut b = vec![0x12];
    let mut n = data.len();
    loop {
        let byte = (n & 0x7f) as u8;
        n >>= 7;
        if n == 0 {
            b.push(byte);
            break;
        }
        b.push(byte | 0x80);
    }
    b.extend_from_slice(data);
    b.extend_from_slice(&[0x1a, 3]);
    b.extend_from_slice(b"png");
    b
}

/// Whatever an image payload decodes to must be a real image.
fn check_payload(p: &ImagePayload<'_>) {
    match p {
        ImagePayload::Raw(raw) => {
            if let Ok(img) = raw.to_rgb() {
                assert_eq!((img.width(), img.height()), (raw.width, raw.height));
            }
        }
        ImagePayload::Compressed { data, .. } => {
            // Small seeds only: a mutated header may claim a huge image, which the image
            // crate's allocation limit refuses.
            if let Ok(img) = decode::decode_compressed(data) {
                assert!(img.width() > 0 && img.height() > 0);
            }
        }
    }
}

#[test]
fn mutated_message_payloads_never_panic() {
    let png = png_seed();
    let json_image = serde_json::to_vec(&serde_json::json!({
        "timestamp": {"sec": 1, "nsec": 2}, "frame_id": "cam", "format": "png",
        "data": base64::engine::general_purpose::STANDARD.encode(&png),
    }))
    .expect("json");
    let seeds: Vec<(&str, Vec<u8>)> = vec![
        ("f32", cdr_f32_array(&[0.5, -1.0, 2.0])),
        ("f64", {
            // Header, empty layout, length 2, then 4 bytes of padding to align the f64s.
            let mut b = vec![0x00, 0x01, 0x00, 0x00, 0, 0, 0, 0, 0, 0, 0, 0, 2, 0, 0, 0];
            b.extend_from_slice(&[0; 4]);
            b.extend_from_slice(&1.5f64.to_le_bytes());
            b.extend_from_slice(&(-0.5f64).to_le_bytes());
            b
        }),
        ("raw", cdr_raw_image()),
        ("compressed", cdr_compressed_image(&png)),
        ("protobuf", protobuf_image(&png)),
        ("json_image", json_image),
        ("json_vector", br#"{"data": [0.5, 1, -2.5e-3]}"#.to_vec()),
        ("png", png.clone()),
        ("jpeg", jpeg_seed()),
    ];
    // The seeds decode.
    assert_eq!(
        decode::ros2_float32_array(&seeds[0].1).expect("f32 seed"),
        vec![0.5, -1.0, 2.0]
    );
    assert_eq!(
        decode::ros2_float64_array(&seeds[1].1).expect("f64 seed"),
        vec![1.5, -0.5]
    );
    let Ok(ImagePayload::Raw(raw)) = decode::ros2_image(&seeds[2].1) else {
        panic!("raw image seed")
    };
    assert_eq!(raw.to_rgb().expect("rgb").dimensions(), (3, 2));
    for (name, seed) in &seeds[3..7] {
        let ok = match *name {
            "compressed" => decode::ros2_compressed_image(seed).map(|_| ()),
            "protobuf" => decode::foxglove_protobuf_image(seed).map(|_| ()),
            "json_image" => decode::foxglove_json_image(seed).map(|_| ()),
            _ => decode::json_vector(seed).map(|_| ()),
        };
        assert!(ok.is_ok(), "seed {name}: {ok:?}");
    }
    runner()
        .run(&mutated(seeds.len()), |(i, edits)| {
            let (name, seed) = &seeds[i];
            let b = apply(seed, &edits);
            // Every decoder sees every mutant: layouts get confused in recordings too.
            let _ = decode::ros2_float32_array(&b);
            let _ = decode::ros2_float64_array(&b);
            let _ = decode::json_vector(&b);
            let _ = decode::is_json_vector(&b);
            for p in [
                decode::ros2_image(&b),
                decode::ros2_compressed_image(&b),
                decode::foxglove_protobuf_image(&b),
            ]
            .iter()
            .flatten()
            {
                check_payload(p);
            }
            if let Ok(p) = decode::foxglove_json_image(&b) {
                check_payload(&p);
            }
            if matches!(*name, "png" | "jpeg") {
                let _ = decode::decode_compressed(&b);
            }
            Ok(())
        })
        .expect("message payloads");
}

/// A small uncompressed MCAP: 8 frames of a 4-d embedding topic (JSON, or CDR
/// Float32MultiArray), with the episode id in metadata.
fn mcap_seed(cdr: bool) -> Vec<u8> {
    let opts = mcap::WriteOptions::new()
        .compression(None)
        .chunk_size(Some(512));
    let mut w = opts.create(Cursor::new(Vec::new())).expect("mcap writer");
    let (schema, encoding) = if cdr {
        (
            w.add_schema(
                "std_msgs/msg/Float32MultiArray",
                "ros2msg",
                b"float32[] data",
            )
            .expect("schema"),
            "cdr",
        )
    } else {
        (
            w.add_schema("urvc.Embedding", "jsonschema", b"{}")
                .expect("schema"),
            "json",
        )
    };
    let channel = w
        .add_channel(schema, "/emb", encoding, &BTreeMap::new())
        .expect("channel");
    for k in 0..8u32 {
        let v: Vec<f32> = (0..4)
            .map(|d| ((k * 4 + d) as f32 * 0.37).sin() + 0.1)
            .collect();
        let data = if cdr {
            cdr_f32_array(&v)
        } else {
            serde_json::to_vec(&serde_json::json!({ "data": v })).expect("json")
        };
        let t = 1_000_000_000 + u64::from(k) * 250_000_000;
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: channel,
                sequence: k,
                log_time: t,
                publish_time: t,
            },
            &data,
        )
        .expect("message");
    }
    let mut meta = BTreeMap::new();
    meta.insert("urvc.episode_id".to_string(), "fuzz-ep".to_string());
    w.write_metadata(&mcap::records::Metadata {
        name: "urvc".into(),
        metadata: meta,
    })
    .expect("metadata");
    w.finish().expect("finish");
    w.into_inner().into_inner()
}

#[test]
fn mcap_with_a_chunk_length_past_its_end_is_a_corrupt_file() {
    // Found by this file's fuzzing (FUZZ_CASES=20000): one flipped bit made the mcap crate's
    // linear reader subtract with overflow (a panic in debug builds).
    let seed = mcap_seed(false);
    let b = apply(
        &seed,
        &[Mutation::Flip {
            at: 9380094710959567159,
            bit: 0,
        }],
    );
    assert_ne!(b, seed);
    let r = read_mcap(&b, "m", &McapOptions::default());
    assert!(
        matches!(r, Err(urvc::ingest::IngestError::Corrupt { .. })),
        "{r:?}"
    );
}

#[test]
fn mutated_mcap_recordings_never_panic() {
    let seeds = [mcap_seed(false), mcap_seed(true)];
    let opts = McapOptions {
        fps: 0.0,
        ..McapOptions::default()
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("m.mcap");
    let n = std::cell::Cell::new(0u64);
    runner()
        .run(&mutated(seeds.len()), |(i, edits)| {
            let b = apply(&seeds[i], &edits);
            let check = |r: Result<EpisodeRecord, _>| {
                if let Ok(rec) = r {
                    let json = serde_json::to_string(&rec).expect("json");
                    // What the reader returns is validated already: it must parse again.
                    let e = parse_episode(&json).expect("a read recording is a valid episode");
                    assert_valid_episode(&e);
                }
            };
            check(read_mcap(&b, "m", &opts));
            // Every 8th case through a real file, as `urvc embed` and the upload route read it.
            n.set(n.get() + 1);
            if n.get().is_multiple_of(8) {
                std::fs::write(&file, &b).expect("write");
                check(episode_from_mcap(&file, &opts, None));
            }
            Ok(())
        })
        .expect("MCAP");
}

/// Found by the cargo-fuzz target `mcap` (fuzz/, bench/RESULTS.md): a mutated record length
/// inside a chunk of a foxglove protobuf recording makes the mcap crate's linear reader
/// reserve more than `isize::MAX` bytes (`capacity overflow`, a panic inside the crate). It
/// must come out as a corrupt file, not a panic.
#[test]
fn mcap_with_a_record_length_past_isize_max_is_a_corrupt_file() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/fuzz/mcap_record_length_overflow.mcap");
    let bytes = std::fs::read(&path).expect("the fuzz crash file");
    let r = read_mcap(&bytes, "crash", &McapOptions::default());
    assert!(
        matches!(r, Err(urvc::ingest::IngestError::Corrupt { .. })),
        "{r:?}"
    );
}

/// Found by the cargo-fuzz target `mcap` after the one above: a mutated record length inside
/// a zstd chunk just below `isize::MAX` makes the mcap crate's chunk reader (mcap 0.26
/// `RawMessageStream`, which sets no record-length limit) ask the allocator for ~4 EB, and a
/// failed allocation aborts the process: `catch_unwind` cannot turn it into an error, so one
/// 48 KB upload would stop the server. The reader now bounds record lengths (mcap's sans-io
/// reader with a record length limit, `src/ingest/mcap.rs`).
#[test]
fn mcap_with_a_record_length_beyond_memory_is_a_corrupt_file() {
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/fuzz/mcap_record_length_abort.mcap");
    let bytes = std::fs::read(&path).expect("the fuzz crash file");
    let r = read_mcap(&bytes, "crash", &McapOptions::default());
    assert!(
        matches!(r, Err(urvc::ingest::IngestError::Corrupt { .. })),
        "{r:?}"
    );
}
