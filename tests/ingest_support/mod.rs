//! What the image tests share: where the committed test data lives, how a missing Python
//! peer is reported (a failure under CI, a loud skip elsewhere), and the ONNX Runtime library.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

pub fn data_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data")
}

/// Reports a missing prerequisite: a failure under CI, a loud skip elsewhere.
pub fn missing(what: &str) -> Option<()> {
    if std::env::var_os("CI").is_some() {
        panic!("{what} is missing; .ci/run must install it");
    }
    eprintln!("SKIPPED: {what} is missing (pip install onnxruntime==1.32.0 onnx mcap mcap-ros2-support mcap-protobuf-support foxglove-schemas-protobuf numpy pillow)");
    None
}

pub fn python_ok(modules: &str) -> bool {
    Command::new("python3")
        .args(["-c", &format!("import {modules}")])
        .output()
        .is_ok_and(|o| o.status.success())
}

/// The ONNX Runtime library: `ORT_DYLIB_PATH`, else the one inside the onnxruntime wheel.
pub fn ort_lib() -> Option<PathBuf> {
    static LIB: OnceLock<Option<PathBuf>> = OnceLock::new();
    LIB.get_or_init(|| {
        if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
            return Some(PathBuf::from(p));
        }
        let out = Command::new("python3")
            .args([
                "-c",
                "import onnxruntime, os, glob; print(sorted(glob.glob(os.path.join(os.path.dirname(onnxruntime.__file__), 'capi', 'libonnxruntime.so*')))[0])",
            ])
            .output()
            .ok()?;
        out.status
            .success()
            .then(|| PathBuf::from(String::from_utf8_lossy(&out.stdout).trim()))
    })
    .clone()
    .or_else(|| missing("the ONNX Runtime library (ORT_DYLIB_PATH or the onnxruntime wheel)").and(None))
}
