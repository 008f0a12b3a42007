//! Exports for training pipelines (`urvc export`, `GET /v1/export`), end to end: a real
//! `urvc serve` fed over HTTP, its store exported by the command line and by the service, the
//! parquet read back by pyarrow (a real reader), the values held to the served labels, a
//! pinned version exported again after more ingests and deletions, and the errors.

mod service_support;

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use serde_json::Value;
use service_support::*;
use urvc::model::{EpisodeRecord, Labels};

/// Reads parquet files with pyarrow and prints, per file, its schema, key-value metadata,
/// `created_by` and columns as JSON.
const READ_PARQUET: &str = r#"
import json, sys
import pyarrow.parquet as pq
out = []
for path in sys.argv[1:]:
    f = pq.ParquetFile(path)
    t = f.read()
    md = t.schema.metadata or {}
    out.append({
        "schema": [[fld.name, str(fld.type), fld.nullable] for fld in t.schema],
        "metadata": {k.decode(): v.decode() for k, v in md.items()},
        "created_by": f.metadata.created_by,
        "columns": {name: t.column(name).to_pylist() for name in t.column_names},
    })
print(json.dumps(out))
"#;

fn pyarrow_read(paths: &[&Path]) -> Vec<Value> {
    let out = Command::new("python3")
        .arg("-c")
        .arg(READ_PARQUET)
        .args(paths)
        .output()
        .expect("run python3 (pyarrow is installed by .ci/run)");
    assert!(
        out.status.success(),
        "pyarrow could not read the export: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).expect("reader output");
    v.as_array().expect("one entry per file").clone()
}

/// `urvc export` with `args`: (exit code, stderr).
fn cli_export(dir: &Path, args: &[&str]) -> (i32, String) {
    let out = Command::new(BIN)
        .arg("export")
        .arg("--data-dir")
        .arg(dir.join("data"))
        .args(args)
        .output()
        .expect("run urvc export");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn cli_export_ok(dir: &Path, args: &[&str]) {
    let (code, err) = cli_export(dir, args);
    assert_eq!(code, 0, "urvc export {args:?} failed: {err}");
}

/// GET of a binary body: status and bytes.
fn get_bytes(server: &Server, path: &str) -> (u16, Vec<u8>) {
    let r = match agent().get(&server.url(path)).call() {
        Ok(r) => r,
        Err(ureq::Error::Status(_, r)) => r,
        Err(e) => panic!("GET {path}: {e}"),
    };
    let status = r.status();
    let mut body = Vec::new();
    std::io::Read::read_to_end(&mut r.into_reader(), &mut body).expect("body");
    (status, body)
}

/// The small two-task corpus, with `meta.episode_index` on the `fold` episodes given in
/// reverse ingest order (so the sidecar's order is the meta's, not ingest order).
fn corpus_with_meta() -> Vec<EpisodeRecord> {
    let mut all = small_corpus(11);
    let folds: Vec<usize> = (0..all.len())
        .filter(|&i| all[i].task.as_deref() == Some("fold"))
        .collect();
    let n = folds.len();
    for (j, &i) in folds.iter().enumerate() {
        all[i].meta = Some(serde_json::json!({"episode_index": 100 + (n - 1 - j), "rig": j}));
    }
    all
}

fn served_all(server: &Server) -> HashMap<String, Labels> {
    server
        .list()
        .into_iter()
        .map(|id| {
            let l = server.labels(&id);
            (id, l)
        })
        .collect()
}

#[test]
fn lerobot_sidecar_reads_back_in_pyarrow_with_the_served_labels() {
    let tmp = tempdir();
    let server = Server::start(tmp.path(), &[], &[]);
    let all = corpus_with_meta();
    let refs: Vec<&EpisodeRecord> = all.iter().collect();
    for chunk in refs.chunks(5) {
        let (s, v) = server.post_ndjson(chunk);
        assert_eq!(s, 201, "{v}");
    }
    let version = server.version();
    let served = served_all(&server);
    let cli = tmp.path().join("progress.parquet");
    cli_export_ok(
        tmp.path(),
        &[
            "--format",
            "lerobot",
            "--output",
            cli.to_str().expect("path"),
        ],
    );
    // The service's export (from memory) is the same file as the command line's (recomputed
    // from the store by the exact engine).
    let (s, http) = get_bytes(&server, "/v1/export?format=lerobot");
    assert_eq!(s, 200);
    assert_eq!(
        http,
        std::fs::read(&cli).expect("cli export"),
        "HTTP and CLI exports differ"
    );

    let file = &pyarrow_read(&[&cli])[0];
    let schema: Vec<(String, String, bool)> = file["schema"]
        .as_array()
        .expect("schema")
        .iter()
        .map(|f| {
            (
                f[0].as_str().expect("name").to_string(),
                f[1].as_str().expect("type").to_string(),
                f[2].as_bool().expect("nullable"),
            )
        })
        .collect();
    let expected = [
        ("index", "int64"),
        ("episode_index", "int64"),
        ("frame_index", "int64"),
        ("progress_sparse", "double"),
        ("progress_time", "double"),
        ("advantage", "double"),
        ("advantage_positive", "bool"),
        ("measured", "bool"),
    ];
    assert_eq!(
        schema,
        expected
            .iter()
            .map(|(n, t)| (n.to_string(), t.to_string(), false))
            .collect::<Vec<_>>()
    );
    let md = &file["metadata"];
    assert_eq!(md["urvc.version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(md["urvc.corpus_version"], version.to_string());
    assert_eq!(md["urvc.format"], "lerobot-frame-signals");
    assert_eq!(md["lerobot.reward_scoring.format"], "lerobot.frame_signals");
    assert_eq!(md["lerobot.reward_scoring.schema_version"], "1");
    assert_eq!(md["urvc.engine"], "exact");
    assert_eq!(
        file["created_by"],
        format!("urvc version {}", env!("CARGO_PKG_VERSION"))
    );
    let params: Value =
        serde_json::from_str(md["urvc.params"].as_str().expect("params")).expect("json");
    for task in ["fold", "pour"] {
        assert_eq!(params[task]["tau"], 0.3, "{params}");
        assert_eq!(params[task]["rho"], 0.9, "{params}");
        assert_eq!(params[task]["positive_frac"], 0.2, "{params}");
    }
    let ids: HashMap<u64, String> = serde_json::from_str::<HashMap<String, String>>(
        md["urvc.episode_ids"].as_str().expect("ids"),
    )
    .expect("json")
    .into_iter()
    .map(|(k, v)| (k.parse().expect("index"), v))
    .collect();
    assert_eq!(ids.len(), all.len());

    // Episode indices: `fold` from meta (100..), `pour` by ingest order among all exported.
    let order = server.list();
    for (pos, id) in order.iter().enumerate() {
        let rec = all.iter().find(|r| &r.episode_id == id).expect("record");
        let want = rec
            .meta
            .as_ref()
            .and_then(|m| m["episode_index"].as_u64())
            .unwrap_or(pos as u64);
        assert_eq!(ids.get(&want), Some(id), "episode_index {want}");
    }

    let col = |name: &str| file["columns"][name].as_array().expect("column").clone();
    let (index, ep, fr) = (col("index"), col("episode_index"), col("frame_index"));
    let (prog, time, adv, posv, measured) = (
        col("progress_sparse"),
        col("progress_time"),
        col("advantage"),
        col("advantage_positive"),
        col("measured"),
    );
    // These episodes are stored at full resolution: one row per stored frame, each
    // measured, with its SPEC labels.
    let total: usize = served.values().map(|l| l.g.len()).sum();
    assert_eq!(ep.len(), total, "one row per frame");
    assert!(measured.iter().all(|m| m.as_bool() == Some(true)));
    // Rows go episode by episode in episode_index order; within one, frame by frame.
    let mut row = 0;
    let mut sorted: Vec<u64> = ids.keys().copied().collect();
    sorted.sort_unstable();
    let mut from = 0u64;
    for e in sorted {
        let l = &served[&ids[&e]];
        for k in 0..l.g.len() {
            assert_eq!(ep[row].as_u64(), Some(e));
            assert_eq!(fr[row].as_u64(), Some(l.frame_index[k]));
            assert_eq!(index[row].as_u64(), Some(from + l.frame_index[k]));
            // Bit for bit: the same f64 the service serves.
            assert_eq!(
                prog[row].as_f64(),
                Some(l.corrected[k]),
                "{} frame {k}",
                l.episode_id
            );
            assert_eq!(time[row].as_f64(), Some(l.g[k]));
            assert_eq!(adv[row].as_f64(), Some(l.advantage[k]));
            assert_eq!(posv[row].as_bool(), Some(l.positive[k]));
            row += 1;
        }
        let rec = all
            .iter()
            .find(|r| r.episode_id == l.episode_id)
            .expect("record");
        from += rec.num_frames.unwrap_or(l.g.len() as u64);
    }

    // An episode map overrides meta and ingest order.
    let map_path = tmp.path().join("map.json");
    let mut map = serde_json::Map::new();
    for (i, id) in order.iter().enumerate() {
        map.insert(
            id.clone(),
            serde_json::json!({"episode_index": 7 * i, "dataset_from_index": 1000 * i}),
        );
    }
    std::fs::write(&map_path, Value::Object(map).to_string()).expect("map");
    let mapped = tmp.path().join("mapped.parquet");
    cli_export_ok(
        tmp.path(),
        &[
            "--format",
            "lerobot",
            "--task",
            "pour",
            "--episode-map",
            map_path.to_str().expect("path"),
            "--output",
            mapped.to_str().expect("path"),
        ],
    );
    let m = &pyarrow_read(&[&mapped])[0];
    let first_pour = order
        .iter()
        .position(|id| served[id].task == "pour")
        .expect("a pour episode");
    assert_eq!(
        m["columns"]["episode_index"][0].as_u64(),
        Some(7 * first_pour as u64)
    );
    assert_eq!(
        m["columns"]["index"][0].as_u64(),
        Some(1000 * first_pour as u64 + served[&order[first_pour]].frame_index[0])
    );
    let pour_frames: usize = served
        .values()
        .filter(|l| l.task == "pour")
        .map(|l| l.g.len())
        .sum();
    assert_eq!(
        m["columns"]["episode_index"].as_array().map(Vec::len),
        Some(pour_frames)
    );

    // Two episodes mapped to one index is refused, naming both.
    let first_two: Vec<&String> = order
        .iter()
        .filter(|id| served[*id].task == "pour")
        .take(2)
        .collect();
    std::fs::write(
        &map_path,
        serde_json::json!({first_two[0].as_str(): 3, first_two[1].as_str(): 3}).to_string(),
    )
    .expect("map");
    let (code, err) = cli_export(
        tmp.path(),
        &[
            "--format",
            "lerobot",
            "--task",
            "pour",
            "--episode-map",
            map_path.to_str().expect("path"),
            "--output",
            tmp.path().join("dup.parquet").to_str().expect("path"),
        ],
    );
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("episode_index 3") && err.contains(first_two[1].as_str()),
        "{err}"
    );
    assert!(!tmp.path().join("dup.parquet").exists());
}

#[test]
fn openpi_export_writes_chi0_prompts_and_task_index() {
    let tmp = tempdir();
    let server = Server::start(tmp.path(), &[], &[]);
    // Each task numbers its episodes from 0 in `meta.episode_index`, as two LeRobot
    // datasets imported under two tasks do.
    let mut all = small_corpus(5);
    let mut next: HashMap<String, u64> = HashMap::new();
    for r in &mut all {
        let i = next.entry(r.task.clone().unwrap_or_default()).or_default();
        r.meta = Some(serde_json::json!({ "episode_index": *i }));
        *i += 1;
    }
    let refs: Vec<&EpisodeRecord> = all.iter().collect();
    let (s, v) = server.post_ndjson(&refs);
    assert_eq!(s, 201, "{v}");
    let served = served_all(&server);
    let out = tmp.path().join("openpi");
    cli_export_ok(
        tmp.path(),
        &[
            "--format",
            "openpi",
            "--task",
            "fold",
            "--output",
            out.to_str().expect("path"),
        ],
    );
    assert_eq!(
        std::fs::read_to_string(out.join("meta/tasks.jsonl")).expect("tasks.jsonl"),
        "{\"task_index\": 0, \"task\": \"fold, Advantage: negative\"}\n\
         {\"task_index\": 1, \"task\": \"fold, Advantage: positive\"}\n"
    );
    let folds: Vec<String> = server
        .list()
        .into_iter()
        .filter(|id| served[id].task == "fold")
        .collect();
    let paths: Vec<std::path::PathBuf> = (0..folds.len())
        .map(|i| out.join(format!("data/chunk-000/episode_{i:06}.parquet")))
        .collect();
    let refs: Vec<&Path> = paths.iter().map(|p| p.as_path()).collect();
    let files = pyarrow_read(&refs);
    for (i, (f, id)) in files.iter().zip(&folds).enumerate() {
        let l = &served[id];
        let types: Vec<(&str, &str)> = f["schema"]
            .as_array()
            .expect("schema")
            .iter()
            .map(|x| (x[0].as_str().expect("n"), x[1].as_str().expect("t")))
            .collect();
        assert_eq!(
            types,
            [
                ("index", "int64"),
                ("episode_index", "int64"),
                ("frame_index", "int64"),
                ("task_index", "int32")
            ]
        );
        let ti: Vec<u64> = f["columns"]["task_index"]
            .as_array()
            .expect("task_index")
            .iter()
            .map(|x| x.as_u64().expect("int"))
            .collect();
        let want: Vec<u64> = l.positive.iter().map(|&p| u64::from(p)).collect();
        assert_eq!(ti, want, "{id}");
        assert!(f["columns"]["episode_index"]
            .as_array()
            .expect("ep")
            .iter()
            .all(|x| x.as_u64() == Some(i as u64)));
    }
    let manifest: Value = serde_json::from_slice(
        &std::fs::read(out.join("meta/urvc_export.json")).expect("manifest"),
    )
    .expect("json");
    assert_eq!(manifest["corpus_version"], server.version());
    assert_eq!(manifest["episode_ids"]["0"], folds[0].as_str());

    // Two tasks: 0/1 for the first by name, 2/3 for the second. Both tasks number their
    // episodes from 0 in `meta.episode_index`, so one dataset of both needs a map (without
    // one, the clash is refused).
    let both = tmp.path().join("openpi-all");
    let (code, err) = cli_export(
        tmp.path(),
        &[
            "--format",
            "openpi",
            "--output",
            both.to_str().expect("path"),
        ],
    );
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("episode_index 0 is given to both"), "{err}");
    let map: serde_json::Map<String, Value> = server
        .list()
        .into_iter()
        .enumerate()
        .map(|(i, id)| (id, Value::from(i)))
        .collect();
    let map_path = tmp.path().join("map.json");
    std::fs::write(&map_path, Value::Object(map).to_string()).expect("map");
    cli_export_ok(
        tmp.path(),
        &[
            "--format",
            "openpi",
            "--episode-map",
            map_path.to_str().expect("path"),
            "--output",
            both.to_str().expect("path"),
        ],
    );
    let tasks = std::fs::read_to_string(both.join("meta/tasks.jsonl")).expect("tasks");
    assert_eq!(
        tasks.lines().collect::<Vec<_>>(),
        [
            "{\"task_index\": 0, \"task\": \"fold, Advantage: negative\"}",
            "{\"task_index\": 1, \"task\": \"fold, Advantage: positive\"}",
            "{\"task_index\": 2, \"task\": \"pour, Advantage: negative\"}",
            "{\"task_index\": 3, \"task\": \"pour, Advantage: positive\"}",
        ]
    );

    // The service sends the same directory as a tar.
    let (s, body) = get_bytes(&server, "/v1/export?format=openpi&task=fold");
    assert_eq!(s, 200);
    let mut archive = tar::Archive::new(body.as_slice());
    let mut n = 0;
    for entry in archive.entries().expect("tar") {
        let mut entry = entry.expect("entry");
        let path = entry.path().expect("path").into_owned();
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut entry, &mut bytes).expect("read");
        assert_eq!(
            bytes,
            std::fs::read(out.join(&path)).expect("cli file"),
            "{}",
            path.display()
        );
        n += 1;
    }
    assert_eq!(
        n,
        folds.len() + 2,
        "tasks.jsonl, the manifest and one file per episode"
    );
    // An existing, non-empty output directory is not overwritten.
    let (code, err) = cli_export(
        tmp.path(),
        &[
            "--format",
            "openpi",
            "--output",
            out.to_str().expect("path"),
        ],
    );
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("not empty"), "{err}");
}

/// Every export of `version` (CLI: three formats; HTTP: three formats), as bytes.
fn exports_at(server: &Server, tmp: &Path, version: u64, tag: &str) -> Vec<Vec<u8>> {
    let v = version.to_string();
    let mut out = Vec::new();
    for format in ["lerobot", "jsonl"] {
        let p = tmp.join(format!("{tag}-{format}.out"));
        cli_export_ok(
            tmp,
            &[
                "--format",
                format,
                "--version",
                &v,
                "--output",
                p.to_str().expect("path"),
            ],
        );
        out.push(std::fs::read(&p).expect("export"));
    }
    let dir = tmp.join(format!("{tag}-openpi"));
    cli_export_ok(
        tmp,
        &[
            "--format",
            "openpi",
            "--version",
            &v,
            "--output",
            dir.to_str().expect("path"),
        ],
    );
    let mut files: Vec<std::path::PathBuf> = walk(&dir);
    files.sort();
    for f in files {
        out.push(
            f.strip_prefix(&dir)
                .expect("rel")
                .to_string_lossy()
                .into_owned()
                .into_bytes(),
        );
        out.push(std::fs::read(&f).expect("file"));
    }
    for format in ["lerobot", "jsonl", "openpi"] {
        let (s, body) = get_bytes(server, &format!("/v1/export?format={format}&version={v}"));
        assert_eq!(s, 200, "{}", String::from_utf8_lossy(&body));
        out.push(body);
    }
    out
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).expect("dir") {
        let p = e.expect("entry").path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

#[test]
fn pinned_export_is_byte_identical_after_more_ingests_and_deletions() {
    let tmp = tempdir();
    // Two versions in memory: the pinned one is soon recomputed from the store.
    let server = Server::start(tmp.path(), &[("URVC_KEEP_VERSIONS", "2")], &[]);
    let all = small_corpus(23);
    let refs: Vec<&EpisodeRecord> = all.iter().collect();
    for chunk in refs[..10].chunks(3) {
        let (s, v) = server.post_ndjson(chunk);
        assert_eq!(s, 201, "{v}");
    }
    let pinned = server.version();
    let served: HashMap<String, Labels> = served_all(&server);
    let before = exports_at(&server, tmp.path(), pinned, "a");
    // The JSONL export of the pinned version is the served labels of that version.
    let lines: Vec<Labels> = String::from_utf8(before[1].clone())
        .expect("utf8")
        .lines()
        .map(|l| serde_json::from_str(l).expect("labels"))
        .collect();
    assert_eq!(lines.len(), served.len());
    for l in &lines {
        let s = &served[&l.episode_id];
        assert_eq!(l.corpus_version, pinned);
        assert_eq!(
            (&l.g, &l.corrected, &l.advantage),
            (&s.g, &s.corrected, &s.advantage)
        );
        assert_eq!((&l.positive, &l.num_matches), (&s.positive, &s.num_matches));
    }
    // More ingests, and deletions of episodes live at the pinned version.
    for chunk in refs[10..].chunks(4) {
        let (s, v) = server.post_ndjson(chunk);
        assert_eq!(s, 201, "{v}");
    }
    for id in [&all[0].episode_id, &all[4].episode_id] {
        let (s, v) = server.delete(id);
        assert_eq!(s, 200, "{v}");
    }
    let (s, v) = server.post_one(&all[0]);
    assert_eq!(s, 201, "{v}");
    assert!(server.version() >= pinned + 5);
    let (s, v) = server.get(&format!(
        "/v1/episodes/{}/labels?version={pinned}",
        all[1].episode_id
    ));
    assert_eq!(s, 410, "the pinned version is no longer in memory: {v}");
    let after = exports_at(&server, tmp.path(), pinned, "b");
    assert_eq!(before.len(), after.len());
    for (i, (a, b)) in before.iter().zip(&after).enumerate() {
        assert!(
            a == b,
            "export {i} of version {pinned} changed after more ingests"
        );
    }
    // And once more with the service stopped: the store alone reproduces it.
    assert!(server.terminate());
    let p = tmp.path().join("c.parquet");
    cli_export_ok(
        tmp.path(),
        &[
            "--format",
            "lerobot",
            "--version",
            &pinned.to_string(),
            "--output",
            p.to_str().expect("path"),
        ],
    );
    assert_eq!(std::fs::read(&p).expect("export"), before[0]);
}

#[test]
fn unknown_versions_tasks_and_formats_are_clear_errors() {
    let tmp = tempdir();
    let server = Server::start(tmp.path(), &[], &[]);
    let all = small_corpus(3);
    let (s, v) = server.post_ndjson(&all.iter().collect::<Vec<_>>());
    assert_eq!(s, 201, "{v}");
    let latest = server.version();
    let out = tmp.path().join("x.parquet");
    let o = out.to_str().expect("path");
    let (code, err) = cli_export(
        tmp.path(),
        &["--format", "lerobot", "--version", "999", "--output", o],
    );
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains(&format!(
            "corpus version 999 does not exist (the latest is {latest})"
        )),
        "{err}"
    );
    let (code, err) = cli_export(
        tmp.path(),
        &["--format", "lerobot", "--task", "nope", "--output", o],
    );
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("task \"nope\""), "{err}");
    assert!(!out.exists(), "a failed export writes nothing");
    let bad_dir = Command::new(BIN)
        .args(["export", "--format", "jsonl", "--output", o, "--data-dir"])
        .arg(tmp.path().join("no-such-dir"))
        .output()
        .expect("run");
    assert_eq!(bad_dir.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad_dir.stderr).contains("no urvc.db"));

    let (s, v) = server.get("/v1/export?format=lerobot&version=999");
    assert_eq!(s, 404, "{v}");
    assert_eq!(v["error"]["code"], "unknown_version");
    assert!(v["error"]["message"]
        .as_str()
        .expect("message")
        .contains(&format!(
            "corpus version 999 does not exist (the latest is {latest})"
        )));
    let (s, v) = server.get("/v1/export?format=lerobot&task=nope");
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (404, Some("unknown_task")),
        "{v}"
    );
    let (s, v) = server.get("/v1/export?format=csv");
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (400, Some("bad_query")),
        "{v}"
    );
    assert!(v["error"]["message"].as_str().expect("m").contains("csv"));
    let (s, v) = server.get("/v1/export");
    assert_eq!(s, 400, "{v}");
    let (s, v) = server.get("/v1/export?format=jsonl&version=-1");
    assert_eq!(s, 400, "{v}");
    assert_eq!(server.version(), latest, "errors change nothing");
}
