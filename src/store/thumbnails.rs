//! Frame thumbnails: one file per stored episode, `thumbnails/<id>.<content hash>.jpgs`,
//! holding a small JPEG per stored frame.
//!
//! Why one file per episode and not one per frame: an episode's thumbnails are written and
//! removed together, and one file is one fsync instead of hundreds. Why the content hash in
//! the name: an episode deleted and re-ingested with other content gets a new file, so a
//! reader never serves thumbnails of another recording under the same id, and a writer never
//! overwrites a file a reader is using.
//!
//! Layout: `URVCTHM1`, a little-endian `u32` frame count `n`, `n` little-endian `u32` JPEG
//! lengths, then the JPEGs back to back. Files are written to a temporary name, fsynced and
//! renamed into place (the directory fsynced too), so a file under its final name is whole.

use std::fs::File;
use std::io::Write;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use super::{io_err, StoreError};

const MAGIC: &[u8; 8] = b"URVCTHM1";
const SUFFIX: &str = ".jpgs";
const TMP_PREFIX: &str = ".tmp-";

/// The thumbnails directory of a data directory.
#[derive(Debug, Clone)]
pub struct Thumbnails {
    dir: PathBuf,
}

static TMP_COUNTER: AtomicU64 = AtomicU64::new(0);

impl Thumbnails {
    /// Opens (creating) `data_dir/thumbnails`.
    pub fn open(data_dir: &Path) -> Result<Thumbnails, StoreError> {
        let dir = data_dir.join("thumbnails");
        std::fs::create_dir_all(&dir).map_err(|e| io_err(&dir, "creating", e))?;
        Ok(Thumbnails { dir })
    }

    /// Where the thumbnails of episode `id` with content hash `hash` live. Episode ids hold
    /// no `/` (SPEC §4), so the name stays inside the directory.
    pub fn path(&self, id: &str, hash: u64) -> PathBuf {
        self.dir.join(format!("{id}.{hash:016x}{SUFFIX}"))
    }

    /// Writes an episode's thumbnails (one JPEG per stored frame) durably: when this returns,
    /// the file is whole under its final name and survives a crash.
    pub fn write(&self, id: &str, hash: u64, jpegs: &[Vec<u8>]) -> Result<(), StoreError> {
        let final_path = self.path(id, hash);
        let tmp = self.dir.join(format!(
            "{TMP_PREFIX}{}-{}-{id}",
            std::process::id(),
            TMP_COUNTER.fetch_add(1, Ordering::Relaxed)
        ));
        let count = u32::try_from(jpegs.len())
            .map_err(|_| StoreError::Corrupt(format!("{} thumbnails is too many", jpegs.len())))?;
        let mut header = Vec::with_capacity(12 + 4 * jpegs.len());
        header.extend_from_slice(MAGIC);
        header.extend_from_slice(&count.to_le_bytes());
        for j in jpegs {
            let len = u32::try_from(j.len())
                .map_err(|_| StoreError::Corrupt("a thumbnail over 4 GiB".into()))?;
            header.extend_from_slice(&len.to_le_bytes());
        }
        let written = (|| {
            let mut f = std::io::BufWriter::new(File::create(&tmp)?);
            f.write_all(&header)?;
            for j in jpegs {
                f.write_all(j)?;
            }
            let f = f.into_inner().map_err(|e| e.into_error())?;
            f.sync_all()?;
            std::fs::rename(&tmp, &final_path)?;
            File::open(&self.dir)?.sync_all()
        })();
        if let Err(e) = written {
            let _ = std::fs::remove_file(&tmp);
            return Err(io_err(&final_path, "writing thumbnails", e));
        }
        Ok(())
    }

    /// The JPEG of stored frame `k`; `None` when the episode has no thumbnails file or no
    /// frame `k`.
    pub fn read(&self, id: &str, hash: u64, k: usize) -> Result<Option<Vec<u8>>, StoreError> {
        let path = self.path(id, hash);
        let f = match File::open(&path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(io_err(&path, "opening", e)),
        };
        let read_err = |e| io_err(&path, "reading", e);
        let file_len = f.metadata().map_err(read_err)?.len();
        let mut head = [0u8; 12];
        f.read_exact_at(&mut head, 0).map_err(read_err)?;
        let corrupt = |what: &str| StoreError::Corrupt(format!("{}: {what}", path.display()));
        if &head[..8] != MAGIC {
            return Err(corrupt("not a thumbnails file"));
        }
        let count = u32::from_le_bytes([head[8], head[9], head[10], head[11]]) as usize;
        if 12 + 4 * count as u64 > file_len {
            return Err(corrupt("its frame count exceeds its size"));
        }
        if k >= count {
            return Ok(None);
        }
        let mut lens = vec![0u8; 4 * (k + 1)];
        f.read_exact_at(&mut lens, 12).map_err(read_err)?;
        let lens: Vec<u64> = lens
            .chunks_exact(4)
            .map(|c| u64::from(u32::from_le_bytes([c[0], c[1], c[2], c[3]])))
            .collect();
        let start = 12 + 4 * count as u64 + lens[..k].iter().sum::<u64>();
        let len = lens[k];
        if start + len > file_len {
            return Err(corrupt("truncated"));
        }
        let mut out = vec![0u8; len as usize];
        f.read_exact_at(&mut out, start).map_err(read_err)?;
        Ok(Some(out))
    }

    /// Removes an episode's thumbnails (absent is fine).
    pub fn remove(&self, id: &str, hash: u64) -> Result<(), StoreError> {
        let path = self.path(id, hash);
        match std::fs::remove_file(&path) {
            Ok(()) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(io_err(&path, "removing", e)),
        }
    }

    /// Every `(episode id, content hash)` with a thumbnails file. Temporary files left by an
    /// interrupted write (never acknowledged) are removed on the way.
    pub fn list(&self) -> Result<Vec<(String, u64)>, StoreError> {
        let entries = std::fs::read_dir(&self.dir).map_err(|e| io_err(&self.dir, "listing", e))?;
        let mut out = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|e| io_err(&self.dir, "listing", e))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.starts_with(TMP_PREFIX) {
                let _ = std::fs::remove_file(entry.path());
                continue;
            }
            let parsed = name
                .strip_suffix(SUFFIX)
                .and_then(|s| s.rsplit_once('.'))
                .and_then(|(id, h)| Some((id.to_string(), u64::from_str_radix(h, 16).ok()?)));
            if let Some(p) = parsed {
                out.push(p);
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thumbnails_round_trip_and_list_by_id_and_hash() {
        let dir = std::env::temp_dir().join(format!("urvc-thumbs-{}", std::process::id()));
        let t = Thumbnails::open(&dir).unwrap();
        let jpegs = vec![b"first".to_vec(), Vec::new(), b"third one".to_vec()];
        t.write("a.b:c", 0xfeed, &jpegs).unwrap();
        for (k, j) in jpegs.iter().enumerate() {
            assert_eq!(t.read("a.b:c", 0xfeed, k).unwrap().as_ref(), Some(j));
        }
        assert_eq!(t.read("a.b:c", 0xfeed, 3).unwrap(), None, "no such frame");
        assert_eq!(t.read("a.b:c", 0xbeef, 0).unwrap(), None, "other content");
        std::fs::write(dir.join("thumbnails/.tmp-1-2-x"), b"half").unwrap();
        assert_eq!(t.list().unwrap(), vec![("a.b:c".to_string(), 0xfeed)]);
        assert!(
            !dir.join("thumbnails/.tmp-1-2-x").exists(),
            "leftover removed"
        );
        t.remove("a.b:c", 0xfeed).unwrap();
        t.remove("a.b:c", 0xfeed).unwrap();
        assert!(t.list().unwrap().is_empty());
        std::fs::write(t.path("bad", 1), b"URVCTHM1\xff\xff\xff\xff").unwrap();
        assert!(matches!(t.read("bad", 1, 0), Err(StoreError::Corrupt(_))));
        std::fs::remove_dir_all(&dir).ok();
    }
}
