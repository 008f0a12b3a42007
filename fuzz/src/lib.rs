//! What the fuzz targets share: the invariants of an accepted episode (`Episode::check_invariants`,
//! as tests/fuzz.rs).

use urvc::model::Episode;

/// Panics unless `e` holds SPEC §2's invariants of a validated episode.
pub fn assert_valid_episode(e: &Episode) {
    if let Err(why) = e.check_invariants() {
        panic!("accepted an episode that breaks an invariant: {why}");
    }
}
