//! Time limits on request bodies: an *idle* limit (no body bytes for that long while the
//! server waits for them) and a *total* limit (the whole body, from the request's head).
//!
//! A write holds its slot ([`super::limits`]) and, for a recording, a temporary file while
//! its body is read; a client that stops sending would hold both for as long as its
//! connection stays open. The limits are a wrapper around every request body, put around
//! the whole router, so each route's own reading (axum's `Bytes` extractor behind the body
//! limit, the recording stream of [`super::mcap`]) sees a failed read when one passes, gives
//! up, and releases what it holds. The answer is then made 408 `request_timeout` here,
//! whatever error the route made of the failed read, and the connection is closed (its
//! unread rest cannot be told from a next request). A client that is gone sees nothing.
//!
//! Only time spent waiting for the client counts towards the idle limit: the clock starts
//! when a read finds no data, not when the last bytes came, so a route that pauses between
//! reads (writing a chunk to disk) is never blamed for its own pause.

use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, OnceLock};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::{Body, Bytes, HttpBody};
use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, StatusCode, Version};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::Router;
use hyper::body::{Frame, SizeHint};
use tokio::time::{Instant, Sleep};

use super::error::{ApiError, ErrorCode};
use super::AppState;
use crate::config::ServerConfig;

/// The code of the answer to a body that passed a limit.
pub const CODE: &str = "request_timeout";

/// The body limits of `[server]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BodyDeadlines {
    /// `server.body_idle_timeout_secs`.
    pub idle: Duration,
    /// `server.body_timeout_secs`.
    pub total: Duration,
}

impl BodyDeadlines {
    /// The limits the configuration sets.
    pub fn from_config(s: &ServerConfig) -> Self {
        BodyDeadlines {
            idle: Duration::from_secs(s.body_idle_timeout_secs),
            total: Duration::from_secs(s.body_timeout_secs),
        }
    }
}

/// A request body that passed one of its limits, with how far it had come.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BodyTimeout {
    /// No body bytes for `limit` while the server waited for them.
    #[error("no body bytes arrived for {} s (server.body_idle_timeout_secs) after {}; nothing of this request was stored — resend it", .limit.as_secs(), progress(*.received, *.declared))]
    Idle {
        limit: Duration,
        received: u64,
        declared: Option<u64>,
    },
    /// The whole body took longer than `limit`.
    #[error("the body was not received within {} s (server.body_timeout_secs): {} had arrived; nothing of this request was stored — resend it over a faster link, split it, or raise URVC_BODY_TIMEOUT_SECS", .limit.as_secs(), progress(*.received, *.declared))]
    Total {
        limit: Duration,
        received: u64,
        declared: Option<u64>,
    },
}

/// "100 of 50000 bytes" when the length was declared, else "100 bytes".
fn progress(received: u64, declared: Option<u64>) -> String {
    match declared {
        Some(n) => format!("{received} of {n} bytes"),
        None => format!("{received} bytes"),
    }
}

impl BodyTimeout {
    /// The 408 answer.
    pub fn to_api_error(&self) -> ApiError {
        ApiError::new(StatusCode::REQUEST_TIMEOUT, CODE, self.to_string())
    }
}

/// The body timeout behind a body read's error, if that is what it was (a route that reads
/// the stream itself can answer with it).
pub fn cause<'a>(e: &'a (dyn std::error::Error + 'static)) -> Option<&'a BodyTimeout> {
    let mut cur = Some(e);
    while let Some(err) = cur {
        if let Some(t) = err.downcast_ref::<BodyTimeout>() {
            return Some(t);
        }
        cur = err.source();
    }
    None
}

/// Puts the limits around every request body of `app`; `state` counts the 408s for
/// `/metrics`. The outermost layer but the in-flight account, so the limits see the bytes
/// as they come off the connection (before any decompression).
pub fn with_body_deadlines(app: Router, deadlines: BodyDeadlines, state: Arc<AppState>) -> Router {
    app.layer(middleware::from_fn_with_state(
        (deadlines, state),
        limit_body,
    ))
}

async fn limit_body(
    State((deadlines, state)): State<(BodyDeadlines, Arc<AppState>)>,
    req: Request,
    next: Next,
) -> Response {
    // Most requests (every GET) have no body: nothing to wait for, no timers to set.
    if req.body().is_end_stream() {
        return next.run(req).await;
    }
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    let http1 = req.version() <= Version::HTTP_11;
    let what = format!("{} {}", req.method(), req.uri().path());
    let passed = Arc::new(OnceLock::new());
    let req = req.map(|body| {
        Body::new(DeadlineBody::new(
            body,
            deadlines,
            declared,
            Arc::clone(&passed),
        ))
    });
    let answer = next.run(req).await;
    let Some(timeout) = passed.get() else {
        return answer;
    };
    tracing::info!("{what}: {timeout}");
    let routed_408 = answer
        .extensions()
        .get::<ErrorCode>()
        .is_some_and(|c| c.0 == CODE);
    let mut answer = if routed_408 {
        answer
    } else {
        // The route saw a failed read and named it as it does any (400 `bad_body`); the
        // client is owed the reason. CORS headers are kept so a browser can read it.
        state.corpus.telemetry().error(CODE);
        let mut ours = timeout.to_api_error().into_response();
        for (name, value) in answer.headers() {
            if name.as_str().starts_with("access-control-") {
                ours.headers_mut().append(name.clone(), value.clone());
            }
        }
        ours
    };
    if http1 {
        answer
            .headers_mut()
            .insert(header::CONNECTION, HeaderValue::from_static("close"));
    }
    answer
}

/// A request body with the two limits; the first to pass fails the read with
/// [`BodyTimeout`] and is left in `passed` for the layer.
struct DeadlineBody {
    inner: Body,
    deadlines: BodyDeadlines,
    /// When the whole body must have arrived.
    total_at: Instant,
    /// The total limit's timer, set at the first read that has to wait.
    total: Option<Pin<Box<Sleep>>>,
    /// The idle limit's timer, reset at each read that has to wait after bytes came.
    idle: Option<Pin<Box<Sleep>>>,
    /// The last read found no data, and the idle timer runs since then.
    waiting: bool,
    received: u64,
    declared: Option<u64>,
    passed: Arc<OnceLock<BodyTimeout>>,
}

impl DeadlineBody {
    fn new(
        inner: Body,
        deadlines: BodyDeadlines,
        declared: Option<u64>,
        passed: Arc<OnceLock<BodyTimeout>>,
    ) -> Self {
        DeadlineBody {
            inner,
            deadlines,
            total_at: Instant::now() + deadlines.total,
            total: None,
            idle: None,
            waiting: false,
            received: 0,
            declared,
            passed,
        }
    }

    fn fail(&mut self, total: bool) -> Poll<Option<Result<Frame<Bytes>, axum::Error>>> {
        let (limit, received, declared) = (
            if total {
                self.deadlines.total
            } else {
                self.deadlines.idle
            },
            self.received,
            self.declared,
        );
        let timeout = if total {
            BodyTimeout::Total {
                limit,
                received,
                declared,
            }
        } else {
            BodyTimeout::Idle {
                limit,
                received,
                declared,
            }
        };
        let timeout = self.passed.get_or_init(|| timeout).clone();
        // Dropping the connection's body tells hyper to stop reading it.
        self.inner = Body::empty();
        Poll::Ready(Some(Err(axum::Error::new(timeout))))
    }
}

impl HttpBody for DeadlineBody {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        let this = self.get_mut();
        if let Some(t) = this.passed.get() {
            return Poll::Ready(Some(Err(axum::Error::new(t.clone()))));
        }
        match Pin::new(&mut this.inner).poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(data) = frame.data_ref() {
                    this.received += data.len() as u64;
                }
                this.waiting = false;
                // A client that never pauses is bounded too.
                if Instant::now() >= this.total_at {
                    return this.fail(true);
                }
                Poll::Ready(Some(Ok(frame)))
            }
            Poll::Ready(end_or_error) => Poll::Ready(end_or_error),
            Poll::Pending => {
                let total_at = this.total_at;
                let total = this
                    .total
                    .get_or_insert_with(|| Box::pin(tokio::time::sleep_until(total_at)));
                if total.as_mut().poll(cx).is_ready() {
                    return this.fail(true);
                }
                let idle_at = Instant::now() + this.deadlines.idle;
                let idle = match &mut this.idle {
                    Some(idle) => {
                        if !this.waiting {
                            idle.as_mut().reset(idle_at);
                        }
                        idle
                    }
                    None => this
                        .idle
                        .insert(Box::pin(tokio::time::sleep_until(idle_at))),
                };
                this.waiting = true;
                if idle.as_mut().poll(cx).is_ready() {
                    return this.fail(false);
                }
                Poll::Pending
            }
        }
    }

    fn is_end_stream(&self) -> bool {
        self.passed.get().is_none() && self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use http_body_util::BodyExt;

    fn deadlines(idle_ms: u64, total_ms: u64) -> BodyDeadlines {
        BodyDeadlines {
            idle: Duration::from_millis(idle_ms),
            total: Duration::from_millis(total_ms),
        }
    }

    /// A body fed by hand, chunk by chunk.
    struct Fed(tokio::sync::mpsc::Receiver<Bytes>);

    impl HttpBody for Fed {
        type Data = Bytes;
        type Error = std::io::Error;

        fn poll_frame(
            mut self: Pin<&mut Self>,
            cx: &mut Context<'_>,
        ) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
            self.0.poll_recv(cx).map(|c| c.map(|b| Ok(Frame::data(b))))
        }
    }

    /// `(sender, wrapped body of a declared 10 bytes, what passed)`.
    fn fed(
        d: BodyDeadlines,
    ) -> (
        tokio::sync::mpsc::Sender<Bytes>,
        DeadlineBody,
        Arc<OnceLock<BodyTimeout>>,
    ) {
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let passed = Arc::new(OnceLock::new());
        let body = DeadlineBody::new(Body::new(Fed(rx)), d, Some(10), Arc::clone(&passed));
        (tx, body, passed)
    }

    #[tokio::test]
    async fn a_stalled_body_fails_at_the_idle_limit() {
        let (tx, mut body, passed) = fed(deadlines(300, 60_000));
        tx.send(Bytes::from_static(b"{")).await.unwrap();
        let first = body.frame().await.unwrap().unwrap();
        assert_eq!(first.into_data().unwrap(), Bytes::from_static(b"{"));
        let t0 = Instant::now();
        let err = body.frame().await.unwrap().unwrap_err();
        assert!(t0.elapsed() >= Duration::from_millis(300));
        let t = cause(&err).expect("a body timeout").clone();
        assert_eq!(
            t,
            BodyTimeout::Idle {
                limit: Duration::from_millis(300),
                received: 1,
                declared: Some(10)
            }
        );
        assert_eq!(passed.get(), Some(&t));
        assert!(t.to_string().contains("after 1 of 10 bytes"), "{t}");
        assert_eq!(t.to_api_error().status, StatusCode::REQUEST_TIMEOUT);
        drop(tx);
    }

    #[tokio::test]
    async fn steady_bytes_reset_the_idle_limit_until_the_total_passes() {
        let (tx, mut body, passed) = fed(deadlines(1000, 1500));
        let feeder = tokio::spawn(async move {
            loop {
                tokio::time::sleep(Duration::from_millis(100)).await;
                if tx.send(Bytes::from_static(b"x")).await.is_err() {
                    return;
                }
            }
        });
        let t0 = Instant::now();
        let mut got = 0;
        let err = loop {
            match body.frame().await.unwrap() {
                Ok(_) => got += 1,
                Err(e) => break e,
            }
        };
        assert!(t0.elapsed() >= Duration::from_millis(1500));
        assert!(
            matches!(cause(&err), Some(BodyTimeout::Total { received, .. }) if *received == got),
            "{err}"
        );
        assert!(passed.get().is_some());
        feeder.abort();
    }

    #[tokio::test]
    async fn a_complete_body_passes_untouched() {
        let (tx, body, passed) = fed(deadlines(1000, 2000));
        tx.send(Bytes::from_static(b"ab")).await.unwrap();
        drop(tx);
        let all = body.collect().await.unwrap().to_bytes();
        assert_eq!(all, Bytes::from_static(b"ab"));
        assert!(passed.get().is_none());
    }
}
