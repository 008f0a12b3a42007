//! Helpers shared by the unit tests.

/// xorshift64 from `x` (non-zero): each call gives the next state.
pub(crate) fn xorshift(mut x: u64) -> impl FnMut() -> u64 {
    move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    }
}

/// Uniform values in `[-0.5, 0.5)` on 24 bits, from xorshift64 at `x`.
pub(crate) fn uniform_f32(x: u64) -> impl FnMut() -> f32 {
    let mut next = xorshift(x);
    move || (next() >> 40) as f32 / (1u64 << 24) as f32 - 0.5
}

/// The time labels `k/n`, `k = 1..=n`, of an `n`-frame episode with every frame stored.
pub(crate) fn time_grid(n: usize) -> Vec<f64> {
    (1..=n).map(|k| k as f64 / n as f64).collect()
}

/// `episodes` synthetic episodes (default knobs) of about `frames` frames in `dim`
/// dimensions, validated, and their time labels.
pub(crate) fn synth_corpus(
    episodes: usize,
    dim: usize,
    frames: usize,
) -> (Vec<crate::model::Episode>, Vec<Vec<f64>>) {
    use crate::synth::{generate, SynthConfig};
    let eps: Vec<crate::model::Episode> = generate(&SynthConfig {
        episodes,
        dim,
        frames,
        ..SynthConfig::default()
    })
    .into_iter()
    .map(|r| crate::model::validate(r).expect("synthetic episodes are valid"))
    .collect();
    let g = eps.iter().map(crate::model::Episode::time_labels).collect();
    (eps, g)
}
