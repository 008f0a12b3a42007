//! The informativeness verdict, and each option beyond the paper on a hand case.

mod common;

use common::episode;
use urvc::correct::diagnostics::Diagnostics;
use urvc::correct::{correct_corpus, CorpusResult, RunOptions};
use urvc::model::{validate, Episode, Labels, Params, Refine};
use urvc::synth::{generate, SynthConfig};

fn run(episodes: &[Episode], p: &Params, diagnostics: bool) -> CorpusResult {
    let opts = RunOptions {
        diagnostics,
        ..RunOptions::default()
    };
    correct_corpus(episodes, p, opts, &urvc::correct::AllPairs, &mut |_, _| {}).expect("corrects")
}

fn labels_of<'a>(res: &'a CorpusResult, id: &str) -> &'a Labels {
    res.tasks[0]
        .labels
        .iter()
        .find(|l| l.episode_id == id)
        .expect("episode present")
}

fn synth(cfg: SynthConfig) -> Vec<Episode> {
    generate(&cfg)
        .into_iter()
        .map(|r| validate(r).expect("synth is valid"))
        .collect()
}

fn small(progress_weight: f64, shared: f64) -> SynthConfig {
    SynthConfig {
        episodes: 14,
        frames: 40,
        dim: 32,
        seed: 11,
        progress_weight,
        shared,
        ..SynthConfig::default()
    }
}

fn verdict(corpus: &[Episode]) -> Diagnostics {
    let res = run(corpus, &Params::default(), true);
    res.tasks[0]
        .stats
        .diagnostics
        .clone()
        .expect("diagnostics asked for")
}

fn unit(theta: f64) -> Vec<f32> {
    vec![theta.cos() as f32, theta.sin() as f32, 0.0]
}

#[test]
fn embeddings_independent_of_progress_are_judged_not_informative() {
    // Every frame shares a dominant scene vector: cosine ≥ 0.98 everywhere, coverage ~100%,
    // yet nothing in the embedding follows progress.
    let d = verdict(&synth(small(0.0, 3.0)));
    assert!(!d.informative, "{d:?}");
    assert!(d.reason.contains("spread ratio"), "{}", d.reason);
    assert!(d.specificity.ratio > 0.8, "{:?}", d.specificity);
    assert!(
        d.warnings
            .iter()
            .any(|w| w.contains("filters almost nothing")),
        "{:?}",
        d.warnings
    );
    // The null correction is nearly the real one.
    assert!(
        d.null_test.correction_correlation.unwrap_or(0.0) > 0.5,
        "{:?}",
        d.null_test
    );
}

#[test]
fn embeddings_following_progress_are_judged_informative() {
    let d = verdict(&synth(small(1.0, 0.0)));
    assert!(d.informative, "{d:?}");
    assert!(d.reason.contains("spread ratio"), "{}", d.reason);
    assert!(d.specificity.ratio < 0.6, "{:?}", d.specificity);
}

#[test]
fn a_corpus_without_matches_is_judged_not_informative() {
    // No shared component and no progress signal: cross-episode cosine is near 0.
    let d = verdict(&synth(small(0.0, 0.0)));
    assert!(!d.informative);
    assert!(d.reason.contains("have a match"), "{}", d.reason);
    assert_eq!(d.matched_share, 0.0);
}

#[test]
fn options_off_and_diagnostics_leave_labels_bit_identical() {
    let corpus = synth(small(1.0, 0.0));
    let plain = run(&corpus, &Params::default(), false);
    let explicit = Params {
        refine: Refine::default(),
        ..Params::default()
    };
    let with_diag = run(&corpus, &explicit, true);
    assert_eq!(plain.tasks[0].labels, with_diag.tasks[0].labels);
    // A δ wider than any similarity gap keeps every match: the same labels, bit for bit.
    let wide = Params {
        refine: Refine {
            delta: Some(2.0),
            ..Refine::default()
        },
        ..Params::default()
    };
    assert_eq!(
        plain.tasks[0].labels,
        run(&corpus, &wide, false).tasks[0].labels
    );
}

/// `a` at g = .5; `b` (sim cos .1, g .5), `d` (cos .2, g .25), `c` (cos .3, g .75).
fn fan() -> Vec<Episode> {
    vec![
        episode("a", &[unit(0.0)], &[0], 2),
        episode("b", &[unit(0.1)], &[1], 4),
        episode("c", &[unit(0.3)], &[2], 4),
        episode("d", &[unit(-0.2)], &[0], 4),
    ]
}

#[test]
fn delta_keeps_only_matches_near_the_best() {
    // cos .1 = .9950, cos .2 = .9801, cos .3 = .9553.
    let with = |d: f64| Params {
        refine: Refine {
            delta: Some(d),
            ..Refine::default()
        },
        ..Params::default()
    };
    let res = run(&fan(), &with(0.02), false);
    assert!((labels_of(&res, "a").corrected[0] - (0.5 + 0.25) / 2.0).abs() < 1e-12);
    let res = run(&fan(), &with(0.001), false);
    assert_eq!(labels_of(&res, "a").corrected[..], [0.5]);
    let res = run(&fan(), &with(0.05), false);
    assert!((labels_of(&res, "a").corrected[0] - (0.5 + 0.25 + 0.75) / 3.0).abs() < 1e-12);
}

#[test]
fn temperature_weights_matches_by_similarity() {
    let t = 0.01;
    let p = Params {
        refine: Refine {
            temperature: Some(t),
            ..Refine::default()
        },
        ..Params::default()
    };
    let res = run(&fan(), &p, false);
    let s = [0.1f64.cos(), 0.2f64.cos(), 0.3f64.cos()];
    let g = [0.5, 0.25, 0.75];
    let w: Vec<f64> = s.iter().map(|x| ((x - s[0]) / t).exp()).collect();
    let want = w.iter().zip(g).map(|(w, g)| w * g).sum::<f64>() / w.iter().sum::<f64>();
    let got = labels_of(&res, "a").corrected[0];
    assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    // A high temperature tends to the plain mean.
    let p = Params {
        refine: Refine {
            temperature: Some(1e6),
            ..Refine::default()
        },
        ..Params::default()
    };
    let got = labels_of(&run(&fan(), &p, false), "a").corrected[0];
    assert!((got - 0.5).abs() < 1e-6, "{got}");
}

#[test]
fn rho_quantile_sets_the_threshold_from_the_data() {
    // Three single-frame episodes at g = .5, .4, .6 (all within τ of each other), with
    // similarities ab = cos .1, bc = cos .2, ac = cos .3. The six (frame, episode) best
    // scores sorted: ac ac bc bc ab ab; the median (index round(2.5) = 3) is bc.
    let corpus = vec![
        episode("a", &[unit(0.0)], &[0], 2),
        episode("b", &[unit(0.1)], &[1], 5),
        episode("c", &[unit(0.3)], &[2], 5),
    ];
    let p = Params {
        rho: 0.0,
        refine: Refine {
            rho_quantile: Some(0.5),
            ..Refine::default()
        },
        ..Params::default()
    };
    let res = run(&corpus, &p, true);
    assert!((labels_of(&res, "a").corrected[0] - 0.4).abs() < 1e-12);
    assert!((labels_of(&res, "b").corrected[0] - 0.55).abs() < 1e-12);
    assert!((labels_of(&res, "c").corrected[0] - 0.4).abs() < 1e-12);
    let d = res.tasks[0].stats.diagnostics.as_ref().unwrap();
    assert!(
        (d.rho_effective - 0.2f64.cos()).abs() < 1e-6,
        "{}",
        d.rho_effective
    );
}

#[test]
fn centring_removes_the_shared_component_before_similarity() {
    // A dominant shared direction makes two different views similar (cos ≈ .990 ≥ ρ);
    // after subtracting the task mean they point in opposite directions.
    let a = episode("a", &[vec![10.0, 1.0, 0.0]], &[0], 2); // g = .5
    let b = episode("b", &[vec![10.0, 0.0, 1.0]], &[1], 2); // g = 1
    let wide = Params {
        tau: 0.6,
        ..Params::default()
    };
    let plain = run(&[a.clone(), b.clone()], &wide, false);
    assert_eq!(labels_of(&plain, "a").corrected[..], [1.0]);
    for (center, whiten) in [(true, false), (false, true)] {
        let p = Params {
            tau: 0.6,
            refine: Refine {
                center,
                whiten,
                ..Refine::default()
            },
            ..Params::default()
        };
        let res = run(&[a.clone(), b.clone()], &p, false);
        assert_eq!(
            labels_of(&res, "a").corrected[..],
            [0.5],
            "center {center} whiten {whiten}"
        );
        assert_eq!(labels_of(&res, "b").corrected[..], [1.0]);
    }
}
