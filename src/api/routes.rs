//! Handlers: each parses its request, calls the corpus, and renders. Reads use the latest
//! published snapshot and never wait on the writer; writes go through the writer's queue.

use std::sync::Arc;

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{DefaultBodyLimit, Path, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use serde::Deserialize;

use super::error::{ApiError, ErrorCode};
use super::AppState;
use crate::corpus::{PastVersion, Snapshot};
use crate::model::{parse_episode, InputError, InputErrorKind};

use super::Shared;

/// The service's routes, with the body limit, write auth and error counting.
pub fn router(state: Arc<AppState>, max_body_bytes: usize) -> Router {
    let writes = Router::new()
        .route("/v1/episodes", axum::routing::post(post_episodes))
        .route("/v1/episodes/{id}", axum::routing::delete(delete_episode))
        .route_layer(middleware::from_fn_with_state(
            Arc::clone(&state),
            super::limits::admit_write,
        ))
        .route_layer(middleware::from_fn_with_state(
            Arc::clone(&state),
            reject_oversize,
        ))
        .route_layer(middleware::from_fn_with_state(
            Arc::clone(&state),
            super::auth::require_write_token,
        ));
    let reads = Router::new()
        .route("/", get(dashboard))
        .route("/healthz", get(healthz))
        .route("/metrics", get(super::metrics::render))
        .route("/v1/episodes", get(list_episodes))
        .route("/v1/episodes/{id}", get(get_episode))
        .route("/v1/episodes/{id}/labels", get(get_labels))
        .route("/v1/stats", get(get_stats))
        .route("/v1/stats/history", get(get_stats_history))
        .merge(super::ui::routes())
        .route("/v1/openapi.json", get(super::openapi::document))
        .route_layer(middleware::from_fn_with_state(
            Arc::clone(&state),
            super::auth::require_read_token,
        ));
    let cors = state.cors_origins.clone();
    let app = writes
        .merge(reads)
        .merge(super::mcap::routes(Arc::clone(&state)))
        .fallback(|| async {
            ApiError::new(
                StatusCode::NOT_FOUND,
                "no_route",
                "no such route; see SPEC §5 for the API",
            )
        })
        .layer(middleware::from_fn_with_state(
            Arc::clone(&state),
            count_errors,
        ))
        .layer(middleware::from_fn(super::ui::etag_for_json))
        .layer(DefaultBodyLimit::max(max_body_bytes))
        // Bodies may come compressed (RFC 9110 §8.4); the body limits count decoded bytes.
        .layer(tower_http::decompression::RequestDecompressionLayer::new())
        .layer(middleware::from_fn(refuse_unknown_encoding))
        .with_state(state);
    super::limits::with_cors(app, &cors)
}

/// The content codings a request body may use (`Content-Encoding`).
const ENCODINGS: [&str; 5] = ["gzip", "deflate", "br", "zstd", "identity"];

/// Refuses a body in a content coding urvc cannot decode with 415 and `Accept-Encoding`
/// (RFC 9110 §15.5.16), rather than reading compressed bytes as JSON; passes the supported
/// ones on, lower-cased, to the decompression layer. Stacked codings are refused too: one
/// is all a client needs.
async fn refuse_unknown_encoding(mut req: Request, next: Next) -> Response {
    let Some(v) = req.headers().get(header::CONTENT_ENCODING) else {
        return next.run(req).await;
    };
    let given = v.to_str().unwrap_or("").trim().to_ascii_lowercase();
    let codings: Vec<&str> = given
        .split(',')
        .map(str::trim)
        .filter(|c| !c.is_empty() && *c != "identity")
        .collect();
    let several = req
        .headers()
        .get_all(header::CONTENT_ENCODING)
        .iter()
        .count()
        > 1;
    match codings.as_slice() {
        [] if !several => {
            req.headers_mut().remove(header::CONTENT_ENCODING);
            next.run(req).await
        }
        [one] if !several && ENCODINGS.contains(one) => {
            if let Ok(h) = HeaderValue::from_str(one) {
                req.headers_mut().insert(header::CONTENT_ENCODING, h);
            }
            next.run(req).await
        }
        _ => {
            let mut r = ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_encoding",
                format!(
                    "Content-Encoding {:?} cannot be decoded: send the body as it is, or in one of {}",
                    v.to_str().unwrap_or("(not text)"),
                    ENCODINGS[..4].join(", ")
                ),
            )
            .into_response();
            r.headers_mut().insert(
                header::ACCEPT_ENCODING,
                HeaderValue::from_static("gzip, deflate, br, zstd"),
            );
            r
        }
    }
}

/// Counts every error response by its code, for `/metrics`.
async fn count_errors(State(s): Shared, req: Request, next: Next) -> Response {
    let r = next.run(req).await;
    if let Some(ErrorCode(code)) = r.extensions().get::<ErrorCode>() {
        s.corpus.telemetry().error(code);
    }
    r
}

fn too_large(limit: usize) -> ApiError {
    ApiError::new(
        StatusCode::PAYLOAD_TOO_LARGE,
        "payload_too_large",
        format!("the request body exceeds server.max_body_bytes ({limit} bytes); split an NDJSON batch, send embeddings as `embeddings_b64` (f16 halves the size), or raise URVC_MAX_BODY_BYTES"),
    )
}

/// Refuses a body whose declared length is over the limit before reading any of it (the
/// body limit layer alone would read up to the limit first, and a client still uploading
/// would not see the answer until it finished).
async fn reject_oversize(State(s): Shared, req: Request, next: Next) -> Response {
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if declared.is_some_and(|n| n > s.max_body_bytes as u64) {
        return too_large(s.max_body_bytes).into_response();
    }
    next.run(req).await
}

fn body_error(r: &BytesRejection, limit: usize) -> ApiError {
    if let Some(t) = super::timeouts::cause(r) {
        return t.to_api_error();
    }
    if r.status() == StatusCode::PAYLOAD_TOO_LARGE {
        too_large(limit)
    } else {
        ApiError::new(r.status(), "bad_body", r.body_text())
    }
}

/// Parses a body: NDJSON (one episode per line) when the content type says so, else one
/// JSON episode. Every line is validated before anything is sent to the writer.
fn parse_body(
    body: &[u8],
    ndjson: bool,
) -> Result<Vec<(crate::model::Episode, Option<usize>)>, ApiError> {
    let text = std::str::from_utf8(body).map_err(|e| {
        ApiError::from(InputError {
            kind: InputErrorKind::BadJson,
            line: None,
            episode: None,
            field: None,
            frame: None,
            message: format!("the body is not UTF-8: {e}"),
        })
    })?;
    if !ndjson {
        return Ok(vec![(parse_episode(text)?, None)]);
    }
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        out.push((
            parse_episode(line).map_err(|e| e.at_line(i + 1))?,
            Some(i + 1),
        ));
    }
    if out.is_empty() {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "empty_body",
            "the NDJSON body holds no episode",
        ));
    }
    Ok(out)
}

async fn post_episodes(
    State(s): Shared,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
    s.corpus
        .telemetry()
        .ingest_requests
        .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let body = body.map_err(|r| body_error(&r, s.max_body_bytes))?;
    let ndjson = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|ct| ct.contains("ndjson") || ct.contains("jsonl"));
    // Decoding and validating a large body is CPU work: keep it off the async workers.
    let episodes = tokio::task::spawn_blocking(move || parse_body(&body, ndjson))
        .await
        .map_err(|e| {
            ApiError::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                "internal",
                format!("parsing failed: {e}"),
            )
        })??;
    let outcome = s.corpus.ingest(episodes).await?;
    let created = outcome.episodes.iter().any(|e| e.status == "created");
    let status = if created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((status, Json(outcome)).into_response())
}

async fn delete_episode(State(s): Shared, Path(id): Path<String>) -> Result<Response, ApiError> {
    let outcome = s.corpus.delete(id).await?;
    Ok(Json(outcome).into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ListQuery {
    offset: Option<usize>,
    limit: Option<usize>,
    task: Option<String>,
}

/// Largest page of `GET /v1/episodes`.
const MAX_PAGE: usize = 1000;

async fn list_episodes(
    State(s): Shared,
    q: Result<Query<ListQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(q) = q.map_err(|e| ApiError::bad_query(e.body_text()))?;
    let snap = s.corpus.latest();
    let offset = q.offset.unwrap_or(0);
    // `limit=0` asks for the count only: no episodes, `total` and `next_offset` as usual.
    let limit = q.limit.unwrap_or(100).min(MAX_PAGE);
    let all: Vec<_> = snap
        .order
        .iter()
        .filter(|e| q.task.as_deref().is_none_or(|t| e.task == t))
        .collect();
    let page: Vec<serde_json::Value> = all
        .iter()
        .skip(offset)
        .take(limit)
        .map(|e| {
            serde_json::json!({
                "episode_id": e.episode_id, "task": e.task, "seq": e.seq,
                "version_added": e.version_added, "frames": e.frames,
            })
        })
        .collect();
    let next = (offset + page.len() < all.len()).then_some(offset + page.len());
    Ok(Json(serde_json::json!({
        "corpus_version": snap.version,
        "total": all.len(),
        "offset": offset,
        "next_offset": next,
        "episodes": page,
    }))
    .into_response())
}

async fn get_episode(State(s): Shared, Path(id): Path<String>) -> Result<Response, ApiError> {
    let snap = s.corpus.latest();
    let info = snap
        .episodes
        .get(&id)
        .ok_or_else(|| ApiError::not_found(&id))?;
    let mut v = serde_json::to_value(&**info).unwrap_or_default();
    v["corpus_version"] = snap.version.into();
    Ok(Json(v).into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LabelsQuery {
    version: Option<u64>,
}

/// Whether `If-None-Match` already names `etag`: any of its entity tags (a list, possibly
/// over several header lines) equal to ours by the weak comparison RFC 9110 §13.1.2
/// prescribes for it (`W/"x"` matches `"x"`), or `*`.
pub(super) fn not_modified(headers: &HeaderMap, etag: &str) -> bool {
    let ours = etag.strip_prefix("W/").unwrap_or(etag);
    headers
        .get_all(header::IF_NONE_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .map(str::trim)
        .any(|t| t == "*" || t.strip_prefix("W/").unwrap_or(t) == ours)
}

fn with_etag(etag: &str, headers: &HeaderMap, body: impl FnOnce() -> Vec<u8>) -> Response {
    let tag = HeaderValue::from_str(etag).unwrap_or(HeaderValue::from_static("\"0\""));
    if not_modified(headers, etag) {
        return (StatusCode::NOT_MODIFIED, [(header::ETAG, tag)]).into_response();
    }
    (
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/json"),
            ),
            (header::ETAG, tag),
            (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
        ],
        body(),
    )
        .into_response()
}

fn pinned(s: &AppState, version: Option<u64>) -> Result<(Arc<Snapshot>, bool), ApiError> {
    let latest = s.corpus.latest();
    match version {
        None => Ok((latest, true)),
        Some(v) if v == latest.version => Ok((latest, true)),
        Some(v) => match s.corpus.version(v) {
            PastVersion::Found(snap) => {
                let is_latest = snap.version == latest.version;
                Ok((snap, is_latest))
            }
            PastVersion::Gone { oldest_kept } => Err(ApiError::new(
                StatusCode::GONE,
                "version_gone",
                format!("corpus version {v} is no longer kept (the oldest kept is {oldest_kept}, the latest {}); read the latest, or raise server.keep_versions", latest.version),
            )),
            PastVersion::Future => Err(ApiError::new(
                StatusCode::NOT_FOUND,
                "unknown_version",
                format!("corpus version {v} does not exist yet (the latest is {})", latest.version),
            )),
        },
    }
}

async fn get_labels(
    State(s): Shared,
    Path(id): Path<String>,
    headers: HeaderMap,
    q: Result<Query<LabelsQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(q) = q.map_err(|e| ApiError::bad_query(e.body_text()))?;
    let (snap, is_latest) = pinned(&s, q.version)?;
    let info = snap.episodes.get(&id).ok_or_else(|| {
        if q.version.is_some() {
            ApiError::new(
                StatusCode::NOT_FOUND,
                "not_found",
                format!("no episode {id:?} in corpus version {}", snap.version),
            )
        } else {
            ApiError::not_found(&id)
        }
    })?;
    let task = snap
        .tasks
        .get(&info.task)
        .ok_or_else(|| ApiError::not_found(&id))?;
    let entry = task
        .labels
        .get(&id)
        .ok_or_else(|| ApiError::not_found(&id))?;
    let up_to_date = is_latest && s.corpus.task_settled(&info.task);
    // Whether labels of this task are worth training on travels with them: the task's
    // verdict (`null` until its diagnostics are computed, or when they are off).
    let diag = s.diagnostics.view(task);
    let informative = diag.diagnostics.as_ref().map(|d| d.informative);
    let etag = format!(
        "\"l{}-{}-{}-{}\"",
        entry.seq,
        task.version,
        u8::from(up_to_date),
        diag.tag()
    );
    Ok(with_etag(&etag, &headers, || {
        // The answer's own fields + the cached labels object without its opening brace.
        let json = entry.json();
        let head = serde_json::json!({
            "up_to_date": up_to_date,
            "informative": informative,
            "diagnostics_status": diag.status,
        })
        .to_string();
        let mut out = Vec::with_capacity(json.len() + head.len());
        out.extend_from_slice(head.trim_end_matches('}').as_bytes());
        out.push(b',');
        out.extend_from_slice(json.get(1..).unwrap_or(b"}"));
        out
    }))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StatsQuery {
    task: Option<String>,
    limit: Option<usize>,
}

async fn get_stats(
    State(s): Shared,
    headers: HeaderMap,
    q: Result<Query<StatsQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(q) = q.map_err(|e| ApiError::bad_query(e.body_text()))?;
    let snap = s.corpus.latest();
    match q.task {
        Some(t) => {
            let task = snap.tasks.get(&t).ok_or_else(|| {
                ApiError::new(
                    StatusCode::NOT_FOUND,
                    "unknown_task",
                    format!("no episode of task {t:?} is stored"),
                )
            })?;
            let up = s.corpus.task_settled(&t);
            let diag = s.diagnostics.view(task);
            let etag = format!("\"s{}-{}-{}\"", task.version, u8::from(up), diag.tag());
            Ok(with_etag(&etag, &headers, || {
                let mut v = serde_json::to_value(&task.stats).unwrap_or_default();
                v["up_to_date"] = up.into();
                diag.annotate(&mut v);
                serde_json::to_vec(&v).unwrap_or_default()
            }))
        }
        None => {
            let diags: Vec<_> = snap.tasks.values().map(|t| s.diagnostics.view(t)).collect();
            let tags = super::diagnostics::DiagnosticsView::combined_tag(&diags);
            let etag = format!("\"a{}-{tags}\"", snap.version);
            Ok(with_etag(&etag, &headers, || {
                let tasks: Vec<_> = snap
                    .tasks
                    .values()
                    .zip(&diags)
                    .map(|(t, d)| {
                        let mut v = serde_json::to_value(&t.stats).unwrap_or_default();
                        d.annotate(&mut v);
                        v
                    })
                    .collect();
                serde_json::to_vec(&serde_json::json!({
                    "corpus_version": snap.version,
                    "tasks": tasks,
                }))
                .unwrap_or_default()
            }))
        }
    }
}

async fn get_stats_history(
    State(s): Shared,
    q: Result<Query<StatsQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(q) = q.map_err(|e| ApiError::bad_query(e.body_text()))?;
    let task = q
        .task
        .ok_or_else(|| ApiError::bad_query("`task` is required: /v1/stats/history?task=NAME"))?;
    let limit = q.limit.unwrap_or(1000).clamp(1, 100_000);
    let s2 = Arc::clone(&s);
    let t2 = task.clone();
    let rows = tokio::task::spawn_blocking(move || {
        let h = s2
            .history
            .lock()
            .map_err(|_| "history reader poisoned".to_string())?;
        if !h.has_task(&t2).map_err(|e| e.to_string())? {
            return Ok(None);
        }
        h.stats_history(&t2, limit)
            .map(Some)
            .map_err(|e| e.to_string())
    })
    .await
    .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", e.to_string()))?
    .map_err(|e: String| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "storage_failed", e))?
    .ok_or_else(|| {
        ApiError::new(
            StatusCode::NOT_FOUND,
            "unknown_task",
            format!("task {task:?} has no history"),
        )
    })?;
    let mut body = format!(
        "{{\"task\":{},\"history\":[",
        serde_json::Value::String(task)
    );
    body.push_str(&rows.join(","));
    body.push_str("]}");
    Ok((
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        )],
        body,
    )
        .into_response())
}

async fn healthz(State(s): Shared) -> Response {
    let snap = s.corpus.latest();
    Json(serde_json::json!({
        "status": "ok",
        "corpus_version": snap.version,
        "episodes": snap.order.len(),
        "frames": snap.frames,
        "uptime_secs": s.started.elapsed().as_secs(),
    }))
    .into_response()
}

async fn dashboard() -> Html<&'static str> {
    Html(include_str!("dashboard.html"))
}
