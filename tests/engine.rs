//! The exact engine against hand-computed cases, SPEC's properties, and an O(N²) oracle.

mod common;

use common::{episode, oracle, random_corpus, with_task};
use urvc::correct::advantage::{advantage, positive_labels};
use urvc::correct::exact::{match_pair, EpisodeView, MatchParams, PairScratch};
use urvc::correct::matches::{MatchState, Slot};
use urvc::correct::{correct_corpus, label_episodes, CorpusResult, RunOptions};
use urvc::model::{Episode, Labels, Params};

fn run(episodes: &[Episode], p: &Params) -> CorpusResult {
    correct_corpus(
        episodes,
        p,
        RunOptions::default(),
        &urvc::correct::AllPairs,
        &mut |_, _| {},
    )
    .expect("corrects")
}

fn labels_of<'a>(res: &'a CorpusResult, id: &str) -> &'a Labels {
    res.tasks
        .iter()
        .flat_map(|t| &t.labels)
        .find(|l| l.episode_id == id)
        .expect("episode present")
}

fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

fn unit(theta: f32) -> Vec<f32> {
    vec![theta.cos(), theta.sin(), 0.0]
}

// ---------------------------------------------------------------- hand-computed cases

#[test]
fn lone_episode_keeps_time_labels() {
    let e = episode("solo", &[unit(0.0), unit(0.1), unit(0.2)], &[0, 5, 9], 10);
    let res = run(&[e], &Params::default());
    let l = labels_of(&res, "solo");
    assert_eq!(l.corrected[..], [0.1, 0.6, 1.0]);
    assert_eq!(l.g, l.corrected);
    assert_eq!(l.num_matches[..], [0, 0, 0]);
}

#[test]
fn identical_content_at_other_pace_swaps_time_labels() {
    // Same four views; A records them at g = .25 .5 .75 1, B at g = .125 .375 .625 1.
    let views = vec![
        vec![1.0, 0.0, 0.0],
        vec![0.0, 1.0, 0.0],
        vec![0.0, 0.0, 1.0],
        vec![0.0, 0.6, 0.8],
    ];
    let a = episode("a", &views, &[0, 1, 2, 3], 4);
    let b = episode("b", &views, &[0, 2, 4, 7], 8);
    let res = run(&[a, b], &Params::default());
    assert_eq!(
        labels_of(&res, "a").corrected[..],
        [0.125, 0.375, 0.625, 1.0]
    );
    assert_eq!(labels_of(&res, "b").corrected[..], [0.25, 0.5, 0.75, 1.0]);
    assert_eq!(labels_of(&res, "a").num_matches[..], [1, 1, 1, 1]);
}

#[test]
fn match_below_rho_is_ignored() {
    let a = episode("a", &[vec![1.0, 0.0]], &[0], 2); // g = 0.5
    let b = episode("b", &[vec![0.8, 0.6]], &[1], 2); // g = 1.0, similarity 0.8
    let strict = Params {
        rho: 0.9,
        tau: 0.6,
        ..Params::default()
    };
    let res = run(&[a.clone(), b.clone()], &strict);
    assert_eq!(labels_of(&res, "a").corrected[..], [0.5]);
    assert_eq!(labels_of(&res, "a").num_matches[..], [0]);
    let loose = Params {
        rho: 0.75,
        ..strict
    };
    let res = run(&[a, b], &loose);
    assert_eq!(labels_of(&res, "a").corrected[..], [1.0]);
    assert_eq!(labels_of(&res, "b").corrected[..], [0.5]);
}

#[test]
fn match_outside_band_is_ignored_and_band_is_inclusive() {
    // Identical vectors at g = 0.25 and g = 0.75: |Δg| = 0.5 exactly.
    let a = episode("a", &[vec![1.0, 0.0]], &[0], 4);
    let b = episode("b", &[vec![1.0, 0.0]], &[2], 4);
    let narrow = Params {
        tau: 0.49,
        ..Params::default()
    };
    let res = run(&[a.clone(), b.clone()], &narrow);
    assert_eq!(labels_of(&res, "a").corrected[..], [0.25]);
    let edge = Params {
        tau: 0.5,
        ..Params::default()
    };
    let res = run(&[a, b], &edge);
    assert_eq!(labels_of(&res, "a").corrected[..], [0.75]);
    assert_eq!(labels_of(&res, "b").corrected[..], [0.25]);
}

#[test]
fn ties_prefer_nearer_time_then_smaller_frame() {
    let q = vec![1.0, 0.0, 0.0];
    let other = vec![0.0, 1.0, 0.0];
    let a = episode("a", std::slice::from_ref(&q), &[0], 2); // g = 0.5
                                                             // Equal similarity at g = .25 and .75 (equal |Δg|): the smaller frame, g = .25, wins.
    let b = episode(
        "b",
        &[q.clone(), other.clone(), q.clone(), other.clone()],
        &[0, 1, 2, 3],
        4,
    );
    let res = run(&[a.clone(), b], &Params::default());
    assert_eq!(labels_of(&res, "a").corrected[..], [0.25]);
    // Equal similarity at g = .25 and .625: the nearer, g = .625, wins.
    let c = episode(
        "c",
        &[q.clone(), other.clone(), q.clone(), other],
        &[1, 3, 4, 7],
        8,
    );
    let res = run(&[a, c], &Params::default());
    assert_eq!(labels_of(&res, "a").corrected[..], [0.625]);
}

#[test]
fn top_m_keeps_the_most_similar_and_breaks_ties_by_ingest_order() {
    let a = episode("a", &[unit(0.0)], &[0], 2); // g = 0.5
                                                 // Similarities cos(θ): b .995, c .955, d .980, e .980 (d and e tie; d is earlier).
    let b = episode("b", &[unit(0.1)], &[1], 4); // g = .5
    let c = episode("c", &[unit(0.3)], &[2], 4); // g = .75
    let d = episode("d", &[unit(0.2)], &[0], 4); // g = .25
    let e = episode("e", &[unit(-0.2)], &[6], 10); // g = .7
    let corpus = [a, b, c, d, e];
    let p = Params {
        rho: 0.9,
        top_m: Some(2),
        ..Params::default()
    };
    let res = run(&corpus, &p);
    assert!(close(
        &labels_of(&res, "a").corrected,
        &[(0.5 + 0.25) / 2.0],
        1e-12
    ));
    assert_eq!(labels_of(&res, "a").num_matches[..], [2]);
    let p3 = Params {
        top_m: Some(3),
        ..p
    };
    let res = run(&corpus, &p3);
    // b, then d and e (an exact tie: cos is even), then c.
    assert!(close(
        &labels_of(&res, "a").corrected,
        &[(0.5 + 0.25 + 0.7) / 3.0],
        1e-12
    ));
    let uncapped = Params { top_m: None, ..p };
    let res = run(&corpus, &uncapped);
    assert!(close(
        &labels_of(&res, "a").corrected,
        &[(0.5 + 0.75 + 0.25 + 0.7) / 4.0],
        1e-12
    ));
}

#[test]
fn cap_ties_go_to_the_earlier_ingested_episode() {
    // Exact ties: b and c hold the very same vector as each other, at different times.
    let a = episode("a", &[vec![1.0, 0.0]], &[0], 2); // g = .5
    let b = episode("b", &[vec![0.96, 0.28]], &[0], 4); // g = .25
    let c = episode("c", &[vec![0.96, 0.28]], &[2], 4); // g = .75
    let p = Params {
        top_m: Some(1),
        ..Params::default()
    };
    let res = run(&[a.clone(), b.clone(), c.clone()], &p);
    assert_eq!(labels_of(&res, "a").corrected[..], [0.25]);
    let res = run(&[a, c, b], &p);
    assert_eq!(labels_of(&res, "a").corrected[..], [0.75]);
}

#[test]
fn advantage_rescales_near_the_end() {
    // n = 5, h = 0.4: H = 2.
    let r = advantage(&[0.0, 0.1, 0.3, 0.6, 1.0], 0.4);
    let want = [0.3, 0.5, 0.7, 2.0 / 1.0 * (1.0 - 0.6), 0.8];
    assert!(close(&r, &want, 1e-12), "{r:?}");
    // n = 4, h = 0.5: H = 2; k = 2 has one frame left: 2/1 · (ĝ3 − ĝ2).
    let r = advantage(&[0.2, 0.4, 0.5, 0.9], 0.5);
    assert!(close(&r, &[0.3, 0.5, 0.8, 0.8], 1e-12), "{r:?}");
    assert_eq!(advantage(&[0.7], 0.05), vec![0.0]);
    assert_eq!(
        advantage(&[0.1, 0.4], 0.05),
        vec![0.30000000000000004, 0.30000000000000004]
    );
}

#[test]
fn positives_are_top_q_with_ties_by_episode_then_frame() {
    let e0 = [0.5, 0.1, 0.5];
    let e1 = [0.5, 0.2];
    let p = positive_labels(&[&e0, &e1], 0.4); // ceil(0.4 · 5) = 2
    assert_eq!(p, vec![vec![true, false, true], vec![false, false]]);
    let p = positive_labels(&[&e0, &e1], 0.6); // 3
    assert_eq!(p, vec![vec![true, false, true], vec![true, false]]);
    let p = positive_labels(&[&e1, &e0], 0.4); // e1 is now the earlier episode
    assert_eq!(p, vec![vec![true, false], vec![true, false, false]]);
}

// ---------------------------------------------------------------- properties

fn params_grid() -> Vec<Params> {
    let base = Params {
        rho: 0.7,
        ..Params::default()
    };
    vec![
        base,
        Params {
            top_m: Some(2),
            ..base
        },
        Params {
            tau: 0.1,
            rho: 0.5,
            ..base
        },
        Params {
            tau: 1.0,
            rho: -1.0,
            top_m: Some(3),
            ..base
        },
    ]
}

#[test]
fn exact_engine_equals_plain_loop() {
    for seed in 0..12u64 {
        for quantised in [false, true] {
            let corpus = random_corpus(seed, 2 + (seed as usize % 5), 40, quantised);
            for p in params_grid() {
                let p = if quantised {
                    Params { rho: 0.25, ..p }
                } else {
                    p
                };
                let res = run(&corpus, &p);
                let want = oracle(&corpus, &p);
                for (e, (c, nm)) in corpus.iter().zip(&want) {
                    let l = labels_of(&res, &e.id);
                    assert!(
                        close(&l.corrected, c, 1e-6),
                        "seed {seed} quantised {quantised} {p:?} episode {}:\n{:?}\n{:?}",
                        e.id,
                        l.corrected,
                        c
                    );
                    assert_eq!(&l.num_matches[..], &nm[..], "seed {seed} {p:?}");
                }
            }
        }
    }
}

#[test]
fn correction_stays_within_the_band() {
    for seed in 0..20u64 {
        let corpus = random_corpus(100 + seed, 6, 30, seed % 2 == 0);
        for p in params_grid() {
            let res = run(&corpus, &p);
            for l in res.tasks.iter().flat_map(|t| &t.labels) {
                for (c, g) in l.corrected.iter().zip(l.g.iter()) {
                    assert!(
                        (c - g).abs() <= p.tau + 1e-12,
                        "|ĝ−g| = {} > τ",
                        (c - g).abs()
                    );
                }
            }
        }
    }
}

#[test]
fn permuting_episode_order_changes_nothing_but_tie_order() {
    for seed in 0..8u64 {
        let corpus = random_corpus(200 + seed, 6, 30, false);
        let mut reversed = corpus.clone();
        reversed.reverse();
        for p in params_grid() {
            let a = run(&corpus, &p);
            let b = run(&reversed, &p);
            let mut positives = (0, 0);
            for e in &corpus {
                let (x, y) = (labels_of(&a, &e.id), labels_of(&b, &e.id));
                assert!(
                    close(&x.corrected, &y.corrected, 1e-12),
                    "seed {seed} {p:?}"
                );
                assert!(close(&x.advantage, &y.advantage, 1e-12));
                assert_eq!(x.num_matches, y.num_matches);
                positives.0 += x.positive.iter().filter(|&&v| v).count();
                positives.1 += y.positive.iter().filter(|&&v| v).count();
            }
            assert_eq!(positives.0, positives.1);
        }
    }
}

#[test]
fn duplicating_a_frame_does_not_reweight_its_episode() {
    // Frame k of episode 0 is recorded again one step later (same view). An episode counts
    // once per frame whatever its sampling: other episodes' frames keep the same number of
    // matches and move by at most that one time step, except where the copy sits exactly on
    // the band edge of a frame (entering a band its original was outside of).
    let p = Params {
        rho: 0.7,
        ..Params::default()
    };
    for seed in 0..10u64 {
        let corpus = random_corpus(300 + seed, 5, 25, false);
        let e0 = &corpus[0];
        // Re-sample e0 on a doubled clock so there is room for the copy: idx → 2·idx.
        let idx2: Vec<u64> = e0.frame_index.iter().map(|i| 2 * i).collect();
        let rows: Vec<Vec<f32>> = (0..e0.len()).map(|k| e0.frame(k).to_vec()).collect();
        let t2 = 2 * e0.num_frames;
        let base_e0 = episode(&e0.id, &rows, &idx2, t2);
        let k = e0.len() / 2;
        let mut rows_d = rows.clone();
        rows_d.insert(k + 1, rows[k].clone());
        let mut idx_d = idx2.clone();
        idx_d.insert(k + 1, idx2[k] + 1);
        let dup_e0 = episode(&e0.id, &rows_d, &idx_d, t2);
        let g_dup = (idx2[k] + 2) as f64 / t2 as f64;
        let step = 1.0 / t2 as f64;

        let mut base = corpus.clone();
        base[0] = base_e0;
        let mut dup = corpus.clone();
        dup[0] = dup_e0;
        let (ra, rb) = (run(&base, &p), run(&dup, &p));
        for e in &corpus[1..] {
            let (x, y) = (labels_of(&ra, &e.id), labels_of(&rb, &e.id));
            for i in 0..x.g.len() {
                let edge = ((x.g[i] - g_dup).abs() - p.tau).abs() <= step + 1e-12;
                if edge {
                    continue;
                }
                assert_eq!(x.num_matches[i], y.num_matches[i], "seed {seed}");
                assert!(
                    (x.corrected[i] - y.corrected[i]).abs() <= step + 1e-12,
                    "seed {seed}"
                );
            }
        }
    }
}

#[test]
fn tasks_are_kept_apart() {
    let a: Vec<Episode> = random_corpus(400, 4, 20, false)
        .into_iter()
        .map(|e| with_task(e, "fold"))
        .collect();
    let b: Vec<Episode> = random_corpus(401, 5, 20, false)
        .into_iter()
        .map(|e| with_task(e, "pour"))
        .collect();
    let mut mixed = Vec::new();
    for i in 0..5 {
        if let Some(e) = b.get(i) {
            mixed.push(e.clone());
        }
        if let Some(e) = a.get(i) {
            mixed.push(e.clone());
        }
    }
    let p = Params {
        rho: 0.5,
        ..Params::default()
    };
    let (alone_a, alone_b, both) = (run(&a, &p), run(&b, &p), run(&mixed, &p));
    assert_eq!(both.tasks.len(), 2);
    for e in a.iter().chain(&b) {
        let alone = if e.task == "fold" { &alone_a } else { &alone_b };
        assert_eq!(labels_of(alone, &e.id), labels_of(&both, &e.id));
    }
    let fold = both.tasks.iter().find(|t| t.task == "fold").unwrap();
    assert_eq!(fold.stats, alone_a.tasks[0].stats);
}

#[test]
fn match_state_grows_and_shrinks_to_the_batch_answer() {
    // The incremental path: episodes matched pair by pair into a MatchState, one removed,
    // must label exactly as the batch engine does on the corpus without it.
    for (seed, cap) in [(500u64, None), (501, Some(2)), (502, Some(1))] {
        let corpus = random_corpus(seed, 6, 25, false);
        let p = Params {
            rho: 0.6,
            top_m: cap,
            ..Params::default()
        };
        let g: Vec<Vec<f64>> = corpus.iter().map(Episode::time_labels).collect();
        let views: Vec<EpisodeView<'_>> = corpus
            .iter()
            .zip(&g)
            .map(|(e, g)| EpisodeView::of(e, g))
            .collect();
        let mut state = MatchState::default();
        let mut scratch = PairScratch::default();
        let mp = MatchParams::for_params(&p, false);
        // Ingest one by one: each new episode against every stored one.
        for n in 0..corpus.len() {
            state.insert_episode(n as Slot, corpus[n].len());
            for old in 0..n {
                let pair = match_pair(views[old], views[n], &mp, &mut scratch);
                state.add_pair(old as Slot, n as Slot, &pair);
            }
        }
        state.remove_episode(2);
        let slots: Vec<Slot> = state.slots().collect();
        assert_eq!(slots, vec![0, 1, 3, 4, 5]);
        let gs: Vec<Vec<f64>> = slots.iter().map(|&s| g[s as usize].clone()).collect();
        let inc = label_episodes(&state, &slots, &gs, &p, u64::from);

        let rest: Vec<Episode> = corpus
            .iter()
            .enumerate()
            .filter(|(i, _)| *i != 2)
            .map(|(_, e)| e.clone())
            .collect();
        let batch = run(&rest, &p);
        for (s, l) in slots.iter().zip(&inc) {
            let b = labels_of(&batch, &corpus[*s as usize].id);
            assert!(close(&l.corrected, &b.corrected, 1e-12), "seed {seed}");
            assert_eq!(l.num_matches[..], b.num_matches[..]);
            assert_eq!(&l.positive[..], &b.positive[..]);
        }
    }
}
