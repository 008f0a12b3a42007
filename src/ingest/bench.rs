//! `urvc bench embed`: images per second through the encoder, against Python onnxruntime running
//! the same model on the same images in the same run (a ratio, since these machines are shared
//! and noisy), and the share of urvc's time spent decoding and resizing.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::decode::decode_compressed;
use super::{Encoder, EncoderConfig};

/// Parameters of `urvc bench embed`.
#[derive(Debug, Clone)]
pub struct EmbedBenchConfig {
    /// The model; default a ViT-shaped model with random weights made by
    /// `bench/embed/make_bench_encoder.py`.
    pub model: Option<PathBuf>,
    pub ort_lib: Option<PathBuf>,
    /// JPEG camera frames synthesised, of `width × height`.
    pub images: usize,
    pub width: u32,
    pub height: u32,
    pub batch_size: usize,
    /// Intra-op threads, the same on both sides.
    pub threads: usize,
    /// Passes timed; the best is kept.
    pub repeats: usize,
    /// Where `make_bench_encoder.py` and `embed_python.py` are.
    pub scripts: PathBuf,
}

/// What `urvc bench embed` measured.
#[derive(Debug, Clone, Serialize)]
pub struct EmbedBenchReport {
    pub model: String,
    pub images: usize,
    pub image_size: (u32, u32),
    pub input_size: (u32, u32),
    pub batch_size: usize,
    pub threads: usize,
    /// Model only, on pixels preprocessed beforehand.
    pub urvc_model_images_per_s: f64,
    pub python_model_images_per_s: f64,
    /// urvc ÷ Python, model only (≥ 1: urvc adds no overhead of its own).
    pub model_ratio: f64,
    /// JPEG decode + resize + normalise + model.
    pub urvc_end_to_end_images_per_s: f64,
    pub python_end_to_end_images_per_s: f64,
    pub end_to_end_ratio: f64,
    pub decode_ms_per_image: f64,
    pub resize_ms_per_image: f64,
    /// Share of urvc's end-to-end time spent decoding and resizing.
    pub decode_resize_share: f64,
    pub onnxruntime: String,
}

#[derive(Deserialize)]
struct PythonReport {
    model_images_per_s: f64,
    end_to_end_images_per_s: f64,
    onnxruntime: String,
}

/// A deterministic camera-like frame: smooth gradients with texture, so JPEG has work to do.
fn frame(i: usize, w: u32, h: u32) -> image::RgbImage {
    image::RgbImage::from_fn(w, h, |x, y| {
        let t = i as f64 * 0.37;
        let v = |a: f64, b: f64| {
            let s = (f64::from(x) * a + t).sin() * (f64::from(y) * b - t).cos();
            let grain = ((x.wrapping_mul(7919) ^ y.wrapping_mul(104_729)) % 23) as f64;
            (128.0 + 100.0 * s + grain) as u8
        };
        image::Rgb([v(0.031, 0.017), v(0.011, 0.043), v(0.023, 0.029)])
    })
}

fn run_python(script: &Path, args: &[String]) -> Result<String, String> {
    let out = Command::new("python3")
        .arg(script)
        .args(args)
        .output()
        .map_err(|e| format!("cannot run python3 {}: {e}", script.display()))?;
    if !out.status.success() {
        return Err(format!(
            "{} failed: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// Runs the benchmark; errors are one line naming what failed (a missing library, Python).
pub fn bench_embed(cfg: &EmbedBenchConfig) -> Result<EmbedBenchReport, String> {
    if cfg.images == 0 || cfg.batch_size == 0 || cfg.repeats == 0 {
        return Err("--images, --batch-size and --repeats must be at least 1".into());
    }
    let dir = std::env::temp_dir().join(format!("urvc-bench-embed-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
    let result = run(cfg, &dir);
    let _ = std::fs::remove_dir_all(&dir);
    result
}

fn run(cfg: &EmbedBenchConfig, dir: &Path) -> Result<EmbedBenchReport, String> {
    let model = match &cfg.model {
        Some(m) => m.clone(),
        None => {
            let m = dir.join("bench_encoder.onnx");
            run_python(
                &cfg.scripts.join("make_bench_encoder.py"),
                &[m.display().to_string()],
            )?;
            m
        }
    };
    let mut ecfg = EncoderConfig::new(&model);
    ecfg.ort_lib = cfg.ort_lib.clone();
    ecfg.batch_size = cfg.batch_size;
    ecfg.intra_threads = cfg.threads;
    let enc = Encoder::load(&ecfg).map_err(|e| e.to_string())?;

    let mut paths = Vec::with_capacity(cfg.images);
    let mut jpegs = Vec::with_capacity(cfg.images);
    for i in 0..cfg.images {
        let mut bytes = Vec::new();
        let img = frame(i, cfg.width, cfg.height);
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 90)
            .encode_image(&img)
            .map_err(|e| format!("encoding a JPEG: {e}"))?;
        let path = dir.join(format!("frame_{i:04}.jpg"));
        std::fs::write(&path, &bytes).map_err(|e| format!("writing {}: {e}", path.display()))?;
        paths.push(path);
        jpegs.push(bytes);
    }

    let per = enc.pixels_per_image();
    let n = cfg.images;
    let mut pixels = vec![0f32; per * n];
    let (mut decode_s, mut resize_s) = (f64::INFINITY, f64::INFINITY);
    for _ in 0..cfg.repeats {
        let t = Instant::now();
        let images: Vec<_> = jpegs
            .iter()
            .map(|b| decode_compressed(b))
            .collect::<Result<_, _>>()?;
        decode_s = decode_s.min(t.elapsed().as_secs_f64());
        let t = Instant::now();
        for (img, out) in images.iter().zip(pixels.chunks_mut(per)) {
            enc.preprocess_into(img, out);
        }
        resize_s = resize_s.min(t.elapsed().as_secs_f64());
    }
    let model_pass = |pixels: &[f32]| -> Result<(), String> {
        for (k, chunk) in pixels.chunks(per * cfg.batch_size).enumerate() {
            let m = chunk.len() / per;
            enc.embed_preprocessed(chunk, m)
                .map_err(|e| format!("batch {k}: {e}"))?;
        }
        Ok(())
    };
    model_pass(&pixels[..per * cfg.batch_size.min(n)])?; // warm-up
    let mut model_s = f64::INFINITY;
    for _ in 0..cfg.repeats {
        let t = Instant::now();
        model_pass(&pixels)?;
        model_s = model_s.min(t.elapsed().as_secs_f64());
    }

    let mut args = vec![
        "--model".to_string(),
        model.display().to_string(),
        "--threads".into(),
        cfg.threads.to_string(),
        "--batch".into(),
        cfg.batch_size.to_string(),
        "--repeats".into(),
        cfg.repeats.to_string(),
    ];
    args.extend(paths.iter().map(|p| p.display().to_string()));
    let py: PythonReport =
        serde_json::from_str(run_python(&cfg.scripts.join("embed_python.py"), &args)?.trim())
            .map_err(|e| format!("embed_python.py printed no report: {e}"))?;

    // Time urvc again after Python: the machines are shared, and a burst of load during one
    // side's turn would otherwise bias the ratio. Both sides keep their best pass.
    for _ in 0..cfg.repeats {
        let t = Instant::now();
        model_pass(&pixels)?;
        model_s = model_s.min(t.elapsed().as_secs_f64());
    }

    let e2e_s = decode_s + resize_s + model_s;
    let urvc_model = n as f64 / model_s;
    let urvc_e2e = n as f64 / e2e_s;
    Ok(EmbedBenchReport {
        model: model.display().to_string(),
        images: n,
        image_size: (cfg.width, cfg.height),
        input_size: enc.input_size(),
        batch_size: cfg.batch_size,
        threads: cfg.threads,
        urvc_model_images_per_s: urvc_model,
        python_model_images_per_s: py.model_images_per_s,
        model_ratio: urvc_model / py.model_images_per_s,
        urvc_end_to_end_images_per_s: urvc_e2e,
        python_end_to_end_images_per_s: py.end_to_end_images_per_s,
        end_to_end_ratio: urvc_e2e / py.end_to_end_images_per_s,
        decode_ms_per_image: decode_s * 1e3 / n as f64,
        resize_ms_per_image: resize_s * 1e3 / n as f64,
        decode_resize_share: (decode_s + resize_s) / e2e_s,
        onnxruntime: py.onnxruntime,
    })
}

/// Parameters of `urvc bench import`.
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

/// What `urvc bench import` measured.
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

/// Runs `urvc bench import`; errors are one line naming what failed.
pub fn bench_import(cfg: &ImportBenchConfig) -> Result<ImportBenchReport, String> {
    use super::lerobot::{embed_episodes, plan_episodes, Dataset, ImportOptions, Sampling};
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
        let model = match &cfg.model {
            Some(m) => m.clone(),
            None => {
                let m = dir.join("bench_encoder.onnx");
                run_python(
                    &cfg.embed_scripts.join("make_bench_encoder.py"),
                    &[m.display().to_string()],
                )?;
                m
            }
        };
        let mut ecfg = EncoderConfig::new(&model);
        ecfg.ort_lib = cfg.ort_lib.clone();
        ecfg.batch_size = cfg.batch_size;
        ecfg.intra_threads = cfg.threads;
        let enc = Encoder::load(&ecfg).map_err(|e| e.to_string())?;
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
            let mut files = super::lerobot::table::DataFiles::default();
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
                    super::video::each_frame_at(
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
