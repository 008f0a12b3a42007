//! Embeddings as they are held in memory: f32 as validated, or rounded to f16.
//!
//! At 10^4 episodes the vectors are most of the service's memory, and the writer's f32 copy
//! alone was twice the size of the corpus in f16 (bench/RESULTS.md). With `engine.vectors =
//! "f16"` every episode is rounded to f16 once, where it enters (ingest, the store's load, a
//! batch run's input), and everything after works on the rounded values: an f16 value
//! widens to f32 exactly, so the products, the f64 re-scores, the graphs and the labels are
//! those of the rounded episode held in f32, only half the size. The rounding is the one
//! place labels change; `urvc-bench agreement` reports by how much.

use std::borrow::Cow;
use std::ops::Range;

use half::f16;
use half::slice::HalfFloatSliceExt;

/// Widens `h` into `out` (as many values as both hold), exactly: with F16C 8 at a time
/// (`half`'s slice conversion calls a function per 8 values, which the write path showed
/// at a fifth of its time), else one by one.
pub fn widen(h: &[f16], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("f16c") && std::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU has the features `widen_f16c` is compiled for (just detected).
        unsafe { widen_f16c(h, out) };
        return;
    }
    for (o, x) in out.iter_mut().zip(h) {
        *o = x.to_f32();
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx,f16c")]
unsafe fn widen_f16c(h: &[f16], out: &mut [f32]) {
    use std::arch::x86_64::{__m128i, _mm256_cvtph_ps, _mm256_storeu_ps, _mm_loadu_si128};
    let n = h.len().min(out.len());
    let mut i = 0;
    while i + 8 <= n {
        // SAFETY: `i + 8 <= n` keeps the 16-byte load inside `h` and the 32-byte store
        // inside `out`; both intrinsics take unaligned addresses, and `f16` is a `u16`.
        unsafe {
            let v = _mm_loadu_si128(h.as_ptr().add(i).cast::<__m128i>());
            _mm256_storeu_ps(out.as_mut_ptr().add(i), _mm256_cvtph_ps(v));
        }
        i += 8;
    }
    for j in i..n {
        out[j] = h[j].to_f32();
    }
}
use serde::{Deserialize, Serialize};

/// How embeddings are held in memory (`engine.vectors`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// As validated (4 bytes a value).
    #[default]
    F32,
    /// Rounded to the nearest f16 (2 bytes a value).
    F16,
}

impl Precision {
    /// Parses `"f32"` or `"f16"`.
    pub fn parse(s: &str) -> Option<Precision> {
        match s.trim().to_ascii_lowercase().as_str() {
            "f32" => Some(Precision::F32),
            "f16" => Some(Precision::F16),
            _ => None,
        }
    }

    /// Its name in the configuration.
    pub fn as_str(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F16 => "f16",
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Precision::parse(s).ok_or_else(|| "expected \"f32\" or \"f16\"".to_string())
    }
}

/// An episode's `n × dim` embeddings, row-major.
#[derive(Debug, Clone, PartialEq)]
pub enum Embeddings {
    F32(Vec<f32>),
    F16(Vec<f16>),
}

impl Default for Embeddings {
    fn default() -> Self {
        Embeddings::F32(Vec::new())
    }
}

impl From<Vec<f32>> for Embeddings {
    fn from(v: Vec<f32>) -> Self {
        Embeddings::F32(v)
    }
}

impl Embeddings {
    /// Values held (`n × dim`).
    pub fn len(&self) -> usize {
        self.view().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn precision(&self) -> Precision {
        match self {
            Embeddings::F32(_) => Precision::F32,
            Embeddings::F16(_) => Precision::F16,
        }
    }

    /// A borrowed view.
    pub fn view(&self) -> EmbRef<'_> {
        match self {
            Embeddings::F32(v) => EmbRef::F32(v),
            Embeddings::F16(v) => EmbRef::F16(v),
        }
    }

    /// The same values held at `p`: f32 → f16 rounds to nearest, f16 → f32 is exact.
    pub fn into_precision(self, p: Precision) -> Embeddings {
        match (self, p) {
            (Embeddings::F32(v), Precision::F16) => {
                let mut h = vec![f16::ZERO; v.len()];
                h.convert_from_f32_slice(&v);
                Embeddings::F16(h)
            }
            (Embeddings::F16(h), Precision::F32) => Embeddings::F32(EmbRef::F16(&h).to_f32_vec()),
            (e, _) => e,
        }
    }

    /// Bytes of the values.
    pub fn bytes(&self) -> usize {
        match self {
            Embeddings::F32(v) => v.len() * 4,
            Embeddings::F16(v) => v.len() * 2,
        }
    }
}

/// Borrowed embeddings (or a range of their values).
#[derive(Debug, Clone, Copy)]
pub enum EmbRef<'a> {
    F32(&'a [f32]),
    F16(&'a [f16]),
}

impl<'a> From<&'a [f32]> for EmbRef<'a> {
    fn from(v: &'a [f32]) -> Self {
        EmbRef::F32(v)
    }
}

impl<'a> From<&'a Vec<f32>> for EmbRef<'a> {
    fn from(v: &'a Vec<f32>) -> Self {
        EmbRef::F32(v)
    }
}

impl<'a> EmbRef<'a> {
    /// Values held.
    pub fn len(self) -> usize {
        match self {
            EmbRef::F32(v) => v.len(),
            EmbRef::F16(v) => v.len(),
        }
    }

    pub fn is_empty(self) -> bool {
        self.len() == 0
    }

    /// Values `r`, or `None` past the end.
    pub fn get(self, r: Range<usize>) -> Option<EmbRef<'a>> {
        Some(match self {
            EmbRef::F32(v) => EmbRef::F32(v.get(r)?),
            EmbRef::F16(v) => EmbRef::F16(v.get(r)?),
        })
    }

    /// Values `r` (empty where `r` lies past the end).
    pub fn slice(self, r: Range<usize>) -> EmbRef<'a> {
        self.get(r).unwrap_or(match self {
            EmbRef::F32(_) => EmbRef::F32(&[]),
            EmbRef::F16(_) => EmbRef::F16(&[]),
        })
    }

    /// The values in f32: borrowed when they are f32, widened (exactly) when f16.
    pub fn f32(self) -> Cow<'a, [f32]> {
        match self {
            EmbRef::F32(v) => Cow::Borrowed(v),
            EmbRef::F16(_) => Cow::Owned(self.to_f32_vec()),
        }
    }

    /// The values in f32, widened into `buf` when they are f16 (no allocation, and no
    /// clearing, once `buf` is large enough).
    pub fn f32_in<'b>(self, buf: &'b mut Vec<f32>) -> &'b [f32]
    where
        'a: 'b,
    {
        match self {
            EmbRef::F32(v) => v,
            EmbRef::F16(h) => {
                buf.truncate(h.len());
                if buf.len() < h.len() {
                    buf.resize(h.len(), 0.0);
                }
                widen(h, buf);
                buf
            }
        }
    }

    /// Appends the values, in f32, to `out`.
    pub fn extend_f32(self, out: &mut Vec<f32>) {
        match self {
            EmbRef::F32(v) => out.extend_from_slice(v),
            EmbRef::F16(h) => {
                let at = out.len();
                out.resize(at + h.len(), 0.0);
                widen(h, &mut out[at..]);
            }
        }
    }

    /// An owned f32 copy.
    pub fn to_f32_vec(self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.len());
        self.extend_f32(&mut out);
        out
    }

    /// Value `i` in f32.
    pub fn at(self, i: usize) -> Option<f32> {
        match self {
            EmbRef::F32(v) => v.get(i).copied(),
            EmbRef::F16(h) => h.get(i).map(|x| x.to_f32()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f16_round_trip_is_exact_after_the_first_rounding() {
        let v: Vec<f32> = (0..37).map(|i| (i as f32 * 0.37).sin() / 7.0).collect();
        let h = Embeddings::F32(v.clone()).into_precision(Precision::F16);
        assert_eq!(h.precision(), Precision::F16);
        assert_eq!(h.bytes(), v.len() * 2);
        let widened = h.clone().into_precision(Precision::F32);
        let Embeddings::F32(w) = &widened else {
            panic!("not f32")
        };
        for (a, b) in v.iter().zip(w) {
            assert_eq!(*b, f16::from_f32(*a).to_f32(), "nearest f16");
            assert!((a - b).abs() <= a.abs() / 1024.0 + 1e-7);
        }
        assert_eq!(widened.clone().into_precision(Precision::F16), h);
        let mut buf = Vec::new();
        assert_eq!(h.view().f32_in(&mut buf), &w[..]);
        assert_eq!(&*h.view().f32(), &w[..]);
        assert_eq!(h.view().slice(3..5).to_f32_vec(), w[3..5].to_vec());
        assert!(h.view().get(30..40).is_none());
        assert!(h.view().slice(30..40).is_empty());
        assert_eq!(h.view().at(4), Some(w[4]));
    }

    /// The bulk widening gives `half`'s value for every f16, tails and specials included.
    #[test]
    fn widen_gives_every_f16_its_exact_f32() {
        let all: Vec<f16> = (0..=u16::MAX).map(f16::from_bits).collect();
        for len in [0usize, 1, 7, 8, 9, 23, all.len()] {
            let mut out = vec![0.0f32; len];
            widen(&all[..len], &mut out);
            for (x, o) in all[..len].iter().zip(&out) {
                assert_eq!(o.to_bits(), x.to_f32().to_bits(), "{:#06x}", x.to_bits());
            }
        }
        // A shorter output takes what fits.
        let mut short = vec![0.0f32; 3];
        widen(&all[100..110], &mut short);
        assert_eq!(
            short,
            [all[100].to_f32(), all[101].to_f32(), all[102].to_f32()]
        );
    }

    #[test]
    fn precision_parses_its_names_only() {
        assert_eq!(Precision::parse(" F16 "), Some(Precision::F16));
        assert_eq!(Precision::parse("f32"), Some(Precision::F32));
        assert_eq!(Precision::parse("bf16"), None);
        assert_eq!(Precision::F16.as_str(), "f16");
    }
}
