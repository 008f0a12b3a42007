//! The allocator's settings, shared by the binaries (each declares mimalloc its global
//! allocator; the `system-alloc` feature builds with the system's instead, for heap profilers
//! such as heaptrack that hook malloc).
//!
//! mimalloc rather than glibc's malloc: the writer allocates per-pair results on its matching
//! threads and frees them on its own thread. Streaming 1,000 episodes through the write path
//! peaked at 1,602 MiB with glibc, 1,423 MiB with `MALLOC_ARENA_MAX=2`, 1,098 MiB with
//! mimalloc; at 2,000 episodes the writer as it is now peaks at 1.72× the raw f16 vectors with
//! mimalloc at a purge delay of 0 against 1.75× with glibc and 1.70× with
//! `MALLOC_ARENA_MAX=2` at 6% more time (bench/RESULTS.md, the hnsw engine: memory).

/// `mi_option_purge_delay`: its place in mimalloc's `mi_option_e` (mimalloc.h, the same in
/// mimalloc 2 and 3), which libmimalloc-sys leaves out of its constants.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Freed memory goes back to the system after 10 ms rather than mimalloc 3's default second:
/// each write frees its scratch on several threads, and held for a second that memory adds to
/// the next write's peak. At 1,000 episodes the peak was 1.94–1.99× the raw f16 vectors at
/// 1000 ms, 1.92× at 100, 1.81–1.83× at 10 and 1.79–1.80× at 0, for 3% (10 ms) and 9% (0)
/// more time than at 1000.
const PURGE_DELAY_MS: std::ffi::c_long = 10;

/// Sets mimalloc's purge delay unless `MIMALLOC_PURGE_DELAY` says otherwise. Call it first in
/// `main`, before any other thread exists.
pub fn set_defaults() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: `mi_option_set` takes two integers and stores the value in mimalloc's
        // option table; it is not thread safe, and the binaries call this first in `main`,
        // before any thread of theirs exists.
        unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, PURGE_DELAY_MS) };
    }
}
