//! urvc — Unsupervised Robotic Value Correction.
//!
//! Robot demonstrations are labelled with normalized time `g = t/T`, which cannot show a slip
//! and bakes each operator's speed into the label. UR-VC corrects it without training: each
//! frame's corrected progress is the mean time label of its most similar frames in the other
//! episodes of its task, within a band of normalized time and above a similarity threshold.
//! `../shared/SPEC.md` (mirrored in `README.md`) is the contract.
//!
//! # Layout
//!
//! The layers point one way: the data model → the math ([`correct`]) → the index → storage →
//! the writer ([`corpus`]) → HTTP ([`api`]) and exports ([`export`]) → the command line
//! (the binary). [`ingest`] reads outside data into the model and knows nothing above it.
//!
//! - [`model`]: plain data — episodes as they arrive (JSON Lines) and validated, parameters,
//!   labels — and the validation whose errors name the episode, field and frame.
//! - [`vectors`]: embeddings held as f32 or, with `engine.vectors = "f16"`, rounded to f16
//!   once where they enter (half the memory; the one place labels change).
//! - [`correct`]: the UR-VC math, pure and synchronous: bands and views, the exact pair engine
//!   and its kernels, the label rule (`correct::matches::corrected_from_ranked`), the
//!   projection fit, advantages and positive labels, metrics and the one quantile rule,
//!   diagnostics, the scaling study. A batch run takes its pairs from a `PairSource`.
//! - [`index`]: the `hnsw` engine's band-partitioned hnsw_rs graphs over a projection: they
//!   nominate the episode pairs the exact pair engine then matches; the engine type from
//!   configuration to run (`index::engine`), the batch entry points, the agreement with exact.
//! - [`store`]: durable state — SQLite for episodes, versions and stats history, append-only
//!   vector segments read once at start; fsync before acknowledgement, orphans trimmed at
//!   open; the read-only view exports use (`store::at_rest`). No SQL lives outside it.
//! - [`corpus`]: the single writer that applies ingests and deletions incrementally (equal to
//!   the batch engine) and publishes immutable versions that readers never wait for, a file
//!   per stage; and which recorded episodes' thumbnails are kept (`corpus::ThumbnailKeeper`).
//! - [`config`]: the service's configuration: defaults, `config/urvc.toml`, `URVC_…` env, flags.
//! - [`api`]: the axum HTTP service of SPEC §5 (`urvc serve`), thin over [`corpus`]: routes,
//!   recordings uploaded over HTTP and their thumbnails' routes (`api::mcap`), the background
//!   diagnostics of `/v1/stats` (`api::diagnostics`), the dashboard and its read routes
//!   (`api::ui`).
//! - [`export`]: label exports for training pipelines at a stated corpus version, reproducible
//!   from the store alone, at dataset resolution (every frame of each recording): LeRobot's
//!   frame-signal parquet (RA-BC reads it), a relabelled copy of a LeRobot dataset with χ0's
//!   advantage prompts, openpi / χ0 task prompts, JSON Lines.
//! - [`ingest`]: outside data in — MCAP recordings and LeRobot datasets (parquet tables, MP4
//!   videos decoded by FFmpeg's libraries) read into episodes, camera frames embedded by an
//!   ONNX image encoder (SigLIP-2) through ONNX Runtime loaded at run time.
//! - [`audit`]: `urvc audit`, a stored corpus's served labels against exact ones, sampled.
//! - [`synth`]: seeded synthetic corpora with known ground-truth progress, for tests, the
//!   demo and the benchmarks.
//! - [`alloc`]: the allocator's settings both binaries apply.
//!
//! The binary (`src/main.rs`, and `src/cli/`, a file per command group) is the command line;
//! it is the only place that prints, reads files or turns errors into exit codes. The
//! benchmarks are a crate of their own (`bench/`, binary `urvc-bench`) that depends on this
//! one.

pub mod alloc;
pub mod api;
pub mod audit;
pub mod config;
pub mod corpus;
pub mod correct;
pub mod export;
pub mod index;
pub mod ingest;
pub mod model;
pub mod store;
pub mod synth;
#[cfg(test)]
mod testutil;
pub mod vectors;
