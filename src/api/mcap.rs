//! Recordings in: `POST /v1/episodes/{id}/mcap` and the frame thumbnails it keeps,
//! `GET /v1/episodes/{id}/frames/{k}/thumbnail`.
//!
//! An upload streams to a private temporary file under the data directory (a recording can be
//! gigabytes; it is never held in memory whole), then [`crate::ingest::episode_from_mcap_with`]
//! reads it memory-mapped on a blocking thread, embedding images with the one shared
//! [`Encoder`], and the episode takes the normal ingest path (durable when answered). The
//! temporary file is removed whatever happens, and leftovers of a killed process are removed
//! at start.
//!
//! Thumbnails are written durably *before* the episode is acknowledged, under a name that
//! carries the episode's content hash ([`crate::store::thumbnails`]); they are served only
//! while the published corpus holds that id with that hash, so a deleted episode's thumbnails
//! are never served, and a sweeper removes their file once the corpus no longer holds them
//! ([`crate::corpus::ThumbnailKeeper`] keeps that account).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Weak};
use std::time::Duration;

use axum::body::Body;
use axum::extract::{Path as UrlPath, RawQuery, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use http_body_util::BodyExt;
use tokio::io::AsyncWriteExt;

use super::error::ApiError;
use super::AppState;
use crate::config::Config;
use crate::corpus::ThumbnailKeeper;
use crate::ingest::thumbnail::thumbnail_jpeg;
use crate::ingest::{episode_from_mcap_with, Encoder, IngestError, McapHooks, McapOptions};
use crate::model::{is_valid_id, validate, Episode};
use crate::store::{content_hash, StoreError};

use super::Shared;

/// The routes of this module: the upload (a write: token required) and the thumbnails.
pub fn routes(state: Arc<AppState>) -> Router<Arc<AppState>> {
    // The upload is a write like the others (token, then a write slot), but has its own body
    // limit (`mcap.max_recording_bytes`), so not the JSON routes' oversize check.
    let writes = Router::new()
        .route("/v1/episodes/{id}/mcap", post(post_mcap))
        .route_layer(middleware::from_fn_with_state(
            Arc::clone(&state),
            super::limits::admit_write,
        ))
        .route_layer(middleware::from_fn_with_state(
            Arc::clone(&state),
            super::auth::require_write_token,
        ));
    let reads = Router::new()
        .route("/v1/episodes/{id}/frames/{k}/thumbnail", get(get_thumbnail))
        .route_layer(middleware::from_fn_with_state(
            state,
            super::auth::require_read_token,
        ));
    writes.merge(reads)
}

/// What the recording routes share: the encoder, the defaults, the temporary directory and
/// the thumbnails with their bookkeeping.
pub struct Recordings {
    /// Loaded once at start and shared by every request (its session is behind a mutex).
    pub encoder: Option<Arc<Encoder>>,
    /// `mcap.max_recording_bytes`.
    pub max_bytes: u64,
    /// Default topics and frame rate (the query parameters override them).
    pub topics: Vec<String>,
    pub fps: f64,
    /// Longest side of thumbnails; 0 keeps none.
    pub thumbnail_size: u32,
    tmp_dir: PathBuf,
    /// The thumbnail files and which of them may be removed.
    pub thumbnails: ThumbnailKeeper,
}

static UPLOADS: AtomicU64 = AtomicU64::new(0);

/// A temporary upload file, removed when dropped.
struct TempFile(PathBuf);

impl Drop for TempFile {
    fn drop(&mut self) {
        if let Err(e) = std::fs::remove_file(&self.0) {
            if e.kind() != std::io::ErrorKind::NotFound {
                tracing::warn!("cannot remove upload {}: {e}", self.0.display());
            }
        }
    }
}

impl Recordings {
    /// Prepares the directories under the data directory and removes the upload leftovers
    /// of an earlier process (the data directory is locked, so no other server uses them).
    pub fn open(config: &Config, encoder: Option<Arc<Encoder>>) -> Result<Self, StoreError> {
        let data_dir = &config.server.data_dir;
        let tmp_dir = data_dir.join("uploads");
        let io = |what: &str, path: &Path, source| StoreError::Io {
            path: path.to_path_buf(),
            what: what.to_string(),
            source,
        };
        if tmp_dir.exists() {
            std::fs::remove_dir_all(&tmp_dir)
                .map_err(|e| io("clearing interrupted uploads in", &tmp_dir, e))?;
        }
        std::fs::create_dir_all(&tmp_dir).map_err(|e| io("creating", &tmp_dir, e))?;
        Ok(Recordings {
            encoder,
            max_bytes: config.mcap.max_recording_bytes,
            topics: config.mcap.topics.clone(),
            fps: config.mcap.fps,
            thumbnail_size: config.mcap.thumbnail_size,
            tmp_dir,
            thumbnails: ThumbnailKeeper::open(data_dir)?,
        })
    }
}

/// Sweeps deleted episodes' thumbnails whenever the corpus version moves. Holds the state
/// weakly, so it never keeps the service (and its writer) alive past shutdown.
pub fn spawn_sweeper(state: &Arc<AppState>) {
    let weak: Weak<AppState> = Arc::downgrade(state);
    tokio::spawn(async move {
        let mut last = None;
        loop {
            tokio::time::sleep(Duration::from_millis(500)).await;
            let Some(s) = weak.upgrade() else { return };
            let version = s.corpus.latest().version;
            if last == Some(version) {
                continue;
            }
            last = Some(version);
            let _ = tokio::task::spawn_blocking(move || {
                s.recordings.thumbnails.sweep(|| s.corpus.latest());
            })
            .await;
        }
    });
}

/// A failed write of the upload file: 507 `storage_full` when the disk is full (the client
/// can free space and retry; nothing was stored), else the server's own 500.
fn io_failure(what: &str, e: std::io::Error) -> ApiError {
    if super::error::is_disk_full(&e) {
        tracing::error!("storage full: {what}: {e}");
        return ApiError::new(
            StatusCode::INSUFFICIENT_STORAGE,
            "storage_full",
            format!("{what}: the disk is full ({e}); nothing of this request was stored — free space and retry"),
        );
    }
    internal(what, e)
}

fn internal(what: &str, e: impl std::fmt::Display) -> ApiError {
    ApiError::new(
        StatusCode::INTERNAL_SERVER_ERROR,
        "internal",
        format!("{what}: {e}"),
    )
}

fn too_large(limit: u64) -> ApiError {
    ApiError::new(
        StatusCode::PAYLOAD_TOO_LARGE,
        "recording_too_large",
        format!("the recording exceeds mcap.max_recording_bytes ({limit} bytes); split the recording, or raise the limit (URVC_MAX_RECORDING_BYTES)"),
    )
}

/// The request's options: the path's id, then `topic` (repeatable), `fps` and `task` from
/// the query over the configured defaults.
fn options(rec: &Recordings, id: &str, query: Option<&str>) -> Result<McapOptions, ApiError> {
    let pairs: Vec<(String, String)> = serde_urlencoded::from_str(query.unwrap_or(""))
        .map_err(|e| ApiError::bad_query(format!("cannot read the query string: {e}")))?;
    let mut opts = McapOptions {
        topics: Vec::new(),
        fps: rec.fps,
        episode_id: Some(id.to_string()),
        ..McapOptions::default()
    };
    for (k, v) in pairs {
        match k.as_str() {
            "topic" => opts.topics.push(v),
            "fps" => {
                opts.fps = v.trim().parse().map_err(|_| {
                    ApiError::bad_query(format!("fps={v:?} is not a number (frames per second of log time; 0 keeps every frame)"))
                })?;
                if !(opts.fps.is_finite() && opts.fps >= 0.0) {
                    return Err(ApiError::bad_query(format!(
                        "fps={v} must be a finite number ≥ 0 (0 keeps every frame)"
                    )));
                }
            }
            "task" => opts.task = Some(v),
            other => {
                return Err(ApiError::bad_query(format!(
                    "unknown query parameter {other:?}; this route takes topic (repeatable), fps and task"
                )))
            }
        }
    }
    if opts.topics.is_empty() {
        opts.topics = rec.topics.clone();
    }
    Ok(opts)
}

/// A refused or failed recording as an answer: 4xx naming the problem when the recording or
/// the request is at fault, 5xx when the server's encoder or disk is.
fn ingest_error(e: IngestError) -> ApiError {
    let status = |bad| {
        if bad {
            StatusCode::UNPROCESSABLE_ENTITY
        } else {
            StatusCode::INTERNAL_SERVER_ERROR
        }
    };
    match e {
        IngestError::Invalid(i) => i.into(),
        IngestError::NoEncoder { topic } => ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "encoder_not_configured",
            format!("topic {topic} holds images, but this server has no image encoder: configure one (an [encoder] section with `model = \"…/encoder.onnx\"` in the config file, or URVC_MODEL) and restart, or upload a recording that carries embeddings"),
        ),
        IngestError::BadOption(m) => ApiError::bad_query(m),
        other => {
            let bad = other.is_bad_input();
            if !bad {
                tracing::error!("recording ingest failed: {other}");
            }
            ApiError::new(status(bad), other.code(), other.to_string())
        }
    }
}

/// Largest body read (and dropped) before answering a request refused on its path or query.
const DRAIN_BYTES: usize = 1 << 20;

/// Answers `err` for a request refused before its body was read, after reading a small body
/// to its end: a server that closes the connection with unread bytes resets it, and a client
/// still sending (one that does not use `Expect: 100-continue`) would see a broken pipe instead
/// of the answer. A large body is not read: it is refused at once.
async fn refuse_early(body: Body, err: ApiError) -> ApiError {
    let drain = axum::body::to_bytes(body, DRAIN_BYTES);
    let _ = tokio::time::timeout(Duration::from_secs(2), drain).await;
    err
}

/// Streams the body to `path`, refusing it past `limit` bytes.
async fn receive(body: Body, path: &Path, limit: u64) -> Result<u64, ApiError> {
    let file = tokio::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
        .await
        .map_err(|e| io_failure("cannot create the upload file", e))?;
    let mut out = tokio::io::BufWriter::with_capacity(1 << 20, file);
    let mut body = body;
    let mut total = 0u64;
    while let Some(frame) = body.frame().await {
        let frame = frame.map_err(|e| {
            // A stalled or too slow upload (server.body_*timeout_secs): 408, and the
            // temporary file goes with the caller's guard.
            if let Some(t) = super::timeouts::cause(&e) {
                return t.to_api_error();
            }
            ApiError::new(
                StatusCode::BAD_REQUEST,
                "bad_body",
                format!("reading the recording failed after {total} bytes: {e}"),
            )
        })?;
        let Ok(data) = frame.into_data() else {
            continue;
        };
        total += data.len() as u64;
        if total > limit {
            return Err(too_large(limit));
        }
        out.write_all(&data)
            .await
            .map_err(|e| io_failure("writing the upload file", e))?;
    }
    out.flush()
        .await
        .map_err(|e| io_failure("writing the upload file", e))?;
    if total == 0 {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "empty_body",
            "the body is empty: send the MCAP recording as the request body",
        ));
    }
    Ok(total)
}

/// The episode read from a recording, with its content hash and whether thumbnails were
/// written for it.
struct Read {
    episode: Episode,
    hash: u64,
    thumbnails: bool,
}

/// Reads the recording (blocking): the episode, and its thumbnails written durably.
fn read_recording(rec: &Recordings, path: &Path, opts: &McapOptions) -> Result<Read, ApiError> {
    let mut jpegs: Vec<Option<Vec<u8>>> = Vec::new();
    let size = rec.thumbnail_size;
    let mut keep = |k: usize, img: &image::RgbImage| {
        if k >= jpegs.len() {
            jpegs.resize(k + 1, None);
        }
        match thumbnail_jpeg(img, size) {
            Ok(j) => jpegs[k] = Some(j),
            Err(e) => tracing::warn!("thumbnail of frame {k} failed: {e}"),
        }
    };
    let hooks = McapHooks {
        progress: &mut |_, _| {},
        frame_image: (size > 0).then_some(&mut keep as &mut dyn FnMut(usize, &image::RgbImage)),
        name: Some("the uploaded recording"),
    };
    let record =
        episode_from_mcap_with(path, opts, rec.encoder.as_deref(), hooks).map_err(ingest_error)?;
    let episode = validate(record)?;
    let hash = content_hash(&episode);
    let jpegs: Option<Vec<Vec<u8>>> = (jpegs.len() == episode.len())
        .then(|| jpegs.into_iter().collect())
        .flatten();
    let thumbnails = jpegs.is_some();
    if let Some(jpegs) = jpegs {
        // 507 storage_full on a full disk, else 500 storage_failed.
        rec.thumbnails
            .write(&episode.id, hash, &jpegs)
            .map_err(ApiError::from)?;
    }
    Ok(Read {
        episode,
        hash,
        thumbnails,
    })
}

async fn post_mcap(
    State(s): Shared,
    UrlPath(id): UrlPath<String>,
    RawQuery(query): RawQuery,
    headers: HeaderMap,
    body: Body,
) -> Result<Response, ApiError> {
    s.corpus
        .telemetry()
        .ingest_requests
        .fetch_add(1, Ordering::Relaxed);
    let limit = s.recordings.max_bytes;
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if declared.is_some_and(|n| n > limit) {
        return Err(too_large(limit));
    }
    let checked = if is_valid_id(&id) {
        options(&s.recordings, &id, query.as_deref())
    } else {
        Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "bad_id",
            format!(
                "episode id {id:?} in the path must be 1–128 characters of A-Z a-z 0-9 . _ : -"
            ),
        ))
    };
    let opts = match checked {
        Ok(o) => o,
        Err(e) => return Err(refuse_early(body, e).await),
    };
    let tmp = TempFile(s.recordings.tmp_dir.join(format!(
        "{}-{}.mcap",
        std::process::id(),
        UPLOADS.fetch_add(1, Ordering::Relaxed)
    )));
    receive(body, &tmp.0, limit).await?;
    // From here on the work runs to its end even if the client goes away, so the thumbnail
    // bookkeeping and the temporary file are always settled.
    let task = tokio::spawn(async move {
        let s2 = Arc::clone(&s);
        let path = tmp.0.clone();
        let read =
            tokio::task::spawn_blocking(move || read_recording(&s2.recordings, &path, &opts))
                .await
                .map_err(|e| internal("reading the recording", e));
        drop(tmp);
        let read = read??;
        let key = (read.episode.id.clone(), read.hash);
        let outcome = s.corpus.ingest(vec![(read.episode, None)]).await;
        if read.thumbnails {
            s.recordings.thumbnails.finish(key, outcome.is_ok());
        }
        let outcome = outcome?;
        let created = outcome.episodes.iter().any(|e| e.status == "created");
        let status = if created {
            StatusCode::CREATED
        } else {
            StatusCode::OK
        };
        Ok::<Response, ApiError>((status, Json(outcome)).into_response())
    });
    task.await
        .map_err(|e| internal("ingesting the recording", e))?
}

async fn get_thumbnail(
    State(s): Shared,
    UrlPath((id, k)): UrlPath<(String, String)>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let snap = s.corpus.latest();
    let info = snap
        .episodes
        .get(&id)
        .ok_or_else(|| ApiError::not_found(&id))?;
    let frame = k
        .parse::<usize>()
        .ok()
        .filter(|&k| k < info.frames)
        .ok_or_else(|| {
            ApiError::new(
                StatusCode::NOT_FOUND,
                "no_frame",
                format!(
                    "episode {id:?} has no stored frame {k:?}: frames are numbered 0..{}",
                    info.frames
                ),
            )
        })?;
    let hash = u64::from_str_radix(&info.content_hash, 16)
        .map_err(|e| internal("the episode's content hash", e))?;
    let etag = format!("\"t{hash:016x}-{frame}\"");
    if super::routes::not_modified(&headers, &etag) {
        return Ok((
            StatusCode::NOT_MODIFIED,
            [(
                header::ETAG,
                HeaderValue::from_str(&etag).map_err(|e| internal("etag", e))?,
            )],
        )
            .into_response());
    }
    let s2 = Arc::clone(&s);
    let id2 = id.clone();
    let jpeg = tokio::task::spawn_blocking(move || s2.recordings.thumbnails.read(&id2, hash, frame))
        .await
        .map_err(|e| internal("reading the thumbnail", e))?
        .map_err(|e| {
            tracing::error!("reading a thumbnail failed: {e}");
            ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "storage_failed", e.to_string())
        })?
        .ok_or_else(|| {
            ApiError::new(
                StatusCode::NOT_FOUND,
                "no_thumbnail",
                format!("episode {id:?} has no thumbnails: only episodes uploaded as image recordings (POST /v1/episodes/{{id}}/mcap, mcap.thumbnail_size > 0) have them"),
            )
        })?;
    Ok((
        [
            (header::CONTENT_TYPE, HeaderValue::from_static("image/jpeg")),
            (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
            (
                header::ETAG,
                HeaderValue::from_str(&etag).map_err(|e| internal("etag", e))?,
            ),
        ],
        jpeg,
    )
        .into_response())
}
