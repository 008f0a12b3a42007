//! The config file and the `URVC_<KEY>` environment values: no panic. The input is split at
//! its first NUL: before it the file, after it `KEY=VALUE` lines taken as the environment.
#![no_main]

use std::collections::HashMap;
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use urvc::config::{Config, Overrides};

/// One file per fuzzing process, rewritten for each input.
fn file() -> &'static std::path::Path {
    static PATH: OnceLock<std::path::PathBuf> = OnceLock::new();
    PATH.get_or_init(|| {
        std::env::temp_dir().join(format!("urvc-fuzz-config-{}.toml", std::process::id()))
    })
}

fuzz_target!(|data: &[u8]| {
    let (toml, env) = match data.iter().position(|&b| b == 0) {
        Some(at) => (&data[..at], &data[at + 1..]),
        None => (data, &[][..]),
    };
    let env: HashMap<String, String> = String::from_utf8_lossy(env)
        .lines()
        .filter_map(|l| l.split_once('='))
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    if std::fs::write(file(), toml).is_err() {
        return;
    }
    let _ = Config::load(Some(file()), |k| env.get(k).cloned(), &Overrides::default());
    let _ = Config::load(None, |k| env.get(k).cloned(), &Overrides::default());
});
