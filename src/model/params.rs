//! The correction's parameters (SPEC §2) and the options beyond the paper.

use serde::{Deserialize, Serialize};

/// The correction's parameters (SPEC §2), with the paper's defaults.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Params {
    /// Band `τ`: candidates lie within this distance in normalized time.
    pub tau: f64,
    /// Threshold `ρ`: a representative is kept only if its cosine similarity is at least this.
    pub rho: f64,
    /// Cap `m`: keep at most this many matches per frame, the most similar (none = uncapped).
    pub top_m: Option<usize>,
    /// Horizon fraction `h`: the advantage looks `max(1, round(h·n))` stored frames ahead.
    pub horizon: f64,
    /// Share `q` of a task's frames labelled positive.
    pub positive_frac: f64,
    /// Options beyond the paper, all off by default (then the labels are exactly SPEC §2's).
    pub refine: Refine,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            tau: 0.3,
            rho: 0.90,
            top_m: None,
            horizon: 0.05,
            positive_frac: 0.2,
            refine: Refine::default(),
        }
    }
}

/// Options beyond the paper. Each is off by default; with all off the labels are bit for bit
/// those of SPEC §2. They are batch options (`urvc correct`/`stats`): centring and a quantile
/// threshold depend on the whole task, which an incremental service does not have in advance.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Refine {
    /// Threshold relative to the data: `ρ` becomes this quantile of the task's per-(frame,
    /// other episode) best in-band similarities (e.g. 0.8 keeps the top 20% of them).
    pub rho_quantile: Option<f64>,
    /// Keep only the episodes whose representative is within `δ` of the frame's best match.
    pub delta: Option<f64>,
    /// Similarity-weighted mean with weights `exp((s − s_max) / T)` instead of the plain mean.
    pub temperature: Option<f64>,
    /// Subtract the task's mean embedding (and renormalise) before similarity.
    pub center: bool,
    /// Whiten the task's embeddings (centre, then unit variance along each principal axis).
    pub whiten: bool,
}

impl Refine {
    /// Whether every option is off.
    pub fn is_off(&self) -> bool {
        *self == Refine::default()
    }
}

impl Params {
    /// Checks ranges, naming the parameter that is out of range.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.tau.is_finite() && self.tau >= 0.0) {
            return Err(format!("tau must be a finite number ≥ 0, got {}", self.tau));
        }
        if !(self.rho.is_finite() && (-1.0..=1.0).contains(&self.rho)) {
            return Err(format!("rho must lie in [-1, 1], got {}", self.rho));
        }
        if self.top_m == Some(0) {
            return Err("top_m must be at least 1 (omit it for uncapped)".into());
        }
        if !(self.horizon.is_finite() && self.horizon >= 0.0) {
            return Err(format!(
                "horizon must be a finite number ≥ 0, got {}",
                self.horizon
            ));
        }
        if !(self.positive_frac.is_finite() && (0.0..=1.0).contains(&self.positive_frac)) {
            return Err(format!(
                "positive_frac must lie in [0, 1], got {}",
                self.positive_frac
            ));
        }
        let r = &self.refine;
        if let Some(q) = r.rho_quantile {
            if !(q.is_finite() && (0.0..=1.0).contains(&q)) {
                return Err(format!("rho_quantile must lie in [0, 1], got {q}"));
            }
        }
        if let Some(d) = r.delta {
            if !(d.is_finite() && d >= 0.0) {
                return Err(format!("delta must be a finite number ≥ 0, got {d}"));
            }
        }
        if let Some(t) = r.temperature {
            if !(t.is_finite() && t > 0.0) {
                return Err(format!("temperature must be a finite number > 0, got {t}"));
            }
        }
        Ok(())
    }
}
