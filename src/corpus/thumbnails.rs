//! Which thumbnail files of recorded episodes are kept: those of the episodes the published
//! corpus holds, with the content they were written for.
//!
//! The files themselves are written, read and removed by [`crate::store::thumbnails`]; this
//! is the bookkeeping that decides when a file may go, which needs the published snapshots
//! and so sits with the writer rather than in storage or in the HTTP routes.

use std::collections::{HashMap, HashSet};
use std::path::Path;
use std::sync::{Arc, Mutex, MutexGuard};

use super::Snapshot;
use crate::store::thumbnails::Thumbnails;
use crate::store::StoreError;

/// The thumbnail files with their bookkeeping, shared by every recording upload.
pub struct ThumbnailKeeper {
    files: Thumbnails,
    registry: Mutex<Registry>,
}

/// Which thumbnail files the sweeper may remove.
///
/// `acked`: files of acknowledged ingests. `pending`: files of ingests in flight (counted, as
/// two requests may carry the same content). A file is removed only when it is acknowledged,
/// not pending, and absent from a snapshot read *while holding this lock* — an ingest moves
/// its file from pending to acked (under the lock) only after its version is published, so
/// such a snapshot already holds it.
#[derive(Default)]
struct Registry {
    acked: HashSet<(String, u64)>,
    pending: HashMap<(String, u64), usize>,
}

impl ThumbnailKeeper {
    /// The thumbnail directory under `data_dir`, created if needed.
    pub fn open(data_dir: &Path) -> Result<Self, StoreError> {
        Ok(ThumbnailKeeper {
            files: Thumbnails::open(data_dir)?,
            registry: Mutex::new(Registry::default()),
        })
    }

    fn registry(&self) -> MutexGuard<'_, Registry> {
        self.registry
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// At start: keeps the thumbnail files of episodes the corpus holds, removes the others
    /// (written by an ingest that was never acknowledged, or of episodes deleted before a
    /// crash).
    pub fn adopt(&self, snap: &Snapshot) -> Result<(), StoreError> {
        let mut reg = self.registry();
        for (id, hash) in self.files.list()? {
            if holds(snap, &id, hash) {
                reg.acked.insert((id, hash));
            } else {
                self.files.remove(&id, hash)?;
            }
        }
        Ok(())
    }

    /// Removes the thumbnails of acknowledged episodes the latest corpus no longer holds.
    pub fn sweep(&self, latest: impl FnOnce() -> Arc<Snapshot>) {
        let mut reg = self.registry();
        let snap = latest();
        let gone: Vec<(String, u64)> = reg
            .acked
            .iter()
            .filter(|k| !reg.pending.contains_key(*k) && !holds(&snap, &k.0, k.1))
            .cloned()
            .collect();
        for key in gone {
            match self.files.remove(&key.0, key.1) {
                Ok(()) => {
                    reg.acked.remove(&key);
                }
                Err(e) => tracing::warn!("cannot remove thumbnails of {:?}: {e}", key.0),
            }
        }
    }

    /// Writes an ingest's thumbnails durably, before the episode is handed to the writer.
    /// Every `Ok` must be followed by [`ThumbnailKeeper::finish`] once the ingest ended.
    pub fn write(&self, id: &str, hash: u64, jpegs: &[Vec<u8>]) -> Result<(), StoreError> {
        let key = (id.to_string(), hash);
        *self.registry().pending.entry(key.clone()).or_default() += 1;
        let written = self.files.write(id, hash, jpegs);
        if written.is_err() {
            self.finish(key, false);
        }
        written
    }

    /// After the ingest of `key` ended (its version published, or refused).
    pub fn finish(&self, key: (String, u64), acknowledged: bool) {
        let mut reg = self.registry();
        let left = match reg.pending.get_mut(&key) {
            Some(n) => {
                *n -= 1;
                *n
            }
            None => 0,
        };
        if left == 0 {
            reg.pending.remove(&key);
        }
        if acknowledged {
            reg.acked.insert(key);
        } else if left == 0 && !reg.acked.contains(&key) {
            if let Err(e) = self.files.remove(&key.0, key.1) {
                tracing::warn!("cannot remove thumbnails of refused {:?}: {e}", key.0);
            }
        }
    }

    /// Frame `k`'s thumbnail of episode `id` as written for content `hash`, if kept.
    pub fn read(&self, id: &str, hash: u64, k: usize) -> Result<Option<Vec<u8>>, StoreError> {
        self.files.read(id, hash, k)
    }
}

/// Whether `snap` holds episode `id` with content hash `hash`.
fn holds(snap: &Snapshot, id: &str, hash: u64) -> bool {
    snap.episodes
        .get(id)
        .is_some_and(|e| u64::from_str_radix(&e.content_hash, 16).ok() == Some(hash))
}
