//! The labels saved at a clean shutdown, served at once by the next start while the match
//! state is rebuilt behind them.

use super::*;

/// Name of the labels file written at a clean shutdown.
pub(super) const SAVED_LABELS: &str = "labels-at-shutdown.json";

/// What a clean shutdown leaves: the derived labels and stats of its last version.
#[derive(Serialize, serde::Deserialize)]
pub(super) struct SavedLabels {
    corpus_version: u64,
    params: Params,
    /// How the vectors were held (files from before the setting were f32).
    #[serde(default)]
    vectors: Precision,
    /// The engine that computed them; files from before the field do not say, and are not
    /// used (the labels of another engine or other index settings must not be served).
    #[serde(default)]
    engine: Option<Engine>,
    tasks: Vec<SavedTask>,
}

#[derive(Serialize, serde::Deserialize)]
pub(super) struct SavedTask {
    task: String,
    version: u64,
    stats: ServiceStats,
    /// In ingest order.
    labels: Vec<Labels>,
    seqs: Vec<u64>,
}

/// Saves the latest version's labels (write to a temporary file, fsync, rename), so that
/// the next start can serve them before its match state is rebuilt.
pub(super) fn save_labels(
    dir: &std::path::Path,
    snap: &Snapshot,
    params: &Params,
    vectors: Precision,
    engine: Engine,
) -> std::io::Result<()> {
    let tasks = snap
        .tasks
        .values()
        .map(|t| {
            let mut entries: Vec<&Arc<LabelsEntry>> = t.labels.values().collect();
            entries.sort_by_key(|e| e.seq);
            SavedTask {
                task: t.task.clone(),
                version: t.version,
                stats: t.stats.clone(),
                seqs: entries.iter().map(|e| e.seq).collect(),
                labels: entries.into_iter().map(|e| e.labels.clone()).collect(),
            }
        })
        .collect();
    let saved = SavedLabels {
        corpus_version: snap.version,
        params: *params,
        vectors,
        engine: Some(engine),
        tasks,
    };
    let tmp = dir.join(format!("{SAVED_LABELS}.tmp"));
    {
        let f = std::fs::File::create(&tmp)?;
        let mut w = std::io::BufWriter::new(f);
        serde_json::to_writer(&mut w, &saved).map_err(std::io::Error::other)?;
        let f = w.into_inner().map_err(|e| e.into_error())?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, dir.join(SAVED_LABELS))?;
    std::fs::File::open(dir)?.sync_all()
}

/// The saved labels, if they belong to exactly this corpus version and these parameters and
/// cover exactly the stored episodes; else `None` (they are then recomputed).
pub(super) fn load_saved_labels(
    dir: &std::path::Path,
    version: u64,
    opts: &CorpusOptions,
    episodes: &[StoredEpisode],
) -> Option<Snapshot> {
    let text = std::fs::read(dir.join(SAVED_LABELS)).ok()?;
    let saved: SavedLabels = match serde_json::from_slice(&text) {
        Ok(s) => s,
        Err(e) => {
            tracing::warn!("ignoring unreadable {SAVED_LABELS}: {e}");
            return None;
        }
    };
    if saved.corpus_version != version
        || saved.params != opts.params
        || saved.vectors != opts.vectors
    {
        return None;
    }
    if !saved.engine.is_some_and(|e| e.same_state(&opts.engine)) {
        tracing::info!(
            "{SAVED_LABELS} was computed by another engine or other index settings: recomputing"
        );
        return None;
    }
    let infos: BTreeMap<u64, Arc<EpisodeInfo>> = episodes
        .iter()
        .map(|e| (e.seq, Arc::new(info_of(e))))
        .collect();
    let by_seq: HashMap<u64, &StoredEpisode> = episodes.iter().map(|e| (e.seq, e)).collect();
    let mut tasks = BTreeMap::new();
    let mut covered = 0;
    for t in saved.tasks {
        let mut labels = HashMap::new();
        for (l, seq) in t.labels.into_iter().zip(t.seqs) {
            let e = by_seq.get(&seq)?;
            if e.episode.id != l.episode_id || e.episode.len() != l.corrected.len() {
                return None;
            }
            covered += 1;
            labels.insert(
                l.episode_id.clone(),
                Arc::new(LabelsEntry {
                    labels: l,
                    seq,
                    episode: Arc::clone(&e.episode),
                    json: OnceLock::new(),
                }),
            );
        }
        tasks.insert(
            t.task.clone(),
            Arc::new(TaskSnapshot {
                task: t.task,
                version: t.version,
                labels,
                stats: t.stats,
            }),
        );
    }
    if covered != episodes.len() {
        return None;
    }
    let order: Vec<Arc<EpisodeInfo>> = infos.into_values().collect();
    Some(Snapshot {
        version,
        tasks,
        frames: order.iter().map(|i| i.frames).sum(),
        episodes: Arc::new(
            order
                .iter()
                .map(|i| (i.episode_id.clone(), Arc::clone(i)))
                .collect(),
        ),
        order: Arc::new(order),
    })
}
