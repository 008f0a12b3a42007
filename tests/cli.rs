//! The `urvc` binary end to end on synthetic corpora: files, stdin/stdout, exit codes.

use std::io::Write;
use std::path::Path;
use std::process::{Command, Output, Stdio};

use urvc::correct::{correct_corpus, RunOptions};
use urvc::model::{read_jsonl, Labels, Params};

fn urvc(args: &[&str], stdin: Option<&[u8]>) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_urvc"))
        .args(args)
        .stdin(if stdin.is_some() {
            Stdio::piped()
        } else {
            Stdio::null()
        })
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("urvc starts");
    if let Some(bytes) = stdin {
        let mut pipe = child.stdin.take().expect("stdin");
        pipe.write_all(bytes).expect("write stdin");
    }
    child.wait_with_output().expect("urvc finishes")
}

fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "status {:?}, stderr: {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout.clone()).expect("utf-8")
}

fn synth(dir: &Path, name: &str, extra: &[&str]) -> String {
    let path = dir.join(name).to_string_lossy().into_owned();
    let mut args = vec![
        "synth",
        "--episodes",
        "8",
        "--frames",
        "20",
        "--dim",
        "16",
        "--seed",
        "3",
        "-o",
        &path,
    ];
    args.extend_from_slice(extra);
    ok(&urvc(&args, None));
    path
}

#[test]
fn correct_writes_one_label_line_per_episode_equal_to_the_library() {
    let dir = tempfile::tempdir().unwrap();
    let input = synth(dir.path(), "eps.jsonl", &[]);
    let output = dir.path().join("labels.jsonl");
    ok(&urvc(
        &[
            "correct",
            "-i",
            &input,
            "-o",
            output.to_str().unwrap(),
            "--rho",
            "0.8",
        ],
        None,
    ));
    let text = std::fs::read_to_string(&output).unwrap();
    let labels: Vec<Labels> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(labels.len(), 8);

    let episodes = read_jsonl(std::io::BufReader::new(
        std::fs::File::open(&input).unwrap(),
    ))
    .unwrap();
    let params = Params {
        rho: 0.8,
        ..Params::default()
    };
    let res = correct_corpus(
        &episodes,
        &params,
        RunOptions::default(),
        &urvc::correct::AllPairs,
        &mut |_, _| {},
    )
    .unwrap();
    let want = res.labels_in_input_order(&episodes);
    for (got, want) in labels.iter().zip(want) {
        assert_eq!(got, want);
    }
    let positives: usize = labels
        .iter()
        .flat_map(|l| l.positive.iter())
        .filter(|&&p| p)
        .count();
    let frames: usize = labels.iter().map(|l| l.g.len()).sum();
    assert_eq!(positives, (frames as f64 * 0.2).ceil() as usize);
    // Some frames found matches: the corpus is informative at rho = 0.8.
    assert!(labels
        .iter()
        .flat_map(|l| l.num_matches.iter())
        .any(|&m| m > 0));
}

#[test]
fn stdin_to_stdout_pipeline_matches_files() {
    let dir = tempfile::tempdir().unwrap();
    let corpus = ok(&urvc(
        &[
            "synth",
            "--episodes",
            "5",
            "--frames",
            "12",
            "--dim",
            "8",
            "-o",
            "-",
        ],
        None,
    ));
    assert_eq!(corpus.lines().count(), 5);
    let piped = ok(&urvc(
        &["correct", "-i", "-", "-o", "-"],
        Some(corpus.as_bytes()),
    ));
    let file = dir.path().join("c.jsonl");
    std::fs::write(&file, &corpus).unwrap();
    let out = dir.path().join("l.jsonl");
    ok(&urvc(
        &[
            "correct",
            "-i",
            file.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ],
        None,
    ));
    assert_eq!(piped, std::fs::read_to_string(out).unwrap());
}

#[test]
fn stats_prints_every_spec_metric_and_ground_truth() {
    let dir = tempfile::tempdir().unwrap();
    let input = synth(dir.path(), "eps.jsonl", &[]);
    let text = ok(&urvc(&["stats", "-i", &input], None));
    let v: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    for key in [
        "coverage_band@0.90",
        "coverage_band@0.955",
        "coverage_any@0.90",
        "coverage_any@0.955",
        "roughness",
        "neg_adv_frac",
        "corr_time",
        "mean_abs_correction",
        "mean_matches",
        "episodes",
        "frames",
        "corpus_version",
    ] {
        assert!(v.get(key).is_some(), "missing {key} in {v}");
    }
    assert_eq!(v["episodes"], 8);
    assert!(v["ground_truth"]["spearman_corrected"].is_number());
    // ρ off the fixed thresholds gets its own key.
    let text = ok(&urvc(&["stats", "-i", &input, "--rho", "0.85"], None));
    let v: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    assert!(v["coverage_band@0.85"].is_number());
    let band = v["coverage_band@0.85"].as_f64().unwrap();
    let any = v["coverage_any@0.85"].as_f64().unwrap();
    assert!(any >= band, "the band can only lower coverage");
}

#[test]
fn scaling_prints_json_on_stdout_and_a_table_on_stderr() {
    let dir = tempfile::tempdir().unwrap();
    let input = synth(dir.path(), "eps.jsonl", &[]);
    let out = urvc(
        &[
            "scaling",
            "-i",
            &input,
            "--sizes",
            "2,4,8,50",
            "--repeats",
            "3",
        ],
        None,
    );
    let text = ok(&out);
    let table = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> = table.lines().filter(|l| !l.starts_with("urvc:")).collect();
    assert!(lines[0].contains("coverage_band@0.90"), "{table}");
    assert_eq!(lines.len(), 1 + 3, "{table}");
    assert_eq!(text.lines().count(), 1, "stdout is the JSON only: {text}");
    let rows: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    assert_eq!(rows.as_array().unwrap().len(), 3);
    assert_eq!(rows[2]["size"], 8);
    // The full corpus has one subset only: no spread.
    assert_eq!(rows[2]["coverage_band_std"], 0.0);
}

#[test]
fn bad_input_exits_2_with_one_line_naming_the_culprit() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.jsonl");
    std::fs::write(
        &bad,
        "{\"episode_id\":\"ok\",\"embeddings\":[[1,0]]}\n{\"episode_id\":\"rig-7\",\"embeddings\":[[1,0],[0,0]]}\n",
    )
    .unwrap();
    let out_path = dir.path().join("out.jsonl");
    let out = urvc(
        &[
            "correct",
            "-i",
            bad.to_str().unwrap(),
            "-o",
            out_path.to_str().unwrap(),
        ],
        None,
    );
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    for needle in ["line 2", "\"rig-7\"", "frame 1", "zero vector"] {
        assert!(err.contains(needle), "{err} lacks {needle}");
    }
    assert!(!out_path.exists(), "no output is left behind on bad input");

    let out = urvc(&["correct", "-i", "/nonexistent/x.jsonl", "-o", "-"], None);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/x.jsonl"));

    let good = synth(dir.path(), "g.jsonl", &[]);
    let out = urvc(&["correct", "-i", &good, "-o", "-", "--rho", "1.5"], None);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("rho"));
    // `auto` switches as a service's corpus grows; a batch run is refused, naming it.
    let out = urvc(
        &["correct", "-i", &good, "-o", "-", "--engine", "auto"],
        None,
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--engine auto"));
}

#[test]
fn synth_is_deterministic_and_its_knobs_act() {
    let dir = tempfile::tempdir().unwrap();
    let a = synth(dir.path(), "a.jsonl", &[]);
    let b = synth(dir.path(), "b.jsonl", &[]);
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    // Time as a good proxy: no slips, stalls or speed changes → g tracks true progress.
    let good = synth(
        dir.path(),
        "good.jsonl",
        &[
            "--slip-rate",
            "0",
            "--stall-rate",
            "0",
            "--speed-jitter",
            "0",
        ],
    );
    let bad = synth(
        dir.path(),
        "bad.jsonl",
        &[
            "--slip-rate",
            "3",
            "--stall-rate",
            "3",
            "--speed-jitter",
            "0.5",
        ],
    );
    let time_spearman = |path: &str| -> f64 {
        let text = ok(&urvc(&["stats", "-i", path], None));
        let v: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
        v["ground_truth"]["spearman_time"].as_f64().unwrap()
    };
    let (g, b) = (time_spearman(&good), time_spearman(&bad));
    assert!(g > 0.99, "time tracks progress without slips: {g}");
    assert!(
        b < g - 0.02,
        "slips and stalls make time a worse proxy: {b} vs {g}"
    );
}

/// What Python's own XML parser finds in an SVG file: every `<text>` (whitespace trimmed)
/// and the number of drawn lines (`<polyline>`), or the parse error.
fn svg_contents(path: &Path) -> (Vec<String>, usize) {
    let script = r#"
import json, sys, xml.etree.ElementTree as ET
root = ET.parse(sys.argv[1]).getroot()
ns = "{http://www.w3.org/2000/svg}"
assert root.tag == ns + "svg", root.tag
texts = [" ".join(t.itertext()).strip() for t in root.iter(ns + "text")]
print(json.dumps([texts, len(list(root.iter(ns + "polyline")))]))
"#;
    let out = Command::new("python3")
        .args(["-c", script])
        .arg(path)
        .output()
        .expect("python3");
    assert!(
        out.status.success(),
        "{} is not valid SVG: {}",
        path.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("json")
}

/// `scaling --plot` draws coverage and roughness per task with their spread, and `stats
/// --plot DIR` one file per task with the similarity distribution against ρ and the
/// matched-g spread against the uniform band, their figures the stats' own.
#[test]
fn plots_are_valid_svg_with_the_expected_series() {
    let dir = tempfile::tempdir().unwrap();
    let a = synth(dir.path(), "a.jsonl", &["--task", "fold"]);
    let b = synth(dir.path(), "b.jsonl", &["--task", "pour", "--shared", "1"]);
    let both = dir.path().join("both.jsonl");
    // The helper's seed is fixed: the second task's ids get a prefix of their own.
    let text = std::fs::read_to_string(&a).unwrap()
        + &std::fs::read_to_string(&b)
            .unwrap()
            .replace("\"synth-3-", "\"pour-");
    std::fs::write(&both, text).unwrap();
    let input = both.to_str().unwrap();

    let svg = dir.path().join("scaling.svg");
    ok(&urvc(
        &[
            "scaling",
            "-i",
            input,
            "--sizes",
            "2,4,8",
            "--repeats",
            "2",
            "--plot",
            svg.to_str().unwrap(),
        ],
        None,
    ));
    let (texts, lines) = svg_contents(&svg);
    for task in ["fold", "pour"] {
        for series in ["coverage", "roughness"] {
            let label = format!("{task} ({series}, mean ± std)");
            assert!(texts.contains(&label), "{label:?} not in {texts:?}");
        }
    }
    // A line per task and panel, and an error bar per point (3 sizes × 2 tasks × 2 panels).
    assert!(lines >= 2 * 2 + 12, "{lines} lines");
    let bad = urvc(&["scaling", "-i", input, "--plot", "out.png"], None);
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("*.svg"));

    // A directory that cannot be made (a file is in the way): refused, naming it.
    let blocked = dir.path().join("blocked");
    std::fs::write(&blocked, b"").unwrap();
    let bad = urvc(
        &["stats", "-i", input, "--plot", blocked.to_str().unwrap()],
        None,
    );
    assert_eq!(bad.status.code(), Some(2));
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("--plot") && err.contains("blocked"), "{err}");

    let plots = dir.path().join("plots");
    let stats = ok(&urvc(
        &["stats", "-i", input, "--plot", plots.to_str().unwrap()],
        None,
    ));
    for line in stats.lines() {
        let s: serde_json::Value = serde_json::from_str(line).unwrap();
        let task = s["task"].as_str().unwrap();
        let d = &s["diagnostics"];
        let (texts, _) = svg_contents(&plots.join(format!("{task}.svg")));
        let has = |want: &str| texts.iter().any(|t| t == want);
        let rho = d["rho_effective"].as_f64().unwrap();
        let share = 100.0 * d["share_reaching_rho"].as_f64().unwrap();
        let want_rho = format!("ρ = {rho:.3}: {share:.0}% of pairs reach it");
        assert!(has(&want_rho), "{want_rho:?} not in {texts:?}");
        let sp = &d["specificity"];
        for want in [
            format!(
                "matched frames: {:.4}",
                sp["matched_spread"].as_f64().unwrap()
            ),
            format!(
                "uniform in the band: {:.4}",
                sp["uniform_spread"].as_f64().unwrap()
            ),
            format!(
                "matched-g spread: ratio {:.2} (informative below 0.6)",
                sp["ratio"].as_f64().unwrap()
            ),
        ] {
            assert!(has(&want), "{want:?} not in {texts:?}");
        }
        let count = d["episode_best_similarity"]["count"].as_u64().unwrap();
        let want = format!("best per (frame, other episode) (p05 … p95, {count} values)");
        assert!(has(&want), "{want:?} not in {texts:?}");
    }
}
