//! `urvc serve`: the service, after the checks that must come before anything is loaded.

use std::io;
use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::Args;

use super::BadInput;
use urvc::index::EngineKind;

/// `urvc serve`: flags override the config file, which overrides the defaults (an unset
/// flag leaves the file's or the environment's value).
#[derive(Args)]
pub struct ServeArgs {
    /// Configuration file (TOML; see config/urvc.toml) [default: built-in defaults].
    #[arg(long, env = "URVC_CONFIG")]
    config: Option<PathBuf>,
    /// Address to listen on [default: 127.0.0.1:7878].
    #[arg(long)]
    listen: Option<String>,
    /// Directory of the database and vector segments [default: ./urvc-data].
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// Matching engine.
    #[arg(long, value_enum)]
    engine: Option<EngineKind>,
    /// Band τ [default: 0.3].
    #[arg(long)]
    tau: Option<f64>,
    /// Threshold ρ [default: 0.90].
    #[arg(long)]
    rho: Option<f64>,
    /// Cap m [default: uncapped].
    #[arg(long)]
    top_m: Option<usize>,
    /// Horizon fraction h [default: 0.05].
    #[arg(long)]
    horizon: Option<f64>,
    /// Positive share q [default: 0.2].
    #[arg(long)]
    positive_frac: Option<f64>,
    /// Worker threads of the similarity products [default: the machine's cores].
    #[arg(long)]
    threads: Option<usize>,
    /// Seed a small synthetic corpus through the HTTP ingest path and print where to look.
    #[arg(long)]
    demo: bool,
}

pub fn run(a: ServeArgs) -> Result<()> {
    let flags = urvc::config::Overrides {
        listen: a.listen,
        data_dir: a.data_dir,
        engine: a.engine,
        tau: a.tau,
        rho: a.rho,
        top_m: a.top_m,
        horizon: a.horizon,
        positive_frac: a.positive_frac,
        threads: a.threads,
    };
    let cfg = urvc::config::Config::load(a.config.as_deref(), |k| std::env::var(k).ok(), &flags)
        .map_err(|e| BadInput(e.to_string()))?;
    check_data_dir_writable(&cfg.server.data_dir)?;
    raise_open_file_limit();
    urvc::api::run(cfg, a.demo)?;
    Ok(())
}

/// Refuses to serve from a data directory on a read-only file system (a `ro` mount or
/// volume), naming it, before anything is loaded: the service writes every ingest there. A
/// probe file is the one check that also holds for root, whom permission bits do not stop.
/// Other failures (a path under a regular file, …) are left to the store, which names them.
fn check_data_dir_writable(dir: &Path) -> Result<()> {
    if !dir.is_dir() {
        return Ok(());
    }
    let probe = dir.join(format!(".urvc-write-probe-{}", std::process::id()));
    match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&probe)
    {
        Ok(f) => {
            drop(f);
            let _ = std::fs::remove_file(&probe);
            Ok(())
        }
        Err(e) if e.raw_os_error() == Some(libc::EROFS) => anyhow::bail!(
            "the data directory {} is on a read-only file system ({e}): urvc serve stores every episode there; mount it read-write or pick another --data-dir (urvc export reads a data directory without writing to it)",
            dir.display()
        ),
        Err(e) if e.kind() == io::ErrorKind::PermissionDenied => anyhow::bail!(
            "the data directory {} is not writable by this user ({e}): urvc serve stores every episode there; give it write access or pick another --data-dir",
            dir.display()
        ),
        Err(_) => Ok(()),
    }
}

/// Raises the soft limit on open files to the hard limit: every connection is a descriptor,
/// and the common default soft limit (1024) would refuse connections long before the
/// service's own limits do. Logged; a failure only warns.
fn raise_open_file_limit() {
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit writes one `rlimit` into the valid, exclusively borrowed `lim`.
    if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) } != 0 {
        tracing::warn!(
            "cannot read the open-file limit: {}",
            io::Error::last_os_error()
        );
        return;
    }
    // Linux refuses more than fs.nr_open (default 2^20) even when the hard limit is infinite.
    let target = lim.rlim_max.min(1 << 20);
    if lim.rlim_cur >= target {
        return;
    }
    let raised = libc::rlimit {
        rlim_cur: target,
        rlim_max: lim.rlim_max,
    };
    // SAFETY: setrlimit only reads the valid `raised`; it changes no memory of this process.
    if unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &raised) } == 0 {
        tracing::info!(
            "open-file limit raised from {} to {target} (the hard limit)",
            lim.rlim_cur
        );
    } else {
        tracing::warn!(
            "open-file limit stays {} ({}): at most about that many connections at once",
            lim.rlim_cur,
            io::Error::last_os_error()
        );
    }
}
