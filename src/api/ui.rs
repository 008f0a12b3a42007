//! The dashboard's routes and the export route: thin handlers over published snapshots (and,
//! for an export of a version no longer in memory, over the store read-only).
//!
//! - `GET /v1/export?format=lerobot|openpi|jsonl&task=&version=`: the files of
//!   [`crate::export`] (LeRobot and openpi at dataset resolution); openpi's directory comes
//!   as a tar. `lerobot-dataset` copies a dataset from disk and is the command line's.
//! - `GET /v1/episodes/{id}/frames/{k}/matches`: a frame's representative in every other
//!   episode of its task, computed on demand by SPEC §2's exact definition.
//! - `GET /v1/ui/overview`, `GET /v1/ui/episodes?task=`: what the dashboard shows at a glance
//!   and its episode list (per-episode mean |ĝ − g| and share of negative advantage).
//! - `GET /assets/…`: the dashboard's vendored static files (compiled in).
//! - [`etag_for_json`]: a layer that gives every JSON GET answer without an ETag one (a hash
//!   of its body) and answers 304 to a matching `If-None-Match`.

use std::path::PathBuf;
use std::sync::Arc;

use axum::body::Body;
use axum::extract::{Path, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use serde::Deserialize;

use super::error::ApiError;
use super::AppState;
use crate::corpus::{PastVersion, Snapshot};
use crate::correct::exact::{dot_f64, in_band};
use crate::export::{self, ExportCorpus, ExportError, Format};

use super::Shared;
type QueryResult<T> = Result<Query<T>, axum::extract::rejection::QueryRejection>;

/// The routes of this module (read-only; merged into the service's read routes).
pub fn routes() -> Router<Arc<AppState>> {
    Router::new()
        .route("/v1/export", get(get_export))
        .route("/v1/episodes/{id}/frames/{k}/matches", get(get_matches))
        .route("/v1/ui/overview", get(get_overview))
        .route("/v1/ui/episodes", get(get_episode_summaries))
        .route("/assets/{name}", get(get_asset))
}

/// The vendored static files of the dashboard.
const ASSETS: &[(&str, &str, &[u8])] = &[
    (
        "uPlot.iife.min.js",
        "text/javascript; charset=utf-8",
        include_bytes!("assets/uPlot.iife.min.js"),
    ),
    (
        "uPlot.min.css",
        "text/css; charset=utf-8",
        include_bytes!("assets/uPlot.min.css"),
    ),
    (
        "uPlot.LICENSE",
        "text/plain; charset=utf-8",
        include_bytes!("assets/uPlot.LICENSE"),
    ),
];

async fn get_asset(Path(name): Path<String>) -> Response {
    match ASSETS.iter().find(|(n, _, _)| *n == name) {
        Some((_, ctype, bytes)) => (
            [
                (header::CONTENT_TYPE, HeaderValue::from_static(ctype)),
                (
                    header::CACHE_CONTROL,
                    HeaderValue::from_static("public, max-age=86400"),
                ),
            ],
            *bytes,
        )
            .into_response(),
        None => ApiError::new(
            StatusCode::NOT_FOUND,
            "no_route",
            format!("no asset {name:?}"),
        )
        .into_response(),
    }
}

/// FNV-1a 64 of a body: a stable, cheap ETag.
fn body_tag(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("\"b{h:016x}\"")
}

use super::routes::not_modified as if_none_match;

/// Gives a successful JSON answer to a GET that carries no ETag one (a hash of its body), and
/// turns it into 304 when the request's `If-None-Match` names it. Answers with an ETag of
/// their own (labels, stats) pass through untouched, and so does everything not JSON.
pub async fn etag_for_json(req: Request, next: Next) -> Response {
    let is_get = req.method() == Method::GET;
    let inm: Vec<HeaderValue> = req
        .headers()
        .get_all(header::IF_NONE_MATCH)
        .iter()
        .cloned()
        .collect();
    let r = next.run(req).await;
    let json = r
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/json"));
    if !is_get || r.status() != StatusCode::OK || !json || r.headers().contains_key(header::ETAG) {
        return r;
    }
    let (mut parts, body) = r.into_parts();
    // JSON answers are built in memory already; the limit only guards against surprises.
    let bytes = match axum::body::to_bytes(body, 256 << 20).await {
        Ok(b) => b,
        Err(e) => {
            return ApiError::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                "internal",
                format!("reading the answer: {e}"),
            )
            .into_response()
        }
    };
    let tag = body_tag(&bytes);
    let Ok(value) = HeaderValue::from_str(&tag) else {
        return Response::from_parts(parts, Body::from(bytes));
    };
    let mut headers = HeaderMap::new();
    for v in inm {
        headers.append(header::IF_NONE_MATCH, v);
    }
    if if_none_match(&headers, &tag) {
        return (StatusCode::NOT_MODIFIED, [(header::ETAG, value)]).into_response();
    }
    parts.headers.insert(header::ETAG, value);
    parts
        .headers
        .entry(header::CACHE_CONTROL)
        .or_insert(HeaderValue::from_static("no-cache"));
    Response::from_parts(parts, Body::from(bytes))
}

fn internal(e: impl std::fmt::Display) -> ApiError {
    ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", e.to_string())
}

impl From<ExportError> for ApiError {
    fn from(e: ExportError) -> Self {
        let (status, code) = match &e {
            ExportError::UnknownVersion { .. } => (StatusCode::NOT_FOUND, "unknown_version"),
            ExportError::VersionUnreachable { .. } => (StatusCode::GONE, "version_gone"),
            ExportError::UnknownTask(_) => (StatusCode::NOT_FOUND, "unknown_task"),
            ExportError::UnknownFormat(_) => (StatusCode::BAD_REQUEST, "bad_query"),
            ExportError::NeedsDataset => (StatusCode::BAD_REQUEST, "needs_dataset"),
            ExportError::EpisodeMap(_)
            | ExportError::DuplicateEpisodeIndex { .. }
            | ExportError::OverlappingIndex { .. }
            | ExportError::IndexOutOfRange { .. } => {
                (StatusCode::UNPROCESSABLE_ENTITY, "bad_episode_index")
            }
            ExportError::TooManyRows { .. } => (StatusCode::UNPROCESSABLE_ENTITY, "too_many_rows"),
            ExportError::NoParams { .. } => (StatusCode::CONFLICT, "no_params"),
            ExportError::NotInDataset { .. }
            | ExportError::LengthMismatch { .. }
            | ExportError::Unlabelled { .. }
            | ExportError::Dataset(_) => (StatusCode::UNPROCESSABLE_ENTITY, "bad_dataset"),
            ExportError::Store { .. } | ExportError::Parquet(_) | ExportError::Io { .. } => {
                (StatusCode::INTERNAL_SERVER_ERROR, "export_failed")
            }
        };
        ApiError::new(status, code, e.to_string())
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ExportQuery {
    format: Option<String>,
    task: Option<String>,
    version: Option<u64>,
}

/// Where an export's labels come from: a snapshot in memory, or the store.
enum Source {
    Memory(Arc<Snapshot>),
    Store { oldest_kept: u64 },
}

async fn get_export(State(s): Shared, q: QueryResult<ExportQuery>) -> Result<Response, ApiError> {
    let Query(q) = q.map_err(|e| ApiError::bad_query(e.body_text()))?;
    let format: Format = q
        .format
        .as_deref()
        .ok_or_else(|| {
            ApiError::bad_query("`format` is required: /v1/export?format=lerobot|openpi|jsonl")
        })?
        .parse()?;
    if format == Format::LerobotDataset {
        return Err(ExportError::NeedsDataset.into());
    }
    let latest = s.corpus.latest();
    // An export is the store's recompute (exact, or the deterministic batch hnsw engine), so
    // that a version gives the same file whenever it is asked for; the exact engine's served
    // labels are that recompute, the hnsw engine's may not be (after restarts or deletions),
    // so they are not exported from memory. A task `auto` still matches exactly has the
    // exact engine's labels (and a task never switches back).
    let exact = match s.engine {
        crate::index::EngineKind::Exact => true,
        crate::index::EngineKind::Hnsw => false,
        crate::index::EngineKind::Auto => latest
            .tasks
            .values()
            .filter(|t| q.task.as_deref().is_none_or(|name| name == t.task))
            .all(|t| t.stats.engine.as_deref() == Some("exact")),
    };
    let source = match q.version {
        _ if !exact => match q.version {
            Some(v) if v > latest.version => {
                return Err(ExportError::UnknownVersion {
                    asked: v,
                    latest: latest.version,
                }
                .into())
            }
            _ => Source::Store {
                oldest_kept: latest.version,
            },
        },
        None => Source::Memory(latest),
        Some(v) if v == latest.version => Source::Memory(latest),
        Some(v) => match s.corpus.version(v) {
            PastVersion::Found(snap) => Source::Memory(snap),
            PastVersion::Future => {
                return Err(ExportError::UnknownVersion {
                    asked: v,
                    latest: latest.version,
                }
                .into())
            }
            PastVersion::Gone { oldest_kept } => Source::Store { oldest_kept },
        },
    };
    let dir: PathBuf = s.data_dir.clone();
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let (version, body) = tokio::task::spawn_blocking(move || -> Result<_, ExportError> {
        let corpus = match source {
            Source::Memory(snap) => ExportCorpus::from_snapshot(&snap, q.task.as_deref())?,
            Source::Store { oldest_kept } => {
                let asked = q.version.unwrap_or_default();
                let unreachable = |e: ExportError| match e {
                    ExportError::Store { message, .. } => ExportError::VersionUnreachable {
                        asked,
                        oldest_kept,
                        reason: message,
                    },
                    other => other,
                };
                export::pinned::StoreAtRest::open(&dir)
                    .and_then(|mut st| st.corpus_at(q.version, q.task.as_deref(), threads))
                    .map_err(unreachable)?
            }
        };
        let files = export::render(&corpus, format, None)?;
        let body = if format.is_directory() {
            export::tar(&files).map_err(|e| ExportError::Store {
                dir: dir.display().to_string(),
                message: format!("building the tar: {e}"),
            })?
        } else {
            files.into_iter().next().map(|f| f.1).unwrap_or_default()
        };
        Ok((corpus.corpus_version, body))
    })
    .await
    .map_err(internal)??;
    let (ctype, name) = match format {
        Format::Lerobot => (
            "application/vnd.apache.parquet",
            format!("urvc-progress-v{version}.parquet"),
        ),
        Format::Openpi | Format::LerobotDataset => {
            ("application/x-tar", format!("urvc-openpi-v{version}.tar"))
        }
        Format::Jsonl => (
            "application/x-ndjson",
            format!("urvc-labels-v{version}.jsonl"),
        ),
    };
    let mut r = body.into_response();
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(ctype));
    if let Ok(v) = HeaderValue::from_str(&format!("attachment; filename=\"{name}\"")) {
        h.insert(header::CONTENT_DISPOSITION, v);
    }
    h.insert("x-urvc-corpus-version", HeaderValue::from(version));
    Ok(r)
}

/// A frame's representative in one other episode, by SPEC §2.
#[derive(serde::Serialize)]
struct Representative {
    episode_id: String,
    /// Ingest order of the episode.
    seq: u64,
    /// The representative's stored frame, its original frame index and its time label.
    k: usize,
    frame_index: u64,
    g: f64,
    similarity: f64,
    /// `similarity ≥ ρ`.
    kept: bool,
    /// Kept and within the cap `m`: one of the matches ĝ averages.
    used: bool,
    /// Where its image is served, when the episode came with images.
    thumbnail: String,
}

async fn get_matches(
    State(s): Shared,
    Path((id, k)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    let k: usize = k.parse().map_err(|_| {
        ApiError::bad_query(format!(
            "frame {k:?} is not a frame number (0-based index of a stored frame)"
        ))
    })?;
    let snap = s.corpus.latest();
    let body = tokio::task::spawn_blocking(move || matches_of(&snap, &id, k))
        .await
        .map_err(internal)??;
    Ok((
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        )],
        body,
    )
        .into_response())
}

/// Every other episode's representative of frame `k` of `id`, by the exact definition: the
/// most similar in-band frame (f64 dot products of the stored unit vectors; ties: nearer in
/// time, then earlier frame), kept when its similarity reaches ρ, used when among the `m`
/// most similar kept ones (ties: earlier-ingested episode).
fn matches_of(snap: &Snapshot, id: &str, k: usize) -> Result<Vec<u8>, ApiError> {
    let info = snap
        .episodes
        .get(id)
        .ok_or_else(|| ApiError::not_found(id))?;
    let ts = snap
        .tasks
        .get(&info.task)
        .ok_or_else(|| ApiError::not_found(id))?;
    let entry = ts.labels.get(id).ok_or_else(|| ApiError::not_found(id))?;
    let n = entry.labels.g.len();
    if k >= n {
        return Err(ApiError::new(
            StatusCode::NOT_FOUND,
            "no_frame",
            format!(
                "episode {id:?} has {n} stored frames (0..{}); frame {k} does not exist",
                n.saturating_sub(1)
            ),
        ));
    }
    let p = ts.stats.task.params;
    let gi = entry.labels.g[k];
    let f = entry.episode.frame(k);
    // Rows of episodes held in f16 are widened here, one at a time, without allocating.
    let mut wide = Vec::new();
    let mut reps: Vec<Representative> = Vec::new();
    for other in snap.order.iter() {
        if other.task != info.task || other.episode_id == id {
            continue;
        }
        let Some(oe) = ts.labels.get(&other.episode_id) else {
            continue;
        };
        let g = &oe.labels.g;
        let mut best: Option<(usize, f64, f64)> = None;
        for (j, &gj) in g.iter().enumerate() {
            if !in_band(gj, gi, p.tau) {
                continue;
            }
            let d = oe.episode.dim;
            let row = oe.episode.embeddings.view().slice(j * d..(j + 1) * d);
            let sim = dot_f64(&f, row.f32_in(&mut wide));
            let dg = (gj - gi).abs();
            let better = match best {
                None => true,
                Some((_, bs, bdg)) => sim > bs || (sim == bs && dg < bdg),
            };
            if better {
                best = Some((j, sim, dg));
            }
        }
        if let Some((j, sim, _)) = best {
            reps.push(Representative {
                episode_id: other.episode_id.clone(),
                seq: other.seq,
                k: j,
                frame_index: oe.labels.frame_index[j],
                g: g[j],
                similarity: sim,
                kept: sim >= p.rho,
                used: false,
                thumbnail: format!("/v1/episodes/{}/frames/{j}/thumbnail", other.episode_id),
            });
        }
    }
    // Most similar first; the sort is stable, so ties keep ingest order.
    reps.sort_by(|a, b| b.similarity.total_cmp(&a.similarity));
    // Sorted most similar first, the kept ones (≥ ρ) are a prefix.
    let reach = reps.iter().take_while(|r| r.kept).count();
    let (corrected, used) = crate::correct::matches::corrected_from_ranked(
        gi,
        reach,
        p.top_m,
        reps.iter().map(|r| r.g),
    );
    for r in reps.iter_mut().take(used) {
        r.used = true;
    }
    let body = serde_json::json!({
        "episode_id": id,
        "task": info.task,
        "corpus_version": snap.version,
        "frame": k,
        "frame_index": entry.labels.frame_index[k],
        "g": gi,
        "corrected": entry.labels.corrected[k],
        "corrected_from_matches": corrected,
        "num_matches": used,
        "advantage": entry.labels.advantage[k],
        "positive": entry.labels.positive[k],
        "params": p,
        "definition": "exact: SPEC §2 recomputed on demand from the published corpus version (f64 cosine of the stored unit vectors)",
        "thumbnail": format!("/v1/episodes/{id}/frames/{k}/thumbnail"),
        "representatives": reps,
    });
    serde_json::to_vec(&body).map_err(internal)
}

async fn get_overview(State(s): Shared) -> Result<Response, ApiError> {
    let snap = s.corpus.latest();
    let t = s.corpus.telemetry();
    // Ingest rate from the store's version log: episodes acknowledged in the last minute and
    // the last ten minutes (the log is the durable truth, and survives restarts).
    let state = Arc::clone(&s);
    let rate = tokio::task::spawn_blocking(move || {
        state.history.lock().ok().and_then(|h| ingest_counts(&h))
    })
    .await
    .map_err(internal)?
    .unwrap_or_default();
    let tasks: Vec<serde_json::Value> = snap
        .tasks
        .values()
        .map(|ts| {
            serde_json::json!({
                "task": ts.task, "episodes": ts.stats.task.episodes, "frames": ts.stats.task.frames,
                "version": ts.version, "up_to_date": s.corpus.task_settled(&ts.task),
            })
        })
        .collect();
    let body = serde_json::json!({
        "corpus_version": snap.version,
        "episodes": snap.order.len(),
        "frames": snap.frames,
        "engine": s.engine,
        "queue_depth": t.queue_depth.load(std::sync::atomic::Ordering::Relaxed),
        "episodes_ingested_total": t.episodes_ingested.load(std::sync::atomic::Ordering::Relaxed),
        "ingest_per_min_1m": rate.0,
        "ingest_per_min_10m": rate.1 / 10.0,
        "tasks": tasks,
    });
    Ok(axum::Json(body).into_response())
}

/// Episodes ingested in the last 60 s and the last 600 s.
fn ingest_counts(history: &crate::store::HistoryReader) -> Option<(f64, f64)> {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .ok()?
        .as_millis() as i64;
    let count = |since: i64| {
        history
            .episodes_ingested_since(since)
            .ok()
            .map(|n| n as f64)
    };
    Some((count(now - 60_000)?, count(now - 600_000)?))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SummaryQuery {
    task: String,
}

async fn get_episode_summaries(
    State(s): Shared,
    headers: HeaderMap,
    q: QueryResult<SummaryQuery>,
) -> Result<Response, ApiError> {
    let Query(q) = q.map_err(|e| ApiError::bad_query(e.body_text()))?;
    let snap = s.corpus.latest();
    let ts = snap.tasks.get(&q.task).cloned().ok_or_else(|| {
        ApiError::new(
            StatusCode::NOT_FOUND,
            "unknown_task",
            format!("no episode of task {:?} is stored", q.task),
        )
    })?;
    let etag = format!(
        "\"u{}-{}-{}\"",
        snap.version,
        ts.version,
        u8::from(s.corpus.task_settled(&q.task))
    );
    if if_none_match(&headers, &etag) {
        return Ok((
            StatusCode::NOT_MODIFIED,
            [(
                header::ETAG,
                HeaderValue::from_str(&etag).map_err(internal)?,
            )],
        )
            .into_response());
    }
    let body = tokio::task::spawn_blocking(move || {
        let rows: Vec<serde_json::Value> = snap
            .order
            .iter()
            .filter(|e| e.task == q.task)
            .filter_map(|e| {
                let l = &ts.labels.get(&e.episode_id)?.labels;
                let n = l.g.len().max(1) as f64;
                let mac =
                    l.g.iter()
                        .zip(l.corrected.iter())
                        .map(|(g, c)| (c - g).abs())
                        .sum::<f64>()
                        / n;
                let neg = l.advantage.iter().filter(|&&r| r < -0.02).count() as f64 / n;
                let pos = l.positive.iter().filter(|&&p| p).count() as f64 / n;
                let mm = l.num_matches.iter().map(|&m| f64::from(m)).sum::<f64>() / n;
                Some(serde_json::json!({
                    "episode_id": e.episode_id, "seq": e.seq, "version_added": e.version_added,
                    "frames": e.frames, "mean_abs_correction": mac, "neg_adv_frac": neg,
                    "positive_frac": pos, "mean_matches": mm,
                }))
            })
            .collect();
        serde_json::to_vec(&serde_json::json!({
            "task": ts.task, "corpus_version": snap.version, "task_version": ts.version,
            "episodes": rows,
        }))
    })
    .await
    .map_err(internal)?
    .map_err(internal)?;
    Ok((
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/json"),
            ),
            (
                header::ETAG,
                HeaderValue::from_str(&etag).map_err(internal)?,
            ),
            (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
        ],
        body,
    )
        .into_response())
}
