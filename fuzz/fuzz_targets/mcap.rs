//! MCAP recordings as the upload route and `urvc embed` read them (embedding topics, JSON or
//! CDR; no encoder): no panic, and a recording read is a valid episode.
#![no_main]

use libfuzzer_sys::fuzz_target;
use urvc::ingest::mcap::{episode_from_mcap_bytes, McapHooks};
use urvc::ingest::McapOptions;
use urvc::model::parse_episode;
use urvc_fuzz::assert_valid_episode;

fuzz_target!(|data: &[u8]| {
    // urvc turns a panic inside the mcap crate into a corrupt-file error (catch_unwind);
    // libFuzzer's panic hook would abort on it first. The default hook only prints, and a
    // panic that escapes still aborts (libfuzzer-sys checks for one after every input).
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| drop(std::panic::take_hook()));
    let opts = McapOptions {
        fps: 0.0,
        ..McapOptions::default()
    };
    let read = episode_from_mcap_bytes(
        data,
        "fuzz",
        &opts,
        None,
        McapHooks {
            progress: &mut |_, _| {},
            frame_image: None,
            name: None,
        },
    );
    if let Ok(rec) = read {
        let json = serde_json::to_string(&rec).expect("an episode record serialises");
        let e = parse_episode(&json).expect("a read recording is a valid episode");
        assert_valid_episode(&e);
    }
});
