//! The encoder flags `urvc embed` and `urvc import` share, and the encoder they load.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use urvc::ingest::{Encoder, EncoderConfig, EncoderError};

use super::BadInput;

/// The ONNX image encoder and how it runs.
#[derive(Args)]
pub struct EncoderArgs {
    /// The ONNX image encoder (a SigLIP-2 vision tower; see README). Not needed for
    /// precomputed embeddings.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Encoder settings as TOML (the README's encoder config keys); flags override it.
    #[arg(long)]
    pub encoder_config: Option<PathBuf>,
    /// The ONNX Runtime shared library (libonnxruntime.so.1.32.0).
    #[arg(long, env = "ORT_DYLIB_PATH")]
    pub ort_lib: Option<PathBuf>,
    /// Images per encoder call.
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// ONNX Runtime intra-op threads (0: one per core).
    #[arg(long)]
    pub threads: Option<usize>,
}

impl EncoderArgs {
    /// The encoder these flags name: `--encoder-config`, with `--model` over its model,
    /// else `fallback` (a service config's `[encoder]`), with the other flags over either;
    /// `None` when nothing names a model. A missing or unusable model or library is bad
    /// input (exit 2), naming the file.
    pub fn load(&self, fallback: Option<EncoderConfig>) -> Result<Option<Encoder>> {
        let mut cfg = match &self.encoder_config {
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|e| {
                    BadInput(format!("cannot read --encoder-config {}: {e}", p.display()))
                })?;
                Some(
                    toml::from_str::<EncoderConfig>(&text)
                        .map_err(|e| BadInput(format!("--encoder-config {}: {e}", p.display())))?,
                )
            }
            None => None,
        };
        if let Some(m) = &self.model {
            match &mut cfg {
                Some(c) => c.model = m.clone(),
                None => cfg = Some(EncoderConfig::new(m)),
            }
        }
        let Some(mut c) = cfg.or(fallback) else {
            return Ok(None);
        };
        if self.ort_lib.is_some() {
            c.ort_lib = self.ort_lib.clone();
        }
        if let Some(b) = self.batch_size {
            c.batch_size = b;
        }
        if let Some(t) = self.threads {
            c.intra_threads = t;
        }
        Encoder::load(&c).map(Some).map_err(bad_encoder)
    }
}

/// An encoder error as the command line reports it: a failed run is a failure (exit 1),
/// anything about the files given is bad input (exit 2).
pub fn bad_encoder(e: EncoderError) -> anyhow::Error {
    match e {
        EncoderError::Run { .. } => anyhow::Error::new(e),
        other => BadInput(other.to_string()).into(),
    }
}
