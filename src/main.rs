//! The `urvc` binary: the allocator, the log, and the command line of [`cli`].

use std::io;
use std::process::ExitCode;

use clap::Parser;

mod cli;

// mimalloc (see `urvc::alloc`); the `system-alloc` feature builds with the system's.
#[cfg(not(feature = "system-alloc"))]
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> ExitCode {
    #[cfg(not(feature = "system-alloc"))]
    urvc::alloc::set_defaults();
    // Colours only on a terminal: a log redirected to a file (systemd, docker, a rig's
    // supervisor) stays plain text that grep finds `key=value` in.
    tracing_subscriber::fmt()
        .with_writer(io::stderr)
        .with_ansi(io::IsTerminal::is_terminal(&io::stderr()))
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
                tracing_subscriber::EnvFilter::new("info,ort=warn,hnsw_rs=warn")
            }),
        )
        .init();
    let cli = cli::Cli::parse();
    match cli::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let bad = e.downcast_ref::<cli::BadInput>().is_some();
            eprintln!("urvc: error: {e:#}");
            ExitCode::from(if bad { 2 } else { 1 })
        }
    }
}
