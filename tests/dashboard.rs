//! The dashboard and its routes, end to end against a real `urvc serve`:
//!
//! - the retrieval view (`/v1/episodes/{id}/frames/{k}/matches`) against a brute-force
//!   reading of SPEC §2 written here, and against the served labels;
//! - the episode summaries against the served labels, and ETags on the dashboard's polls;
//! - the page itself in Debian's headless Chromium driven by playwright-core
//!   (`tests/browser/dashboard.mjs`): the figures it shows equal `/v1/stats`, its episode
//!   list sorts, and clicking an episode and a frame shows that frame's matches. A screenshot
//!   is saved (`URVC_UPDATE_SCREENSHOT=1` writes it to `docs/dashboard.png`).
//!
//! The browser test needs `chromium`, `node` and `npm ci --prefix tests/browser` (`.ci/run`
//! installs them). Without them it fails, unless `URVC_SKIP_BROWSER=1` is set.

mod service_support;

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use serde_json::Value;
use service_support::*;

/// The background diagnostics of `/v1/stats` finish at a moment of their own and change the
/// stats' ETag when they do; these tests poll for 304s and compare figures, so they run
/// without them (tests/service_diagnostics.rs covers them).
const NO_DIAGNOSTICS: &[(&str, &str)] = &[("URVC_DIAGNOSTICS", "false")];

/// Environment variables of a server start.
type Env<'a> = &'a [(&'a str, &'a str)];
use urvc::model::{validate, Episode, EpisodeRecord, Labels};
use urvc::synth::{generate, SynthConfig};

fn corpus(seed: u64) -> Vec<EpisodeRecord> {
    let mut a = generate(&SynthConfig {
        episodes: 14,
        frames: 40,
        dim: 24,
        seed,
        task: "fold".into(),
        ..SynthConfig::default()
    });
    a.extend(generate(&SynthConfig {
        episodes: 5,
        frames: 20,
        dim: 8,
        seed: seed + 1,
        task: "pour".into(),
        ..SynthConfig::default()
    }));
    a
}

/// Posts `all` in several requests, so the stats history has several versions.
fn seed(server: &Server, all: &[EpisodeRecord]) {
    let refs: Vec<&EpisodeRecord> = all.iter().collect();
    for chunk in refs.chunks(4) {
        let (s, v) = server.post_ndjson(chunk);
        assert_eq!(s, 201, "{v}");
    }
}

/// SPEC §2 read literally: in every other episode of the task, the most similar frame within
/// the band (ties: nearer in time, then earlier), with its similarity in f64.
fn brute_force_representatives(
    query: &Episode,
    k: usize,
    others: &[&Episode],
    tau: f64,
) -> Vec<(String, usize, f64)> {
    let gq = query.time_labels()[k];
    let f = query.frame(k);
    let mut out = Vec::new();
    for e in others {
        let g = e.time_labels();
        let mut best: Option<(usize, f64, f64)> = None;
        for (j, gj) in g.iter().enumerate() {
            if (gj - gq).abs() > tau {
                continue;
            }
            let s: f64 = f
                .iter()
                .zip(e.frame(j).iter())
                .map(|(a, b)| f64::from(*a) * f64::from(*b))
                .sum();
            let d = (gj - gq).abs();
            let better = match best {
                None => true,
                Some((_, bs, bd)) => s > bs + 1e-12 || ((s - bs).abs() <= 1e-12 && d < bd),
            };
            if better {
                best = Some((j, s, d));
            }
        }
        if let Some((j, s, _)) = best {
            out.push((e.id.clone(), j, s));
        }
    }
    out
}

#[test]
fn frame_matches_follow_the_exact_definition_and_explain_the_served_label() {
    let tmp = tempdir();
    // Last, the same store held in f16: the representatives are those of the rounded rows.
    let f16_env: Env<'_> = &[("URVC_DIAGNOSTICS", "false"), ("URVC_VECTORS", "f16")];
    let runs: [(Env<'_>, &[&str]); 3] = [
        (NO_DIAGNOSTICS, &[]),
        (NO_DIAGNOSTICS, &["--top-m", "3", "--rho", "0.5"]),
        (f16_env, &[]),
    ];
    for (env, args) in runs {
        let server = Server::start(tmp.path(), env, args);
        let precision = if env.len() > 1 {
            urvc::vectors::Precision::F16
        } else {
            urvc::vectors::Precision::F32
        };
        let all = corpus(4);
        if server.list().is_empty() {
            seed(&server, &all);
        }
        let (rho, cap) = if args.is_empty() {
            (0.9, usize::MAX)
        } else {
            (0.5, 3)
        };
        let episodes: Vec<Episode> = all
            .iter()
            .map(|r| {
                validate(r.clone())
                    .expect("valid")
                    .with_precision(precision)
            })
            .collect();
        let order = server.list();
        let by_id: HashMap<&str, &Episode> = episodes.iter().map(|e| (e.id.as_str(), e)).collect();
        for (qi, id) in order.iter().enumerate().step_by(5) {
            let q = by_id[id.as_str()];
            let served: Labels = server.labels(id);
            let others: Vec<&Episode> = order
                .iter()
                .filter(|o| *o != id && by_id[o.as_str()].task == q.task)
                .map(|o| by_id[o.as_str()])
                .collect();
            for k in [0, q.len() / 3, q.len() - 1] {
                let (s, m) = server.get(&format!("/v1/episodes/{id}/frames/{k}/matches"));
                assert_eq!(s, 200, "{m}");
                let reps = m["representatives"].as_array().expect("representatives");
                let want = brute_force_representatives(q, k, &others, 0.3);
                assert_eq!(
                    reps.len(),
                    want.len(),
                    "{id} frame {k}: one per other episode"
                );
                let mut got: Vec<(String, usize, f64)> = reps
                    .iter()
                    .map(|r| {
                        (
                            r["episode_id"].as_str().expect("id").to_string(),
                            r["k"].as_u64().expect("k") as usize,
                            r["similarity"].as_f64().expect("sim"),
                        )
                    })
                    .collect();
                got.sort_by(|a, b| a.0.cmp(&b.0));
                let mut want = want;
                want.sort_by(|a, b| a.0.cmp(&b.0));
                for (g, w) in got.iter().zip(&want) {
                    assert_eq!((&g.0, g.1), (&w.0, w.1), "{id} frame {k}: representative");
                    assert!((g.2 - w.2).abs() < 1e-9, "{id} frame {k}: similarity");
                }
                // Sorted by similarity; `used` = the first `m` that reach ρ.
                let sims: Vec<f64> = reps
                    .iter()
                    .map(|r| r["similarity"].as_f64().expect("s"))
                    .collect();
                assert!(sims.windows(2).all(|w| w[0] >= w[1]), "most similar first");
                let used: Vec<&Value> = reps.iter().filter(|r| r["used"] == true).collect();
                let reach = sims.iter().filter(|&&s| s >= rho).count();
                assert_eq!(used.len(), reach.min(cap), "{id} frame {k}");
                assert_eq!(
                    m["num_matches"].as_u64(),
                    Some(u64::from(served.num_matches[k]))
                );
                let mean = if used.is_empty() {
                    served.g[k]
                } else {
                    used.iter()
                        .map(|r| r["g"].as_f64().expect("g"))
                        .sum::<f64>()
                        / used.len() as f64
                };
                assert!(
                    (mean - served.corrected[k]).abs() < 1e-12,
                    "{id} frame {k}: the used matches' mean {mean} is the served ĝ {}",
                    served.corrected[k]
                );
                assert_eq!(m["corrected"].as_f64(), Some(served.corrected[k]));
                assert_eq!(
                    m["thumbnail"],
                    format!("/v1/episodes/{id}/frames/{k}/thumbnail")
                );
            }
            if qi > 12 {
                break;
            }
        }
        // A frame past the end, a frame that is not a number, an unknown episode.
        let id = &order[0];
        let n = server.labels(id).g.len();
        let (s, v) = server.get(&format!("/v1/episodes/{id}/frames/{n}/matches"));
        assert_eq!(
            (s, v["error"]["code"].as_str()),
            (404, Some("no_frame")),
            "{v}"
        );
        assert!(v["error"]["message"]
            .as_str()
            .expect("m")
            .contains(&format!("has {n} stored frames")));
        let (s, v) = server.get(&format!("/v1/episodes/{id}/frames/x/matches"));
        assert_eq!(s, 400, "{v}");
        let (s, v) = server.get("/v1/episodes/nope/frames/0/matches");
        assert_eq!(
            (s, v["error"]["code"].as_str()),
            (404, Some("not_found")),
            "{v}"
        );
        assert!(server.terminate());
    }
}

fn get_with_etag(server: &Server, path: &str, etag: Option<&str>) -> (u16, Option<String>) {
    let mut r = agent().get(&server.url(path));
    if let Some(t) = etag {
        r = r.set("If-None-Match", t);
    }
    match r.call() {
        Ok(resp) => (resp.status(), resp.header("ETag").map(str::to_string)),
        Err(ureq::Error::Status(s, resp)) => (s, resp.header("ETag").map(str::to_string)),
        Err(e) => panic!("GET {path}: {e}"),
    }
}

#[test]
fn episode_summaries_equal_the_labels_and_polls_get_304_until_a_change() {
    let tmp = tempdir();
    let server = Server::start(tmp.path(), NO_DIAGNOSTICS, &[]);
    let all = corpus(9);
    seed(&server, &all[..12]);
    let (s, v) = server.get("/v1/ui/episodes?task=fold");
    assert_eq!(s, 200, "{v}");
    let rows = v["episodes"].as_array().expect("episodes");
    assert_eq!(rows.len(), 12);
    for r in rows {
        let l = server.labels(r["episode_id"].as_str().expect("id"));
        let n = l.g.len() as f64;
        let mac =
            l.g.iter()
                .zip(l.corrected.iter())
                .map(|(g, c)| (c - g).abs())
                .sum::<f64>()
                / n;
        let neg = l.advantage.iter().filter(|&&a| a < -0.02).count() as f64 / n;
        assert!((r["mean_abs_correction"].as_f64().expect("mac") - mac).abs() < 1e-12);
        assert!((r["neg_adv_frac"].as_f64().expect("neg") - neg).abs() < 1e-12);
        assert_eq!(r["frames"].as_u64(), Some(l.g.len() as u64));
    }
    let (s, v) = server.get("/v1/ui/episodes?task=nope");
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (404, Some("unknown_task"))
    );

    let (s, v) = server.get("/v1/ui/overview");
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["episodes"], 12);
    assert_eq!(v["engine"], "auto", "the default engine");
    assert_eq!(v["queue_depth"], 0);
    // Every episode was POSTed within the last minute.
    assert_eq!(v["ingest_per_min_1m"], 12.0);
    assert_eq!(v["tasks"][0]["task"], "fold");

    // Every poll of the page: 200 with an ETag, then 304 for the same ETag, until a write.
    let polls = [
        "/v1/ui/episodes?task=fold",
        "/v1/stats/history?task=fold",
        "/v1/stats?task=fold",
        "/v1/episodes?task=fold",
    ];
    let mut tags = Vec::new();
    for p in polls {
        let (s, tag) = get_with_etag(&server, p, None);
        assert_eq!(s, 200, "{p}");
        let tag = tag.unwrap_or_else(|| panic!("{p} has no ETag"));
        assert_eq!(get_with_etag(&server, p, Some(&tag)).0, 304, "{p}");
        tags.push(tag);
    }
    let (s, v) = server.post_one(&all[12]);
    assert_eq!(s, 201, "{v}");
    for (p, tag) in polls.iter().zip(&tags) {
        assert_eq!(
            get_with_etag(&server, p, Some(tag)).0,
            200,
            "{p} after a write"
        );
    }
    // The static assets are compiled in.
    let r = agent()
        .get(&server.url("/assets/uPlot.iife.min.js"))
        .call()
        .expect("asset");
    assert_eq!(
        r.header("Content-Type"),
        Some("text/javascript; charset=utf-8")
    );
    assert!(r.into_string().expect("js").contains("uPlot"));
    let (s, _) = server.get("/assets/nope.js");
    assert_eq!(s, 404);
}

fn have(cmd: &str, arg: &str) -> bool {
    Command::new(cmd)
        .arg(arg)
        .output()
        .is_ok_and(|o| o.status.success())
}

/// The browser and its driver (tests/browser, playwright-core over Debian's Chromium); `None`
/// only when they are missing and `URVC_SKIP_BROWSER=1` says to skip.
fn browser() -> Option<(std::path::PathBuf, String)> {
    let browser_dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/browser");
    let chromium = std::env::var("URVC_CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
    let missing: Vec<&str> = [
        (!have("node", "--version")).then_some("node"),
        (!Path::new(&chromium).exists()).then_some("chromium (apt-get install chromium)"),
        (!browser_dir.join("node_modules/playwright-core").exists())
            .then_some("playwright-core (npm ci --prefix tests/browser)"),
    ]
    .into_iter()
    .flatten()
    .collect();
    if !missing.is_empty() {
        if std::env::var("URVC_SKIP_BROWSER").as_deref() == Ok("1") {
            eprintln!("SKIPPED: the browser test needs {missing:?} (URVC_SKIP_BROWSER=1 is set)");
            return None;
        }
        panic!(
            "the browser test needs {missing:?}; .ci/run installs them (set URVC_SKIP_BROWSER=1 to skip locally)"
        );
    }
    Some((browser_dir, chromium))
}

/// Runs a driver script of tests/browser on `server`; what it printed, as JSON.
fn drive(browser_dir: &Path, chromium: &str, script: &str, server: &Server, shot: &Path) -> Value {
    let out = Command::new("node")
        .arg(browser_dir.join(script))
        .arg(&server.base)
        .arg(shot)
        .env("URVC_CHROMIUM", chromium)
        .output()
        .expect("run node");
    assert!(
        out.status.success(),
        "the browser run failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "browser output is not JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

/// `serve --demo` seeds a task whose embeddings follow progress and one where a shared scene
/// dominates: the page opens on both verdicts, in words, with what to try for the one that is
/// not informative; it opens the episode time was corrected most on; its axes of versions
/// and frames tick on whole numbers.
#[test]
fn the_demo_page_shows_both_verdicts_first() {
    let Some((browser_dir, chromium)) = browser() else {
        return;
    };
    let tmp = tempdir();
    let server = Server::start(tmp.path(), &[], &["--demo"]);
    let t0 = std::time::Instant::now();
    let verdicts = loop {
        let (_, all) = server.get("/v1/stats");
        let tasks = all["tasks"].as_array().cloned().unwrap_or_default();
        if server.get("/healthz").1["episodes"] == 48
            && tasks.len() == 2
            && tasks.iter().all(|t| t["diagnostics_status"] == "current")
        {
            break tasks;
        }
        assert!(
            t0.elapsed().as_secs() < 120,
            "the demo did not settle: {all}"
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    };
    let page = drive(
        &browser_dir,
        &chromium,
        "verdicts.mjs",
        &server,
        &tmp.path().join("verdicts.png"),
    );
    assert_eq!(
        page["pageErrors"],
        Value::Array(vec![]),
        "script errors on the page"
    );
    assert_eq!(page["firstSection"], "verdicts", "the verdicts come first");
    let banners = page["banners"].as_array().expect("banners");
    assert_eq!(banners.len(), 2, "{banners:?}");
    let mut seen = Vec::new();
    for t in &verdicts {
        let task = t["task"].as_str().expect("task");
        let d = &t["diagnostics"];
        let informative = d["informative"].as_bool().expect("verdict");
        let b = banners
            .iter()
            .find(|b| b["task"] == task)
            .unwrap_or_else(|| panic!("no banner for {task}: {banners:?}"));
        let word = if informative {
            "informative"
        } else {
            "not informative"
        };
        assert_eq!(b["word"], word, "{task}");
        assert_eq!(b["reason"], d["reason"], "{task}: the reason in words");
        let tips = b["tips"].as_array().expect("tips");
        assert_eq!(
            tips.is_empty(),
            informative,
            "{task}: what to try, when not: {tips:?}"
        );
        if !informative {
            assert!(tips
                .iter()
                .any(|x| x.as_str().is_some_and(|x| x.contains("camera"))));
        }
        // The default engine, `auto`, says where the task switches to the graphs.
        let frames = t["frames"].as_u64().expect("frames");
        let switch = t["switch_frames"]
            .as_u64()
            .expect("switch_frames under auto");
        assert_eq!(t["engine"], "exact", "{task}: the demo is below the switch");
        assert_eq!(
            b["engine"],
            format!(
                "matched exactly; switches to hnsw at {} frames ({} now)",
                thousands(switch),
                thousands(frames)
            ),
            "{task}"
        );
        seen.push((task.to_string(), informative));
    }
    seen.sort();
    assert_eq!(
        seen,
        [
            ("demo_fold".to_string(), true),
            ("demo_shared_scene".to_string(), false)
        ]
    );
    // The episode open without a click: the task's largest mean |ĝ − g|.
    let task = page["task"].as_str().expect("task");
    let (_, eps) = server.get(&format!("/v1/ui/episodes?task={task}"));
    let rows = eps["episodes"].as_array().expect("rows");
    let most = rows.iter().fold(&rows[0], |a, b| {
        if b["mean_abs_correction"].as_f64() > a["mean_abs_correction"].as_f64() {
            b
        } else {
            a
        }
    });
    assert_eq!(page["openedEpisode"], most["episode_id"]);
    // Whole-number ticks: no blank label (a fractional split would be one), at least two.
    let all_ticks = page["versionTicks"]
        .as_array()
        .expect("ticks")
        .iter()
        .chain(std::iter::once(&page["frameTicks"]));
    for ticks in all_ticks {
        let ticks: Vec<&str> = ticks
            .as_array()
            .expect("ticks")
            .iter()
            .filter_map(Value::as_str)
            .collect();
        assert!(ticks.len() >= 2, "{ticks:?}");
        assert!(ticks.iter().all(|t| t.parse::<i64>().is_ok()), "{ticks:?}");
    }
}

#[test]
fn dashboard_in_headless_chromium_shows_the_stats_and_a_frames_matches() {
    let Some((browser_dir, chromium)) = browser() else {
        return;
    };
    let tmp = tempdir();
    let server = Server::start(tmp.path(), NO_DIAGNOSTICS, &[]);
    let all = corpus(21);
    seed(&server, &all);
    let shot = tmp.path().join("dashboard.png");
    let page = drive(&browser_dir, &chromium, "dashboard.mjs", &server, &shot);
    assert_eq!(
        page["pageErrors"],
        Value::Array(vec![]),
        "script errors on the page"
    );
    // Only the thumbnails may fail (these episodes came without images).
    for e in page["consoleErrors"].as_array().expect("console") {
        let e = e.as_str().expect("text");
        assert!(e.contains("/thumbnail"), "console error: {e}");
    }

    // At a glance: the service's own figures.
    let (_, health) = server.get("/healthz");
    assert_eq!(page["glance"]["episodes"], health["episodes"].to_string());
    assert_eq!(page["glance"]["frames"], health["frames"].to_string());
    assert_eq!(
        page["glance"]["version"],
        health["corpus_version"].to_string()
    );
    assert_eq!(page["glance"]["engine"], "auto");
    assert_eq!(page["glance"]["queue"], "0");
    assert_eq!(page["tasks"], serde_json::json!(["fold", "pour"]));

    // The task's figures are /v1/stats's, value for value.
    let task = page["task"].as_str().expect("task");
    let (_, stats) = server.get(&format!("/v1/stats?task={task}"));
    let shown = page["stats"].as_array().expect("stats");
    let keys: Vec<&str> = shown
        .iter()
        .map(|s| s["key"].as_str().expect("key"))
        .collect();
    for k in [
        "coverage_band@0.90",
        "coverage_band@0.955",
        "roughness",
        "neg_adv_frac",
        "corr_time",
        "mean_abs_correction",
        "mean_matches",
        "episodes",
        "frames",
    ] {
        assert!(keys.contains(&k), "the page shows {k}: {keys:?}");
    }
    for s in shown {
        let k = s["key"].as_str().expect("key");
        assert_eq!(s["value"], stats[k], "{k}");
        let text = match (k, stats[k].as_f64()) {
            ("episodes" | "frames", _) => stats[k].to_string(),
            (_, Some(x)) => format!("{x:.4}"),
            (_, None) => "–".to_string(),
        };
        assert_eq!(s["text"], text, "{k}");
    }
    assert_eq!(page["historyCharts"].as_array().map(Vec::len), Some(6));

    // The episode list: every episode of the task, by mean |ĝ − g| descending, then ascending.
    let served: HashMap<String, Labels> = server
        .list()
        .into_iter()
        .filter_map(|id| {
            let l = server.labels(&id);
            (l.task == task).then_some((id, l))
        })
        .collect();
    let mac = |id: &str| {
        let l = &served[id];
        l.g.iter()
            .zip(l.corrected.iter())
            .map(|(g, c)| (c - g).abs())
            .sum::<f64>()
            / l.g.len() as f64
    };
    let ids = |key: &str| -> Vec<String> {
        page[key]
            .as_array()
            .expect("rows")
            .iter()
            .map(|r| r["id"].as_str().expect("id").to_string())
            .collect()
    };
    let desc = ids("episodesDefault");
    assert_eq!(desc.len(), served.len());
    assert!(
        desc.windows(2).all(|w| mac(&w[0]) >= mac(&w[1])),
        "{desc:?}"
    );
    let asc = ids("episodesAscending");
    assert!(asc.windows(2).all(|w| mac(&w[0]) <= mac(&w[1])), "{asc:?}");
    for r in page["episodesDefault"].as_array().expect("rows") {
        let id = r["id"].as_str().expect("id");
        assert_eq!(r["mac"], format!("{:.4}", mac(id)));
    }

    // The clicked frame's matches are the service's retrieval view of that frame.
    let episode = page["episode"].as_str().expect("episode");
    assert_eq!(episode, desc[0]);
    let frame_name = page["frameName"].as_str().expect("frame");
    let k: usize = frame_name
        .split(' ')
        .next()
        .and_then(|x| x.parse().ok())
        .unwrap_or_else(|| panic!("frame name {frame_name:?}"));
    assert_eq!(frame_name, format!("{k} of {episode}"));
    let (s, m) = server.get(&format!("/v1/episodes/{episode}/frames/{k}/matches"));
    assert_eq!(s, 200, "{m}");
    let want: Vec<(String, f64, bool)> = m["representatives"]
        .as_array()
        .expect("reps")
        .iter()
        .map(|r| {
            (
                r["episode_id"].as_str().expect("id").to_string(),
                r["similarity"].as_f64().expect("s"),
                r["used"].as_bool().expect("used"),
            )
        })
        .collect();
    let got: Vec<(String, f64, bool)> = page["matches"]
        .as_array()
        .expect("matches")
        .iter()
        .map(|r| {
            (
                r["episode"].as_str().expect("id").to_string(),
                r["similarity"].as_f64().expect("s"),
                r["used"].as_bool().expect("used"),
            )
        })
        .collect();
    assert_eq!(got, want);
    assert_eq!(
        page["frameUsed"],
        served[episode].num_matches[k].to_string()
    );
    assert_eq!(
        page["frameCorrected"],
        format!("{:.4}", served[episode].corrected[k])
    );

    // Switching the task shows the other task's figures and episodes.
    let other = page["otherTask"].as_str().expect("a second task");
    let (_, other_stats) = server.get(&format!("/v1/stats?task={other}"));
    for s in page["otherStats"].as_array().expect("stats") {
        let k = s["key"].as_str().expect("key");
        assert_eq!(s["value"], other_stats[k], "{other}: {k}");
    }
    let mut shown: Vec<String> = page["otherEpisodes"]
        .as_array()
        .expect("episodes")
        .iter()
        .map(|v| v.as_str().expect("id").to_string())
        .collect();
    shown.sort();
    let mut want: Vec<String> = all
        .iter()
        .filter(|r| r.task.as_deref() == Some(other))
        .map(|r| r.episode_id.clone())
        .collect();
    want.sort();
    assert_eq!(shown, want);

    let png = std::fs::read(&shot).expect("screenshot");
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    if std::env::var("URVC_UPDATE_SCREENSHOT").as_deref() == Ok("1") {
        let docs = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs");
        std::fs::create_dir_all(&docs).expect("docs");
        std::fs::write(docs.join("dashboard.png"), png).expect("write docs/dashboard.png");
    }
}

/// `n` with commas between thousands, as the page writes counts.
fn thousands(n: u64) -> String {
    let digits = n.to_string();
    let mut out = String::new();
    for (i, c) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}
