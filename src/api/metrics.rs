//! `/metrics` in the Prometheus text format, written by hand from the corpus's counters:
//! a handful of series does not justify a metrics framework's global registry.

use std::fmt::Write;
use std::sync::atomic::Ordering;
use std::sync::Arc;

use axum::extract::State;
use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};

use super::AppState;

/// Renders every series.
pub async fn render(State(s): State<Arc<AppState>>) -> Response {
    let t = s.corpus.telemetry();
    let snap = s.corpus.latest();
    let mut out = String::with_capacity(2048);
    let mut counter = |name: &str, help: &str, v: u64| {
        let _ = writeln!(
            out,
            "# HELP {name} {help}\n# TYPE {name} counter\n{name} {v}"
        );
    };
    counter(
        "urvc_ingest_requests_total",
        "POST /v1/episodes requests received.",
        t.ingest_requests.load(Ordering::Relaxed),
    );
    counter(
        "urvc_episodes_ingested_total",
        "Episodes stored by ingests.",
        t.episodes_ingested.load(Ordering::Relaxed),
    );
    counter(
        "urvc_episodes_unchanged_total",
        "Identical re-POSTs answered without a change.",
        t.episodes_unchanged.load(Ordering::Relaxed),
    );
    counter(
        "urvc_episodes_deleted_total",
        "Episodes deleted.",
        t.episodes_deleted.load(Ordering::Relaxed),
    );
    let _ = writeln!(
        out,
        "# HELP urvc_errors_total Refused or failed requests by error code.\n# TYPE urvc_errors_total counter"
    );
    if let Ok(errors) = t.errors.lock() {
        for (code, n) in errors.iter() {
            let _ = writeln!(out, "urvc_errors_total{{code=\"{code}\"}} {n}");
        }
    }
    let mut gauge = |name: &str, help: &str, v: String| {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {v}");
    };
    gauge(
        "urvc_queue_depth",
        "Writes queued or in progress.",
        t.queue_depth.load(Ordering::Relaxed).to_string(),
    );
    gauge(
        "urvc_corpus_version",
        "Latest published corpus version.",
        snap.version.to_string(),
    );
    gauge(
        "urvc_corpus_episodes",
        "Stored episodes.",
        snap.order.len().to_string(),
    );
    gauge(
        "urvc_corpus_frames",
        "Stored frames.",
        snap.frames.to_string(),
    );
    gauge(
        "urvc_corpus_tasks",
        "Tasks with at least one episode.",
        snap.tasks.len().to_string(),
    );
    let (cum, sum, count) = t.recompute.read();
    let _ = writeln!(
        out,
        "# HELP urvc_recompute_seconds Time from a write's start to its version's publication (store + matching + labels + stats).\n# TYPE urvc_recompute_seconds histogram"
    );
    for (b, c) in t.recompute.bounds.iter().zip(&cum) {
        let _ = writeln!(out, "urvc_recompute_seconds_bucket{{le=\"{b}\"}} {c}");
    }
    let _ = writeln!(out, "urvc_recompute_seconds_bucket{{le=\"+Inf\"}} {count}");
    let _ = writeln!(out, "urvc_recompute_seconds_sum {sum}");
    let _ = writeln!(out, "urvc_recompute_seconds_count {count}");
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("text/plain; version=0.0.4"),
        )],
        out,
    )
        .into_response()
}
