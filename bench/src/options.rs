//! `urvc-bench options`: time, the paper's default and each option beyond it, side by side on
//! synthetic corpora with known progress where embeddings are informative, weakly so, or not
//! at all.

use serde::Serialize;

use urvc::correct::{correct_task, RunOptions};
use urvc::model::{validate, Episode, Params};
use urvc::synth::{generate, SynthConfig};

/// One line of `urvc-bench options`: a labelling variant on one synthetic regime.
#[derive(Debug, Clone, Serialize)]
pub struct OptionsRow {
    pub regime: String,
    pub variant: String,
    pub spearman: Option<f64>,
    pub voc: Option<f64>,
    pub mae: f64,
    pub regression_precision: Option<f64>,
    pub regression_recall: Option<f64>,
    pub informative: Option<bool>,
}

/// The regimes of `urvc-bench options`: name and synth knobs (progress weight, shared scene).
pub const OPTION_REGIMES: [(&str, f64, f64); 3] = [
    ("informative (w=1, shared=0)", 1.0, 0.0),
    ("weak (w=0.1, shared=3)", 0.1, 3.0),
    ("uninformative (w=0, shared=3)", 0.0, 3.0),
];

/// The variants of `urvc-bench options`: the paper's default and each option beyond it.
pub fn option_variants() -> Vec<(&'static str, urvc::model::Refine)> {
    use urvc::model::Refine;
    let r = Refine::default;
    vec![
        ("paper default", r()),
        (
            "rho_quantile 0.9",
            Refine {
                rho_quantile: Some(0.9),
                ..r()
            },
        ),
        (
            "delta 0.005",
            Refine {
                delta: Some(0.005),
                ..r()
            },
        ),
        (
            "temperature 0.005",
            Refine {
                temperature: Some(0.005),
                ..r()
            },
        ),
        (
            "center",
            Refine {
                center: true,
                ..r()
            },
        ),
        (
            "whiten",
            Refine {
                whiten: true,
                ..r()
            },
        ),
        (
            "center + rho_quantile 0.9",
            Refine {
                center: true,
                rho_quantile: Some(0.9),
                ..r()
            },
        ),
        (
            "center + temperature 0.05",
            Refine {
                center: true,
                temperature: Some(0.05),
                ..r()
            },
        ),
    ]
}

/// Runs `urvc-bench options`: time, the paper's default and each option, side by side, on
/// synthetic corpora with known progress in each regime.
pub fn bench_options(episodes: usize, frames: usize, dim: usize, seed: u64) -> Vec<OptionsRow> {
    let mut rows = Vec::new();
    for (regime, w, shared) in OPTION_REGIMES {
        let cfg = SynthConfig {
            episodes,
            frames,
            dim,
            seed,
            progress_weight: w,
            shared,
            ..SynthConfig::default()
        };
        let corpus: Vec<Episode> = generate(&cfg)
            .into_iter()
            .filter_map(|r| validate(r).ok())
            .collect();
        let refs: Vec<&Episode> = corpus.iter().collect();
        let opts = RunOptions {
            diagnostics: true,
            threads: 2,
            ..RunOptions::default()
        };
        let mut first = true;
        for (name, refine) in option_variants() {
            let params = Params {
                refine,
                ..Params::default()
            };
            let res = correct_task(
                "bench",
                &refs,
                &params,
                opts,
                &urvc::correct::AllPairs,
                &mut |_| {},
            );
            let gt = res.stats.ground_truth.clone();
            if first {
                // Time itself, from the same run's ground truth.
                if let Some(gt) = &gt {
                    rows.push(OptionsRow {
                        regime: regime.to_string(),
                        variant: "time g = t/T".into(),
                        spearman: gt.spearman_time,
                        voc: gt.voc_time,
                        mae: gt.mae_time,
                        regression_precision: None,
                        regression_recall: None,
                        informative: None,
                    });
                }
                first = false;
            }
            if let Some(gt) = gt {
                rows.push(OptionsRow {
                    regime: regime.to_string(),
                    variant: name.to_string(),
                    spearman: gt.spearman_corrected,
                    voc: gt.voc_corrected,
                    mae: gt.mae_corrected,
                    regression_precision: gt.regression_precision,
                    regression_recall: gt.regression_recall,
                    informative: res.stats.diagnostics.as_ref().map(|d| d.informative),
                });
            }
        }
    }
    rows
}
