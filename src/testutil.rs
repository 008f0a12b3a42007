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
