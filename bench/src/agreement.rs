//! `urvc-bench agreement`: the `hnsw` engine against the exact engine with the same cap, on
//! one synthetic corpus, for a grid of index settings — the trade-off table of bench/RESULTS.md.
//!
//! Agreement is measured on what the labels are made of: for every frame, the matches
//! (episode, frame) it used under the exact engine and under hnsw (recall of
//! representatives), the absolute difference of the corrected labels (mean and p99), and the
//! share of frames whose positive label differs. Speed is the ratio of wall times in the same
//! process.

use std::time::Instant;

use serde::Serialize;

use urvc::correct::{RunOptions, TaskResult};
use urvc::index::IndexParams;
use urvc::index::{correct_task, Engine};
use urvc::model::{Episode, Params};

/// Parameters of `urvc-bench agreement`.
#[derive(Debug, Clone)]
pub struct AgreementConfig {
    pub episodes: usize,
    pub frames: usize,
    pub dim: usize,
    pub seed: u64,
    pub params: Params,
    pub threads: usize,
    /// Index settings to compare (name, settings, whether vectors are rounded to f16 first).
    pub variants: Vec<(String, IndexParams, bool)>,
}

/// One row of the table.
#[derive(Debug, Clone, Serialize)]
pub struct AgreementRow {
    pub variant: String,
    pub index: IndexParams,
    pub f16_vectors: bool,
    pub seconds: f64,
    /// hnsw wall time / exact wall time.
    pub time_ratio: f64,
    /// Episode pairs matched / every pair.
    pub pairs_share: f64,
    /// Of the matches the exact engine used, the share hnsw used too.
    pub recall: f64,
    pub mae: f64,
    pub p99_abs_error: f64,
    pub max_abs_error: f64,
    /// Share of frames whose positive label differs from exact.
    pub positive_differs: f64,
}

/// What `urvc-bench agreement` measured.
#[derive(Debug, Clone, Serialize)]
pub struct AgreementReport {
    pub episodes: usize,
    pub frames: usize,
    pub dim: usize,
    pub top_m: Option<usize>,
    pub exact_seconds: f64,
    pub exact_pairs: u64,
    pub rows: Vec<AgreementRow>,
}

/// One row given on the command line: `NAME:key=value,...` over the default settings, keys
/// as in `[engine.index]`, plus `f16=true|false`.
pub fn parse_variant(text: &str) -> Result<(String, IndexParams, bool), String> {
    let (name, sets) = text
        .split_once(':')
        .ok_or_else(|| format!("{text:?}: expected NAME:key=value,..."))?;
    let (params, f16) =
        apply_settings(IndexParams::default(), sets).map_err(|e| format!("{:?}: {e}", name))?;
    Ok((name.trim().to_string(), params, f16))
}

/// `base` with the `key=value,...` settings of `sets` applied (`[engine.index]` keys, and
/// `f16`, returned apart), checked.
pub fn apply_settings(base: IndexParams, sets: &str) -> Result<(IndexParams, bool), String> {
    let mut fields = serde_json::to_value(base).map_err(|e| e.to_string())?;
    let mut f16 = false;
    for set in sets.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let (key, value) = set
            .split_once('=')
            .ok_or_else(|| format!("{set:?}: expected key=value"))?;
        let value: serde_json::Value = serde_json::from_str(value.trim())
            .map_err(|_| format!("{key}: {value:?} is not a number or boolean"))?;
        if key.trim() == "f16" {
            f16 = value
                .as_bool()
                .ok_or_else(|| format!("f16: {value} is not true or false"))?;
        } else if let Some(map) = fields.as_object_mut() {
            map.insert(key.trim().to_string(), value);
        }
    }
    let params: IndexParams = serde_json::from_value(fields).map_err(|e| e.to_string())?;
    params.validate(Params::default().tau)?;
    Ok((params, f16))
}

/// The settings grid: the default, and one knob at a time around it.
pub fn default_variants() -> Vec<(String, IndexParams, bool)> {
    let d = IndexParams::default();
    vec![
        ("default".into(), d, false),
        ("default, f16 vectors".into(), d, true),
        (
            "episodes_per_query 16".into(),
            IndexParams {
                episodes_per_query: 16,
                ..d
            },
            false,
        ),
        (
            "episodes_per_query 96".into(),
            IndexParams {
                episodes_per_query: 96,
                ..d
            },
            false,
        ),
        (
            "query_stride 2".into(),
            IndexParams {
                query_stride: 2,
                ..d
            },
            false,
        ),
        (
            "query_stride 4".into(),
            IndexParams {
                query_stride: 4,
                ..d
            },
            false,
        ),
        (
            "proj_dim 64".into(),
            IndexParams { proj_dim: 64, ..d },
            false,
        ),
        (
            "proj_dim 256".into(),
            IndexParams { proj_dim: 256, ..d },
            false,
        ),
        (
            "proj_dim 128".into(),
            IndexParams { proj_dim: 128, ..d },
            false,
        ),
        (
            "band_width 0.1".into(),
            IndexParams {
                band_width: 0.1,
                ..d
            },
            false,
        ),
        (
            "match_radius 0.1".into(),
            IndexParams {
                match_radius: 0.1,
                ..d
            },
            false,
        ),
        (
            "insert_stride 1".into(),
            IndexParams {
                insert_stride: 1,
                ..d
            },
            false,
        ),
        (
            "insert_stride 3".into(),
            IndexParams {
                insert_stride: 3,
                ..d
            },
            false,
        ),
        (
            "ef_construction 48".into(),
            IndexParams {
                ef_construction: 48,
                ..d
            },
            false,
        ),
        (
            "min_nominations 1".into(),
            IndexParams {
                min_nominations: 1,
                ..d
            },
            false,
        ),
        (
            "min_nominations 3".into(),
            IndexParams {
                min_nominations: 3,
                ..d
            },
            false,
        ),
    ]
}

fn run(episodes: &[Episode], params: &Params, engine: Engine, threads: usize) -> TaskResult {
    let refs: Vec<&Episode> = episodes.iter().collect();
    let opts = RunOptions {
        threads,
        keep_used: true,
        ..RunOptions::default()
    };
    correct_task("bench", &refs, params, engine, opts, &mut |_| {})
}

/// Runs the exact engine once, then each variant, and tabulates agreement and time.
pub fn bench_agreement(cfg: &AgreementConfig, progress: &mut dyn FnMut(&str)) -> AgreementReport {
    let episodes = crate::exact::synth_corpus(cfg.episodes, cfg.frames, cfg.dim, cfg.seed);
    progress("exact");
    let t0 = Instant::now();
    let exact = run(&episodes, &cfg.params, Engine::Exact, cfg.threads);
    let exact_seconds = t0.elapsed().as_secs_f64();
    let mut rows = Vec::new();
    for (name, ip, f16) in &cfg.variants {
        progress(name);
        let rounded;
        let input = if *f16 {
            rounded = episodes
                .iter()
                .map(|e| e.clone().with_precision(urvc::vectors::Precision::F16))
                .collect::<Vec<_>>();
            &rounded
        } else {
            &episodes
        };
        let t = Instant::now();
        let engine = Engine::Hnsw {
            index: *ip,
            switch_frames: ip.fit_frames,
        };
        let res = run(input, &cfg.params, engine, cfg.threads);
        let seconds = t.elapsed().as_secs_f64();
        let a = urvc::index::agreement::agreement(&exact, &res);
        let (recall, mae, p99, max, positive_differs) = (
            a.recall,
            a.mae,
            a.p99_abs_error,
            a.max_abs_error,
            a.positive_differs,
        );
        rows.push(AgreementRow {
            variant: name.clone(),
            index: *ip,
            f16_vectors: *f16,
            seconds,
            time_ratio: seconds / exact_seconds,
            pairs_share: res.work.episode_pairs as f64 / exact.work.episode_pairs.max(1) as f64,
            recall,
            mae,
            p99_abs_error: p99,
            max_abs_error: max,
            positive_differs,
        });
    }
    AgreementReport {
        episodes: cfg.episodes,
        frames: cfg.frames,
        dim: cfg.dim,
        top_m: cfg.params.top_m,
        exact_seconds,
        exact_pairs: exact.work.episode_pairs,
        rows,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_variant_sets_keys_over_the_defaults() {
        let (name, p, f16) =
            parse_variant("wide: episodes_per_query=48, match_radius=0.2, f16=true").expect("ok");
        assert_eq!(name, "wide");
        assert_eq!(p.episodes_per_query, 48);
        assert_eq!(p.match_radius, 0.2);
        assert_eq!(p.links, IndexParams::default().links);
        assert!(f16);
        let (_, p, f16) = parse_variant("default:").expect("ok");
        assert_eq!(p, IndexParams::default());
        assert!(!f16);
    }

    /// Settings over another base keep the base's other keys (`bench scale --index` after
    /// its flags).
    #[test]
    fn settings_apply_over_any_base() {
        let base = IndexParams {
            episodes_per_query: 40,
            ..IndexParams::default()
        };
        let (p, f16) = apply_settings(base, "links=6").expect("ok");
        assert_eq!((p.links, p.episodes_per_query, f16), (6, 40, false));
        let e = apply_settings(base, "query_stride=0").expect_err("zero stride");
        assert!(e.contains("index.query_stride"), "{e}");
    }

    #[test]
    fn a_bad_variant_is_refused_by_name() {
        for (text, culprit) in [
            ("no colon", "NAME:key=value"),
            ("x:links", "\"links\""),
            ("x:linkz=3", "linkz"),
            ("x:links=many", "links"),
            ("x:match_radius=0", "index.match_radius"),
            ("x:f16=1", "f16"),
        ] {
            let e = parse_variant(text).expect_err(text);
            assert!(e.contains(culprit), "{text}: {e}");
        }
    }
}
