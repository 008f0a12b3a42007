//! NDJSON episodes (`read_jsonl`: the batch input and the NDJSON POST): no panic, and every
//! accepted episode holds SPEC §2's invariants.
#![no_main]

use libfuzzer_sys::fuzz_target;
use urvc::model::read_jsonl;
use urvc_fuzz::assert_valid_episode;

fuzz_target!(|data: &[u8]| {
    if let Ok(eps) = read_jsonl(std::io::Cursor::new(data)) {
        eps.iter().for_each(assert_valid_episode);
    }
});
