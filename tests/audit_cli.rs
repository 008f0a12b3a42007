//! `urvc audit`'s refusals, run as the binary: each exits with the status `main` gives input
//! errors (2) and names what was wrong. The data directories are written straight through the
//! store (what the service's writer does once an ingest is checked), a few short episodes
//! each, so that no server has to start.

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::sync::{Mutex, MutexGuard};

use urvc::model::{validate, Episode};
use urvc::store::{content_hash, Opened, Store};
use urvc::synth::{generate, SynthConfig};

const BIN: &str = env!("CARGO_BIN_EXE_urvc");

/// The exit status of a usage or input error (`main`'s `BadInput`).
const BAD_INPUT: i32 = 2;

/// `episodes` synthetic episodes of `dim`-d embeddings, their ids prefixed with `prefix`.
fn episodes(prefix: &str, episodes: usize, dim: usize, seed: u64) -> Vec<Episode> {
    generate(&SynthConfig {
        episodes,
        frames: 12,
        dim,
        seed,
        ..SynthConfig::default()
    })
    .into_iter()
    .map(|mut r| {
        r.episode_id = format!("{prefix}{}", r.episode_id);
        validate(r).expect("valid synthetic episode")
    })
    .collect()
}

/// Taken while this process holds a store open and while it spawns a child, so the two never
/// overlap. A child holds a copy of every descriptor of ours from the fork until its exec
/// (close-on-exec closes them only then), and an `flock` lasts while any copy is open: a
/// store that one test drops while another test is spawning `urvc` stays locked for that
/// moment, and the next open of it, in the test or in the child, is refused as `Locked`.
/// CI saw exactly that once.
static FORK: Mutex<()> = Mutex::new(());

fn fork_guard() -> MutexGuard<'static, ()> {
    // A test that panicked while holding it left nothing half-done that the guard protects.
    FORK.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Runs `f` on the store in `data` (created if needed), with no child being spawned meanwhile;
/// the store is closed when this returns.
fn with_store<R>(data: &Path, f: impl FnOnce(Opened) -> R) -> R {
    let _turn = fork_guard();
    f(Store::open(data).expect("open the store"))
}

/// Stores `episodes` in the data directory `data` as one corpus version.
fn store(data: &Path, episodes: &[Episode]) {
    with_store(data, |opened| {
        let mut store = opened.store;
        let batch: Vec<(&Episode, u64)> = episodes.iter().map(|e| (e, content_hash(e))).collect();
        store
            .ingest(&batch, opened.version + 1)
            .expect("store the episodes");
    });
}

/// `urvc audit --data-dir data` with `extra`, away from any `URVC_*` of the caller's.
fn audit(data: &Path, extra: &[&str]) -> Output {
    let mut cmd = Command::new(BIN);
    cmd.arg("audit").arg("--data-dir").arg(data).args(extra);
    for (k, _) in std::env::vars() {
        if k.starts_with("URVC_") {
            cmd.env_remove(k);
        }
    }
    cmd.env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    // `spawn` returns once the child has exec'd (or failed to), so our descriptors are
    // closed in it by then.
    let child = {
        let _turn = fork_guard();
        cmd.spawn().expect("run urvc audit")
    };
    child.wait_with_output().expect("wait for urvc audit")
}

/// Asserts that `out` is a refusal with the input-error status whose message holds every one
/// of `names`; returns the message.
fn refused(out: &Output, names: &[&str]) -> String {
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(out.status.code(), Some(BAD_INPUT), "{err}");
    assert!(out.stdout.is_empty(), "a refusal prints no report");
    for n in names {
        assert!(err.contains(n), "stderr does not name {n:?}: {err}");
    }
    err
}

fn tempdir() -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix("urvc-audit-")
        .tempdir()
        .expect("tempdir")
}

#[test]
fn zero_episodes_to_audit_is_refused_before_the_directory_is_opened() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let out = audit(&data, &["--episodes", "0"]);
    refused(&out, &["--episodes"]);
    assert!(
        !data.exists(),
        "the refusal must not create a data directory"
    );
}

#[test]
fn a_data_directory_without_live_episodes_is_refused_by_name() {
    let tmp = tempdir();
    // A store that never took an episode.
    let fresh = tmp.path().join("fresh");
    with_store(&fresh, drop);
    let out = audit(&fresh, &[]);
    refused(&out, &[&fresh.display().to_string(), "no episodes"]);
    // A store whose only episode was deleted: deleted episodes are not audited.
    let emptied = tmp.path().join("emptied");
    let one = episodes("", 1, 8, 1);
    store(&emptied, &one);
    with_store(&emptied, |opened| {
        let mut s = opened.store;
        assert!(s
            .delete(&one[0].id, opened.version + 1)
            .expect("delete the episode"));
    });
    let out = audit(&emptied, &[]);
    refused(&out, &[&emptied.display().to_string(), "no episodes"]);
}

/// `--threads 0` is not an error: as in the service's `engine.threads`, 0 means the
/// machine's cores. (`AuditError::Threads` is the operating system refusing to start the
/// threads, which no argument makes happen on purpose.)
#[test]
fn zero_threads_audits_on_the_machines_cores() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let stored = episodes("", 4, 8, 2);
    store(&data, &stored);
    let out = audit(&data, &["--threads", "0", "--episodes", "2"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("audit JSON");
    let t = &v[0];
    assert_eq!(t["episodes"], 4, "{v}");
    assert_eq!(t["episodes_audited"], 2, "{v}");
    let frames: usize = urvc::audit::spread(4, 2)
        .into_iter()
        .map(|i| stored[i].len())
        .sum();
    assert_eq!(t["frames_audited"], frames, "{v}");
    // The exact engine serves exact labels.
    assert_eq!(t["engine"], "exact", "{v}");
    assert_eq!(t["max_abs_error"], 0.0, "{v}");
}

/// The audit compares plain similarities, and so does the service: its configuration has no
/// refine options (`center`, `whiten`, `rho_quantile`), and a configuration that sets one is
/// refused by the key's name before any data is read.
#[test]
fn a_config_with_refine_options_is_refused_by_the_key() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    store(&data, &episodes("", 3, 8, 3));
    for (key, value) in [
        ("center", "true"),
        ("whiten", "true"),
        ("rho_quantile", "0.9"),
    ] {
        let cfg = tmp.path().join(format!("{key}.toml"));
        std::fs::write(&cfg, format!("[engine]\n{key} = {value}\n")).expect("write config");
        let cfg_arg = cfg.to_string_lossy().to_string();
        refused(&audit(&data, &["--config", &cfg_arg]), &[key]);
    }
}

/// A data directory that does not exist is refused by name and not created: opening a store
/// creates it, and a mistyped path must not leave an empty corpus behind.
#[test]
fn a_missing_data_directory_is_refused_and_not_created() {
    let tmp = tempdir();
    let data = tmp.path().join("no-such-dir");
    let out = audit(&data, &[]);
    refused(
        &out,
        &[&data.display().to_string(), "no such data directory"],
    );
    assert!(!data.exists(), "the refusal must not create the directory");
}

/// A store whose only segment file is gone is refused as corrupt (exit 1, not an input
/// error), naming the missing file, and the file is not created again.
#[test]
fn a_store_missing_its_segment_is_refused_naming_the_file() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    store(&data, &episodes("", 2, 8, 3));
    let seg = data.join("segments").join("000001.vec");
    std::fs::remove_file(&seg).expect("remove the segment");
    let out = audit(&data, &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(out.stdout.is_empty(), "a refusal prints no report");
    assert!(
        err.contains(&format!("segment {} is missing", seg.display())),
        "stderr does not name the segment: {err}"
    );
    assert!(!seg.exists(), "the refusal must not create the segment");
}
