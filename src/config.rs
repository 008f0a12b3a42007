//! The service's configuration: compiled-in defaults, then `config/urvc.toml` (or `--config`),
//! then `URVC_…` environment variables, then command-line flags — each layer overriding the
//! one before, so a deployment can keep one file and vary a key per machine.
//!
//! Every key has one environment variable, `URVC_` + the key in upper case (keys are unique
//! across sections): `URVC_LISTEN`, `URVC_DATA_DIR`, `URVC_MAX_BODY_BYTES`, `URVC_TOKEN`,
//! `URVC_KEEP_VERSIONS`, `URVC_DIAGNOSTICS`, `URVC_DIAGNOSTICS_MAX_EPISODES`, `URVC_AUTH_READ`,
//! `URVC_MAX_QUEUED_WRITES`, `URVC_HEADER_TIMEOUT_SECS`, `URVC_BODY_IDLE_TIMEOUT_SECS`,
//! `URVC_BODY_TIMEOUT_SECS`, `URVC_SHUTDOWN_GRACE_SECS`,
//! `URVC_CORS_ORIGINS` (comma-separated), `URVC_ENGINE`, `URVC_AUTO_SWITCH_FRAMES`,
//! `URVC_CHECKPOINT_EVERY`, `URVC_TAU`,
//! `URVC_RHO`, `URVC_TOP_M` (`none` for uncapped), `URVC_HORIZON`, `URVC_POSITIVE_FRAC`,
//! `URVC_THREADS`, `URVC_VECTORS`, `URVC_BOUND_DIM`; for recordings `URVC_MAX_RECORDING_BYTES`, `URVC_TOPICS` (comma-separated),
//! `URVC_FPS`, `URVC_THUMBNAIL_SIZE`, and of the `[encoder]` section `URVC_MODEL` (which creates
//! the section with SigLIP-2 defaults when the file has none) and `URVC_ORT_LIB`; the encoder's
//! other keys and the hnsw engine's `[engine.index]` keys are set in the file.
//!
//! One file, though long: each key's default, file, environment variable and flag are one
//! precedence rule, and its tests (a third of the file) hold them together.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::ingest::EncoderConfig;
use crate::model::Params;

/// Why the configuration cannot be used; each names the key or file at fault.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("config file {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("environment variable {var}={value:?}: {message}")]
    Env {
        var: String,
        value: String,
        message: String,
    },
    #[error("invalid configuration: {0}")]
    Invalid(String),
}

/// The whole configuration, as `config/urvc.toml` lays it out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub server: ServerConfig,
    pub engine: EngineConfig,
    pub mcap: McapConfig,
    /// The image encoder of `POST /v1/episodes/{id}/mcap`; absent, recordings must carry
    /// embeddings (an image topic is refused with `encoder_not_configured`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub encoder: Option<EncoderConfig>,
}

/// How `POST /v1/episodes/{id}/mcap` reads recordings (query parameters override per request).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct McapConfig {
    /// Largest accepted recording in bytes (past it the answer is 413). Separate from
    /// `server.max_body_bytes`: a recording streams to a temporary file, never into memory.
    pub max_recording_bytes: u64,
    /// Camera (or embedding) topics to read; empty: the first embedding topic, else the first
    /// image topic.
    pub topics: Vec<String>,
    /// Frames kept per second of log time (0 keeps every message).
    pub fps: f64,
    /// Longest side in pixels of the JPEG thumbnail kept per stored frame (never upscaled);
    /// 0 keeps none.
    pub thumbnail_size: u32,
}

impl Default for McapConfig {
    fn default() -> Self {
        McapConfig {
            // A minute of four 1080p JPEG cameras at 30 Hz is ~2 GB.
            max_recording_bytes: 4 << 30,
            topics: Vec::new(),
            fps: crate::ingest::McapOptions::default().fps,
            thumbnail_size: 128,
        }
    }
}

/// Where the service listens and keeps its data, and what it accepts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServerConfig {
    /// Socket address to listen on.
    pub listen: String,
    /// Directory of the SQLite database and the vector segments (created if missing).
    pub data_dir: PathBuf,
    /// Largest accepted request body; past it the answer is 413.
    pub max_body_bytes: usize,
    /// Bearer token that writes (POST, DELETE) must present; none leaves writes open.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub token: Option<String>,
    /// Past corpus versions kept in memory for `GET …/labels?version=`.
    pub keep_versions: usize,
    /// Compute the informativeness diagnostics of `/v1/stats` in the background (the batch
    /// product of a task, once per version read); false answers them as `"off"`.
    pub diagnostics: bool,
    /// The diagnostics of a task with more episodes are computed on this many, evenly
    /// spaced in ingest order (0: always all of them).
    pub diagnostics_max_episodes: usize,
    /// Reads (every GET but `/healthz`) need the token too; needs `token`.
    pub auth_read: bool,
    /// Writes admitted at once (reading, queued or being applied); past it 503 + Retry-After.
    pub max_queued_writes: usize,
    /// Origins that browsers may call the API from; empty sends no CORS headers at all.
    pub cors_origins: Vec<String>,
    /// Seconds a client has to send a request's head (request line and headers), also on a
    /// fresh or kept-alive connection that sends nothing; past it the connection is closed.
    pub header_timeout_secs: u64,
    /// Seconds a request body may go without a byte while the server waits for it; past it
    /// the request is answered 408 and its write slot (and upload file) freed.
    pub body_idle_timeout_secs: u64,
    /// Seconds a whole request body may take from its head's arrival, however steady.
    pub body_timeout_secs: u64,
    /// Seconds a shutdown waits for open connections to finish their requests before it
    /// closes them and exits.
    pub shutdown_grace_secs: u64,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            listen: "127.0.0.1:7878".into(),
            data_dir: PathBuf::from("urvc-data"),
            // A 2,000-frame 1152-d episode is ~6 MB as b64 f16 and ~25 MB as nested JSON
            // arrays; 64 MiB takes either with room to spare.
            max_body_bytes: 64 << 20,
            token: None,
            keep_versions: 16,
            diagnostics: true,
            // ~60k frames at 150 per episode: ~20 s of one core per computation.
            diagnostics_max_episodes: 400,
            auth_read: false,
            max_queued_writes: 64,
            cors_origins: Vec::new(),
            // hyper's own default: a head is a few hundred bytes, so even a client on a bad
            // link sends it in well under a second; 30 s only ever cuts off stalled ones.
            header_timeout_secs: 30,
            // A working client never pauses a minute mid-body (TCP itself retransmits for
            // far less); one that does has stalled or gone, and holds a write slot.
            body_idle_timeout_secs: 60,
            body_timeout_secs: DEFAULT_BODY_TIMEOUT_SECS,
            // Requests in this service answer in seconds (a write waits for its version's
            // publication); 10 s lets them finish and leaves the stop's label save and
            // checkpoint most of the 60 s docker/compose.yaml gives `docker stop`.
            shutdown_grace_secs: 10,
        }
    }
}

/// The matching engine and the correction's parameters (SPEC §2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EngineConfig {
    /// `exact`, `hnsw` or `auto` (exact until `auto_switch_frames`, then hnsw).
    pub kind: crate::index::EngineKind,
    /// With `auto`: a task switches to hnsw once the corpus holds this many frames.
    pub auto_switch_frames: usize,
    /// The hnsw engine's graphs (`[engine.index]`).
    pub index: crate::index::IndexParams,
    /// With hnsw/auto: checkpoint the graphs and match state every this many corpus
    /// versions (and at a clean shutdown); 0: at a clean shutdown only. After a crash the
    /// start loads the last checkpoint and adds what the store holds beyond it.
    pub checkpoint_every: u64,
    pub tau: f64,
    pub rho: f64,
    /// Cap m; absent means uncapped.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub top_m: Option<usize>,
    pub horizon: f64,
    pub positive_frac: f64,
    /// Worker threads of the similarity products and, in the service, the writer's pool (0:
    /// the machine's cores).
    pub threads: usize,
    /// How embeddings are held in memory: `f32` as given, or `f16` (half the memory; each
    /// episode rounded once where it enters, see [`crate::vectors`]).
    pub vectors: crate::vectors::Precision,
    /// With hnsw/auto: directions of the bounds that let a write skip the similarity
    /// products that cannot reach the keep floor (0, or not below the embedding dimension:
    /// compute them all). Labels are the same either way; it costs `2·bound_dim + 8` bytes
    /// per stored frame.
    pub bound_dim: usize,
}

impl Default for EngineConfig {
    fn default() -> Self {
        let p = Params::default();
        EngineConfig {
            kind: crate::index::EngineKind::Auto,
            auto_switch_frames: DEFAULT_AUTO_SWITCH_FRAMES,
            index: crate::index::IndexParams::default(),
            checkpoint_every: DEFAULT_CHECKPOINT_EVERY,
            tau: p.tau,
            rho: p.rho,
            top_m: p.top_m,
            horizon: p.horizon,
            positive_frac: p.positive_frac,
            threads: 0,
            vectors: crate::vectors::Precision::F32,
            bound_dim: DEFAULT_BOUND_DIM,
        }
    }
}

/// Seconds a whole request body may take: 3 hours. The largest body is a recording of
/// `mcap.max_recording_bytes` (4 GiB by default), and 4 GiB in 3 h is ~400 kB/s (~3.2 Mbit/s),
/// the uplink of a rig on a shared lab Wi-Fi or a mobile link. Bodies slower than that are
/// better split; a stalled one is cut long before by the idle limit.
pub const DEFAULT_BODY_TIMEOUT_SECS: u64 = 3 * 60 * 60;

/// Bound directions (`bench/RESULTS.md`, the write path at scale): 32 rather than 64:
/// on the synthetic corpus a stream took 0.96× the time with 32 (the looser bounds cost
/// fewer directions in the bounds' GEMM than they add in the kernel) and 64 bytes a frame
/// less, which took the 10^4-episode peak under 1.5× the raw f16 vectors.
pub const DEFAULT_BOUND_DIM: usize = 32;

/// Versions between two checkpoints of the hnsw state: at 10^4 episodes a checkpoint
/// writes a few GB, and a crash then replays at most this many episodes at start.
pub const DEFAULT_CHECKPOINT_EVERY: u64 = 1000;

/// Frames at which `auto` switches from exact to hnsw: where the exact engine's POST→labels
/// p95 passes ~0.4 s (`urvc-bench serve`, bench/RESULTS.md: 396 ms at 10^5 frames).
pub const DEFAULT_AUTO_SWITCH_FRAMES: usize = 100_000;

impl EngineConfig {
    /// The correction parameters these keys give. The hnsw engine caps every task: without
    /// a cap given, m = [`crate::index::DEFAULT_HNSW_TOP_M`]. `auto` keeps the cap as given
    /// until a task switches ([`crate::index::Engine::task_params`]).
    pub fn params(&self) -> Params {
        let top_m = match (self.kind.needs_cap(), self.top_m) {
            (true, None) => Some(crate::index::DEFAULT_HNSW_TOP_M),
            (_, m) => m,
        };
        Params {
            tau: self.tau,
            rho: self.rho,
            top_m,
            horizon: self.horizon,
            positive_frac: self.positive_frac,
            ..Params::default()
        }
    }

    /// The engine `kind` names, with these graph settings.
    pub fn engine(&self) -> crate::index::Engine {
        self.kind.engine(self.index, self.auto_switch_frames)
    }

    /// Worker threads, with 0 resolved to the machine's cores.
    pub fn threads(&self) -> usize {
        if self.threads > 0 {
            self.threads
        } else {
            std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
        }
    }
}

/// Values given on the command line; `None` leaves the layer below in force.
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    pub listen: Option<String>,
    pub data_dir: Option<PathBuf>,
    pub engine: Option<crate::index::EngineKind>,
    pub tau: Option<f64>,
    pub rho: Option<f64>,
    pub top_m: Option<usize>,
    pub horizon: Option<f64>,
    pub positive_frac: Option<f64>,
    pub threads: Option<usize>,
}

impl Config {
    /// Builds the effective configuration: defaults, then `file` (when given), then the
    /// environment as read by `env`, then `flags`; and checks it.
    pub fn load(
        file: Option<&Path>,
        env: impl Fn(&str) -> Option<String>,
        flags: &Overrides,
    ) -> Result<Config, ConfigError> {
        let mut cfg = match file {
            None => Config::default(),
            Some(path) => {
                let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
                    path: path.to_path_buf(),
                    source,
                })?;
                toml::from_str(&text).map_err(|e| ConfigError::Parse {
                    path: path.to_path_buf(),
                    message: e.to_string(),
                })?
            }
        };
        cfg.apply_env(env)?;
        cfg.apply_flags(flags);
        cfg.check()?;
        Ok(cfg)
    }

    fn apply_env(&mut self, env: impl Fn(&str) -> Option<String>) -> Result<(), ConfigError> {
        for (var, set) in ENV {
            if let Some(v) = env(var) {
                set(self, var, v)?;
            }
        }
        Ok(())
    }

    fn apply_flags(&mut self, f: &Overrides) {
        let s = &mut self.server;
        let e = &mut self.engine;
        if let Some(v) = &f.listen {
            s.listen = v.clone();
        }
        if let Some(v) = &f.data_dir {
            s.data_dir = v.clone();
        }
        if let Some(v) = f.engine {
            e.kind = v;
        }
        if let Some(v) = f.tau {
            e.tau = v;
        }
        if let Some(v) = f.rho {
            e.rho = v;
        }
        if let Some(v) = f.top_m {
            e.top_m = Some(v);
        }
        if let Some(v) = f.horizon {
            e.horizon = v;
        }
        if let Some(v) = f.positive_frac {
            e.positive_frac = v;
        }
        if let Some(v) = f.threads {
            e.threads = v;
        }
    }

    fn check(&self) -> Result<(), ConfigError> {
        self.engine
            .params()
            .validate()
            .map_err(ConfigError::Invalid)?;
        self.engine
            .index
            .validate(self.engine.tau)
            .map_err(|m| ConfigError::Invalid(format!("engine.{m}")))?;
        let m = &self.mcap;
        if !(m.fps.is_finite() && m.fps >= 0.0) {
            return Err(ConfigError::Invalid(format!(
                "mcap.fps is {}; it must be a finite number ≥ 0 (0 keeps every frame)",
                m.fps
            )));
        }
        if m.max_recording_bytes < 1024 {
            return Err(ConfigError::Invalid(format!(
                "mcap.max_recording_bytes is {}; at least 1024 is needed for any recording",
                m.max_recording_bytes
            )));
        }
        if m.thumbnail_size > 1024 {
            return Err(ConfigError::Invalid(format!(
                "mcap.thumbnail_size is {}; thumbnails are at most 1024 px (0 keeps none)",
                m.thumbnail_size
            )));
        }
        if let Some(enc) = &self.encoder {
            if enc.batch_size == 0 {
                return Err(ConfigError::Invalid(
                    "encoder.batch_size is 0; at least 1 image per call".into(),
                ));
            }
        }
        if self.server.max_body_bytes < 1024 {
            return Err(ConfigError::Invalid(format!(
                "server.max_body_bytes is {}; at least 1024 is needed for any episode",
                self.server.max_body_bytes
            )));
        }
        self.check_server()
    }

    /// The `[server]` keys of access and admission (auth, queued writes, CORS, time limits).
    fn check_server(&self) -> Result<(), ConfigError> {
        let s = &self.server;
        self.check_time_limits()?;
        if s.auth_read && s.token.is_none() {
            return Err(ConfigError::Invalid(
                "server.auth_read = true needs a token (URVC_TOKEN or server.token): reads cannot require a token that does not exist".into(),
            ));
        }
        if s.max_queued_writes == 0 {
            return Err(ConfigError::Invalid(
                "server.max_queued_writes is 0; at least 1 is needed to accept any write".into(),
            ));
        }
        for o in &s.cors_origins {
            let ok = (o.starts_with("http://") || o.starts_with("https://"))
                && axum::http::HeaderValue::from_str(o).is_ok()
                && !o.ends_with('/');
            if !ok && o != "*" {
                return Err(ConfigError::Invalid(format!(
                    "server.cors_origins holds {o:?}; expected an origin like \"https://lab.example:8080\" (scheme and host, no path or trailing slash) or \"*\""
                )));
            }
        }
        Ok(())
    }

    /// The `[server]` time limits: each at least a second (0 would cut off every client, or,
    /// for the grace, every request in flight at a stop) and at most a bound past which the
    /// value is a mistake (a unit slip: milliseconds written as seconds) rather than a limit.
    fn check_time_limits(&self) -> Result<(), ConfigError> {
        let s = &self.server;
        let hour = 60 * 60;
        for (key, value, max, what) in [
            (
                "header_timeout_secs",
                s.header_timeout_secs,
                hour,
                "the time a client has to send a request's head",
            ),
            (
                "body_idle_timeout_secs",
                s.body_idle_timeout_secs,
                hour,
                "the longest pause in a request body",
            ),
            (
                "body_timeout_secs",
                s.body_timeout_secs,
                7 * 24 * hour,
                "the time a whole request body may take",
            ),
            (
                "shutdown_grace_secs",
                s.shutdown_grace_secs,
                hour,
                "the time a stop waits for requests in flight",
            ),
        ] {
            if !(1..=max).contains(&value) {
                return Err(ConfigError::Invalid(format!(
                    "server.{key} is {value}; it must be 1–{max} seconds ({what})"
                )));
            }
        }
        if s.body_timeout_secs < s.body_idle_timeout_secs {
            return Err(ConfigError::Invalid(format!(
                "server.body_timeout_secs ({}) is below server.body_idle_timeout_secs ({}): the whole body cannot have less time than one pause in it",
                s.body_timeout_secs, s.body_idle_timeout_secs
            )));
        }
        Ok(())
    }

    /// The configuration as TOML with the token masked, for the start-up log.
    pub fn masked(&self) -> String {
        let mut c = self.clone();
        if c.server.token.is_some() {
            c.server.token = Some("********".into());
        }
        toml::to_string(&c).unwrap_or_else(|e| format!("(cannot render config: {e})"))
    }
}

/// Sets one key from the value of its environment variable (named for errors).
type EnvSetter = fn(&mut Config, &str, String) -> Result<(), ConfigError>;

/// The `URVC_<KEY>` variables and what each sets, in the order they apply (`URVC_MODEL`
/// before `URVC_ORT_LIB`, which needs an encoder).
const ENV: &[(&str, EnvSetter)] = &[
    ("URVC_MAX_RECORDING_BYTES", |c, k, v| {
        set(&mut c.mcap.max_recording_bytes, k, &v)
    }),
    ("URVC_TOPICS", |c, _, v| {
        c.mcap.topics = comma_list(&v);
        Ok(())
    }),
    ("URVC_FPS", |c, k, v| set(&mut c.mcap.fps, k, &v)),
    ("URVC_THUMBNAIL_SIZE", |c, k, v| {
        set(&mut c.mcap.thumbnail_size, k, &v)
    }),
    ("URVC_MODEL", |c, _, v| {
        if !v.trim().is_empty() {
            match &mut c.encoder {
                Some(enc) => enc.model = PathBuf::from(v),
                None => c.encoder = Some(EncoderConfig::new(v)),
            }
        }
        Ok(())
    }),
    ("URVC_ORT_LIB", |c, k, v| {
        if v.trim().is_empty() {
            return Ok(());
        }
        match &mut c.encoder {
            Some(enc) => {
                enc.ort_lib = Some(PathBuf::from(v));
                Ok(())
            }
            None => Err(ConfigError::Env {
                var: k.into(),
                value: v,
                message: "no image encoder is configured: set URVC_MODEL or an [encoder] section with `model`".into(),
            }),
        }
    }),
    ("URVC_LISTEN", |c, _, v| {
        c.server.listen = v;
        Ok(())
    }),
    ("URVC_DATA_DIR", |c, _, v| {
        c.server.data_dir = PathBuf::from(v);
        Ok(())
    }),
    ("URVC_MAX_BODY_BYTES", |c, k, v| {
        set(&mut c.server.max_body_bytes, k, &v)
    }),
    ("URVC_TOKEN", |c, _, v| {
        c.server.token = (!v.is_empty()).then_some(v);
        Ok(())
    }),
    ("URVC_KEEP_VERSIONS", |c, k, v| {
        set(&mut c.server.keep_versions, k, &v)
    }),
    ("URVC_DIAGNOSTICS", |c, k, v| {
        set(&mut c.server.diagnostics, k, &v)
    }),
    ("URVC_DIAGNOSTICS_MAX_EPISODES", |c, k, v| {
        set(&mut c.server.diagnostics_max_episodes, k, &v)
    }),
    ("URVC_AUTH_READ", |c, k, v| {
        set(&mut c.server.auth_read, k, &v)
    }),
    ("URVC_MAX_QUEUED_WRITES", |c, k, v| {
        set(&mut c.server.max_queued_writes, k, &v)
    }),
    ("URVC_HEADER_TIMEOUT_SECS", |c, k, v| {
        set(&mut c.server.header_timeout_secs, k, &v)
    }),
    ("URVC_BODY_IDLE_TIMEOUT_SECS", |c, k, v| {
        set(&mut c.server.body_idle_timeout_secs, k, &v)
    }),
    ("URVC_BODY_TIMEOUT_SECS", |c, k, v| {
        set(&mut c.server.body_timeout_secs, k, &v)
    }),
    ("URVC_SHUTDOWN_GRACE_SECS", |c, k, v| {
        set(&mut c.server.shutdown_grace_secs, k, &v)
    }),
    ("URVC_CORS_ORIGINS", |c, _, v| {
        c.server.cors_origins = comma_list(&v);
        Ok(())
    }),
    ("URVC_ENGINE", |c, k, v| set(&mut c.engine.kind, k, &v)),
    ("URVC_AUTO_SWITCH_FRAMES", |c, k, v| {
        set(&mut c.engine.auto_switch_frames, k, &v)
    }),
    ("URVC_CHECKPOINT_EVERY", |c, k, v| {
        set(&mut c.engine.checkpoint_every, k, &v)
    }),
    ("URVC_TAU", |c, k, v| set(&mut c.engine.tau, k, &v)),
    ("URVC_RHO", |c, k, v| set(&mut c.engine.rho, k, &v)),
    ("URVC_TOP_M", |c, k, v| {
        let t = v.trim();
        c.engine.top_m = if t.is_empty() || t.eq_ignore_ascii_case("none") {
            None
        } else {
            Some(parse(k, t)?)
        };
        Ok(())
    }),
    ("URVC_HORIZON", |c, k, v| set(&mut c.engine.horizon, k, &v)),
    ("URVC_POSITIVE_FRAC", |c, k, v| {
        set(&mut c.engine.positive_frac, k, &v)
    }),
    ("URVC_THREADS", |c, k, v| set(&mut c.engine.threads, k, &v)),
    ("URVC_BOUND_DIM", |c, k, v| {
        set(&mut c.engine.bound_dim, k, &v)
    }),
    ("URVC_VECTORS", |c, k, v| set(&mut c.engine.vectors, k, &v)),
];

/// `value` parsed for the variable `var`; the error names both.
fn parse<T: std::str::FromStr>(var: &str, value: &str) -> Result<T, ConfigError>
where
    T::Err: std::fmt::Display,
{
    value.trim().parse().map_err(|e: T::Err| ConfigError::Env {
        var: var.into(),
        value: value.into(),
        message: e.to_string(),
    })
}

/// Sets `field` to `value` parsed for the variable `var`.
fn set<T: std::str::FromStr>(field: &mut T, var: &str, value: &str) -> Result<(), ConfigError>
where
    T::Err: std::fmt::Display,
{
    *field = parse(var, value)?;
    Ok(())
}

/// The non-empty items of a comma-separated value.
fn comma_list(v: &str) -> Vec<String> {
    v.split(',')
        .map(str::trim)
        .filter(|t| !t.is_empty())
        .map(String::from)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn env_overrides_file_and_flags_override_env() {
        let dir = std::env::temp_dir().join(format!("urvc-config-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("c.toml");
        std::fs::write(
            &path,
            "[server]\nlisten = \"127.0.0.1:1\"\n[engine]\ntau = 0.2\nrho = 0.8\n",
        )
        .unwrap();
        let env = |k: &str| match k {
            "URVC_RHO" => Some("0.85".to_string()),
            "URVC_TOKEN" => Some("s3cret".to_string()),
            "URVC_TOP_M" => Some("4".to_string()),
            _ => None,
        };
        let flags = Overrides {
            listen: Some("127.0.0.1:2".into()),
            ..Overrides::default()
        };
        let c = Config::load(Some(&path), env, &flags).unwrap();
        assert_eq!(c.server.listen, "127.0.0.1:2");
        assert_eq!(c.engine.tau, 0.2);
        assert_eq!(c.engine.rho, 0.85);
        assert_eq!(c.engine.top_m, Some(4));
        assert_eq!(c.server.token.as_deref(), Some("s3cret"));
        assert!(!c.masked().contains("s3cret"));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn shipped_config_file_equals_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/urvc.toml");
        let c = Config::load(Some(&path), |_| None, &Overrides::default()).unwrap();
        assert_eq!(c, Config::default());
    }

    #[test]
    fn encoder_section_and_recording_keys_come_from_file_and_env() {
        let dir = std::env::temp_dir().join(format!("urvc-config-enc-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("c.toml");
        std::fs::write(
            &path,
            "[mcap]\nfps = 2.5\n[encoder]\nmodel = \"a.onnx\"\nbatch_size = 4\n",
        )
        .unwrap();
        let c = Config::load(Some(&path), |_| None, &Overrides::default()).unwrap();
        let enc = c.encoder.clone().unwrap();
        assert_eq!(enc.model, PathBuf::from("a.onnx"));
        assert_eq!(enc.batch_size, 4);
        assert_eq!(enc.mean, [0.5; 3], "unset keys keep SigLIP-2's defaults");
        assert_eq!(c.mcap.fps, 2.5);
        assert!(c.masked().contains("a.onnx"));
        let env = |k: &str| match k {
            "URVC_MODEL" => Some("b.onnx".to_string()),
            "URVC_ORT_LIB" => Some("/lib/ort.so".to_string()),
            "URVC_TOPICS" => Some("/cam_a, /cam_b".to_string()),
            _ => None,
        };
        let c = Config::load(Some(&path), env, &Overrides::default()).unwrap();
        let enc = c.encoder.unwrap();
        assert_eq!(enc.model, PathBuf::from("b.onnx"));
        assert_eq!(enc.ort_lib, Some(PathBuf::from("/lib/ort.so")));
        assert_eq!(enc.batch_size, 4);
        assert_eq!(c.mcap.topics, vec!["/cam_a", "/cam_b"]);
        let only_env = Config::load(
            None,
            |k| (k == "URVC_MODEL").then(|| "c.onnx".to_string()),
            &Overrides::default(),
        )
        .unwrap();
        assert_eq!(only_env.encoder, Some(EncoderConfig::new("c.onnx")));
        let err = Config::load(
            None,
            |k| (k == "URVC_ORT_LIB").then(|| "/x.so".to_string()),
            &Overrides::default(),
        )
        .unwrap_err();
        assert!(err.to_string().contains("URVC_MODEL"), "{err}");
        std::fs::write(&path, "[encoder]\nmodel = \"a.onnx\"\nmodle = 1\n").unwrap();
        let err = Config::load(Some(&path), |_| None, &Overrides::default()).unwrap_err();
        assert!(err.to_string().contains("modle"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }

    /// `engine.bound_dim` from the file and `URVC_BOUND_DIM`, and a bad value named.
    #[test]
    fn bound_dim_comes_from_file_and_env() {
        let dir = std::env::temp_dir().join(format!("urvc-config-bound-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("c.toml");
        assert_eq!(Config::default().engine.bound_dim, DEFAULT_BOUND_DIM);
        std::fs::write(&path, "[engine]\nbound_dim = 0\n").unwrap();
        let c = Config::load(Some(&path), |_| None, &Overrides::default()).unwrap();
        assert_eq!(c.engine.bound_dim, 0);
        let env = |k: &str| (k == "URVC_BOUND_DIM").then(|| "32".to_string());
        let c = Config::load(Some(&path), env, &Overrides::default()).unwrap();
        assert_eq!(c.engine.bound_dim, 32, "the environment overrides the file");
        let env = |k: &str| (k == "URVC_BOUND_DIM").then(|| "-1".to_string());
        let err = Config::load(None, env, &Overrides::default()).unwrap_err();
        assert!(err.to_string().contains("URVC_BOUND_DIM"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }

    /// `engine.vectors` from the file and `URVC_VECTORS`, and a bad value of either named.
    #[test]
    fn vectors_come_from_file_and_env_and_bad_values_are_named() {
        use crate::vectors::Precision;
        let dir = std::env::temp_dir().join(format!("urvc-config-vec-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("c.toml");
        assert_eq!(Config::default().engine.vectors, Precision::F32);
        std::fs::write(&path, "[engine]\nvectors = \"f16\"\n").unwrap();
        let c = Config::load(Some(&path), |_| None, &Overrides::default()).unwrap();
        assert_eq!(c.engine.vectors, Precision::F16);
        let env = |k: &str| (k == "URVC_VECTORS").then(|| "F32".to_string());
        let c = Config::load(Some(&path), env, &Overrides::default()).unwrap();
        assert_eq!(
            c.engine.vectors,
            Precision::F32,
            "the environment overrides the file"
        );
        let env = |k: &str| (k == "URVC_VECTORS").then(|| "bf16".to_string());
        let err = Config::load(None, env, &Overrides::default()).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("URVC_VECTORS") && msg.contains("bf16"),
            "{msg}"
        );
        assert!(msg.contains("\"f32\" or \"f16\""), "{msg}");
        std::fs::write(&path, "[engine]\nvectors = \"bf16\"\n").unwrap();
        let err = Config::load(Some(&path), |_| None, &Overrides::default()).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("c.toml") && msg.contains("bf16"), "{msg}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn bad_env_value_names_the_variable() {
        let err = Config::load(
            None,
            |k| (k == "URVC_TAU").then(|| "wide".to_string()),
            &Overrides::default(),
        )
        .unwrap_err();
        assert!(err.to_string().contains("URVC_TAU"), "{err}");
    }

    /// The `[server]` time limits: defaults, the environment over the file, and 0, absurd
    /// values and a total below the idle limit refused by key.
    #[test]
    fn time_limits_come_from_file_and_env_and_bad_values_are_refused() {
        let d = ServerConfig::default();
        assert_eq!(
            (
                d.header_timeout_secs,
                d.body_idle_timeout_secs,
                d.body_timeout_secs,
                d.shutdown_grace_secs
            ),
            (30, 60, 3 * 60 * 60, 10)
        );
        let dir = std::env::temp_dir().join(format!("urvc-config-time-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("c.toml");
        std::fs::write(
            &path,
            "[server]\nheader_timeout_secs = 5\nbody_idle_timeout_secs = 7\nshutdown_grace_secs = 3\n",
        )
        .unwrap();
        let env = |k: &str| match k {
            "URVC_SHUTDOWN_GRACE_SECS" => Some("4".to_string()),
            "URVC_BODY_TIMEOUT_SECS" => Some("600".to_string()),
            _ => None,
        };
        let c = Config::load(Some(&path), env, &Overrides::default()).unwrap();
        let s = &c.server;
        assert_eq!(s.header_timeout_secs, 5);
        assert_eq!(s.body_idle_timeout_secs, 7);
        assert_eq!(s.body_timeout_secs, 600);
        assert_eq!(
            s.shutdown_grace_secs, 4,
            "the environment overrides the file"
        );
        for (var, value, named) in [
            (
                "URVC_HEADER_TIMEOUT_SECS",
                "0",
                "server.header_timeout_secs is 0",
            ),
            (
                "URVC_BODY_IDLE_TIMEOUT_SECS",
                "0",
                "server.body_idle_timeout_secs is 0",
            ),
            (
                "URVC_SHUTDOWN_GRACE_SECS",
                "86400",
                "server.shutdown_grace_secs is 86400",
            ),
            (
                "URVC_BODY_TIMEOUT_SECS",
                "30",
                "server.body_timeout_secs (30) is below server.body_idle_timeout_secs (60)",
            ),
            (
                "URVC_HEADER_TIMEOUT_SECS",
                "30s",
                "URVC_HEADER_TIMEOUT_SECS",
            ),
        ] {
            let err = Config::load(
                None,
                |k| (k == var).then(|| value.to_string()),
                &Overrides::default(),
            )
            .unwrap_err();
            assert!(err.to_string().contains(named), "{var}={value}: {err}");
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn unknown_engine_and_bad_index_keys_are_refused_by_name() {
        let err = Config::load(
            None,
            |k| (k == "URVC_ENGINE").then(|| "faiss".to_string()),
            &Overrides::default(),
        )
        .unwrap_err();
        assert!(
            err.to_string().contains("engine.kind is \"faiss\""),
            "{err}"
        );
        let dir = std::env::temp_dir().join(format!("urvc-config-index-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("urvc.toml");
        for (body, key) in [
            (
                "[engine.index]\nband_width = 0.0\n",
                "engine.index.band_width",
            ),
            ("[engine.index]\nlinks = 300\n", "engine.index.links"),
            (
                "[engine.index]\nmatch_radius = 0.0\n",
                "engine.index.match_radius",
            ),
            (
                "[engine.index]\nquery_stride = 0\n",
                "engine.index.query_stride",
            ),
            (
                "[engine.index]\nnear_radius = -0.1\n",
                "engine.index.near_radius",
            ),
        ] {
            std::fs::write(&file, body).unwrap();
            let err = Config::load(Some(&file), |_| None, &Overrides::default()).unwrap_err();
            assert!(err.to_string().contains(key), "{body}: {err}");
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn hnsw_gets_the_default_cap_and_auto_only_once_switched() {
        let mut e = EngineConfig::default();
        assert_eq!(e.kind, crate::index::EngineKind::Auto);
        assert_eq!(e.params().top_m, None);
        let engine = e.engine();
        assert_eq!(engine.task_params(&e.params(), false).top_m, None);
        assert_eq!(
            engine.task_params(&e.params(), true).top_m,
            Some(crate::index::DEFAULT_HNSW_TOP_M)
        );
        e.kind = crate::index::EngineKind::Exact;
        assert_eq!(e.engine().task_params(&e.params(), true).top_m, None);
        e.kind = crate::index::EngineKind::Hnsw;
        assert_eq!(e.params().top_m, Some(crate::index::DEFAULT_HNSW_TOP_M));
        e.top_m = Some(5);
        assert_eq!(e.params().top_m, Some(5));
    }
}
