//! The soak: a bounded load (time- and count-limited, loopback only) against a real
//! `urvc serve`, mixing POST, GET and DELETE from a few client threads; the server's RSS is
//! sampled from `/proc/<pid>/status` and latency percentiles are kept per interval.
//!
//! CI runs it for 20 s and requires no error answer, a bounded growth of memory (a generous
//! bound, not a timing), and served labels equal to batch at the end. The recorded run
//! (bench/RESULTS.md) is the same test for ten minutes:
//!
//! ```sh
//! URVC_SOAK_SECS=600 URVC_SOAK_INTERVAL_SECS=60 cargo test --test soak -- --nocapture
//! ```
//!
//! `URVC_SOAK_MAX_REQUESTS` caps the request count and `URVC_SOAK_CLIENTS` the threads.

mod service_support;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use service_support::*;
use urvc::model::EpisodeRecord;
use urvc::synth::{generate, SynthConfig};

fn env_or(key: &str, default: u64) -> u64 {
    std::env::var(key)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// The kinds of request, for the per-interval percentiles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Op {
    Post,
    Get,
    Delete,
}

/// What one interval saw.
#[derive(Debug, Default, Clone)]
struct Interval {
    /// (op, latency ms) of every request answered in it.
    latencies: Vec<(Op, f64)>,
    errors: Vec<String>,
    /// Largest RSS sampled in it (KiB).
    rss_kib: u64,
}

/// The intervals, indexed by elapsed time.
struct Recorder {
    t0: Instant,
    every: Duration,
    /// The last interval: requests answered after the deadline count in it.
    last: usize,
    intervals: Mutex<Vec<Interval>>,
}

impl Recorder {
    fn slot(&self) -> usize {
        let k = (self.t0.elapsed().as_secs_f64() / self.every.as_secs_f64()) as usize;
        k.min(self.last)
    }

    fn with<R>(&self, f: impl FnOnce(&mut Interval) -> R) -> R {
        let k = self.slot();
        let mut all = self.intervals.lock().expect("intervals");
        if all.len() <= k {
            all.resize(k + 1, Interval::default());
        }
        f(&mut all[k])
    }
}

/// The server's resident set (KiB), from `/proc/<pid>/status`.
fn rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let k = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[k]
}

/// One client: owns a pool of episodes, keeps at most `max_live` of them stored, and mixes
/// POST (a stored-out one), DELETE (a stored one) and GETs (labels, stats, list, one
/// episode). Returns the ids it left stored.
#[allow(clippy::too_many_arguments)]
fn client(
    base: &str,
    pool: &[EpisodeRecord],
    max_live: usize,
    seed: u64,
    rec: &Recorder,
    stop: &AtomicBool,
    budget: &AtomicU64,
) -> Vec<String> {
    let agent = agent();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut live: Vec<usize> = Vec::new();
    let mut out: Vec<usize> = (0..pool.len()).collect();
    while !stop.load(Ordering::Relaxed) {
        if budget
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |b| b.checked_sub(1))
            .is_err()
        {
            break;
        }
        let roll: f64 = rng.random();
        let op = if live.len() < 5 || (roll < 0.25 && live.len() < max_live) {
            Op::Post
        } else if roll < 0.25 || (roll < 0.38 && !live.is_empty()) {
            Op::Delete
        } else {
            Op::Get
        };
        let t = Instant::now();
        let (want, result, what) = match op {
            Op::Post => {
                let k = out.swap_remove(rng.random_range(0..out.len()));
                let body = serde_json::to_vec(&pool[k]).expect("json");
                let r = agent
                    .post(&format!("{base}/v1/episodes"))
                    .set("Content-Type", "application/json")
                    .send_bytes(&body);
                live.push(k);
                (201, r, format!("POST {}", pool[k].episode_id))
            }
            Op::Delete => {
                let k = live.swap_remove(rng.random_range(0..live.len()));
                out.push(k);
                let id = &pool[k].episode_id;
                let r = agent.delete(&format!("{base}/v1/episodes/{id}")).call();
                (200, r, format!("DELETE {id}"))
            }
            Op::Get => {
                let id = &pool[*live.choose(&mut rng).expect("a live episode")].episode_id;
                let path = match rng.random_range(0..10) {
                    0..=4 => format!("/v1/episodes/{id}/labels"),
                    5..=6 => "/v1/stats?task=soak".to_string(),
                    7..=8 => "/v1/episodes?limit=50".to_string(),
                    _ => format!("/v1/episodes/{id}"),
                };
                let r = agent.get(&format!("{base}{path}")).call();
                (200, r, format!("GET {path}"))
            }
        };
        // The body is read in full: the latency is the whole answer's.
        let status = match result {
            Ok(r) => {
                let s = r.status();
                let _ = r.into_string();
                Ok(s)
            }
            Err(ureq::Error::Status(s, r)) => Err(format!(
                "{what}: {s} {}",
                r.into_string().unwrap_or_default()
            )),
            Err(e) => Err(format!("{what}: {e}")),
        };
        let ms = t.elapsed().as_secs_f64() * 1e3;
        rec.with(|i| match status {
            Ok(s) if s == want => i.latencies.push((op, ms)),
            Ok(s) => i.errors.push(format!("{what}: {s}, expected {want}")),
            Err(e) => i.errors.push(e),
        });
    }
    live.into_iter()
        .map(|k| pool[k].episode_id.clone())
        .collect()
}

#[test]
fn soak_mixed_load_has_no_errors_and_flat_memory() {
    let secs = env_or("URVC_SOAK_SECS", 20);
    let every = env_or("URVC_SOAK_INTERVAL_SECS", 5).max(1);
    let clients = env_or("URVC_SOAK_CLIENTS", 4) as usize;
    let budget = Arc::new(AtomicU64::new(env_or("URVC_SOAK_MAX_REQUESTS", 5_000_000)));
    let tmp = tempdir();
    let server = Server::start(tmp.path(), &[], &[]);
    let pid = server.child.id();
    // Each client's pool: ids distinct across clients (the seed is in the synthetic id).
    let pools: Vec<Arc<Vec<EpisodeRecord>>> = (0..clients)
        .map(|c| {
            Arc::new(generate(&SynthConfig {
                episodes: 60,
                frames: 20,
                dim: 32,
                seed: 500 + c as u64,
                task: "soak".into(),
                ..SynthConfig::default()
            }))
        })
        .collect();
    let rec = Arc::new(Recorder {
        t0: Instant::now(),
        every: Duration::from_secs(every),
        last: (secs.div_ceil(every) as usize).saturating_sub(1),
        intervals: Mutex::new(Vec::new()),
    });
    let stop = Arc::new(AtomicBool::new(false));
    let sampler = {
        let (rec, stop) = (Arc::clone(&rec), Arc::clone(&stop));
        std::thread::spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                if let Some(kib) = rss_kib(pid) {
                    rec.with(|i| i.rss_kib = i.rss_kib.max(kib));
                }
                std::thread::sleep(Duration::from_millis(250));
            }
        })
    };
    let workers: Vec<_> = pools
        .iter()
        .enumerate()
        .map(|(c, pool)| {
            let (base, pool) = (server.base.clone(), Arc::clone(pool));
            let (rec, stop, budget) = (Arc::clone(&rec), Arc::clone(&stop), Arc::clone(&budget));
            std::thread::spawn(move || client(&base, &pool, 40, c as u64, &rec, &stop, &budget))
        })
        .collect();
    let deadline = Instant::now() + Duration::from_secs(secs);
    while Instant::now() < deadline && budget.load(Ordering::Relaxed) > 0 {
        std::thread::sleep(Duration::from_millis(100));
    }
    stop.store(true, Ordering::Relaxed);
    let mut left: Vec<String> = Vec::new();
    for w in workers {
        left.extend(w.join().expect("client thread"));
    }
    sampler.join().expect("sampler");
    let elapsed = rec.t0.elapsed().as_secs_f64();
    let intervals = rec.intervals.lock().expect("intervals").clone();

    // The table for bench/RESULTS.md.
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    eprintln!(
        "soak: {clients} clients, {elapsed:.0} s, intervals of {every} s; load average at the end: {}",
        load.split_whitespace().take(3).collect::<Vec<_>>().join(" ")
    );
    eprintln!("| until (s) | requests | errors | POST p50 / p99 (ms) | GET p50 / p99 (ms) | DELETE p50 / p99 (ms) | all p50 / p95 / p99 (ms) | server RSS max (MiB) |");
    eprintln!("| --- | --- | --- | --- | --- | --- | --- | --- |");
    let mut total = 0;
    let mut errors: Vec<String> = Vec::new();
    for (k, i) in intervals.iter().enumerate() {
        let lat = |op: Option<Op>| {
            let mut v: Vec<f64> = i
                .latencies
                .iter()
                .filter(|(o, _)| op.is_none_or(|x| x == *o))
                .map(|&(_, ms)| ms)
                .collect();
            v.sort_by(f64::total_cmp);
            v
        };
        let (post, get, del, all) = (
            lat(Some(Op::Post)),
            lat(Some(Op::Get)),
            lat(Some(Op::Delete)),
            lat(None),
        );
        let two = |v: &[f64]| format!("{:.1} / {:.1}", percentile(v, 0.5), percentile(v, 0.99));
        eprintln!(
            "| {} | {} | {} | {} | {} | {} | {:.1} / {:.1} / {:.1} | {:.1} |",
            (k as u64 + 1) * every,
            i.latencies.len() + i.errors.len(),
            i.errors.len(),
            two(&post),
            two(&get),
            two(&del),
            percentile(&all, 0.5),
            percentile(&all, 0.95),
            percentile(&all, 0.99),
            i.rss_kib as f64 / 1024.0
        );
        total += i.latencies.len() + i.errors.len();
        errors.extend(i.errors.iter().cloned());
    }
    eprintln!("soak: {total} requests, {} errors", errors.len());
    assert!(
        errors.is_empty(),
        "error answers: {:?}",
        &errors[..errors.len().min(10)]
    );
    assert!(total > 0);

    // Memory is flat: the last full interval's peak stays within a generous bound of the
    // first's (the stored corpus is bounded by the clients, so growth is a leak).
    let rss: Vec<u64> = intervals
        .iter()
        .map(|i| i.rss_kib)
        .filter(|&r| r > 0)
        .collect();
    assert!(rss.len() >= 2, "too few RSS samples: {rss:?}");
    let (first, last) = (rss[0], rss[rss.len() - 1]);
    assert!(
        last <= first * 2 + 64 * 1024,
        "server RSS grew from {first} KiB to {last} KiB"
    );

    // The load left a consistent corpus: exactly the clients' stored episodes, with labels
    // equal to batch in the server's ingest order.
    let order = server.list();
    let mut want = left.clone();
    want.sort();
    let mut have = order.clone();
    have.sort();
    assert_eq!(have, want, "stored episodes vs the clients' ledgers");
    let all: Vec<EpisodeRecord> = pools.iter().flat_map(|p| p.iter().cloned()).collect();
    assert_server_matches_batch(&server, tmp.path(), &all, &order, &[]);
}
