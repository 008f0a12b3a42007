//! Append-only vector segments: each episode's normalised f32 embeddings, little-endian, one
//! after another in `segments/NNNNNN.vec`. Appends are fsynced before the episode row that
//! points at them is committed, so a crash can leave only unreferenced bytes at a segment's
//! end, which [`Segments::open`] trims.

use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use super::StoreError;

/// A segment is closed for appends once it reaches this size, so no file grows without bound.
pub const SEGMENT_BYTES: u64 = 1 << 30;

/// The segment directory and the file appends go to.
pub struct Segments {
    dir: PathBuf,
    active: u32,
    file: File,
    len: u64,
}

/// Where an append landed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Extent {
    pub segment: u32,
    pub offset: u64,
}

fn seg_path(dir: &Path, id: u32) -> PathBuf {
    dir.join(format!("{id:06}.vec"))
}

fn io_err(path: &Path, what: &str, e: std::io::Error) -> StoreError {
    StoreError::Io {
        path: path.to_path_buf(),
        what: what.to_string(),
        source: e,
    }
}

impl Segments {
    /// Opens the directory. `referenced_ends[id]` is the end of the last vectors any row of
    /// segment `id` points at (segments no row points at may be left out); bytes past it are
    /// orphans of a crash between the vector fsync and the row commit, and are cut off.
    /// Returns the trimmed byte count too. A segment that rows point into but that is missing
    /// or shorter than they say is refused by name before anything is created or trimmed.
    pub fn open(
        dir: &Path,
        referenced_ends: &HashMap<u32, u64>,
    ) -> Result<(Segments, u64), StoreError> {
        let mut ids: Vec<u32> = Vec::new();
        match std::fs::read_dir(dir) {
            Ok(entries) => {
                for entry in entries {
                    let entry = entry.map_err(|e| io_err(dir, "listing", e))?;
                    let name = entry.file_name();
                    let name = name.to_string_lossy();
                    if let Some(id) = name
                        .strip_suffix(".vec")
                        .and_then(|s| s.parse::<u32>().ok())
                    {
                        ids.push(id);
                    }
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(io_err(dir, "listing", e)),
        }
        let mut missing: Vec<(u32, u64)> = referenced_ends
            .iter()
            .filter(|&(id, &end)| end > 0 && !ids.contains(id))
            .map(|(&id, &end)| (id, end))
            .collect();
        missing.sort_unstable();
        if let Some(&(id, end)) = missing.first() {
            return Err(StoreError::Corrupt(format!(
                "segment {} is missing but rows point up to byte {end} of it{}",
                seg_path(dir, id).display(),
                if missing.len() > 1 {
                    format!(" ({} segments are missing in all)", missing.len())
                } else {
                    String::new()
                }
            )));
        }
        ids.sort_unstable();
        // Every segment is checked before any is trimmed or created.
        let mut lens = Vec::with_capacity(ids.len());
        for &id in &ids {
            let path = seg_path(dir, id);
            let len = std::fs::metadata(&path)
                .map_err(|e| io_err(&path, "reading", e))?
                .len();
            let end = referenced_ends.get(&id).copied().unwrap_or(0);
            if end > len {
                return Err(StoreError::Corrupt(format!(
                    "segment {} is {len} bytes but rows point up to byte {end}",
                    path.display()
                )));
            }
            lens.push((path, len, end));
        }
        std::fs::create_dir_all(dir).map_err(|e| io_err(dir, "creating", e))?;
        let mut trimmed = 0u64;
        for (path, len, end) in lens {
            if len > end {
                let f = OpenOptions::new()
                    .write(true)
                    .open(&path)
                    .map_err(|e| io_err(&path, "opening", e))?;
                f.set_len(end).map_err(|e| io_err(&path, "trimming", e))?;
                f.sync_all().map_err(|e| io_err(&path, "syncing", e))?;
                trimmed += len - end;
            }
        }
        let active = ids.last().copied().unwrap_or(1);
        let (file, len) = open_append(dir, active)?;
        Ok((
            Segments {
                dir: dir.to_path_buf(),
                active,
                file,
                len,
            },
            trimmed,
        ))
    }

    /// Appends `bytes` and fsyncs them; returns where they are.
    pub fn append(&mut self, bytes: &[u8]) -> Result<Extent, StoreError> {
        if self.len > 0 && self.len + bytes.len() as u64 > SEGMENT_BYTES {
            let next = self.active + 1;
            let (file, len) = open_append(&self.dir, next)?;
            self.active = next;
            self.file = file;
            self.len = len;
        }
        let path = seg_path(&self.dir, self.active);
        let offset = self.len;
        if let Err(e) = self
            .file
            .write_all(bytes)
            .and_then(|()| self.file.sync_data())
        {
            // A partial write leaves bytes no row points at; learn the real length so the
            // next append's offset is right (the leftovers are trimmed or ignored).
            self.len = self.file.metadata().map_or(self.len, |m| m.len());
            return Err(io_err(&path, "appending to", e));
        }
        self.len += bytes.len() as u64;
        Ok(Extent {
            segment: self.active,
            offset,
        })
    }

    /// A reader of these segments.
    pub fn files(&self) -> SegmentFiles {
        SegmentFiles::new(&self.dir)
    }
}

/// Reads vectors back from the segments of a directory, each file opened once.
///
/// Why reads and not a map: at start the store reads every live episode's vectors, 4.4 GB
/// of f32 at 10^4 episodes of 150 × 768. Mapped, every page read stayed in the process's
/// resident set until the map was dropped at the end of the load, so a restart peaked at
/// twice the memory the service held while it streamed (bench/RESULTS.md, checkpoints and restart). A
/// read into a buffer leaves the pages to the kernel's page cache, outside the process.
pub struct SegmentFiles {
    dir: PathBuf,
    files: HashMap<u32, File>,
}

impl SegmentFiles {
    /// The segments in `dir` (the store's `segments/` directory).
    pub fn new(dir: &Path) -> Self {
        SegmentFiles {
            dir: dir.to_path_buf(),
            files: HashMap::new(),
        }
    }

    /// Segment `id`'s file.
    pub fn path(&self, id: u32) -> PathBuf {
        seg_path(&self.dir, id)
    }

    /// Fills `out` with the bytes at `offset` of segment `id` (`UnexpectedEof`: the
    /// segment ends before them).
    pub fn read(&mut self, id: u32, offset: u64, out: &mut [u8]) -> std::io::Result<()> {
        let file = match self.files.entry(id) {
            std::collections::hash_map::Entry::Occupied(o) => o.into_mut(),
            std::collections::hash_map::Entry::Vacant(v) => {
                v.insert(File::open(seg_path(&self.dir, id))?)
            }
        };
        file.read_exact_at(out, offset)
    }
}

fn open_append(dir: &Path, id: u32) -> Result<(File, u64), StoreError> {
    let path = seg_path(dir, id);
    let existed = path.exists();
    let file = OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .map_err(|e| io_err(&path, "opening", e))?;
    let len = file
        .metadata()
        .map_err(|e| io_err(&path, "reading", e))?
        .len();
    if !existed {
        // The new file's directory entry must be durable before a row points into it.
        File::open(dir)
            .and_then(|d| d.sync_all())
            .map_err(|e| io_err(dir, "syncing", e))?;
    }
    Ok((file, len))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_give_back_what_appends_wrote_and_name_a_short_segment() {
        let dir = tempfile::tempdir().expect("tempdir");
        let seg = dir.path().join("segments");
        let (mut s, trimmed) = Segments::open(&seg, &HashMap::new()).expect("open");
        assert_eq!(trimmed, 0);
        let a = s.append(&[1, 2, 3, 4]).expect("append");
        let b = s.append(&[5, 6]).expect("append");
        assert_eq!((a.segment, a.offset, b.offset), (b.segment, 0, 4));

        let mut files = SegmentFiles::new(&seg);
        let mut out = [0u8; 2];
        files.read(b.segment, b.offset, &mut out).expect("read");
        assert_eq!(out, [5, 6]);
        let mut out = [0u8; 3];
        files.read(a.segment, 1, &mut out).expect("read");
        assert_eq!(out, [2, 3, 4]);
        // Past the end, and a segment that is not there.
        let e = files.read(a.segment, 5, &mut out).expect_err("short");
        assert_eq!(e.kind(), std::io::ErrorKind::UnexpectedEof);
        let e = files.read(a.segment + 1, 0, &mut out).expect_err("missing");
        assert_eq!(e.kind(), std::io::ErrorKind::NotFound);
        assert!(files.path(7).ends_with("000007.vec"));
    }

    /// Segments written straight to a fresh directory: `(id, length)`.
    fn segment_dir(files: &[(u32, usize)]) -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::tempdir().expect("tempdir");
        let seg = dir.path().join("segments");
        std::fs::create_dir(&seg).expect("mkdir");
        for &(id, len) in files {
            std::fs::write(seg_path(&seg, id), vec![7u8; len]).expect("write");
        }
        (dir, seg)
    }

    /// Each segment's length, `None` where there is no file.
    fn lens(seg: &Path, ids: &[u32]) -> Vec<Option<u64>> {
        ids.iter()
            .map(|&id| std::fs::metadata(seg_path(seg, id)).ok().map(|m| m.len()))
            .collect()
    }

    #[test]
    fn every_segment_is_checked_before_any_is_trimmed() {
        // Segment 1 has orphan bytes past its rows; segment 2 is shorter than its rows.
        let (_dir, seg) = segment_dir(&[(1, 10), (2, 4)]);
        let ends = HashMap::from([(1, 6), (2, 8)]);
        let e = Segments::open(&seg, &ends)
            .err()
            .expect("refused")
            .to_string();
        assert!(
            e.contains("000002.vec is 4 bytes but rows point up to byte 8"),
            "{e}"
        );
        assert_eq!(lens(&seg, &[1, 2]), [Some(10), Some(4)], "nothing trimmed");
        // Whole, the orphans are trimmed and appends go to the last segment.
        let ends = HashMap::from([(1, 6), (2, 4)]);
        let (mut s, trimmed) = Segments::open(&seg, &ends).expect("open");
        assert_eq!(trimmed, 4);
        assert_eq!(lens(&seg, &[1, 2]), [Some(6), Some(4)]);
        let at = s.append(&[1]).expect("append");
        assert_eq!((at.segment, at.offset), (2, 4));
    }

    #[test]
    fn missing_segments_are_refused_by_name_and_counted() {
        let (_dir, seg) = segment_dir(&[(1, 10)]);
        let ends = HashMap::from([(1, 6), (3, 8), (2, 5), (4, 0)]);
        let e = Segments::open(&seg, &ends)
            .err()
            .expect("refused")
            .to_string();
        assert!(
            e.ends_with(&format!(
                "segment {} is missing but rows point up to byte 5 of it (2 segments are missing in all)",
                seg_path(&seg, 2).display()
            )),
            "{e}"
        );
        assert_eq!(
            lens(&seg, &[1, 2, 3, 4]),
            [Some(10), None, None, None],
            "nothing trimmed or created"
        );
    }
}
