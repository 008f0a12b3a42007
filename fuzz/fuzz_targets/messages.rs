//! The message layouts of recordings (ROS 2 CDR arrays and images, foxglove protobuf and JSON
//! images, JSON vectors) and the compressed image decoder: every decoder on every input, no
//! panic, and a decoded picture has the size it claims.
#![no_main]

use libfuzzer_sys::fuzz_target;
use urvc::ingest::decode::{self, ImagePayload};

fn check_payload(p: &ImagePayload<'_>) {
    match p {
        ImagePayload::Raw(raw) => {
            if let Ok(img) = raw.to_rgb() {
                assert_eq!((img.width(), img.height()), (raw.width, raw.height));
            }
        }
        ImagePayload::Compressed { data, .. } => {
            if let Ok(img) = decode::decode_compressed(data) {
                assert!(img.width() > 0 && img.height() > 0);
            }
        }
    }
}

fuzz_target!(|b: &[u8]| {
    let _ = decode::ros2_float32_array(b);
    let _ = decode::ros2_float64_array(b);
    let _ = decode::json_vector(b);
    let _ = decode::is_json_vector(b);
    for p in [
        decode::ros2_image(b),
        decode::ros2_compressed_image(b),
        decode::foxglove_protobuf_image(b),
    ]
    .iter()
    .flatten()
    {
        check_payload(p);
    }
    if let Ok(p) = decode::foxglove_json_image(b) {
        check_payload(&p);
    }
    let _ = decode::decode_compressed(b);
});
