//! The accept loop: every connection served by hyper with a limit on the time to send a
//! request's head, and a shutdown that cannot be held open.
//!
//! On shutdown the listener closes and every connection is asked to finish: an idle one
//! (kept alive between requests, or fresh and silent) closes at once, one with a request in
//! flight closes after its answer. Whatever is still open after `server.shutdown_grace_secs`
//! is closed, logged with what was cut off, and the service goes on to stop cleanly. A write
//! already handed to the writer is still applied; its client, never answered, retries (a
//! re-POST of a stored episode is a no-op).
//!
//! The header limit is hyper's own (`header_read_timeout`); hyper reads every connection as
//! HTTP/1 first and switches on the HTTP/2 preface, so it also bounds a connection that sends
//! nothing at all, and a kept-alive one between two requests. Body limits are per request,
//! in [`super::timeouts`].

use std::collections::BTreeMap;
use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::{Body, Bytes, HttpBody};
use axum::extract::{Request, State};
use axum::middleware::{self, Next};
use axum::response::Response;
use axum::Router;
use hyper::body::{Frame, SizeHint};
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use hyper_util::service::TowerToHyperService;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::watch;
use tokio::task::JoinSet;

use crate::config::ServerConfig;

/// The connection limits of `[server]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConnectionLimits {
    /// `server.header_timeout_secs`.
    pub header: Duration,
    /// `server.shutdown_grace_secs`.
    pub grace: Duration,
}

impl ConnectionLimits {
    /// The limits the configuration sets.
    pub fn from_config(s: &ServerConfig) -> Self {
        ConnectionLimits {
            header: Duration::from_secs(s.header_timeout_secs),
            grace: Duration::from_secs(s.shutdown_grace_secs),
        }
    }
}

/// The requests in flight (from their head until their answer is sent or dropped), named
/// by method and path, for the log of a shutdown that cuts them off. A `std` mutex: it is
/// held only to insert or remove one entry, never across an await.
#[derive(Debug, Clone, Default)]
pub struct InFlight(Arc<Mutex<Requests>>);

#[derive(Debug, Default)]
struct Requests {
    next: u64,
    open: BTreeMap<u64, String>,
}

/// One request's place in [`InFlight`], given back when dropped.
struct Entry {
    requests: Arc<Mutex<Requests>>,
    id: u64,
}

impl Drop for Entry {
    fn drop(&mut self) {
        let mut r = self.requests.lock().unwrap_or_else(PoisonError::into_inner);
        r.open.remove(&self.id);
    }
}

impl InFlight {
    fn enter(&self, what: String) -> Entry {
        let mut r = self.0.lock().unwrap_or_else(PoisonError::into_inner);
        let id = r.next;
        r.next += 1;
        r.open.insert(id, what);
        Entry {
            requests: Arc::clone(&self.0),
            id,
        }
    }

    /// The requests in flight, oldest first.
    pub fn list(&self) -> Vec<String> {
        let r = self.0.lock().unwrap_or_else(PoisonError::into_inner);
        r.open.values().cloned().collect()
    }

    /// Counts every request of `app` in flight until its answer's last byte is sent (an
    /// export streams for a while after its handler returned). The outermost layer.
    pub fn track(&self, app: Router) -> Router {
        app.layer(middleware::from_fn_with_state(self.clone(), track))
    }
}

async fn track(State(in_flight): State<InFlight>, req: Request, next: Next) -> Response {
    let entry = in_flight.enter(format!("{} {}", req.method(), req.uri().path()));
    next.run(req).await.map(|body| {
        Body::new(Answer {
            body,
            _entry: entry,
        })
    })
}

/// An answer's body that holds its request's [`Entry`] until it is sent or dropped.
struct Answer {
    body: Body,
    _entry: Entry,
}

impl HttpBody for Answer {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        Pin::new(&mut self.get_mut().body).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.body.size_hint()
    }
}

/// Runs hyper's HTTP/2 streams (each on a task of its own, outside its connection's) so that
/// they end too when the grace runs out; HTTP/1 requests run inside their connection's task.
#[derive(Clone)]
struct StreamExecutor {
    cut: watch::Receiver<bool>,
}

impl<F> hyper::rt::Executor<F> for StreamExecutor
where
    F: Future + Send + 'static,
    F::Output: Send + 'static,
{
    fn execute(&self, stream: F) {
        let mut cut = self.cut.clone();
        tokio::spawn(async move {
            tokio::select! {
                _ = stream => {}
                _ = cut.wait_for(|c| *c) => {}
            }
        });
    }
}

/// A connection's socket, noting whether the client has sent anything yet: a connection
/// that has not is idle, and is closed at once at shutdown (hyper itself only closes one
/// that is idle between two requests).
struct Socket {
    stream: TcpStream,
    heard: Arc<AtomicBool>,
}

impl AsyncRead for Socket {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        let before = buf.filled().len();
        let read = Pin::new(&mut this.stream).poll_read(cx, buf);
        if buf.filled().len() > before {
            this.heard.store(true, Ordering::Release);
        }
        read
    }
}

impl AsyncWrite for Socket {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().stream).poll_write(cx, buf)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().stream).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().stream).poll_shutdown(cx)
    }
}

/// The two steps of a shutdown, as every connection task sees them.
#[derive(Clone)]
struct Stop {
    /// Finish the request in flight, then close.
    drain: watch::Receiver<bool>,
    /// Close now.
    cut: watch::Receiver<bool>,
}

/// Serves `app` on `listener` until `shutdown` resolves, then drains the connections for at
/// most `limits.grace` and closes those left. Returns once every connection is closed.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    shutdown: impl Future<Output = ()>,
    limits: ConnectionLimits,
    in_flight: &InFlight,
) {
    let (drain_tx, drain) = watch::channel(false);
    let (cut_tx, cut) = watch::channel(false);
    let stop = Stop { drain, cut };
    let mut builder = auto::Builder::new(StreamExecutor {
        cut: stop.cut.clone(),
    });
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header);
    builder.http2().timer(TokioTimer::new());
    let builder = Arc::new(builder);
    let mut open = JoinSet::new();
    let mut shutdown = std::pin::pin!(shutdown);
    loop {
        tokio::select! {
            () = &mut shutdown => break,
            Some(ended) = open.join_next(), if !open.is_empty() => note_panic(ended),
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => {
                    open.spawn(connection(
                        stream,
                        Arc::clone(&builder),
                        app.clone(),
                        stop.clone(),
                    ));
                }
                Err(e) => accept_failed(e).await,
            },
        }
    }
    drop(listener);
    let _ = drain_tx.send(true);
    while let Some(ended) = open.try_join_next() {
        note_panic(ended);
    }
    if !open.is_empty() {
        tracing::info!(
            connections = open.len(),
            "stopped accepting connections; waiting up to {} s (server.shutdown_grace_secs) for the requests in flight",
            limits.grace.as_secs()
        );
    }
    let drained = tokio::time::timeout(limits.grace, async {
        while let Some(ended) = open.join_next().await {
            note_panic(ended);
        }
    })
    .await;
    if drained.is_err() {
        tracing::warn!(
            connections = open.len(),
            "{}",
            cut_off_summary(open.len(), &in_flight.list(), limits.grace)
        );
        let _ = cut_tx.send(true);
        while let Some(ended) = open.join_next().await {
            note_panic(ended);
        }
    }
}

/// Serves one connection until it ends, or until the shutdown closes it.
async fn connection(
    stream: TcpStream,
    builder: Arc<auto::Builder<StreamExecutor>>,
    app: Router,
    mut stop: Stop,
) {
    let heard = Arc::new(AtomicBool::new(false));
    let socket = Socket {
        stream,
        heard: Arc::clone(&heard),
    };
    let conn = builder.serve_connection(TokioIo::new(socket), TowerToHyperService::new(app));
    let mut conn = std::pin::pin!(conn);
    let mut draining = false;
    loop {
        tokio::select! {
            served = conn.as_mut() => {
                if let Err(e) = served {
                    tracing::debug!("connection closed: {e}");
                }
                return;
            }
            _ = stop.drain.wait_for(|d| *d), if !draining => {
                if !heard.load(Ordering::Acquire) {
                    return;
                }
                conn.as_mut().graceful_shutdown();
                draining = true;
            }
            _ = stop.cut.wait_for(|c| *c) => return,
        }
    }
}

/// The log line of a shutdown whose grace passed: how many connections are closed, and the
/// requests in flight on them by method and path.
fn cut_off_summary(connections: usize, requests: &[String], grace: Duration) -> String {
    let plural =
        |n: usize, one: &str, many: &str| format!("{n} {}", if n == 1 { one } else { many });
    let mut line = format!(
        "shutdown grace of {} s (server.shutdown_grace_secs) passed: closing {} still open; ",
        grace.as_secs(),
        plural(connections, "connection", "connections")
    );
    if requests.is_empty() {
        line.push_str("no request was in flight on them");
    } else {
        line.push_str(&format!(
            "{} cut off: {}",
            plural(requests.len(), "request in flight", "requests in flight"),
            requests.join(", ")
        ));
    }
    let heads = connections.saturating_sub(requests.len());
    if heads > 0 {
        line.push_str(&format!(
            "; {} mid-way through a request head",
            plural(heads, "connection", "connections")
        ));
    }
    line
}

/// A connection task that panicked is logged; the others carry on.
fn note_panic(ended: Result<(), tokio::task::JoinError>) {
    if let Err(e) = ended {
        if e.is_panic() {
            tracing::error!("a connection task panicked: {e}");
        }
    }
}

/// An accept that failed: a connection reset before it was accepted is nothing; anything
/// else (out of file descriptors, most often) is logged, and accepting pauses a second so
/// that closing connections can free some, rather than spinning.
async fn accept_failed(e: io::Error) {
    if matches!(
        e.kind(),
        io::ErrorKind::ConnectionRefused
            | io::ErrorKind::ConnectionAborted
            | io::ErrorKind::ConnectionReset
    ) {
        return;
    }
    tracing::error!("accepting a connection failed: {e}; retrying in 1 s");
    tokio::time::sleep(Duration::from_secs(1)).await;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cut_off_line_names_connections_and_requests() {
        let g = Duration::from_secs(1);
        let line = cut_off_summary(2, &["POST /v1/episodes".to_string()], g);
        assert_eq!(
            line,
            "shutdown grace of 1 s (server.shutdown_grace_secs) passed: closing 2 connections still open; 1 request in flight cut off: POST /v1/episodes; 1 connection mid-way through a request head"
        );
        let line = cut_off_summary(1, &[], g);
        assert!(line.contains("closing 1 connection still open; no request was in flight on them; 1 connection mid-way"), "{line}");
    }

    #[test]
    fn in_flight_entries_leave_when_dropped() {
        let f = InFlight::default();
        let a = f.enter("POST /v1/episodes".into());
        let b = f.enter("GET /v1/export".into());
        assert_eq!(f.list(), ["POST /v1/episodes", "GET /v1/export"]);
        drop(a);
        assert_eq!(f.list(), ["GET /v1/export"]);
        drop(b);
        assert!(f.list().is_empty());
    }
}
