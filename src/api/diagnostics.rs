//! The diagnostics of `/v1/stats` (is the correction informative?), computed off the writer.
//!
//! The writer keeps no per-(frame, episode) similarity samples, so the service cannot update
//! the diagnostics incrementally. Instead the batch engine runs on a task's published
//! episodes in ingest order — exactly what `urvc stats` does on the same episodes, so the two
//! agree — on one background thread, and the result is cached per (task, task version).
//!
//! Reads never wait for it: a `GET /v1/stats` that finds the cache behind the task's version
//! queues a computation (at most one per task is queued or running; a newer request replaces
//! a queued older one) and answers at once with the latest finished diagnostics, marked with
//! the version they belong to:
//!
//! - `"diagnostics_status": "current"` — they belong to this version of the task;
//! - `"stale"` — they belong to the older `diagnostics_version`; the current one is computing;
//! - `"pending"` — none has finished yet (`"diagnostics": null`);
//! - `"off"` — switched off by `server.diagnostics = false` (`"diagnostics": null`).
//!
//! A large task is judged on a sample: past `server.diagnostics_max_episodes` episodes the
//! computation runs on that many, evenly spaced in ingest order (`urvc stats` on the same
//! episodes gives the same answer), and the answer says so in `diagnostics_sample`
//! (`{"episodes": n, "of": N}`; `null` when every episode was used). The verdict is a
//! statistic of the corpus, and the full product of a 10^4-episode task would keep one of the
//! two cores busy for hours.
//!
//! Why one thread, and a plain OS thread: the computation is the full O(frames²) batch
//! product, which must neither starve the writer and the HTTP workers of the two cores nor
//! hold up shutdown (a detached thread ends with the process; Tokio's blocking pool would be
//! waited for).

use std::collections::HashMap;
use std::sync::mpsc;
use std::sync::{Arc, Mutex};

use crate::corpus::TaskSnapshot;
use crate::correct::diagnostics::Diagnostics;
use crate::correct::{correct_task, RunOptions};
use crate::model::{Episode, Params};

/// A computation to run: a task's episodes in ingest order, as of one task version.
struct Job {
    task: String,
    version: u64,
    episodes: Vec<Arc<Episode>>,
    /// The task's episode count when `episodes` is a sample of them.
    sampled_from: Option<usize>,
    /// The parameters the task was labelled with (its cap once `auto` has switched it).
    params: Params,
}

/// The finished diagnostics of one task version.
struct Done {
    version: u64,
    diagnostics: Arc<Diagnostics>,
    /// `(episodes used, episodes in the task)` when they were computed on a sample.
    sample: Option<(usize, usize)>,
}

#[derive(Default)]
struct TaskState {
    /// The latest finished diagnostics and the task version they belong to.
    done: Option<Done>,
    /// The task version last queued (queued or running).
    requested: Option<u64>,
}

type States = Arc<Mutex<HashMap<String, TaskState>>>;

/// The cache and its background worker.
pub struct DiagnosticsCache {
    states: States,
    /// `None` when the diagnostics are switched off (`server.diagnostics = false`).
    jobs: Option<Mutex<mpsc::Sender<Job>>>,
    /// Episodes a computation uses at most (0: all).
    max_episodes: usize,
}

/// What a stats answer says about a task's diagnostics.
pub struct DiagnosticsView {
    pub status: &'static str,
    /// The task version the diagnostics belong to.
    pub version: Option<u64>,
    pub diagnostics: Option<Arc<Diagnostics>>,
    pub sample: Option<(usize, usize)>,
}

impl DiagnosticsView {
    /// A short tag for ETags: changes whenever the diagnostics answered change.
    pub fn tag(&self) -> String {
        self.version
            .map_or_else(|| "p".to_string(), |v| v.to_string())
    }

    /// One short tag for the views of several tasks (an ETag of all-task answers).
    pub fn combined_tag(views: &[DiagnosticsView]) -> String {
        use std::hash::{Hash, Hasher};
        let mut h = std::collections::hash_map::DefaultHasher::new();
        views.iter().for_each(|d| d.tag().hash(&mut h));
        format!("{:x}", h.finish())
    }

    /// Adds `diagnostics`, `diagnostics_status` and `diagnostics_version` to a stats object.
    pub fn annotate(&self, stats: &mut serde_json::Value) {
        stats["diagnostics"] = self
            .diagnostics
            .as_deref()
            .and_then(|d| serde_json::to_value(d).ok())
            .unwrap_or(serde_json::Value::Null);
        stats["diagnostics_status"] = self.status.into();
        stats["diagnostics_version"] = self.version.into();
        stats["diagnostics_sample"] = match self.sample {
            Some((episodes, of)) => serde_json::json!({ "episodes": episodes, "of": of }),
            None => serde_json::Value::Null,
        };
    }
}

impl DiagnosticsCache {
    /// Starts the worker, which corrects with each task's parameters on at most
    /// `max_episodes` episodes of a task (0: all); none when `enabled` is false.
    pub fn start(enabled: bool, max_episodes: usize) -> std::io::Result<DiagnosticsCache> {
        let states: States = Arc::default();
        if !enabled {
            return Ok(DiagnosticsCache {
                states,
                jobs: None,
                max_episodes,
            });
        }
        let (tx, rx) = mpsc::channel::<Job>();
        let worker_states = Arc::clone(&states);
        std::thread::Builder::new()
            .name("urvc-diagnostics".into())
            .spawn(move || worker(&rx, &worker_states))?;
        Ok(DiagnosticsCache {
            states,
            jobs: Some(Mutex::new(tx)),
            max_episodes,
        })
    }

    /// The diagnostics to answer for `task` now; queues their computation when the cache is
    /// behind the task's version.
    pub fn view(&self, task: &TaskSnapshot) -> DiagnosticsView {
        let Some(jobs) = &self.jobs else {
            return DiagnosticsView {
                status: "off",
                version: None,
                diagnostics: None,
                sample: None,
            };
        };
        let mut states = self
            .states
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let st = states.entry(task.task.clone()).or_default();
        if let Some(d) = &st.done {
            if d.version == task.version {
                return DiagnosticsView {
                    status: "current",
                    version: Some(d.version),
                    diagnostics: Some(Arc::clone(&d.diagnostics)),
                    sample: d.sample,
                };
            }
        }
        if st.requested != Some(task.version) {
            let mut entries: Vec<_> = task.labels.values().collect();
            entries.sort_by_key(|e| e.seq);
            let all = entries.len();
            let picked = sample_evenly(all, self.max_episodes);
            let job = Job {
                task: task.task.clone(),
                version: task.version,
                episodes: picked
                    .iter()
                    .map(|&i| Arc::clone(&entries[i].episode))
                    .collect(),
                sampled_from: (picked.len() < all).then_some(all),
                params: task.stats.task.params,
            };
            let sent = jobs.lock().map(|tx| tx.send(job).is_ok()).unwrap_or(false);
            if sent {
                st.requested = Some(task.version);
            } else {
                tracing::error!("the diagnostics worker is gone; diagnostics stay as they are");
            }
        }
        DiagnosticsView {
            status: if st.done.is_some() {
                "stale"
            } else {
                "pending"
            },
            version: st.done.as_ref().map(|d| d.version),
            diagnostics: st.done.as_ref().map(|d| Arc::clone(&d.diagnostics)),
            sample: st.done.as_ref().and_then(|d| d.sample),
        }
    }
}

/// Positions `0..n` to use when at most `max` may be (0: all): evenly spaced, the first and
/// the last included.
pub fn sample_evenly(n: usize, max: usize) -> Vec<usize> {
    if max == 0 || n <= max {
        return (0..n).collect();
    }
    if max == 1 {
        return vec![0];
    }
    (0..max).map(|i| i * (n - 1) / (max - 1)).collect()
}

/// Runs queued jobs one at a time, newest per task first-come; ends when the cache is dropped.
fn worker(rx: &mpsc::Receiver<Job>, states: &States) {
    while let Ok(first) = rx.recv() {
        // Coalesce: of the jobs waiting now, only the newest version of each task is run.
        let mut batch: Vec<Job> = vec![first];
        while let Ok(j) = rx.try_recv() {
            match batch.iter_mut().find(|b| b.task == j.task) {
                Some(b) if b.version < j.version => *b = j,
                Some(_) => {}
                None => batch.push(j),
            }
        }
        for job in batch {
            let refs: Vec<&Episode> = job.episodes.iter().map(|e| &**e).collect();
            let opts = RunOptions {
                coverage_any: true,
                corpus_version: job.version,
                threads: 1,
                diagnostics: true,
                ..RunOptions::default()
            };
            // A panic in the engine must not end the worker (later versions still get theirs).
            let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                correct_task(
                    &job.task,
                    &refs,
                    &job.params,
                    opts,
                    &crate::correct::AllPairs,
                    &mut |_| {},
                )
            }));
            let Ok(Some(d)) = result.map(|r| r.stats.diagnostics) else {
                tracing::error!(task = job.task, "computing the diagnostics failed");
                continue;
            };
            let mut states = states
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            let st = states.entry(job.task).or_default();
            if st
                .done
                .as_ref()
                .is_none_or(|done| done.version < job.version)
            {
                st.done = Some(Done {
                    version: job.version,
                    diagnostics: Arc::new(d),
                    sample: job.sampled_from.map(|of| (job.episodes.len(), of)),
                });
            }
        }
    }
}
