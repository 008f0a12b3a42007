//! `urvc-bench import`: a LeRobot dataset's frames decoded and embedded by the import pipeline,
//! against Python (PyAV decode + onnxruntime, same model, same frames) in the same run: images
//! per second as a ratio, the decode share of each side, and how busy the cores were.

use std::path::PathBuf;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::embed::{load_encoder, run_python};

/// Parameters of `urvc-bench import`.
#[derive(Debug, Clone)]
pub struct ImportBenchConfig {
    /// A LeRobot dataset; default one written by `tests/data/make_lerobot_fixtures.py
    /// --bench` (v3.0, one AV1 camera) of `episodes × length` frames of `width × height`.
    pub dataset: Option<PathBuf>,
    pub episodes: usize,
    pub length: usize,
    pub width: u32,
    pub height: u32,
    /// Frames embedded per second of each episode (as `urvc import --fps`).
    pub fps: f64,
    /// The model; default the ViT-shaped one of `bench embed`.
    pub model: Option<PathBuf>,
    pub ort_lib: Option<PathBuf>,
    pub batch_size: usize,
    /// ONNX Runtime intra-op threads, the same on both sides.
    pub threads: usize,
    /// urvc and Python passes, alternating; each side keeps its best.
    pub repeats: usize,
    /// Where `make_bench_encoder.py` is.
    pub embed_scripts: PathBuf,
    /// Where `make_lerobot_fixtures.py` and `reference_lerobot_embed.py` are.
    pub peer_scripts: PathBuf,
}

/// What `urvc-bench import` measured.
#[derive(Debug, Clone, Serialize)]
pub struct ImportBenchReport {
    pub dataset: String,
    pub cameras: Vec<String>,
    pub episodes: usize,
    /// Images embedded per pass (kept frames × cameras).
    pub images: usize,
    pub model: String,
    pub threads: usize,
    /// The import pipeline end to end (tables, decode, preprocess, encoder, episodes built).
    pub urvc_images_per_s: f64,
    /// PyAV decode + PIL/numpy preprocessing + onnxruntime, the same frames.
    pub python_images_per_s: f64,
    /// urvc ÷ Python.
    pub ratio: f64,
    /// urvc's decode + preprocess alone (no encoder), images/s.
    pub urvc_decode_images_per_s: f64,
    /// Share of urvc's decode + encode work that is decoding (decode ÷ (decode + encode),
    /// each timed alone); the pipeline overlaps the two.
    pub urvc_decode_share: f64,
    /// The same share on Python's side (its passes do not overlap).
    pub python_decode_share: f64,
    /// CPU seconds per wall second of urvc's pipeline pass (2 = both cores busy).
    pub urvc_cores_busy: f64,
    pub onnxruntime: String,
}

#[derive(Deserialize)]
struct PeerReport {
    decode_secs: f64,
    embed_secs: f64,
    total_secs: f64,
    frames: usize,
    onnxruntime: String,
}

/// CPU time (user + system) this process has used, in seconds.
fn cpu_seconds() -> f64 {
    let mut u = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: `rusage` is plain integers, so the zeroed value is a valid one; getrusage
    // writes one `rusage` through the pointer, which is valid and exclusively ours, and on
    // failure leaves the zeroes, which are read as no time.
    let u = unsafe {
        libc::getrusage(libc::RUSAGE_SELF, u.as_mut_ptr());
        u.assume_init()
    };
    let s = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    s(u.ru_utime) + s(u.ru_stime)
}

/// Runs `urvc-bench import`; errors are one line naming what failed.
pub fn bench_import(cfg: &ImportBenchConfig) -> Result<ImportBenchReport, String> {
    use urvc::ingest::lerobot::{embed_episodes, plan_episodes, Dataset, ImportOptions, Sampling};
    if cfg.repeats == 0 || cfg.batch_size == 0 {
        return Err("--repeats and --batch-size must be at least 1".into());
    }
    let dir = std::env::temp_dir().join(format!("urvc-bench-import-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
    let result = (|| {
        let root = match &cfg.dataset {
            Some(d) => d.clone(),
            None => {
                let d = dir.join("dataset");
                eprintln!(
                    "bench import: writing a v3.0 AV1 dataset of {} × {} frames of {}×{} …",
                    cfg.episodes, cfg.length, cfg.width, cfg.height
                );
                run_python(
                    &cfg.peer_scripts.join("make_lerobot_fixtures.py"),
                    &[
                        d.display().to_string(),
                        "--bench".into(),
                        "--episodes".into(),
                        cfg.episodes.to_string(),
                        "--length".into(),
                        cfg.length.to_string(),
                        "--width".into(),
                        cfg.width.to_string(),
                        "--height".into(),
                        cfg.height.to_string(),
                    ],
                )?;
                d
            }
        };
        let (enc, model) = load_encoder(
            cfg.model.as_deref(),
            &cfg.embed_scripts,
            &dir,
            cfg.ort_lib.clone(),
            cfg.batch_size,
            cfg.threads,
        )?;
        let dataset = Dataset::open(&root).map_err(|e| e.to_string())?;
        let mut opts = ImportOptions::new(&dataset);
        opts.sampling = if cfg.fps == 0.0 {
            Sampling::All
        } else {
            Sampling::Fps(cfg.fps)
        };
        let (cameras, plans) = plan_episodes(&dataset, &opts).map_err(|e| e.to_string())?;

        // The frames each episode keeps, for the peer (from a pass of the pipeline itself).
        let mut kept: std::collections::BTreeMap<u64, Vec<u64>> = Default::default();
        let pass = |mut kept: Option<&mut std::collections::BTreeMap<u64, Vec<u64>>>| {
            let mut images = 0usize;
            let mut encode = 0.0;
            let mut failed = None;
            let (t, c) = (Instant::now(), cpu_seconds());
            let r = embed_episodes(
                &dataset,
                &cameras,
                &plans,
                &opts,
                Some(&enc),
                &mut |plan, result| match result {
                    Ok(rec) => {
                        if let (Some(k), Some(f)) = (kept.as_deref_mut(), rec.frame_index) {
                            k.insert(plan.episode.episode_index, f);
                        }
                    }
                    Err(e) => failed = Some(e.to_string()),
                },
                &mut |p| {
                    images = p.frames;
                    encode = p.encode_secs;
                },
            );
            let (wall, cpu) = (t.elapsed().as_secs_f64(), cpu_seconds() - c);
            r.map_err(|e| e.to_string())?;
            if let Some(e) = failed {
                return Err(e);
            }
            Ok::<_, String>((images, wall, cpu, encode))
        };
        pass(Some(&mut kept))?; // warm-up, and the frames
        let frames_json = dir.join("frames.json");
        let m: serde_json::Map<String, serde_json::Value> = kept
            .iter()
            .map(|(e, f)| (e.to_string(), serde_json::json!(f)))
            .collect();
        std::fs::write(&frames_json, serde_json::Value::Object(m).to_string())
            .map_err(|e| format!("writing {}: {e}", frames_json.display()))?;

        // Decode + preprocess alone, as the pipeline's decode thread does it.
        let decode_pass = || -> Result<(usize, f64), String> {
            let per = enc.pixels_per_image();
            let mut out = vec![0f32; per];
            let mut files = urvc::ingest::lerobot::table::DataFiles::default();
            let t = Instant::now();
            let mut n = 0;
            for plan in &plans {
                let table = files
                    .episode(&dataset, &plan.episode, None)
                    .map_err(|e| e.to_string())?;
                let frames = &kept[&plan.episode.episode_index];
                let ts: Vec<f64> = frames
                    .iter()
                    .map(|&f| table.timestamp[f as usize])
                    .collect();
                for key in &cameras {
                    let span = &plan.episode.videos[key];
                    let wanted: Vec<f64> = ts.iter().map(|t| span.from_timestamp + t).collect();
                    urvc::ingest::video::each_frame_at(
                        &dataset.root.join(&span.path),
                        &wanted,
                        opts.tolerance_s,
                        0,
                        &mut |img| {
                            enc.preprocess_into(&img, &mut out);
                            n += 1;
                            true
                        },
                    )
                    .map_err(|e| e.to_string())?;
                }
            }
            Ok((n, t.elapsed().as_secs_f64()))
        };

        let mut peer_args = vec![
            "--dataset".to_string(),
            root.display().to_string(),
            "--model".into(),
            model.display().to_string(),
            "--frames".into(),
            frames_json.display().to_string(),
            "--batch".into(),
            cfg.batch_size.to_string(),
            "--threads".into(),
            cfg.threads.to_string(),
        ];
        for c in &cameras {
            peer_args.push("--camera".into());
            peer_args.push(c.clone());
        }
        let peer_script = cfg.peer_scripts.join("reference_lerobot_embed.py");
        let (mut best_urvc, mut best_cpu, mut best_encode) = (f64::INFINITY, 0.0, 0.0);
        let mut best_decode = f64::INFINITY;
        let mut best_py: Option<PeerReport> = None;
        let mut images = 0;
        for _ in 0..cfg.repeats {
            let (n, wall, cpu, encode) = pass(None)?;
            images = n;
            if wall < best_urvc {
                (best_urvc, best_cpu, best_encode) = (wall, cpu, encode);
            }
            let (_, d) = decode_pass()?;
            best_decode = best_decode.min(d);
            let py: PeerReport = serde_json::from_str(
                run_python(&peer_script, &peer_args)?
                    .lines()
                    .last()
                    .unwrap_or_default(),
            )
            .map_err(|e| format!("reference_lerobot_embed.py printed no report: {e}"))?;
            if best_py
                .as_ref()
                .is_none_or(|b| py.total_secs < b.total_secs)
            {
                best_py = Some(py);
            }
        }
        let py = best_py.ok_or("no Python pass ran")?;
        if py.frames != images {
            return Err(format!(
                "the peer embedded {} images, urvc {images}",
                py.frames
            ));
        }
        let urvc_rate = images as f64 / best_urvc;
        let py_rate = py.frames as f64 / py.total_secs;
        Ok(ImportBenchReport {
            dataset: root.display().to_string(),
            cameras: cameras.clone(),
            episodes: plans.len(),
            images,
            model: model.display().to_string(),
            threads: cfg.threads,
            urvc_images_per_s: urvc_rate,
            python_images_per_s: py_rate,
            ratio: urvc_rate / py_rate,
            urvc_decode_images_per_s: images as f64 / best_decode,
            urvc_decode_share: best_decode / (best_decode + best_encode),
            python_decode_share: py.decode_secs / (py.decode_secs + py.embed_secs),
            urvc_cores_busy: best_cpu / best_urvc,
            onnxruntime: py.onnxruntime,
        })
    })();
    let _ = std::fs::remove_dir_all(&dir);
    result
}
