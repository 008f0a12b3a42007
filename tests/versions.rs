//! Published versions share the label series of the episodes a write did not change (with
//! each other and with the writer), positive labels included, and a write never changes a
//! version already published.
//! Against the real store in a temporary directory.

mod common;

use std::sync::Arc;

use common::episode;
use urvc::corpus::{self, CorpusHandle, CorpusOptions, PastVersion};
use urvc::index::Engine;
use urvc::model::{Episode, Labels, Params};
use urvc::store::Store;

fn unit(theta: f32) -> Vec<f32> {
    vec![theta.cos(), theta.sin(), 0.0]
}

fn labels_at(handle: &CorpusHandle, version: u64, id: &str) -> Labels {
    let PastVersion::Found(snap) = handle.version(version) else {
        panic!("version {version} is not kept");
    };
    snap.tasks
        .values()
        .find_map(|t| t.labels.get(id))
        .unwrap_or_else(|| panic!("{id} is not in version {version}"))
        .labels
        .clone()
}

fn shares(a: &Labels, b: &Labels) -> bool {
    Arc::ptr_eq(&a.frame_index, &b.frame_index)
        && Arc::ptr_eq(&a.g, &b.g)
        && Arc::ptr_eq(&a.corrected, &b.corrected)
        && Arc::ptr_eq(&a.advantage, &b.advantage)
        && Arc::ptr_eq(&a.num_matches, &b.num_matches)
}

#[test]
fn versions_share_unchanged_series_and_keep_their_own() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = Store::open(dir.path()).expect("store");
    let opts = CorpusOptions {
        params: Params::default(),
        threads: 1,
        keep_versions: 8,
        engine: Engine::Exact,
        checkpoint_every: 0,
        vectors: urvc::vectors::Precision::F32,
        bound_dim: 0,
    };
    let (handle, writer, _) = corpus::start(store, opts).expect("corpus starts");
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    let views = [unit(0.0), unit(0.1), unit(0.2)];
    // `b` and `d` show `a`'s views at other paces, so each moves `a`'s labels; `c` is
    // orthogonal to all of them (similarity 0, below ρ and the keep floor): it changes
    // nobody's matches.
    let a = episode("a", &views, &[0, 1, 2], 3);
    let b = episode("b", &views, &[0, 2, 5], 6);
    let c = episode("c", &vec![vec![0.0, 0.0, 1.0]; 3], &[0, 1, 2], 3);
    let d = episode("d", &views, &[0, 4, 5], 6);
    let ingest = |e: Episode| -> u64 {
        rt.block_on(handle.ingest(vec![(e, None)]))
            .expect("ingested");
        handle.latest().version
    };
    let v1 = ingest(a);
    let v2 = ingest(b);
    let a1 = labels_at(&handle, v1, "a");
    let a2 = labels_at(&handle, v2, "a");
    assert_ne!(a1.corrected, a2.corrected, "b moves a's labels");
    assert!(Arc::ptr_eq(&a1.g, &a2.g), "time labels never change");

    let v3 = ingest(c);
    let a3 = labels_at(&handle, v3, "a");
    let b2 = labels_at(&handle, v2, "b");
    let b3 = labels_at(&handle, v3, "b");
    assert_eq!(a3.corpus_version, v3);
    assert!(
        shares(&a2, &a3),
        "c changed none of a's series: {a2:?} {a3:?}"
    );
    assert!(shares(&b2, &b3), "c changed none of b's series");
    assert_eq!(a3.num_matches[..], [1, 1, 1]);

    let a3_values = (a3.corrected.to_vec(), a3.advantage.to_vec());
    let v4 = ingest(d);
    let a4 = labels_at(&handle, v4, "a");
    assert_ne!(a4.corrected, a3.corrected, "d moves a's labels");
    assert!(!Arc::ptr_eq(&a4.corrected, &a3.corrected));
    assert_eq!(a4.num_matches[..], [2, 2, 2]);
    // The versions published before are as they were.
    let a3_again = labels_at(&handle, v3, "a");
    assert_eq!(
        (a3_again.corrected.to_vec(), a3_again.advantage.to_vec()),
        a3_values
    );
    assert_eq!(labels_at(&handle, v2, "a").corrected, a2.corrected);
    assert_eq!(labels_at(&handle, v1, "a").corrected, a1.corrected);

    // Positive labels a write left as they were are the same allocation in both versions
    // (the selection runs over every frame on each write, so a copy per version would add
    // a byte a frame per kept version).
    let pairs = [(&a1, &a2), (&a2, &a3), (&b2, &b3), (&a3, &a4)];
    let equal: Vec<bool> = pairs
        .iter()
        .map(|(x, y)| x.positive[..] == y.positive[..])
        .collect();
    assert!(
        equal.iter().any(|&e| e),
        "some write must leave some episode's positives as they were: {equal:?}"
    );
    for ((x, y), e) in pairs.iter().zip(&equal) {
        assert_eq!(
            *e,
            Arc::ptr_eq(&x.positive, &y.positive),
            "{} at versions {} and {}: equal positives shared, changed ones not",
            x.episode_id,
            x.corpus_version,
            y.corpus_version
        );
    }
    drop(handle);
    writer.join().expect("writer stops");
}
