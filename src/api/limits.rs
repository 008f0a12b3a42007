//! Admission of writes and CORS.
//!
//! A write holds a slot from the moment its headers are accepted until it is answered (or
//! its client goes away): while its body is read, parsed, queued for the writer and applied.
//! Counting here rather than in the writer's queue alone also bounds the memory of bodies
//! being read. Past `server.max_queued_writes` a write is answered 503 with `Retry-After`
//! before any of its body is read, so nothing of it is stored. The writer's own queue depth
//! is checked too: jobs whose clients left stay queued and still count.

use std::sync::atomic::{AtomicUsize, Ordering};

use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::Router;
use tower_http::cors::{AllowOrigin, CorsLayer};

use super::error::ApiError;
use super::Shared;

/// Seconds a refused write is told to wait.
pub const RETRY_AFTER_SECS: u64 = 1;

/// The write slots.
#[derive(Debug)]
pub struct WriteAdmission {
    max: usize,
    in_flight: AtomicUsize,
}

impl WriteAdmission {
    /// At most `max` writes at once.
    pub fn new(max: usize) -> Self {
        WriteAdmission {
            max,
            in_flight: AtomicUsize::new(0),
        }
    }

    /// A slot, or `None` when all are taken.
    fn try_acquire(&self, writer_queue: i64) -> Option<Slot<'_>> {
        let before = self.in_flight.fetch_add(1, Ordering::AcqRel);
        let slot = Slot(self);
        let queue_full = usize::try_from(writer_queue).is_ok_and(|q| q >= self.max);
        (before < self.max && !queue_full).then_some(slot)
    }

    /// Writes holding a slot now.
    pub fn in_flight(&self) -> usize {
        self.in_flight.load(Ordering::Acquire)
    }
}

/// A held slot, given back when dropped (also when the request future is dropped).
struct Slot<'a>(&'a WriteAdmission);

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        self.0.in_flight.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Refuses a write with 503 + `Retry-After` when no slot is free.
pub async fn admit_write(State(s): Shared, req: Request, next: Next) -> Response {
    let queue = s.corpus.telemetry().queue_depth.load(Ordering::Relaxed);
    let Some(_slot) = s.writes.try_acquire(queue) else {
        let mut r = ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "overloaded",
            format!(
                "{} writes are already in progress (server.max_queued_writes); nothing of this request was stored — retry after {RETRY_AFTER_SECS} s",
                s.writes.max
            ),
        )
        .into_response();
        r.headers_mut()
            .insert(header::RETRY_AFTER, HeaderValue::from(RETRY_AFTER_SECS));
        return r;
    };
    next.run(req).await
}

/// Adds CORS for `origins` (`"*"`: any); with none configured the router is returned as
/// it is and no response carries a CORS header. Origins were checked by the config.
pub fn with_cors(app: Router, origins: &[String]) -> Router {
    if origins.is_empty() {
        return app;
    }
    let allow = if origins.iter().any(|o| o == "*") {
        AllowOrigin::any()
    } else {
        AllowOrigin::list(origins.iter().filter_map(|o| HeaderValue::from_str(o).ok()))
    };
    app.layer(
        CorsLayer::new()
            .allow_origin(allow)
            .allow_methods([Method::GET, Method::POST, Method::DELETE])
            .allow_headers([
                header::AUTHORIZATION,
                header::CONTENT_TYPE,
                header::IF_NONE_MATCH,
            ])
            .expose_headers([header::ETAG, header::RETRY_AFTER]),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slots_are_bounded_and_given_back() {
        let a = WriteAdmission::new(2);
        let s1 = a.try_acquire(0);
        let s2 = a.try_acquire(0);
        assert!(s1.is_some() && s2.is_some());
        assert!(a.try_acquire(0).is_none());
        assert_eq!(a.in_flight(), 2);
        drop(s1);
        assert!(a.try_acquire(0).is_some());
        assert_eq!(a.in_flight(), 1);
        // A writer queue at the cap refuses even with free slots.
        assert!(a.try_acquire(2).is_none());
        drop(s2);
        assert_eq!(a.in_flight(), 0);
    }
}
