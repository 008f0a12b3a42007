//! Relabelling what a write changed and publishing the version: corrected labels of the
//! frames whose lists changed, advantages and positives of their episodes, stats, snapshot.

use super::*;

impl Writer {
    pub(super) fn publish(&mut self, touched: &HashSet<String>) -> Result<(), CorpusError> {
        self.on_pool(|w| w.publish_here(touched))
    }

    pub(super) fn publish_here(&mut self, touched: &HashSet<String>) -> Result<(), CorpusError> {
        let t0 = Instant::now();
        let mut stats_took = Duration::ZERO;
        let prev = self.latest();
        let mut tasks = prev.tasks.clone();
        for name in touched {
            match self.tasks.get_mut(name) {
                None => {
                    tasks.remove(name);
                }
                Some(ts) => {
                    // A task the graphs match is labelled with their cap.
                    let params = self
                        .opts
                        .engine
                        .task_params(&self.opts.params, ts.index.is_some());
                    let mut snap =
                        index_while_relabelling(name, ts, &params, self.version, self.opts.threads);
                    snap.stats.vectors = Some(self.opts.vectors);
                    if let Engine::Hnsw { switch_frames, .. } = self.opts.engine {
                        snap.stats.switch_frames = Some(switch_frames);
                        if let Some(ix) = snap.stats.index.as_mut() {
                            ix.switch_frames = Some(switch_frames);
                        }
                    }
                    let t = Instant::now();
                    if let Ok(json) = serde_json::to_string(&snap.stats) {
                        // Derived data: a failure here loses one history row, not an episode.
                        if let Err(e) = self.store.record_stats(name, self.version, &json) {
                            tracing::warn!(task = %name, "stats history not recorded: {e}");
                        }
                    }
                    stats_took += t.elapsed();
                    tasks.insert(name.clone(), Arc::new(snap));
                }
            }
        }
        let t_tasks = t0.elapsed();
        let order: Vec<Arc<EpisodeInfo>> = self.infos.values().cloned().collect();
        let episodes: HashMap<String, Arc<EpisodeInfo>> = order
            .iter()
            .map(|i| (i.episode_id.clone(), Arc::clone(i)))
            .collect();
        let snap = Arc::new(Snapshot {
            version: self.version,
            tasks,
            frames: order.iter().map(|i| i.frames).sum(),
            episodes: Arc::new(episodes),
            order: Arc::new(order),
        });
        let t_snapshot = t0.elapsed();
        publish_snapshot(&self.shared, snap, self.opts.keep_versions);
        tracing::debug!(
            version = self.version,
            tasks_ms = t_tasks.as_secs_f64() * 1e3,
            stats_history_ms = stats_took.as_secs_f64() * 1e3,
            episodes_ms = (t_snapshot - t_tasks).as_secs_f64() * 1e3,
            swap_ms = (t0.elapsed() - t_snapshot).as_secs_f64() * 1e3,
            "published"
        );
        Ok(())
    }
}

/// Relabels a task ([`relabel`]) while the episodes its write added go into the graphs, as
/// two tasks of the writer's threads when it has two (the one that finishes first helps
/// with the other's parallel parts): the labels do not read the graphs, and the graphs do
/// not read the labels (at 2,500 episodes the inserts were ~8 ms of a write and the positive
/// selection and stats ran on one core).
pub(super) fn index_while_relabelling(
    task: &str,
    ts: &mut TaskState,
    params: &Params,
    version: u64,
    threads: usize,
) -> TaskSnapshot {
    if threads <= 1 {
        ts.index_pending();
    }
    let pending = std::mem::take(&mut ts.unindexed);
    let mut snap = match ts.index.take() {
        Some(mut index) if !pending.is_empty() => {
            let members: Vec<(Slot, Arc<Episode>, Arc<[f64]>)> = pending
                .into_iter()
                .filter_map(|s| {
                    let m = ts.members.get(s as usize)?.as_ref()?;
                    Some((s, Arc::clone(&m.episode), Arc::clone(&m.g)))
                })
                .collect();
            let (took, snap) = rayon::join(
                || {
                    let t = Instant::now();
                    for (slot, episode, g) in &members {
                        index.insert_episode(*slot, EpisodeView::of(episode, g), Some(episode));
                    }
                    t.elapsed()
                },
                || relabel(task, ts, params, version, threads),
            );
            tracing::debug!(
                task,
                episodes = members.len(),
                insert_ms = took.as_secs_f64() * 1e3,
                "inserted in the graphs while relabelling"
            );
            ts.index = Some(index);
            snap
        }
        index => {
            ts.index = index;
            relabel(task, ts, params, version, threads)
        }
    };
    snap.stats.engine = Some(if ts.index.is_some() { "hnsw" } else { "exact" }.to_string());
    snap.stats.index = ts.index.as_ref().map(TaskIndex::stats);
    snap
}

/// A frame's recomputed labels.
pub(super) struct FrameUpdate {
    k: u32,
    corrected: f64,
    num_matches: u32,
}

/// Recomputes a task's dirty frames, the advantages of the episodes holding them, the
/// positive ranking and the stats, and returns the task's new snapshot.
pub(super) fn relabel(
    task: &str,
    ts: &mut TaskState,
    params: &Params,
    version: u64,
    threads: usize,
) -> TaskSnapshot {
    let t0 = Instant::now();
    let dirty: Vec<(Slot, Vec<u32>)> = std::mem::take(&mut ts.dirty)
        .into_iter()
        .filter(|(s, _)| ts.members[*s as usize].is_some())
        .map(|(s, mut frames)| {
            frames.sort_unstable();
            frames.dedup();
            (s, frames)
        })
        .collect();
    {
        let kept = &ts.kept;
        let members = &ts.members;
        let vectors = |s: Slot| vectors_of(members, s);
        let compute = |(slot, frames): &(Slot, Vec<u32>)| -> Vec<FrameUpdate> {
            let own = members[*slot as usize]
                .as_ref()
                .map_or(&[][..], |m| &m.g[..]);
            let ids = kept.frame_ids();
            frames
                .iter()
                .map(|&k| {
                    let k_ = k as usize;
                    let Some(rows) = kept.rows(*slot) else {
                        return FrameUpdate {
                            k,
                            corrected: own[k_],
                            num_matches: 0,
                        };
                    };
                    let mut exact = |id| exact_sim(ids, &vectors, (*slot, k_), id);
                    debug_assert!(rows.best_is_exact(k_, &mut exact), "slot {slot} frame {k}");
                    // The list is sorted, so those reaching ρ are a prefix of it. Lists
                    // never hold a deleted episode's entries ([`TaskState::forget`]).
                    let reach = rows.reach(k_, params.rho, &mut exact);
                    let (corrected, n) = corrected_from_ranked(
                        own[k_],
                        reach,
                        params.top_m,
                        rows.ids(k_).map(|id| ids.time_label(id)),
                    );
                    FrameUpdate {
                        k,
                        corrected,
                        num_matches: n as u32,
                    }
                })
                .collect()
        };
        let work: usize = dirty.iter().map(|(_, f)| f.len()).sum();
        // On the writer's threads (see `Writer::pool`) once there is enough to share.
        let updates: Vec<Vec<FrameUpdate>> = if threads > 1 && work >= 512 {
            dirty.par_iter().map(compute).collect()
        } else {
            dirty.iter().map(compute).collect()
        };
        for ((slot, _), up) in dirty.iter().zip(updates) {
            if let Some(m) = ts.members[*slot as usize].as_mut() {
                // Copies of the series only where a published version still shares them.
                let corrected = Arc::make_mut(&mut m.corrected);
                let num_matches = Arc::make_mut(&mut m.num_matches);
                for u in up {
                    corrected[u.k as usize] = u.corrected;
                    num_matches[u.k as usize] = u.num_matches;
                }
                ts.dirty_episodes.insert(*slot);
            }
        }
    }
    let dirty_episodes = std::mem::take(&mut ts.dirty_episodes);
    let kept = &ts.kept;
    let update = |slot: Slot, m: &mut Member| {
        m.advantage = advantage(&m.corrected, params.horizon).into();
        m.sums = metrics::episode_sums(&m.metrics_view(kept.bests(slot)), params);
    };
    if threads > 1 && dirty_episodes.len() >= 64 {
        // Every member is visited to hand the dirty ones out as disjoint borrows.
        ts.members
            .par_iter_mut()
            .enumerate()
            .filter(|(s, _)| dirty_episodes.contains(&(*s as Slot)))
            .for_each(|(s, m)| {
                if let Some(m) = m.as_mut() {
                    update(s as Slot, m);
                }
            });
    } else {
        for &slot in &dirty_episodes {
            if let Some(m) = ts.members[slot as usize].as_mut() {
                update(slot, m);
            }
        }
    }
    let t_frames = t0.elapsed();
    let slots: Vec<Slot> = ts
        .order
        .values()
        .copied()
        .filter(|&s| ts.members[s as usize].is_some())
        .collect();
    let members: Vec<&Member> = slots
        .iter()
        .filter_map(|&s| ts.members[s as usize].as_ref())
        .collect();
    let kept = &ts.kept;
    let advs: Vec<&[f64]> = members.iter().map(|m| &m.advantage[..]).collect();
    let changed: Vec<bool> = slots.iter().map(|s| dirty_episodes.contains(s)).collect();
    let (selection, truth_ranks) = (&mut ts.positive_selection, &mut ts.truth_ranks);
    let mut select = || {
        let t = Instant::now();
        let p = positive_update(&advs, &changed, params.positive_frac, selection);
        (p, t.elapsed())
    };
    let mut aggregate = || {
        let t = Instant::now();
        let sums: Vec<&metrics::EpisodeSums> = members.iter().map(|m| &m.sums).collect();
        let with_truth: Vec<(Slot, &Member)> = slots
            .iter()
            .copied()
            .zip(members.iter().copied())
            .filter(|(_, m)| m.episode.progress_true.is_some())
            .collect();
        let truth_frames: usize = with_truth.iter().map(|(_, m)| m.g.len()).sum();
        // Ranking every frame on every write is O(N log N): past the limit, an even sample
        // of the episodes (the same ones from one write to the next while the task grows
        // slowly).
        let step = truth_frames.div_ceil(GROUND_TRUTH_RANK_FRAMES).max(1);
        let sampled: Vec<(Slot, &Member)> = with_truth.iter().copied().step_by(step).collect();
        let ids: Vec<u64> = sampled.iter().map(|(_, m)| m.seq).collect();
        let views: Vec<metrics::EpisodeView<'_>> = sampled
            .iter()
            .map(|&(s, m)| m.metrics_view(kept.bests(s)))
            .collect();
        let spearmans =
            metrics::global_spearmans_with(&views.iter().collect::<Vec<_>>(), &ids, truth_ranks);
        let stats = metrics::aggregate(task, &sums, &spearmans, params, version);
        (stats, t.elapsed())
    };
    // The positive selection and the stats each read every frame of the task, and neither
    // needs the other: on two threads when the writer has them.
    let ((positive, positive_took), (stats, stats_took)) = if threads > 1 {
        rayon::join(select, aggregate)
    } else {
        (select(), aggregate())
    };
    let t_selected = t0.elapsed();
    // Each episode's positive labels are shared with its member (and so with the versions
    // before) unless this selection changed them; then its labels, in slot order.
    let mut labels = HashMap::with_capacity(slots.len());
    for (&s, p) in slots.iter().zip(positive) {
        let Some(m) = ts.members[s as usize].as_mut() else {
            continue;
        };
        if let Some(p) = p.filter(|p| *m.positive != **p) {
            m.positive = p.into();
        }
        let m = &*m;
        let entry = LabelsEntry {
            labels: Labels {
                episode_id: m.episode.id.clone(),
                task: task.to_string(),
                corpus_version: version,
                frame_index: Arc::clone(&m.frame_index),
                g: Arc::clone(&m.g),
                corrected: Arc::clone(&m.corrected),
                advantage: Arc::clone(&m.advantage),
                positive: Arc::clone(&m.positive),
                num_matches: Arc::clone(&m.num_matches),
            },
            seq: m.seq,
            episode: Arc::clone(&m.episode),
            json: OnceLock::new(),
        };
        labels.insert(m.episode.id.clone(), Arc::new(entry));
    }
    tracing::debug!(
        task,
        version,
        frames_ms = t_frames.as_secs_f64() * 1e3,
        positive_ms = positive_took.as_secs_f64() * 1e3,
        stats_ms = stats_took.as_secs_f64() * 1e3,
        selected_ms = (t_selected - t_frames).as_secs_f64() * 1e3,
        labels_ms = (t0.elapsed() - t_selected).as_secs_f64() * 1e3,
        "relabelled"
    );
    TaskSnapshot {
        task: task.to_string(),
        version,
        labels,
        stats: ServiceStats::of(stats),
    }
}
