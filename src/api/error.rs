//! The one error type of the HTTP layer: SPEC §5's `{"error": {"code", "message"}}` with a
//! 4xx status (5xx only for the server's own failures), the code stable for programs and the
//! message naming the field, frame or episode for people.

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;

use crate::corpus::CorpusError;
use crate::model::{InputError, InputErrorKind};
use crate::store::StoreError;

/// A refused or failed request.
#[derive(Debug, Clone)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
    /// Where a refused input was wrong, for programs: `field`, `episode_id`, `line`,
    /// `frame`, each present only when known (the message says the same for people).
    pub at: serde_json::Map<String, serde_json::Value>,
}

/// The error code of a response, left in its extensions for the metrics middleware.
#[derive(Debug, Clone, Copy)]
pub struct ErrorCode(pub &'static str);

impl ApiError {
    /// An error with an explicit status and code.
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        ApiError {
            status,
            code,
            message: message.into(),
            at: serde_json::Map::new(),
        }
    }

    /// 404 for a missing episode.
    pub fn not_found(id: &str) -> Self {
        ApiError::new(
            StatusCode::NOT_FOUND,
            "not_found",
            format!("no episode {id:?} is stored"),
        )
    }

    /// 400 for a bad query parameter.
    pub fn bad_query(message: impl Into<String>) -> Self {
        ApiError::new(StatusCode::BAD_REQUEST, "bad_query", message)
    }
}

impl From<InputError> for ApiError {
    fn from(e: InputError) -> Self {
        // Malformed JSON is a bad request; well-formed JSON that breaks a rule is 422.
        let status = match e.kind {
            InputErrorKind::BadJson => StatusCode::BAD_REQUEST,
            _ => StatusCode::UNPROCESSABLE_ENTITY,
        };
        let mut r = ApiError::new(status, e.kind.as_str(), e.to_string());
        if let Some(f) = &e.field {
            r.at.insert("field".into(), f.as_str().into());
        }
        if let Some(id) = &e.episode {
            r.at.insert("episode_id".into(), id.as_str().into());
        }
        if let Some(l) = e.line {
            r.at.insert("line".into(), l.into());
        }
        if let Some(k) = e.frame {
            r.at.insert("frame".into(), k.into());
        }
        r
    }
}

impl From<CorpusError> for ApiError {
    fn from(e: CorpusError) -> Self {
        match e {
            CorpusError::Input(i) => i.into(),
            CorpusError::Conflict { ref id, .. } => {
                let mut r = ApiError::new(StatusCode::CONFLICT, "conflict", e.to_string());
                r.at.insert("episode_id".into(), id.as_str().into());
                r
            }
            CorpusError::NotFound(id) => ApiError::not_found(&id),
            CorpusError::ShuttingDown => ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "shutting_down",
                "the service is shutting down; retry against the restarted service",
            ),
            CorpusError::Store(s) => s.into(),
            CorpusError::TaskFull { .. } => {
                ApiError::new(StatusCode::INSUFFICIENT_STORAGE, "task_full", e.to_string())
            }
        }
    }
}

impl From<StoreError> for ApiError {
    /// A full disk (or quota) is 507 `storage_full`, which the client can act on by freeing
    /// space and retrying; any other storage failure is the server's own, 500. Either way the
    /// store refused the whole request (vectors are fsynced before the one transaction that
    /// makes an episode visible), so nothing of it was stored.
    fn from(s: StoreError) -> Self {
        if s.is_storage_full() {
            tracing::error!("storage full: {s}");
            return ApiError::new(
                StatusCode::INSUFFICIENT_STORAGE,
                "storage_full",
                format!(
                    "the disk holding the data directory is full ({s}); nothing of this request was stored — free space on it and retry"
                ),
            );
        }
        tracing::error!("storage failure: {s}");
        ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "storage_failed",
            format!("{s}; nothing of this request was acknowledged"),
        )
    }
}

/// Whether an I/O error means the file system ran out of space or quota.
pub fn is_disk_full(e: &std::io::Error) -> bool {
    crate::store::is_disk_full(e)
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut error = self.at;
        error.insert("code".into(), self.code.into());
        error.insert("message".into(), self.message.into());
        let body = serde_json::json!({ "error": error });
        let mut r = (self.status, Json(body)).into_response();
        r.extensions_mut().insert(ErrorCode(self.code));
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A task past its 31-bit frame ids is 507 `task_full`, naming the task and the count,
    /// and saying that nothing was stored (the corpus refuses before the store is touched).
    /// The corpus's own check is `kept::frames_fit`, tested at its boundary; reaching it over
    /// HTTP would take 2^31 frames.
    #[test]
    fn a_full_task_is_507_task_full_naming_the_task() {
        let e = ApiError::from(CorpusError::TaskFull {
            task: "pick".into(),
            frames: 1 << 31,
        });
        assert_eq!(e.status, StatusCode::INSUFFICIENT_STORAGE);
        assert_eq!(e.code, "task_full");
        assert!(
            e.message
                .starts_with("task \"pick\" would hold 2147483648 frames"),
            "{}",
            e.message
        );
        assert!(
            e.message.contains("nothing of it was stored"),
            "{}",
            e.message
        );
    }
}
