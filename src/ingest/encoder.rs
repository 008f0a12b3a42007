//! The image encoder: an ONNX vision tower (SigLIP-2 by default) run through ONNX Runtime, which
//! is loaded from a shared library at run time (`ort`'s `load-dynamic`), never linked or
//! downloaded at build time.
//!
//! Preprocessing is SigLIP-2's: RGB, resized to the model's input size with Pillow's
//! antialiased convolution resampling (bilinear by default), `× 1/255`, `(x − mean) / std` with
//! mean = std = 0.5, NCHW float32. The resize is done in float32 without the 8-bit rounding
//! Pillow applies between its two passes on `uint8` images, so that `tests/data/reference_embed.py`
//! (Pillow on mode-"F" planes) reproduces it to float precision; the difference from
//! Hugging Face's `uint8` path is below one grey level.
//!
//! One file, though long: loading ONNX Runtime, the model's contract (its input, size and
//! output) and the preprocessing that must equal SigLIP-2's processor are the encoder's one
//! promise, tested against Python onnxruntime as one.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use image::RgbImage;
use ort::environment::Environment;
use ort::logging::LogLevel;
use ort::session::Session;
use ort::value::{TensorElementType, TensorRef, ValueType};
use serde::{Deserialize, Serialize};

/// The environment variable that names the ONNX Runtime shared library when the config does not.
pub const ORT_DYLIB_ENV: &str = "ORT_DYLIB_PATH";

/// What to tell a person whose ONNX Runtime library cannot be found or loaded.
const ORT_HINT: &str =
    "install the ONNX Runtime 1.32 shared library (`pip install onnxruntime==1.32.0` \
     puts it at site-packages/onnxruntime/capi/libonnxruntime.so.1.32.0) and point ORT_DYLIB_PATH \
     or the encoder's `ort_lib` key at it";

/// The encoder's configuration (`[encoder]` in the service config; flags of `urvc embed`).
/// Every key but `model` has SigLIP-2's default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderConfig {
    /// The ONNX model: a vision tower taking NCHW float32 pixels.
    pub model: PathBuf,
    /// ONNX Runtime shared library; when absent, the `ORT_DYLIB_PATH` environment variable.
    #[serde(default)]
    pub ort_lib: Option<PathBuf>,
    /// The model input fed the pixels; default its first input.
    #[serde(default)]
    pub input_name: Option<String>,
    /// The model output taken as the embedding; default its first output (export
    /// `pooler_output` first, or name it here).
    #[serde(default)]
    pub output_name: Option<String>,
    /// Square side the images are resized to when the model leaves its spatial size dynamic
    /// (a model that fixes it is always fed its own size).
    #[serde(default = "default_input_size")]
    pub input_size: u32,
    /// Resampling filter of the resize.
    #[serde(default)]
    pub resize: ResizeFilter,
    /// Factor applied to the 0–255 pixel values before normalisation.
    #[serde(default = "default_rescale")]
    pub rescale: f32,
    /// Per-channel (RGB) mean subtracted after rescaling.
    #[serde(default = "default_half")]
    pub mean: [f32; 3],
    /// Per-channel (RGB) standard deviation divided by after the mean.
    #[serde(default = "default_half")]
    pub std: [f32; 3],
    /// Images per ONNX Runtime call.
    #[serde(default = "default_batch_size")]
    pub batch_size: usize,
    /// ONNX Runtime intra-op threads; 0 lets ONNX Runtime choose (one per core).
    #[serde(default)]
    pub intra_threads: usize,
}

fn default_input_size() -> u32 {
    224
}
fn default_rescale() -> f32 {
    1.0 / 255.0
}
fn default_half() -> [f32; 3] {
    [0.5; 3]
}
fn default_batch_size() -> usize {
    16
}

impl EncoderConfig {
    /// SigLIP-2 defaults for the model at `model`.
    pub fn new(model: impl Into<PathBuf>) -> Self {
        EncoderConfig {
            model: model.into(),
            ort_lib: None,
            input_name: None,
            output_name: None,
            input_size: default_input_size(),
            resize: ResizeFilter::default(),
            rescale: default_rescale(),
            mean: default_half(),
            std: default_half(),
            batch_size: default_batch_size(),
            intra_threads: 0,
        }
    }
}

/// The resampling filter: Pillow's convolution filters, antialiased when downscaling.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ResizeFilter {
    /// Triangle filter (Pillow's `BILINEAR`), SigLIP-2's.
    #[default]
    Bilinear,
    /// Cubic filter with a = −0.5 (Pillow's `BICUBIC`).
    Bicubic,
}

/// Why the encoder could not be built or run. Each names the file and what to do.
#[derive(Debug, thiserror::Error)]
pub enum EncoderError {
    #[error("no ONNX Runtime library configured: {ORT_HINT}")]
    OrtLibraryUnset,
    #[error("ONNX Runtime library {} does not exist: {ORT_HINT}", path.display())]
    OrtLibraryMissing { path: PathBuf },
    #[error("cannot load the ONNX Runtime library {}: {reason}; {ORT_HINT}", path.display())]
    OrtLibraryLoad { path: PathBuf, reason: String },
    #[error(
        "ONNX Runtime is already loaded from {} in this process; cannot also load {} (use one library)",
        loaded.display(), requested.display()
    )]
    OrtLibraryConflict { loaded: PathBuf, requested: PathBuf },
    #[error("encoder model {} does not exist: export the vision tower to ONNX (see README, \"Images in\") and set the model path", path.display())]
    ModelMissing { path: PathBuf },
    #[error("cannot load the encoder model {}: {reason}", path.display())]
    ModelLoad { path: PathBuf, reason: String },
    #[error("encoder model {} does not fit: {reason}", path.display())]
    BadModel { path: PathBuf, reason: String },
    #[error("bad encoder config: {0}")]
    BadConfig(String),
    #[error("the encoder failed on a batch of {batch} images: {reason}")]
    Run { batch: usize, reason: String },
}

/// The ONNX Runtime this process loaded: the library's path and the one environment.
///
/// Both are global to a process (`ort` keeps the API table in a `OnceLock` and allows one
/// environment), so a second, different library path would silently be ignored: it is refused.
struct Runtime {
    library: PathBuf,
    env: Environment,
}

static RUNTIME: Mutex<Option<Runtime>> = Mutex::new(None);

/// An ONNX image encoder, shared by reference across threads and requests.
///
/// The session sits behind a `Mutex` because `Session::run` needs `&mut self` (ONNX Runtime's
/// allocators are not reentrant) and one session already uses every core through its intra-op
/// threads: a pool would add memory (one copy of the weights each), not throughput, on the
/// two-core machines this runs on. Callers batch instead.
pub struct Encoder {
    session: Mutex<Session>,
    model: PathBuf,
    input_name: String,
    output_name: String,
    /// Height and width the images are resized to.
    height: u32,
    width: u32,
    /// Embedding dimension when the model fixes it.
    dim: Option<usize>,
    filter: ResizeFilter,
    rescale: f32,
    mean: [f32; 3],
    std: [f32; 3],
    batch_size: usize,
}

impl std::fmt::Debug for Encoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Encoder")
            .field("model", &self.model)
            .field("input", &self.input_name)
            .field("output", &self.output_name)
            .field("size", &(self.height, self.width))
            .field("dim", &self.dim)
            .finish_non_exhaustive()
    }
}

/// Loads ONNX Runtime from `path` once per process, after checking the file is there (`ort`
/// would otherwise fail deep inside `dlopen`, or panic on first use with the env route), and
/// returns the process's environment.
fn runtime(path: &Path) -> Result<Environment, EncoderError> {
    if !path.is_file() {
        return Err(EncoderError::OrtLibraryMissing {
            path: path.to_path_buf(),
        });
    }
    let canonical = path.canonicalize().unwrap_or_else(|_| path.to_path_buf());
    let mut loaded = RUNTIME
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some(rt) = loaded.as_ref() {
        if rt.library == canonical {
            return Ok(rt.env.clone());
        }
        return Err(EncoderError::OrtLibraryConflict {
            loaded: rt.library.clone(),
            requested: canonical,
        });
    }
    let load_err = |reason: String| EncoderError::OrtLibraryLoad {
        path: path.to_path_buf(),
        reason,
    };
    let env = ort::init_from(&canonical)
        .map_err(|e| load_err(e.to_string()))?
        .with_name("urvc")
        .with_logger(std::sync::Arc::new(forward_log))
        .build()
        .map_err(|e| load_err(e.to_string()))?;
    *loaded = Some(Runtime {
        library: canonical,
        env: env.clone(),
    });
    Ok(env)
}

/// ONNX Runtime's own log lines: warnings and errors as such, the rest (a dozen lines of
/// allocator chatter per session at info level) at debug, so `urvc embed` stays readable
/// under the binary's default `info` filter.
fn forward_log(level: LogLevel, category: &str, _id: &str, location: &str, message: &str) {
    match level {
        LogLevel::Error | LogLevel::Fatal => {
            tracing::error!(target: "ort", category, location, "{message}")
        }
        LogLevel::Warning => tracing::warn!(target: "ort", category, location, "{message}"),
        LogLevel::Info | LogLevel::Verbose => {
            tracing::debug!(target: "ort", category, location, "{message}")
        }
    }
}

impl Encoder {
    /// Loads the ONNX Runtime library and the model, and checks the model takes NCHW float32
    /// pixels. Every failure is an [`EncoderError`] naming the file; nothing here panics.
    pub fn load(cfg: &EncoderConfig) -> Result<Encoder, EncoderError> {
        if cfg.batch_size == 0 {
            return Err(EncoderError::BadConfig(
                "batch_size must be at least 1".into(),
            ));
        }
        if cfg.input_size == 0 {
            return Err(EncoderError::BadConfig(
                "input_size must be at least 1".into(),
            ));
        }
        if !(cfg.rescale.is_finite() && cfg.rescale > 0.0) {
            return Err(EncoderError::BadConfig(format!(
                "rescale must be a finite number > 0, got {}",
                cfg.rescale
            )));
        }
        if let Some(s) = cfg.std.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
            return Err(EncoderError::BadConfig(format!(
                "std must be finite and > 0, got {s}"
            )));
        }
        if let Some(m) = cfg.mean.iter().find(|m| !m.is_finite()) {
            return Err(EncoderError::BadConfig(format!(
                "mean must be finite, got {m}"
            )));
        }
        let lib = match &cfg.ort_lib {
            Some(p) => p.clone(),
            None => match std::env::var_os(ORT_DYLIB_ENV) {
                Some(p) if !p.is_empty() => PathBuf::from(p),
                _ => return Err(EncoderError::OrtLibraryUnset),
            },
        };
        // The model first: a missing model is the likelier mistake and needs no library.
        if !cfg.model.is_file() {
            return Err(EncoderError::ModelMissing {
                path: cfg.model.clone(),
            });
        }
        let env = runtime(&lib)?;

        let model_err = |e: ort::Error| EncoderError::ModelLoad {
            path: cfg.model.clone(),
            reason: e.to_string(),
        };
        let mut builder = Session::builder(&env).map_err(model_err)?;
        if cfg.intra_threads > 0 {
            builder = builder
                .with_intra_threads(cfg.intra_threads)
                .map_err(|e| model_err(ort::Error::<()>::from(e)))?;
        }
        let session = builder.commit_from_file(&cfg.model).map_err(model_err)?;

        let bad = |reason: String| EncoderError::BadModel {
            path: cfg.model.clone(),
            reason,
        };
        let input = match &cfg.input_name {
            Some(name) => session
                .inputs()
                .iter()
                .find(|i| i.name() == name)
                .ok_or_else(|| {
                    bad(format!(
                        "no input named {name:?}; its inputs are {:?}",
                        session
                            .inputs()
                            .iter()
                            .map(|i| i.name())
                            .collect::<Vec<_>>()
                    ))
                })?,
            None => session
                .inputs()
                .first()
                .ok_or_else(|| bad("it has no inputs".into()))?,
        };
        let (ty, shape) = tensor_info(input.dtype())
            .ok_or_else(|| bad(format!("input {:?} is not a tensor", input.name())))?;
        if ty != TensorElementType::Float32 {
            return Err(bad(format!(
                "input {:?} is {ty:?}; urvc feeds float32 pixels",
                input.name()
            )));
        }
        if shape.len() != 4 || (shape[1] != 3 && shape[1] != -1) {
            return Err(bad(format!(
                "input {:?} has shape {shape:?}; urvc feeds NCHW pixels [N, 3, H, W]",
                input.name()
            )));
        }
        let side = |d: i64| {
            if d > 0 {
                u32::try_from(d).map_err(|_| bad(format!("input size {d} is too large")))
            } else {
                Ok(cfg.input_size)
            }
        };
        let (height, width) = (side(shape[2])?, side(shape[3])?);

        let output = match &cfg.output_name {
            Some(name) => session
                .outputs()
                .iter()
                .find(|o| o.name() == name)
                .ok_or_else(|| {
                    bad(format!(
                        "no output named {name:?}; its outputs are {:?}",
                        session
                            .outputs()
                            .iter()
                            .map(|o| o.name())
                            .collect::<Vec<_>>()
                    ))
                })?,
            None => session
                .outputs()
                .first()
                .ok_or_else(|| bad("it has no outputs".into()))?,
        };
        let (oty, oshape) = tensor_info(output.dtype())
            .ok_or_else(|| bad(format!("output {:?} is not a tensor", output.name())))?;
        if oty != TensorElementType::Float32 {
            return Err(bad(format!(
                "output {:?} is {oty:?}; urvc reads float32 embeddings",
                output.name()
            )));
        }
        let dim = match oshape.get(1..) {
            Some(rest) if !rest.is_empty() && rest.iter().all(|&d| d > 0) => {
                Some(rest.iter().map(|&d| d as usize).product())
            }
            _ => None,
        };
        let input_name = input.name().to_string();
        let output_name = output.name().to_string();
        tracing::info!(
            model = %cfg.model.display(),
            input = %input_name,
            output = %output_name,
            height,
            width,
            ?dim,
            "encoder loaded"
        );
        Ok(Encoder {
            session: Mutex::new(session),
            model: cfg.model.clone(),
            input_name,
            output_name,
            height,
            width,
            dim,
            filter: cfg.resize,
            rescale: cfg.rescale,
            mean: cfg.mean,
            std: cfg.std,
            batch_size: cfg.batch_size,
        })
    }

    /// The model file it was loaded from.
    pub fn model_path(&self) -> &Path {
        &self.model
    }

    /// Height and width the model is fed.
    pub fn input_size(&self) -> (u32, u32) {
        (self.height, self.width)
    }

    /// Embedding dimension, when the model's output shape fixes it.
    pub fn dim(&self) -> Option<usize> {
        self.dim
    }

    /// Images per ONNX Runtime call.
    pub fn batch_size(&self) -> usize {
        self.batch_size
    }

    /// Floats of one preprocessed image (`3 · H · W`).
    pub fn pixels_per_image(&self) -> usize {
        3 * self.height as usize * self.width as usize
    }

    /// Resizes and normalises `img` into `out` (CHW, [`Self::pixels_per_image`] floats).
    pub fn preprocess_into(&self, img: &RgbImage, out: &mut [f32]) {
        preprocess(
            img,
            self.width,
            self.height,
            self.filter,
            self.rescale,
            self.mean,
            self.std,
            out,
        );
    }

    /// Embeds `n` preprocessed images (`pixels` holds `n` CHW blocks, as written by
    /// [`Self::preprocess_into`]) in one ONNX Runtime call: `n` L2-normalised rows, row-major.
    pub fn embed_preprocessed(&self, pixels: &[f32], n: usize) -> Result<Vec<f32>, EncoderError> {
        let per = self.pixels_per_image();
        let run_err = |reason: String| EncoderError::Run { batch: n, reason };
        if n == 0 {
            return Ok(Vec::new());
        }
        if pixels.len() != n * per {
            return Err(run_err(format!(
                "{} floats for {n} images of {per}",
                pixels.len()
            )));
        }
        let shape = [n, 3, self.height as usize, self.width as usize];
        let tensor =
            TensorRef::from_array_view((shape, pixels)).map_err(|e| run_err(e.to_string()))?;
        // A poisoned lock only means another request panicked mid-run; the session itself
        // holds no state between runs, so it is still usable.
        let mut session = self
            .session
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        let outputs = session
            .run(ort::inputs![self.input_name.as_str() => tensor])
            .map_err(|e| run_err(e.to_string()))?;
        let value = outputs
            .get(&self.output_name)
            .ok_or_else(|| run_err(format!("no output {:?}", self.output_name)))?;
        let (out_shape, data) = value
            .try_extract_tensor::<f32>()
            .map_err(|e| run_err(e.to_string()))?;
        if out_shape.first().copied() != Some(n as i64) || data.len() % n != 0 || data.is_empty() {
            return Err(run_err(format!(
                "output {:?} has shape {:?}, expected [{n}, …]",
                self.output_name,
                &out_shape[..]
            )));
        }
        let dim = data.len() / n;
        let mut rows = data.to_vec();
        drop(outputs);
        drop(session);
        for (k, row) in rows.chunks_mut(dim).enumerate() {
            l2_normalise(row).map_err(|why| run_err(format!("embedding {k} is {why}")))?;
        }
        Ok(rows)
    }

    /// Embeds decoded images, in batches of the configured size: L2-normalised rows.
    pub fn embed_images(&self, images: &[RgbImage]) -> Result<Vec<Vec<f32>>, EncoderError> {
        let per = self.pixels_per_image();
        let mut rows = Vec::with_capacity(images.len());
        let mut pixels = vec![0f32; per * self.batch_size.min(images.len().max(1))];
        for batch in images.chunks(self.batch_size) {
            for (img, out) in batch.iter().zip(pixels.chunks_mut(per)) {
                self.preprocess_into(img, out);
            }
            let flat = self.embed_preprocessed(&pixels[..batch.len() * per], batch.len())?;
            let dim = flat.len() / batch.len();
            rows.extend(flat.chunks(dim).map(<[f32]>::to_vec));
        }
        Ok(rows)
    }
}

fn tensor_info(t: &ValueType) -> Option<(TensorElementType, Vec<i64>)> {
    match t {
        ValueType::Tensor { ty, shape, .. } => Some((*ty, shape.iter().copied().collect())),
        _ => None,
    }
}

/// Scales `row` to unit L2 norm (accumulated in f64), or says why it cannot be.
fn l2_normalise(row: &mut [f32]) -> Result<(), &'static str> {
    let norm = row
        .iter()
        .map(|&x| f64::from(x) * f64::from(x))
        .sum::<f64>()
        .sqrt();
    if !norm.is_finite() {
        return Err("not finite");
    }
    if norm < crate::model::MIN_NORM {
        return Err("zero");
    }
    for x in row.iter_mut() {
        *x = (f64::from(*x) / norm) as f32;
    }
    Ok(())
}

/// SigLIP-style preprocessing of one image into `out` (CHW): resize each RGB channel to
/// `width × height` with `filter`, then `(x · rescale − mean) / std`.
#[allow(clippy::too_many_arguments)]
pub fn preprocess(
    img: &RgbImage,
    width: u32,
    height: u32,
    filter: ResizeFilter,
    rescale: f32,
    mean: [f32; 3],
    std: [f32; 3],
    out: &mut [f32],
) {
    let (iw, ih) = (img.width() as usize, img.height() as usize);
    let (ow, oh) = (width as usize, height as usize);
    let plane = ow * oh;
    debug_assert_eq!(out.len(), 3 * plane);
    let horiz = Coefficients::new(iw, ow, filter);
    let vert = Coefficients::new(ih, oh, filter);
    let raw = img.as_raw();
    let mut src = vec![0f32; iw * ih];
    let mut tmp = vec![0f32; ow * ih];
    for c in 0..3 {
        for (s, px) in src.iter_mut().zip(raw.chunks_exact(3)) {
            *s = f32::from(px[c]);
        }
        resample_rows(&src, iw, ih, &horiz, &mut tmp);
        let dst = &mut out[c * plane..(c + 1) * plane];
        resample_cols(&tmp, ow, &vert, dst);
        let (m, s) = (mean[c], std[c]);
        for v in dst.iter_mut() {
            *v = (*v * rescale - m) / s;
        }
    }
}

/// Pillow's resampling weights (`precompute_coeffs` in `Resample.c`): for each output pixel,
/// the first input pixel it reads and its normalised weights. The filter's support widens by
/// the downscale factor, which is what antialiases.
struct Coefficients {
    /// `(first input index, weights)` per output pixel.
    taps: Vec<(usize, Vec<f64>)>,
}

impl Coefficients {
    fn new(in_size: usize, out_size: usize, filter: ResizeFilter) -> Self {
        let (support, kernel): (f64, fn(f64) -> f64) = match filter {
            ResizeFilter::Bilinear => (1.0, triangle),
            ResizeFilter::Bicubic => (2.0, cubic),
        };
        let scale = in_size as f64 / out_size as f64;
        let filterscale = scale.max(1.0);
        let support = support * filterscale;
        let ss = 1.0 / filterscale;
        let taps = (0..out_size)
            .map(|xx| {
                let center = (xx as f64 + 0.5) * scale;
                // C's `(int)` truncates toward zero; both bounds are clamped to the image.
                let xmin = ((center - support + 0.5).trunc().max(0.0)) as usize;
                let xmax = ((center + support + 0.5).trunc() as usize).min(in_size);
                let mut w: Vec<f64> = (xmin..xmax)
                    .map(|x| kernel((x as f64 - center + 0.5) * ss))
                    .collect();
                let total: f64 = w.iter().sum();
                if total != 0.0 {
                    for k in &mut w {
                        *k /= total;
                    }
                }
                (xmin, w)
            })
            .collect();
        Coefficients { taps }
    }
}

fn triangle(x: f64) -> f64 {
    let x = x.abs();
    if x < 1.0 {
        1.0 - x
    } else {
        0.0
    }
}

fn cubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Horizontal pass: `src` is `w × h`, `dst` is `taps × h`.
fn resample_rows(src: &[f32], w: usize, h: usize, co: &Coefficients, dst: &mut [f32]) {
    let ow = co.taps.len();
    for y in 0..h {
        let row = &src[y * w..(y + 1) * w];
        for (x, (first, weights)) in co.taps.iter().enumerate() {
            let acc: f64 = row[*first..*first + weights.len()]
                .iter()
                .zip(weights)
                .map(|(&v, &k)| f64::from(v) * k)
                .sum();
            dst[y * ow + x] = acc as f32;
        }
    }
}

/// Vertical pass: `src` is `w × (input rows)`, `dst` is `w × taps`.
fn resample_cols(src: &[f32], w: usize, co: &Coefficients, dst: &mut [f32]) {
    for (y, (first, weights)) in co.taps.iter().enumerate() {
        for x in 0..w {
            let acc: f64 = weights
                .iter()
                .enumerate()
                .map(|(j, &k)| f64::from(src[(first + j) * w + x]) * k)
                .sum();
            dst[y * w + x] = acc as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_size_resize_is_identity() {
        let img = RgbImage::from_fn(5, 4, |x, y| image::Rgb([x as u8 * 10, y as u8 * 20, 7]));
        let mut out = vec![0f32; 3 * 20];
        preprocess(
            &img,
            5,
            4,
            ResizeFilter::Bilinear,
            1.0,
            [0.0; 3],
            [1.0; 3],
            &mut out,
        );
        assert_eq!(
            out[..20].iter().step_by(5).copied().collect::<Vec<_>>(),
            vec![0.0; 4]
        );
        assert_eq!(out[20 + 5], 20.0);
        assert_eq!(out[40 + 19], 7.0);
    }

    #[test]
    fn downscale_averages_a_constant_image_to_itself() {
        let img = RgbImage::from_pixel(37, 23, image::Rgb([200, 100, 50]));
        let mut out = vec![0f32; 3 * 64];
        preprocess(
            &img,
            8,
            8,
            ResizeFilter::Bicubic,
            1.0,
            [0.0; 3],
            [1.0; 3],
            &mut out,
        );
        for (c, v) in [200.0, 100.0, 50.0].iter().enumerate() {
            assert!(out[c * 64..(c + 1) * 64]
                .iter()
                .all(|x| (x - v).abs() < 1e-3));
        }
    }

    #[test]
    fn missing_model_is_named_before_the_library_is_touched() {
        let mut cfg = EncoderConfig::new("/nonexistent/encoder.onnx");
        cfg.ort_lib = Some("/nonexistent/libonnxruntime.so".into());
        let err = Encoder::load(&cfg).unwrap_err().to_string();
        assert!(err.contains("/nonexistent/encoder.onnx"), "{err}");
    }

    #[test]
    fn encoder_can_be_shared_across_request_threads() {
        fn shared<T: Send + Sync>() {}
        shared::<Encoder>();
    }

    #[test]
    fn config_defaults_are_siglip2() {
        let cfg: EncoderConfig = toml::from_str("model = \"m.onnx\"").unwrap();
        assert_eq!(cfg, EncoderConfig::new("m.onnx"));
        assert!(toml::from_str::<EncoderConfig>("model = \"m\"\nmeans = [0.5]").is_err());
    }
}
