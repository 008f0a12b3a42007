//! `urvc-bench embed`: images per second through the encoder, against Python onnxruntime running
//! the same model on the same images in the same run (a ratio, since these machines are shared
//! and noisy), and the share of urvc's time spent decoding and resizing.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use urvc::ingest::decode::decode_compressed;
use urvc::ingest::{Encoder, EncoderConfig};

/// Parameters of `urvc-bench embed`.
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

/// What `urvc-bench embed` measured.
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

pub(crate) fn run_python(script: &Path, args: &[String]) -> Result<String, String> {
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

/// The encoder a benchmark runs: `model` if given, else the small SigLIP-shaped model that
/// `make_bench_encoder.py` (in `scripts`) writes into `dir`; with the model's path.
pub(crate) fn load_encoder(
    model: Option<&Path>,
    scripts: &Path,
    dir: &Path,
    ort_lib: Option<PathBuf>,
    batch_size: usize,
    threads: usize,
) -> Result<(Encoder, PathBuf), String> {
    let model = match model {
        Some(m) => m.to_path_buf(),
        None => {
            let m = dir.join("bench_encoder.onnx");
            run_python(
                &scripts.join("make_bench_encoder.py"),
                &[m.display().to_string()],
            )?;
            m
        }
    };
    let mut ecfg = EncoderConfig::new(&model);
    ecfg.ort_lib = ort_lib;
    ecfg.batch_size = batch_size;
    ecfg.intra_threads = threads;
    let enc = Encoder::load(&ecfg).map_err(|e| e.to_string())?;
    Ok((enc, model))
}

fn run(cfg: &EmbedBenchConfig, dir: &Path) -> Result<EmbedBenchReport, String> {
    let (enc, model) = load_encoder(
        cfg.model.as_deref(),
        &cfg.scripts,
        dir,
        cfg.ort_lib.clone(),
        cfg.batch_size,
        cfg.threads,
    )?;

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
