//! A task's band graphs on disk: hnsw_rs dumps each graph (`<stem>-bNN.hnsw.graph` and
//! `.hnsw.data`), and [`IndexFile`] holds everything else — the parameters, the projection,
//! which frame each graph point is, the tombstones, and each dump file's length and xxh3
//! checksum.
//!
//! Loading never trusts a file it has not checked: a graph whose files are missing, of the
//! wrong length, with the wrong checksum, that hnsw_rs refuses (or panics on: its loader
//! asserts on bad magic numbers), or whose point count is not the band's, is rebuilt from the
//! store's vectors, with a log line. A rebuilt band holds only live frames.

use std::hash::Hasher;
use std::io::{Read, Write};
use std::path::Path;

use std::sync::Arc;

use hnsw_rs::api::AnnT;
use hnsw_rs::hnsw::Hnsw;
use hnsw_rs::hnswio::HnswIo;
use serde::{Deserialize, Serialize};

use super::rows::{SharedL2, VectorTable};
use super::{BandGraph, IndexParams, IndexedFrame, Projection, TaskIndex};
use crate::correct::matches::Slot;
use crate::model::Episode;

/// Why a checkpoint could not be written.
#[derive(Debug, thiserror::Error)]
pub enum PersistError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("dumping band {band}'s graph into {dir}: {message}")]
    Dump {
        band: usize,
        dir: String,
        message: String,
    },
}

/// An I/O error on `path`, as a checkpoint error.
pub(crate) fn io_err(path: &Path, source: std::io::Error) -> PersistError {
    PersistError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// One dumped file as the checkpoint saw it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileSum {
    pub name: String,
    pub len: u64,
    pub xxh3: u64,
}

/// A band as the checkpoint holds it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BandFile {
    pub frames: Vec<IndexedFrame>,
    pub dead: usize,
    /// The hnsw_rs dump's basename and its two files; `None` for an empty band.
    pub graph: Option<(String, [FileSum; 2])>,
}

/// The settings as a state file holds them: bincode is positional, so this keeps the
/// fields [`IndexParams`] had when the file format was set, in their order. Those added
/// since (`far_neighbours`, `near_radius`) only steer the searches of writes to come: they
/// are not stored, and a loaded index takes them from the running configuration
/// ([`TaskIndex::set_search`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FileParams {
    band_width: f64,
    proj_dim: usize,
    links: usize,
    ef_construction: usize,
    ef_search: usize,
    episodes_per_query: usize,
    query_stride: usize,
    match_radius: f64,
    min_nominations: usize,
    sure_rank: usize,
    insert_stride: usize,
    fit_frames: usize,
    rebuild_dead_share: f64,
}

impl From<IndexParams> for FileParams {
    fn from(p: IndexParams) -> Self {
        FileParams {
            band_width: p.band_width,
            proj_dim: p.proj_dim,
            links: p.links,
            ef_construction: p.ef_construction,
            ef_search: p.ef_search,
            episodes_per_query: p.episodes_per_query,
            query_stride: p.query_stride,
            match_radius: p.match_radius,
            min_nominations: p.min_nominations,
            sure_rank: p.sure_rank,
            insert_stride: p.insert_stride,
            fit_frames: p.fit_frames,
            rebuild_dead_share: p.rebuild_dead_share,
        }
    }
}

impl From<FileParams> for IndexParams {
    /// The stored settings, with today's defaults for those the file does not hold.
    fn from(f: FileParams) -> Self {
        IndexParams {
            band_width: f.band_width,
            proj_dim: f.proj_dim,
            links: f.links,
            ef_construction: f.ef_construction,
            ef_search: f.ef_search,
            episodes_per_query: f.episodes_per_query,
            query_stride: f.query_stride,
            match_radius: f.match_radius,
            min_nominations: f.min_nominations,
            sure_rank: f.sure_rank,
            insert_stride: f.insert_stride,
            fit_frames: f.fit_frames,
            rebuild_dead_share: f.rebuild_dead_share,
            ..IndexParams::default()
        }
    }
}

/// Everything of a [`TaskIndex`] but the graphs themselves.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IndexFile {
    pub params: FileParams,
    pub tau: f64,
    pub keep: f64,
    pub proj: Projection,
    pub live: Vec<bool>,
    pub bands: Vec<BandFile>,
}

/// What loading did, band by band.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LoadReport {
    pub loaded: usize,
    pub rebuilt: usize,
}

/// Length and xxh3-64 of a file, streamed.
pub fn file_sum(path: &Path) -> std::io::Result<(u64, u64)> {
    let mut f = std::fs::File::open(path)?;
    let mut h = twox_hash::XxHash3_64::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut len = 0u64;
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.write(&buf[..n]);
        len += n as u64;
    }
    Ok((len, h.finish()))
}

impl TaskIndex {
    /// Dumps every non-empty band's graph into `dir` as `<stem>-bNN`, fsyncs the files, and
    /// returns the rest of the index with the files' checksums.
    pub fn save(&self, dir: &Path, stem: &str) -> Result<IndexFile, PersistError> {
        let mut bands = Vec::with_capacity(self.bands.len());
        for (b, band) in self.bands.iter().enumerate() {
            let graph = if band.frames.is_empty() {
                None
            } else {
                let base = format!("{stem}-b{b:02}");
                // hnsw_rs picks another basename when it will not overwrite (after a
                // reload): keep the one it returns.
                let base = band
                    .graph
                    .file_dump(dir, &base)
                    .map_err(|e| PersistError::Dump {
                        band: b,
                        dir: dir.display().to_string(),
                        message: e.to_string(),
                    })?;
                let mut sums = Vec::with_capacity(2);
                for ext in ["hnsw.graph", "hnsw.data"] {
                    let name = format!("{base}.{ext}");
                    let path = dir.join(&name);
                    std::fs::File::open(&path)
                        .and_then(|f| f.sync_all())
                        .map_err(|e| io_err(&path, e))?;
                    let (len, xxh3) = file_sum(&path).map_err(|e| io_err(&path, e))?;
                    sums.push(FileSum { name, len, xxh3 });
                }
                let [g, d]: [FileSum; 2] = match sums.try_into() {
                    Ok(a) => a,
                    Err(_) => unreachable!("two files were summed"),
                };
                Some((base, [g, d]))
            };
            bands.push(BandFile {
                frames: band.frames.clone(),
                dead: band.dead,
                graph,
            });
        }
        Ok(IndexFile {
            params: self.params.into(),
            tau: self.tau,
            keep: self.keep,
            proj: self.proj.clone(),
            live: self.live.clone(),
            bands,
        })
    }

    /// The index `file` describes, its graphs loaded from `dir`, measuring on the stored
    /// episodes `source` gives. A band whose graph cannot be loaded as checkpointed, or that
    /// holds tombstones of episodes the store no longer has (their vectors are gone), is
    /// rebuilt from its live frames.
    pub fn load(
        file: IndexFile,
        dir: &Path,
        source: &dyn Fn(Slot) -> Option<Arc<Episode>>,
    ) -> (TaskIndex, LoadReport) {
        let IndexFile {
            params,
            tau,
            keep,
            proj,
            live,
            bands: files,
        } = file;
        let params = IndexParams::from(params);
        let mut index = TaskIndex::new(params, tau, keep, proj);
        index.live_count = live.iter().filter(|&&l| l).count();
        index.live = live;
        let mut slots: Vec<Slot> = files
            .iter()
            .flat_map(|b| b.frames.iter().map(|f| f.slot))
            .collect();
        slots.sort_unstable();
        slots.dedup();
        // Episodes deleted from the store after the checkpoint was written are dead here.
        let mut died = std::collections::HashSet::new();
        for s in slots {
            match source(s) {
                Some(e) => {
                    let all = (0..e.len() as u32).collect();
                    let rows = index.rows_of(e.embeddings.view(), e.dim, Some(&e), all);
                    index.table.set(s, Some(rows));
                }
                None if index.is_live(s) => {
                    index.live[s as usize] = false;
                    index.live_count -= 1;
                    died.insert(s);
                }
                None => {}
            }
        }
        let mut report = LoadReport::default();
        for (b, bf) in files.into_iter().enumerate().take(index.bands.len()) {
            let BandFile {
                frames,
                mut dead,
                graph,
            } = bf;
            if frames.is_empty() {
                continue;
            }
            dead += frames.iter().filter(|f| died.contains(&f.slot)).count();
            let gone = frames.iter().any(|f| !index.table.has(f.slot));
            let loaded = match graph {
                _ if gone => Some(Err(
                    "it holds tombstones of episodes whose vectors are gone".to_string(),
                )),
                g => {
                    g.map(|(base, sums)| load_graph(dir, &base, &sums, frames.len(), &index.table))
                }
            };
            match loaded {
                Some(Ok(graph)) => {
                    index.bands[b] = BandGraph {
                        graph,
                        frames,
                        dead,
                    };
                    report.loaded += 1;
                    index.bands_loaded += 1;
                }
                problem => {
                    let why = match problem {
                        Some(Err(why)) => why,
                        _ => "no graph file recorded".to_string(),
                    };
                    tracing::warn!(
                        band = b,
                        frames = frames.len(),
                        "band graph not loadable ({why}): rebuilt from the store"
                    );
                    let mut band = BandGraph::new(&params, 0, &index.table);
                    band.frames = frames;
                    band.dead = dead;
                    index.bands[b] = band;
                    index.rebuild_band(b);
                    report.rebuilt += 1;
                }
            }
        }
        (index, report)
    }
}

/// Loads one dumped graph after checking its files against the checkpoint's sums.
fn load_graph(
    dir: &Path,
    base: &str,
    sums: &[FileSum; 2],
    points: usize,
    table: &VectorTable,
) -> Result<Hnsw<'static, u64, SharedL2>, String> {
    for s in sums {
        let path = dir.join(&s.name);
        match file_sum(&path) {
            Ok((len, xxh3)) if len == s.len && xxh3 == s.xxh3 => {}
            Ok((len, _)) if len != s.len => {
                return Err(format!("{} has {len} bytes, {} expected", s.name, s.len))
            }
            Ok(_) => return Err(format!("{} fails its checksum", s.name)),
            Err(e) => return Err(format!("{}: {e}", s.name)),
        }
    }
    // The reloaded graph borrows from its `HnswIo` for its whole life (hnsw_rs ties their
    // lifetimes even without a memory map), and a band's graph lives as long as the index:
    // the loader is leaked, a few hundred bytes per band loaded at start.
    let io: &'static mut HnswIo = Box::leak(Box::new(HnswIo::new(dir, base)));
    // hnsw_rs asserts on a bad magic number or dimension instead of returning an error.
    let loaded = std::panic::catch_unwind(std::panic::AssertUnwindSafe(move || {
        // Moved, not reborrowed: the graph borrows `io` for 'static.
        let io = io;
        io.load_hnsw_with_dist::<u64, SharedL2>(SharedL2 {
            table: table.clone(),
        })
    }));
    let graph = match loaded {
        Ok(Ok(g)) => g,
        Ok(Err(e)) => return Err(format!("hnsw_rs refused it: {e}")),
        Err(_) => return Err("hnsw_rs panicked loading it".to_string()),
    };
    if graph.get_nb_point() != points {
        return Err(format!(
            "it holds {} points, the band {points}",
            graph.get_nb_point()
        ));
    }
    Ok(graph)
}

/// Writes `bytes` to `path` through a temporary file, fsynced, then renamed.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), PersistError> {
    let tmp = path.with_extension("tmp");
    let mut f = std::fs::File::create(&tmp).map_err(|e| io_err(&tmp, e))?;
    f.write_all(bytes).map_err(|e| io_err(&tmp, e))?;
    f.sync_all().map_err(|e| io_err(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| io_err(path, e))
}
