//! What the fuzz targets share: the invariants of an accepted episode (the same checks as
//! tests/fuzz.rs).

use urvc::model::{is_valid_id, Episode};

/// Panics unless `e` holds SPEC §2's invariants of a validated episode.
pub fn assert_valid_episode(e: &Episode) {
    assert!(is_valid_id(&e.id), "accepted id {:?}", e.id);
    assert!(e.dim >= 1 && !e.frame_index.is_empty());
    assert_eq!(e.embeddings.len(), e.frame_index.len() * e.dim);
    for k in 0..e.len() {
        let norm: f64 = e
            .frame(k)
            .iter()
            .map(|&x| f64::from(x) * f64::from(x))
            .sum::<f64>()
            .sqrt();
        assert!((norm - 1.0).abs() < 1e-3, "row {k} norm {norm}");
    }
    assert!(e.frame_index.windows(2).all(|w| w[0] < w[1]));
    assert!(e.num_frames > *e.frame_index.last().unwrap_or(&0));
    if let Some(p) = &e.progress_true {
        assert_eq!(p.len(), e.frame_index.len());
    }
}
