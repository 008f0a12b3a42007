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
//! - [`model`]: plain data — episodes as they arrive (JSON Lines) and validated, parameters,
//!   labels — and the validation whose errors name the episode, field and frame.
//! - [`correct`]: the UR-VC math, pure and synchronous: the exact engine (blocked faer GEMM
//!   over pairs of episodes), the per-frame match state that grows and shrinks episode by
//!   episode, advantages and positive labels, metrics, and the scaling study.
//! - [`index`]: the `hnsw` engine's band-partitioned hnsw_rs graphs over a PCA projection:
//!   they nominate the episode pairs that the exact pair engine then matches.
//! - [`synth`]: seeded synthetic corpora with known ground-truth progress, for tests, the
//!   demo and benchmarks.
//! - [`config`]: the service's configuration: defaults, `config/urvc.toml`, `URVC_…` env, flags.
//! - [`vectors`]: embeddings held as f32 or, with `engine.vectors = "f16"`, rounded to f16
//!   once where they enter (half the memory; the one place labels change).
//! - [`store`]: durable state — SQLite for episodes, versions and stats history, append-only
//!   vector segments read once at start (reads, not a map: see `store::segment`); fsync
//!   before acknowledgement, orphans trimmed at open.
//! - [`corpus`]: the single writer that applies ingests and deletions incrementally (equal to
//!   the batch engine) and publishes immutable versions that readers never wait for.
//! - [`api`]: the axum HTTP service of SPEC §5 (`urvc serve`), thin over [`corpus`]: routes,
//!   recordings uploaded over HTTP and their thumbnails (`api::mcap`), the background
//!   diagnostics of `/v1/stats` (`api::diagnostics`), the dashboard and its read routes
//!   (`api::ui`).
//! - [`audit`]: `urvc audit`, a stored corpus's served labels against exact ones, sampled.
//! - [`ingest`]: outside data in — MCAP recordings and LeRobot datasets (parquet tables, MP4
//!   videos decoded by FFmpeg's libraries) read into episodes, camera frames embedded by an
//!   ONNX image encoder (SigLIP-2) through ONNX Runtime loaded at run time.
//! - [`export`]: label exports for training pipelines at a stated corpus version, reproducible
//!   from the store alone, at dataset resolution (every frame of each recording): LeRobot's
//!   frame-signal parquet (RA-BC reads it), a relabelled copy of a LeRobot dataset with χ0's
//!   advantage prompts, openpi / χ0 task prompts, JSON Lines.
//!
//! The binary (`src/main.rs`, and `src/cli/` for the commands with a file of their own) is
//! the command line; it is the only place that prints, reads files or turns errors into exit
//! codes.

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
