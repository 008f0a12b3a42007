//! The writer's life: its thread pool, its loop over queued jobs, and the admission of each
//! write (validation, conflicts, capacity) before it touches the match state.

use super::*;

impl Writer {
    pub(super) fn new(
        store: Store,
        opts: CorpusOptions,
        version: u64,
        shared: Arc<Shared>,
    ) -> Result<Self, CorpusError> {
        let pool = if opts.threads > 1 {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(opts.threads)
                .thread_name(|i| format!("urvc-match-{i}"))
                .build()
                .map_err(|e| {
                    CorpusError::Store(StoreError::Io {
                        path: "urvc-match".into(),
                        what: "starting the writer's threads".into(),
                        source: std::io::Error::other(e),
                    })
                })?;
            Some(Arc::new(pool))
        } else {
            None
        };
        Ok(Writer {
            store,
            mp: MatchParams {
                // A task the graphs will match is capped from its switch on: its lists are
                // then cut to their best, which needs every kept similarity exact even while
                // the task is uncapped (`auto`). The labels do not depend on it.
                exact_scores: opts.engine.switched_cap(&opts.params).is_some(),
                ..MatchParams::for_params(&opts.params, false)
            },
            opts,
            version,
            tasks: BTreeMap::new(),
            by_id: HashMap::new(),
            task_dim: HashMap::new(),
            infos: BTreeMap::new(),
            shared,
            scratch: Vec::new(),
            checkpointed: 0,
            pool,
        })
    }

    pub(super) fn on_pool<R: Send>(&mut self, op: impl FnOnce(&mut Self) -> R + Send) -> R {
        match self.pool.clone() {
            Some(pool) => pool.install(|| op(self)),
            None => op(self),
        }
    }

    pub(super) fn checkpoint(&mut self) {
        for ts in self.tasks.values_mut() {
            ts.index_pending();
        }
        let t = Instant::now();
        match checkpoint::save(self) {
            Ok(Some(dir)) => {
                self.checkpointed = self.version;
                tracing::info!(
                    version = self.version,
                    dir = %dir.display(),
                    secs = format!("{:.3}", t.elapsed().as_secs_f64()),
                    "index checkpoint written"
                );
            }
            Ok(None) => self.checkpointed = self.version,
            Err(e) => {
                // Not retried at every write: the next attempt is a period later.
                self.checkpointed = self.version;
                tracing::warn!("index checkpoint not written: {e}");
            }
        }
    }

    pub(super) fn observe_recompute(&self, t0: Instant) {
        self.shared
            .telemetry
            .recompute
            .observe(t0.elapsed().as_secs_f64());
    }

    pub(super) fn run(mut self, rx: mpsc::Receiver<Job>) {
        // Ends when every handle is gone: the HTTP server has stopped and drained, so the
        // write in progress and every queued one are finished first.
        for job in rx {
            let t0 = Instant::now();
            match job {
                Job::Ingest {
                    episodes,
                    reply,
                    pending,
                } => {
                    let r = self.ingest(episodes);
                    if r.is_ok() {
                        self.observe_recompute(t0);
                    }
                    drop(pending);
                    let _ = reply.send(r);
                }
                Job::Delete { id, reply, pending } => {
                    let r = self.delete(&id);
                    if r.is_ok() {
                        self.observe_recompute(t0);
                    }
                    drop(pending);
                    let _ = reply.send(r);
                }
            }
            let every = self.opts.checkpoint_every;
            if every > 0 && self.version >= self.checkpointed + every {
                self.checkpoint();
            }
        }
        if self.version != self.checkpointed {
            self.checkpoint();
        }
        let latest = self.latest();
        match save_labels(
            self.store.dir(),
            &latest,
            &self.opts.params,
            self.opts.vectors,
            self.opts.engine,
        ) {
            Ok(()) => tracing::info!(
                version = self.version,
                "writer stopped: every write is flushed, labels saved for a fast restart"
            ),
            Err(e) => tracing::warn!(
                "writer stopped; labels not saved ({e}): the next start recomputes them"
            ),
        }
    }

    pub(super) fn ingest(
        &mut self,
        episodes: Vec<(Episode, Option<usize>)>,
    ) -> Result<IngestOutcome, CorpusError> {
        let at = |e: InputError, line: Option<usize>| match line {
            Some(l) => e.at_line(l),
            None => e,
        };
        // Held (and stored, hashed and compared) as the corpus holds them.
        let p = self.opts.vectors;
        let episodes: Vec<(Episode, Option<usize>)> = episodes
            .into_iter()
            .map(|(e, line)| (e.with_precision(p), line))
            .collect();
        // Check everything before anything is stored: the request is all-or-nothing.
        let mut task_dim = self.task_dim.clone();
        let mut seen: HashMap<&str, Option<usize>> = HashMap::new();
        let mut outcome = Vec::with_capacity(episodes.len());
        let mut fresh: Vec<(usize, u64)> = Vec::new();
        // Frames each task would hold with the request's new episodes.
        let mut task_frames: HashMap<&str, usize> = HashMap::new();
        // The LeRobot places taken in each task the request adds to (built on first need).
        let mut places: HashMap<&str, DatasetPlaces> = HashMap::new();
        for (i, (e, line)) in episodes.iter().enumerate() {
            if let Some(first) = seen.insert(&e.id, *line) {
                let where_ = first.map_or(String::new(), |l| format!("; first seen on line {l}"));
                return Err(CorpusError::Input(at(
                    InputError {
                        kind: InputErrorKind::DuplicateEpisode,
                        line: None,
                        episode: Some(e.id.clone()),
                        field: Some("episode_id".into()),
                        frame: None,
                        message: format!("duplicate episode_id in one request{where_}"),
                    },
                    *line,
                )));
            }
            let hash = content_hash(e);
            if let Some((task, slot)) = self.by_id.get(&e.id) {
                let m = self.tasks[task].members[*slot as usize]
                    .as_ref()
                    .ok_or_else(|| CorpusError::NotFound(e.id.clone()))?;
                if m.episode.same_content(e) {
                    outcome.push(IngestedEpisode {
                        episode_id: e.id.clone(),
                        status: "unchanged",
                        corpus_version: m.info.version_added,
                    });
                    continue;
                }
                return Err(CorpusError::Conflict {
                    id: e.id.clone(),
                    version: m.info.version_added,
                });
            }
            check_task_dim(&mut task_dim, e).map_err(|err| CorpusError::Input(at(err, *line)))?;
            if e.lerobot_index().is_some() || e.dataset_indices().is_some() {
                let task_places = places
                    .entry(&e.task)
                    .or_insert_with(|| DatasetPlaces::of(self.tasks.get(&e.task)));
                task_places
                    .admit(e)
                    .map_err(|err| CorpusError::Input(at(err, *line)))?;
            }
            let held = task_frames
                .entry(&e.task)
                .or_insert_with(|| self.tasks.get(&e.task).map_or(0, |t| t.kept.frames()));
            if !kept::frames_fit(*held, e.len()) {
                return Err(CorpusError::TaskFull {
                    task: e.task.clone(),
                    frames: held.saturating_add(e.len()),
                });
            }
            *held += e.len();
            fresh.push((i, hash));
            outcome.push(IngestedEpisode {
                episode_id: e.id.clone(),
                status: "created",
                corpus_version: 0,
            });
        }
        self.shared
            .telemetry
            .episodes_unchanged
            .fetch_add((episodes.len() - fresh.len()) as u64, Ordering::Relaxed);
        if fresh.is_empty() {
            let v = outcome
                .iter()
                .map(|o| o.corpus_version)
                .max()
                .unwrap_or(self.version);
            return Ok(IngestOutcome {
                corpus_version: v,
                episodes: outcome,
            });
        }
        let version = self.version + 1;
        let batch: Vec<(&Episode, u64)> = fresh.iter().map(|&(i, h)| (&episodes[i].0, h)).collect();
        let t0 = Instant::now();
        let seqs = self.store.ingest(&batch, version)?;
        let t_store = t0.elapsed();
        // Durable from here on; the in-memory state follows.
        self.version = version;
        self.task_dim = task_dim;
        let mut touched = HashSet::new();
        let mut episodes: Vec<Option<Episode>> =
            episodes.into_iter().map(|(e, _)| Some(e)).collect();
        for (&(i, hash), seq) in fresh.iter().zip(seqs) {
            let Some(episode) = episodes[i].take() else {
                continue;
            };
            touched.insert(episode.task.clone());
            self.add(StoredEpisode {
                seq,
                version_added: version,
                content_hash: hash,
                episode: Arc::new(episode),
            });
        }
        for o in &mut outcome {
            if o.status == "created" {
                o.corpus_version = version;
            }
        }
        self.shared
            .telemetry
            .episodes_ingested
            .fetch_add(fresh.len() as u64, Ordering::Relaxed);
        let t_match = t0.elapsed();
        self.publish(&touched)?;
        tracing::debug!(
            version,
            episodes = fresh.len(),
            store_ms = t_store.as_secs_f64() * 1e3,
            match_ms = (t_match - t_store).as_secs_f64() * 1e3,
            label_ms = (t0.elapsed() - t_match).as_secs_f64() * 1e3,
            "ingest applied"
        );
        Ok(IngestOutcome {
            corpus_version: version,
            episodes: outcome,
        })
    }

    pub(super) fn delete(&mut self, id: &str) -> Result<DeleteOutcome, CorpusError> {
        let Some((task, slot)) = self.by_id.get(id).cloned() else {
            return Err(CorpusError::NotFound(id.to_string()));
        };
        let version = self.version + 1;
        if !self.store.delete(id, version)? {
            return Err(CorpusError::NotFound(id.to_string()));
        }
        self.version = version;
        self.by_id.remove(id);
        let ts = self.tasks.entry(task.clone()).or_default();
        ts.poll_rebuilds();
        if let Some(m) = ts.forget(slot) {
            self.infos.remove(&m.seq);
        }
        if ts.order.is_empty() {
            self.tasks.remove(&task);
            self.task_dim.remove(&task);
        }
        self.shared
            .telemetry
            .episodes_deleted
            .fetch_add(1, Ordering::Relaxed);
        let touched = HashSet::from([task]);
        self.publish(&touched)?;
        Ok(DeleteOutcome {
            episode_id: id.to_string(),
            corpus_version: version,
        })
    }

    pub(super) fn latest(&self) -> Arc<Snapshot> {
        match self.shared.versions.read() {
            Ok(v) => Arc::clone(&v.latest),
            Err(p) => Arc::clone(&p.into_inner().latest),
        }
    }
}

/// The LeRobot places of a task's episodes: which `meta.episode_index` each holds and which
/// dataset indices its frames take. An export writes one row per (episode_index, dataset
/// index), so a second episode at a taken place could never be exported; it is refused at
/// ingest, naming the episode that holds the place.
struct DatasetPlaces {
    by_index: HashMap<u64, String>,
    /// Start of each episode's dataset indices → (end, episode id).
    ranges: BTreeMap<u64, (u64, String)>,
}

impl DatasetPlaces {
    fn of(task: Option<&TaskState>) -> Self {
        let mut p = DatasetPlaces {
            by_index: HashMap::new(),
            ranges: BTreeMap::new(),
        };
        for m in task.into_iter().flat_map(|t| t.members.iter().flatten()) {
            // Stores written before these checks may hold clashes: the first one keeps
            // the place, as the export would refuse the second anyway.
            let _ = p.admit(&m.episode);
        }
        p
    }

    /// Takes `e`'s places, or says which episode holds one of them.
    fn admit(&mut self, e: &Episode) -> Result<(), InputError> {
        if let Some(i) = e.lerobot_index() {
            if let Some(holder) = self.by_index.get(&i) {
                return Err(InputError::new(
                    InputErrorKind::EpisodeIndexTaken,
                    format!(
                        "is {i}, which episode {holder:?} of task {:?} already has: a LeRobot export could not write both; give each episode of a dataset its own episode_index, or put the other dataset under another task",
                        e.task
                    ),
                )
                .episode(&e.id)
                .field("meta.episode_index"));
            }
        }
        if let Some(r) = e.dataset_indices() {
            let before = self.ranges.range(..r.end).next_back();
            if let Some((&from, (end, holder))) = before.filter(|(_, (end, _))| *end > r.start) {
                return Err(InputError::new(
                    InputErrorKind::DatasetIndexOverlap,
                    format!(
                        "gives this episode's {} frames the dataset indices {}..{}, which overlap {}..{end} of episode {holder:?} of task {:?}: a LeRobot export could not write both",
                        e.num_frames, r.start, r.end, from, e.task
                    ),
                )
                .episode(&e.id)
                .field("meta.dataset_from_index"));
            }
            self.ranges.insert(r.start, (r.end, e.id.clone()));
        }
        if let Some(i) = e.lerobot_index() {
            self.by_index.insert(i, e.id.clone());
        }
        Ok(())
    }
}
