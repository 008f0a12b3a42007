//! One episode as JSON (nested or base64 f16/f32 embeddings), as `POST /v1/episodes` reads
//! it: no panic, and an accepted episode holds SPEC §2's invariants.
#![no_main]

use libfuzzer_sys::fuzz_target;
use urvc::model::parse_episode;
use urvc_fuzz::assert_valid_episode;

fuzz_target!(|data: &[u8]| {
    // The HTTP layer refuses non-UTF-8 first; the lossy text reaches the parser too.
    let text = String::from_utf8_lossy(data);
    if let Ok(e) = parse_episode(&text) {
        assert_valid_episode(&e);
    }
});
