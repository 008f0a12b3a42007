//! `urvc-bench` run as a user runs it.

/// `urvc-bench scale` streams its corpus through the write path, reports the curve's last
/// point and the memory, and audits the restarted corpus's labels on the episodes asked.
#[test]
fn bench_scale_reports_its_curve_and_audits_the_labels() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_urvc-bench"))
        .args([
            "scale",
            "--episodes",
            "40",
            "--frames",
            "20",
            "--dim",
            "24",
            "--top-m",
            "4",
            "--episodes-per-query",
            "6",
            "--vectors",
            "f16",
            "--index",
            "fit_frames=300",
            "--audit",
            "4",
        ])
        .env("RUST_LOG", "warn")
        .output()
        .expect("run urvc-bench scale");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("report JSON");
    let points = v["points"].as_array().expect("points");
    let last = points.last().expect("a point");
    assert_eq!(last["episodes"], 40, "{v}");
    assert_eq!(last["frames"], 800, "{v}");
    assert_eq!(last["engine"], "hnsw", "{v}");
    assert!(v["peak_rss_mib"].as_f64().unwrap_or(0.0) > 0.0, "{v}");
    let a = &v["audit"];
    assert_eq!(a["episodes"], 40, "{v}");
    assert_eq!(a["episodes_audited"], 4, "{v}");
    assert_eq!(a["frames_audited"], 80, "{v}");
    assert_eq!(a["pairs"], 4 * 39 - 6, "{v}");
    let mae = a["mae"].as_f64().expect("mae");
    let max = a["max_abs_error"].as_f64().expect("max");
    assert!((0.0..=max).contains(&mae) && max <= 0.6, "{v}");
}
