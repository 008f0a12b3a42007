//! The writer's counters and latency histograms, read by `/metrics`.

use super::*;

/// A fixed-bucket latency histogram (Prometheus-style cumulative buckets at render time).
#[derive(Debug)]
pub struct Histogram {
    pub bounds: &'static [f64],
    counts: Vec<AtomicU64>,
    sum_micros: AtomicU64,
    count: AtomicU64,
}

impl Histogram {
    pub(super) fn new(bounds: &'static [f64]) -> Self {
        Histogram {
            bounds,
            counts: bounds.iter().map(|_| AtomicU64::new(0)).collect(),
            sum_micros: AtomicU64::new(0),
            count: AtomicU64::new(0),
        }
    }

    /// Records one observation in seconds.
    pub fn observe(&self, secs: f64) {
        if let Some(i) = self.bounds.iter().position(|&b| secs <= b) {
            self.counts[i].fetch_add(1, Ordering::Relaxed);
        }
        self.sum_micros
            .fetch_add((secs * 1e6) as u64, Ordering::Relaxed);
        self.count.fetch_add(1, Ordering::Relaxed);
    }

    /// Cumulative counts per bound, the sum in seconds, and the total count.
    pub fn read(&self) -> (Vec<u64>, f64, u64) {
        let mut acc = 0;
        let cum = self
            .counts
            .iter()
            .map(|c| {
                acc += c.load(Ordering::Relaxed);
                acc
            })
            .collect();
        (
            cum,
            self.sum_micros.load(Ordering::Relaxed) as f64 / 1e6,
            self.count.load(Ordering::Relaxed),
        )
    }
}

/// Counters the writer and the HTTP layer update and `/metrics` renders.
#[derive(Debug)]
pub struct Telemetry {
    pub ingest_requests: AtomicU64,
    pub episodes_ingested: AtomicU64,
    pub episodes_unchanged: AtomicU64,
    pub episodes_deleted: AtomicU64,
    /// Writes queued or in progress.
    pub queue_depth: AtomicI64,
    /// Refused or failed requests by error code.
    pub errors: Mutex<BTreeMap<String, u64>>,
    /// Time from a write's start to its version's publication.
    pub recompute: Histogram,
}

impl Default for Telemetry {
    fn default() -> Self {
        Telemetry {
            ingest_requests: AtomicU64::new(0),
            episodes_ingested: AtomicU64::new(0),
            episodes_unchanged: AtomicU64::new(0),
            episodes_deleted: AtomicU64::new(0),
            queue_depth: AtomicI64::new(0),
            errors: Mutex::new(BTreeMap::new()),
            recompute: Histogram::new(&[
                0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
            ]),
        }
    }
}

impl Telemetry {
    /// Counts a refused or failed request under its error code.
    pub fn error(&self, code: &str) {
        if let Ok(mut m) = self.errors.lock() {
            *m.entry(code.to_string()).or_default() += 1;
        }
    }
}
