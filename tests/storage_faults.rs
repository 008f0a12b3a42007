//! Faults of the storage under a real `urvc serve`: a full disk (a small tmpfs the
//! test mounts) answers 507 `storage_full` and stores nothing of the refused request, ingest
//! resumes once space is back; a read-only data directory is a clear startup error; and
//! `kill -9` in a loop under concurrent ingests and deletions loses nothing acknowledged.
//!
//! The mounts need root and a kernel that lets this process mount (true on the development
//! machines and in CI, which run privileged as root). Where mounting is refused the two mount
//! tests print why and return without checking anything.

mod service_support;

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::Value;
use service_support::*;
use urvc::model::EpisodeRecord;
use urvc::synth::{generate, SynthConfig};

/// A tmpfs mounted by the test, unmounted (lazily, so a process still inside cannot keep it)
/// when dropped.
struct Tmpfs {
    path: PathBuf,
}

impl Tmpfs {
    /// Mounts a tmpfs of `size` (e.g. `"2m"`) with extra `options` at `path`, or says why not.
    fn mount(path: &Path, size: &str, options: &str) -> Result<Tmpfs, String> {
        std::fs::create_dir_all(path).map_err(|e| format!("creating {}: {e}", path.display()))?;
        let mut opts = format!("size={size}");
        if !options.is_empty() {
            opts.push(',');
            opts.push_str(options);
        }
        run_mount(&["-t", "tmpfs", "-o", &opts, "urvc-test"], path)?;
        Ok(Tmpfs {
            path: path.to_path_buf(),
        })
    }

    /// Remounts it with `options` (`"ro"`, `"rw"`).
    fn remount(&self, options: &str) -> Result<(), String> {
        run_mount(&["-o", &format!("remount,{options}")], &self.path)
    }
}

fn run_mount(args: &[&str], path: &Path) -> Result<(), String> {
    let out = Command::new("mount")
        .args(args)
        .arg(path)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("running mount: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "mount {args:?} {}: {}",
            path.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.path).status();
    }
}

/// The mount for a test, or `None` after printing why the test is skipped.
fn tmpfs_or_skip(test: &str, path: &Path, size: &str) -> Option<Tmpfs> {
    match Tmpfs::mount(path, size, "") {
        Ok(m) => Some(m),
        Err(why) => {
            eprintln!("{test}: SKIPPED, cannot mount a tmpfs here: {why}");
            None
        }
    }
}

/// Fills the file system of `dir` with `filler`, then gives `slack` bytes back.
fn fill_leaving(filler: &Path, slack: u64) {
    let mut f = std::fs::File::create(filler).expect("filler");
    let chunk = vec![0xa5u8; 64 * 1024];
    loop {
        match f.write(&chunk) {
            Ok(0) => break,
            Ok(_) => {}
            Err(e) if e.raw_os_error() == Some(libc::ENOSPC) => break,
            Err(e) => panic!("filling {}: {e}", filler.display()),
        }
    }
    let len = f.metadata().expect("filler size").len();
    f.set_len(len.saturating_sub(slack)).expect("trim filler");
}

/// Asserts a 507 with the SPEC §5 body naming the full disk.
fn assert_storage_full(status: u16, v: &Value, what: &str) {
    assert_eq!(status, 507, "{what}: {v}");
    assert_eq!(v["error"]["code"], "storage_full", "{what}: {v}");
    let m = v["error"]["message"].as_str().unwrap_or_default();
    assert!(
        m.contains("full") && m.contains("nothing of this request was stored"),
        "{what}: {m}"
    );
}

fn episodes(n: usize, frames: usize, dim: usize, seed: u64) -> Vec<EpisodeRecord> {
    generate(&SynthConfig {
        episodes: n,
        frames,
        dim,
        seed,
        task: "fold".into(),
        ..SynthConfig::default()
    })
}

#[test]
fn a_full_disk_answers_507_stores_nothing_partial_and_ingest_resumes_once_space_is_back() {
    let tmp = tempdir();
    let Some(_mount) = tmpfs_or_skip("full disk", &tmp.path().join("data"), "8m") else {
        return;
    };
    let filler = tmp.path().join("data").join("filler");
    let all = episodes(400, 30, 32, 21);
    let server = Server::start(tmp.path(), &[], &[]);
    // Some episodes go in while there is room.
    let mut order: Vec<String> = Vec::new();
    for r in &all[..4] {
        let (s, v) = server.post_one(r);
        assert_eq!(s, 201, "{v}");
        order.push(r.episode_id.clone());
    }
    fill_leaving(&filler, 160 * 1024);
    // POST (singles and NDJSON batches of three) until the disk is full. Every answer is a
    // 201 (stored whole) or a 507 (nothing stored); never a 500, never a dropped connection.
    let mut next = 4;
    let mut refused: Vec<&EpisodeRecord> = Vec::new();
    let mut full_answers = 0;
    let mut request = 0;
    while full_answers < 6 {
        assert!(next + 3 <= all.len(), "the disk never filled");
        request += 1;
        let batch: Vec<&EpisodeRecord> = if request % 3 == 0 {
            all[next..next + 3].iter().collect()
        } else {
            vec![&all[next]]
        };
        next += batch.len();
        let (s, v) = if batch.len() == 1 {
            server.post_one(batch[0])
        } else {
            server.post_ndjson(&batch)
        };
        if s == 201 {
            order.extend(batch.iter().map(|r| r.episode_id.clone()));
            continue;
        }
        assert_storage_full(s, &v, &format!("POST #{request}"));
        eprintln!("POST #{request}: 507 {}", v["error"]["message"]);
        full_answers += 1;
        refused.extend(batch);
    }
    eprintln!(
        "full disk: {} episodes stored, {} refused with 507",
        order.len(),
        refused.len()
    );
    assert!(
        order.len() > 4,
        "nothing fitted in the slack: make it larger"
    );
    // The same, where the database rather than the vector segment runs out: a little space
    // back, and episodes whose vectors are tiny but whose `meta` is large (SQLITE_FULL).
    let mut wordy = episodes(40, 3, 2, 22);
    for (k, r) in wordy.iter_mut().enumerate() {
        r.task = Some("pour".into());
        r.meta = Some(serde_json::json!({"note": format!("{k}:{}", "n".repeat(30_000))}));
    }
    {
        let f = std::fs::OpenOptions::new()
            .write(true)
            .open(&filler)
            .expect("filler");
        let len = f.metadata().expect("filler size").len();
        f.set_len(len.saturating_sub(96 * 1024))
            .expect("trim filler");
    }
    let mut database_full = 0;
    for r in &wordy {
        let (s, v) = server.post_one(r);
        if s == 201 {
            order.push(r.episode_id.clone());
            continue;
        }
        assert_storage_full(s, &v, &format!("POST {}", r.episode_id));
        eprintln!("POST {}: 507 {}", r.episode_id, v["error"]["message"]);
        refused.push(r);
        if v["error"]["message"]
            .as_str()
            .is_some_and(|m| m.contains("database"))
        {
            database_full += 1;
            if database_full == 3 {
                break;
            }
        }
    }
    assert!(database_full > 0, "the database never ran out of space");
    let all: Vec<EpisodeRecord> = all.iter().chain(&wordy).cloned().collect();
    // A deletion on the full disk is all or nothing too.
    let (s, v) = server.delete(&order[1]);
    if s == 200 {
        order.remove(1);
    } else {
        assert_storage_full(s, &v, "DELETE on a full disk");
    }
    // The server still answers, holds exactly what it acknowledged, and serves batch labels.
    assert_eq!(server.get("/healthz").0, 200);
    assert_server_matches_batch(&server, tmp.path(), &all, &order, &[]);
    // Space comes back (the filler is deleted): the same server takes the refused episodes.
    std::fs::remove_file(&filler).expect("remove filler");
    let (now, later) = refused.split_at(refused.len() / 2);
    for r in now {
        let (s, v) = server.post_one(r);
        assert_eq!(s, 201, "{} after space came back: {v}", r.episode_id);
        order.push(r.episode_id.clone());
    }
    assert_server_matches_batch(&server, tmp.path(), &all, &order, &[]);
    // Full again, and a crash on the full disk; space comes back and the restart finds the
    // same corpus (the orphan vector bytes of the refused requests trimmed), whole.
    fill_leaving(&filler, 0);
    let (s, v) = server.post_one(later[0]);
    assert_storage_full(s, &v, "POST on a disk filled again");
    server.kill9();
    std::fs::remove_file(&filler).expect("remove filler");
    let server = Server::start(tmp.path(), &[], &[]);
    assert_server_matches_batch(&server, tmp.path(), &all, &order, &[]);
    for r in later {
        let (s, v) = server.post_one(r);
        assert_eq!(s, 201, "{} after the restart: {v}", r.episode_id);
        order.push(r.episode_id.clone());
    }
    assert_server_matches_batch(&server, tmp.path(), &all, &order, &[]);
    // And a clean restart agrees.
    assert!(server.terminate(), "clean stop");
    let server = Server::start(tmp.path(), &[], &[]);
    assert_server_matches_batch(&server, tmp.path(), &all, &order, &[]);
}

/// Runs `urvc serve` on `data` and expects it to exit with an error; returns its stderr.
fn startup_error(data: &Path) -> String {
    let out = Command::new(BIN)
        .args(["serve", "--listen", "127.0.0.1:0", "--data-dir"])
        .arg(data)
        .env("RUST_LOG", "error")
        .env_remove("URVC_DATA_DIR")
        .stdin(Stdio::null())
        .output()
        .expect("run urvc serve");
    assert!(
        !out.status.success(),
        "urvc serve started on the read-only {}",
        data.display()
    );
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn a_read_only_data_dir_is_a_clear_startup_error() {
    let tmp = tempdir();
    let data = tmp.path().join("data");
    let Some(mount) = tmpfs_or_skip("read-only data dir", &data, "4m") else {
        return;
    };
    // A data directory holding a store, then mounted read-only (root is not stopped by
    // permission bits; a read-only mount stops everyone).
    let all = episodes(3, 10, 8, 5);
    let server = Server::start(tmp.path(), &[], &[]);
    for r in &all {
        assert_eq!(server.post_one(r).0, 201);
    }
    assert!(server.terminate(), "clean stop");
    let listing = |d: &Path| {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .expect("list")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };
    let before = listing(&data);
    mount.remount("ro").expect("remount read-only");
    for _ in 0..2 {
        let err = startup_error(&data);
        assert!(
            err.contains("read-only file system")
                && err.contains(&*data.to_string_lossy())
                && err.contains("--data-dir"),
            "{err}"
        );
    }
    assert_eq!(
        listing(&data),
        before,
        "the read-only directory was changed"
    );
    // Read-write again, the same store serves the same corpus.
    mount.remount("rw").expect("remount read-write");
    let server = Server::start(tmp.path(), &[], &[]);
    let order: Vec<String> = all.iter().map(|r| r.episode_id.clone()).collect();
    assert_server_matches_batch(&server, tmp.path(), &all, &order, &[]);
    drop(server);
    drop(mount);
    // A fresh, empty read-only mount is refused the same way.
    let fresh = tmp.path().join("fresh");
    let Ok(ro) = Tmpfs::mount(&fresh, "1m", "ro") else {
        panic!("a read-write tmpfs mounted, a read-only one did not");
    };
    let err = startup_error(&fresh);
    assert!(err.contains("read-only file system"), "{err}");
    drop(ro);
}

/// What the test knows of one episode of the kill loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Fate {
    /// Never sent (or sent, and found absent after the crash).
    Unsent,
    /// POSTed in request `n`, no answer before the kill: it may or may not be stored (with
    /// the rest of its request: an NDJSON request is all or nothing).
    Posted(u64),
    /// POST acknowledged (201): must be stored.
    Live,
    /// DELETE sent, no answer before the kill: it may or may not be gone.
    Deleting,
    /// DELETE acknowledged (200): must be gone.
    Deleted,
}

/// Counters of the kill loop, printed at its end (the recorded run's figures).
#[derive(Debug, Default)]
struct Tally {
    posts_acked: usize,
    deletes_acked: usize,
    in_flight_posts: usize,
    in_flight_posts_stored: usize,
    in_flight_deletes: usize,
    in_flight_deletes_applied: usize,
}

/// The kill loop's ledger, shared with the client threads.
struct Ledger {
    fate: Vec<Fate>,
    tally: Tally,
    requests: u64,
}

/// Posts episodes taken from `ledger` (singles and NDJSON pairs), at most 40 requests,
/// until a request fails (the server was killed).
fn poster(base: String, all: Arc<Vec<EpisodeRecord>>, ledger: Arc<Mutex<Ledger>>, seed: u64) {
    let agent = agent();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for _ in 0..40 {
        let take = if rng.random_bool(0.5) { 1 } else { 2 };
        let picked: Vec<usize> = {
            let mut l = ledger.lock().expect("ledger");
            let picked: Vec<usize> = (0..l.fate.len())
                .filter(|&i| l.fate[i] == Fate::Unsent)
                .take(take)
                .collect();
            l.requests += 1;
            let n = l.requests;
            for &i in &picked {
                l.fate[i] = Fate::Posted(n);
            }
            picked
        };
        if picked.is_empty() {
            return;
        }
        let refs: Vec<&EpisodeRecord> = picked.iter().map(|&i| &all[i]).collect();
        let res = agent
            .post(&format!("{base}/v1/episodes"))
            .set("Content-Type", "application/x-ndjson")
            .send_bytes(&ndjson(&refs));
        match res {
            Ok(r) if r.status() == 201 => {
                let mut l = ledger.lock().expect("ledger");
                for &i in &picked {
                    l.fate[i] = Fate::Live;
                }
                l.tally.posts_acked += picked.len();
            }
            Ok(r) => panic!("POST answered {}", r.status()),
            Err(ureq::Error::Status(s, r)) => {
                panic!("POST answered {s}: {}", r.into_string().unwrap_or_default())
            }
            // Killed mid-request: the outcome is learnt after the restart.
            Err(_) => return,
        }
    }
}

/// Deletes random acknowledged episodes, at most 15, until a request fails.
fn deleter(base: String, all: Arc<Vec<EpisodeRecord>>, ledger: Arc<Mutex<Ledger>>, seed: u64) {
    let agent = agent();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for _ in 0..15 {
        std::thread::sleep(Duration::from_millis(rng.random_range(0..15)));
        let picked = {
            let mut l = ledger.lock().expect("ledger");
            let live: Vec<usize> = (0..l.fate.len())
                .filter(|&i| l.fate[i] == Fate::Live)
                .collect();
            let Some(&i) = live.choose(&mut rng) else {
                continue;
            };
            l.fate[i] = Fate::Deleting;
            i
        };
        let id = &all[picked].episode_id;
        match agent.delete(&format!("{base}/v1/episodes/{id}")).call() {
            Ok(r) if r.status() == 200 => {
                let mut l = ledger.lock().expect("ledger");
                l.fate[picked] = Fate::Deleted;
                l.tally.deletes_acked += 1;
            }
            Ok(r) => panic!("DELETE {id} answered {}", r.status()),
            Err(ureq::Error::Status(s, r)) => {
                panic!(
                    "DELETE {id} answered {s}: {}",
                    r.into_string().unwrap_or_default()
                )
            }
            Err(_) => return,
        }
    }
}

/// After a restart: checks the stored corpus against the ledger, resolves the in-flight
/// requests from what is stored, and returns the stored ids in ingest order.
fn reconcile(
    server: &Server,
    all: &[EpisodeRecord],
    ledger: &mut Ledger,
    cycle: usize,
) -> Vec<String> {
    let present = server.list();
    let index: HashMap<&str, usize> = all
        .iter()
        .enumerate()
        .map(|(i, r)| (r.episode_id.as_str(), i))
        .collect();
    let stored: std::collections::HashSet<usize> = present
        .iter()
        .map(|id| {
            *index
                .get(id.as_str())
                .unwrap_or_else(|| panic!("cycle {cycle}: unknown episode {id} stored"))
        })
        .collect();
    assert_eq!(
        stored.len(),
        present.len(),
        "cycle {cycle}: an id listed twice"
    );
    // A request cut off by the kill is stored whole or not at all.
    let mut requests: HashMap<u64, (usize, usize)> = HashMap::new();
    for (i, fate) in ledger.fate.iter().enumerate() {
        if let Fate::Posted(n) = fate {
            let e = requests.entry(*n).or_default();
            e.0 += 1;
            e.1 += usize::from(stored.contains(&i));
        }
    }
    for (n, (sent, here)) in requests {
        assert!(
            here == 0 || here == sent,
            "cycle {cycle}: {here} of the {sent} episodes of request {n} stored"
        );
    }
    for (i, fate) in ledger.fate.iter_mut().enumerate() {
        let id = &all[i].episode_id;
        let here = stored.contains(&i);
        *fate = match *fate {
            Fate::Live => {
                assert!(here, "cycle {cycle}: acknowledged {id} lost");
                Fate::Live
            }
            Fate::Deleted => {
                assert!(
                    !here,
                    "cycle {cycle}: deletion of {id} acknowledged, yet stored"
                );
                Fate::Deleted
            }
            Fate::Unsent => {
                assert!(!here, "cycle {cycle}: {id} stored, never sent");
                Fate::Unsent
            }
            Fate::Posted(_) => {
                ledger.tally.in_flight_posts += 1;
                if here {
                    ledger.tally.in_flight_posts_stored += 1;
                    Fate::Live
                } else {
                    Fate::Unsent
                }
            }
            Fate::Deleting => {
                ledger.tally.in_flight_deletes += 1;
                if here {
                    Fate::Live
                } else {
                    ledger.tally.in_flight_deletes_applied += 1;
                    Fate::Deleted
                }
            }
        };
    }
    present
}

#[test]
fn kill9_in_a_loop_under_concurrent_ingest_and_deletes_loses_nothing_acknowledged() {
    // URVC_KILL_CYCLES raises the count for the recorded run (bench/RESULTS.md).
    let cycles: usize = std::env::var("URVC_KILL_CYCLES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20);
    let tmp = tempdir();
    // Tiny episodes: the loop checks durability, not the engine's speed.
    let all = Arc::new(episodes(cycles * 40 + 50, 6, 8, 77));
    let ledger = Arc::new(Mutex::new(Ledger {
        fate: vec![Fate::Unsent; all.len()],
        tally: Tally::default(),
        requests: 0,
    }));
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let t0 = std::time::Instant::now();
    for cycle in 0..=cycles {
        let server = Server::start(tmp.path(), &[], &[]);
        let present = {
            let mut l = ledger.lock().expect("ledger");
            reconcile(&server, &all, &mut l, cycle)
        };
        // Every stored episode is whole: its labels equal batch on the stored corpus.
        assert_server_matches_batch(&server, tmp.path(), &all, &present, &[]);
        if cycle == cycles {
            break;
        }
        // Three posters and a deleter, killed at a random moment.
        let mut threads = Vec::new();
        for k in 0..3 {
            let (base, all, ledger) = (server.base.clone(), Arc::clone(&all), Arc::clone(&ledger));
            let seed: u64 = rng.random();
            threads.push(std::thread::spawn(move || {
                poster(base, all, ledger, seed + k)
            }));
        }
        {
            let (base, all, ledger) = (server.base.clone(), Arc::clone(&all), Arc::clone(&ledger));
            let seed: u64 = rng.random();
            threads.push(std::thread::spawn(move || deleter(base, all, ledger, seed)));
        }
        std::thread::sleep(Duration::from_millis(rng.random_range(10..300)));
        server.kill9();
        for t in threads {
            t.join().expect("client thread");
        }
        eprintln!("cycle {cycle}: {} stored before the kill", present.len());
    }
    let l = ledger.lock().expect("ledger");
    eprintln!(
        "kill -9 loop: {cycles} cycles in {:.1} s; {} episodes acknowledged, {} deletions acknowledged; \
         killed in flight: {} POSTed episodes ({} of them stored), {} DELETEs ({} applied); {} episodes stored at the end",
        t0.elapsed().as_secs_f64(),
        l.tally.posts_acked,
        l.tally.deletes_acked,
        l.tally.in_flight_posts,
        l.tally.in_flight_posts_stored,
        l.tally.in_flight_deletes,
        l.tally.in_flight_deletes_applied,
        l.fate.iter().filter(|f| **f == Fate::Live).count(),
    );
    assert!(
        l.tally.posts_acked > 0 && l.tally.deletes_acked > 0,
        "{:?}",
        l.tally
    );
}

/// An MCAP upload streams to a file under the data directory first: on a full disk that write
/// fails, and the answer is the same clean 507 as a JSON ingest, with nothing stored and no
/// upload file left behind.
#[test]
fn an_mcap_upload_on_a_full_disk_answers_507() {
    let tmp = tempdir();
    let Some(_mount) = tmpfs_or_skip("mcap full disk", &tmp.path().join("data"), "8m") else {
        return;
    };
    let server = Server::start(tmp.path(), &[], &[]);
    let filler = tmp.path().join("data").join("filler");
    fill_leaving(&filler, 64 * 1024);
    // Larger than what is left; it never gets as far as being read as MCAP.
    let body = vec![0x5au8; 1 << 20];
    let (s, v) = server.req(
        "POST",
        "/v1/episodes/rec-1/mcap",
        "application/octet-stream",
        &body,
    );
    assert_storage_full(s, &v, "mcap upload");
    assert!(server.list().is_empty());
    let uploads = tmp.path().join("data").join("uploads");
    let left: Vec<_> = std::fs::read_dir(&uploads)
        .map(|d| d.flatten().map(|e| e.path()).collect())
        .unwrap_or_default();
    assert!(left.is_empty(), "upload leftovers: {left:?}");
    let (s, _) = server.get("/healthz");
    assert_eq!(s, 200);
}
