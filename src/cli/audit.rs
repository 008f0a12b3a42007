//! `urvc audit`: a stored corpus's served labels against exact ones, on a sample.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use super::BadInput;
use urvc::index::EngineKind;

#[derive(Args)]
pub struct AuditArgs {
    /// Configuration file, the service's (TOML; see config/urvc.toml) [default: built-in
    /// defaults].
    #[arg(long, env = "URVC_CONFIG")]
    config: Option<PathBuf>,
    /// Directory of the database and vector segments [default: ./urvc-data].
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// Matching engine (as the service's `engine.kind`).
    #[arg(long, value_enum)]
    engine: Option<EngineKind>,
    /// Episodes per task whose exact labels are computed, evenly spaced in ingest order
    /// (each costs one episode pair per stored episode).
    #[arg(long, default_value_t = 16)]
    episodes: usize,
    /// Only this task.
    #[arg(long)]
    task: Option<String>,
    /// Worker threads [default: the machine's cores].
    #[arg(long)]
    threads: Option<usize>,
}

pub fn run(a: AuditArgs) -> Result<()> {
    let flags = urvc::config::Overrides {
        data_dir: a.data_dir,
        engine: a.engine,
        threads: a.threads,
        ..urvc::config::Overrides::default()
    };
    let cfg = urvc::config::Config::load(a.config.as_deref(), |k| std::env::var(k).ok(), &flags)
        .map_err(|e| BadInput(e.to_string()))?;
    if a.episodes == 0 {
        return Err(BadInput("--episodes: must be at least 1".into()).into());
    }
    let audits =
        urvc::audit::audit_data_dir(&cfg, a.task.as_deref(), a.episodes).map_err(|e| match e {
            urvc::audit::AuditError::Store(_)
            | urvc::audit::AuditError::Corpus(_)
            | urvc::audit::AuditError::Threads(..) => anyhow::Error::new(e),
            other => BadInput(other.to_string()).into(),
        })?;
    println!("{}", serde_json::to_string_pretty(&audits)?);
    eprintln!("| task | engine | episodes | audited | frames | MAE | p99 |Δĝ| | max |Δĝ| | share > 0.01 |");
    eprintln!("| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for t in &audits {
        eprintln!(
            "| {} | {} | {} | {} | {} | {:.5} | {:.4} | {:.4} | {:.4} |",
            t.task,
            t.engine.as_deref().unwrap_or("–"),
            t.episodes,
            t.episodes_audited,
            t.frames_audited,
            t.mae,
            t.p99_abs_error,
            t.max_abs_error,
            t.share_over_0_01
        );
    }
    Ok(())
}
