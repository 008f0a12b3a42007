//! Reading LeRobot's parquet tables (through arrow): metadata tables whole, and the few
//! columns of the data files an import needs, an episode at a time.

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::{
    Float32Type, Float64Type, Int16Type, Int32Type, Int64Type, Int8Type, UInt16Type, UInt32Type,
    UInt64Type, UInt8Type,
};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;

use super::meta::{Dataset, EpisodeMeta};
use super::LerobotError;

/// The data-file columns every LeRobot dataset has.
pub const FRAME_COLUMNS: [&str; 5] = [
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

/// Some columns of one parquet file, in its row order.
#[derive(Debug)]
pub struct Columns {
    path: PathBuf,
    batches: Vec<RecordBatch>,
    names: Vec<String>,
}

fn read_err(path: &Path, e: impl std::fmt::Display) -> LerobotError {
    LerobotError::Read {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

/// Every `*.parquet` file under `dir` (recursively), sorted by path: LeRobot's
/// `chunk-XXX/file-YYY.parquet` order.
pub fn parquet_files_under(dir: &Path) -> Result<Vec<PathBuf>, LerobotError> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let entries = std::fs::read_dir(&d).map_err(|e| read_err(&d, e))?;
        for entry in entries {
            let entry = entry.map_err(|e| read_err(&d, e))?;
            let p = entry.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "parquet") {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Every column of the parquet file at `path`.
pub fn read_all(path: &Path) -> Result<Columns, LerobotError> {
    read(path, None)
}

/// The columns `names` of the parquet file at `path` (each must exist).
pub fn read_columns(path: &Path, names: &[&str]) -> Result<Columns, LerobotError> {
    read(path, Some(names))
}

fn read(path: &Path, names: Option<&[&str]>) -> Result<Columns, LerobotError> {
    let file = File::open(path).map_err(|e| read_err(path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| read_err(path, format!("not a readable parquet file: {e}")))?;
    let schema = Arc::clone(builder.schema());
    let all: Vec<String> = schema.fields().iter().map(|f| f.name().clone()).collect();
    let builder = match names {
        None => builder,
        Some(names) => {
            let mut roots = Vec::with_capacity(names.len());
            for n in names {
                let i = all
                    .iter()
                    .position(|a| a == n)
                    .ok_or_else(|| LerobotError::Malformed {
                        path: path.to_path_buf(),
                        reason: format!("no column {n:?} (columns: {})", all.join(", ")),
                    })?;
                roots.push(i);
            }
            let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
            builder.with_projection(mask)
        }
    };
    let reader = builder
        .build()
        .map_err(|e| read_err(path, format!("not a readable parquet file: {e}")))?;
    let mut batches = Vec::new();
    for b in reader {
        batches.push(b.map_err(|e| read_err(path, format!("corrupt parquet data: {e}")))?);
    }
    let names = match batches.first() {
        Some(b) => b
            .schema()
            .fields()
            .iter()
            .map(|f| f.name().clone())
            .collect(),
        None => names
            .map(|n| n.iter().map(|s| s.to_string()).collect())
            .unwrap_or(all),
    };
    Ok(Columns {
        path: path.to_path_buf(),
        batches,
        names,
    })
}

/// The column names of the parquet file at `path`, without reading its data.
pub fn column_names(path: &Path) -> Result<Vec<String>, LerobotError> {
    let file = File::open(path).map_err(|e| read_err(path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| read_err(path, format!("not a readable parquet file: {e}")))?;
    Ok(builder
        .schema()
        .fields()
        .iter()
        .map(|f| f.name().clone())
        .collect())
}

impl Columns {
    fn malformed(&self, reason: String) -> LerobotError {
        LerobotError::Malformed {
            path: self.path.clone(),
            reason,
        }
    }

    /// Rows in the file.
    pub fn rows(&self) -> usize {
        self.batches.iter().map(RecordBatch::num_rows).sum()
    }

    /// Whether the file has column `name`.
    pub fn has(&self, name: &str) -> bool {
        self.names.iter().any(|n| n == name)
    }

    fn arrays(&self, name: &str) -> Result<Vec<ArrayRef>, LerobotError> {
        if !self.has(name) {
            return Err(self.malformed(format!(
                "no column {name:?} (columns: {})",
                self.names.join(", ")
            )));
        }
        let mut out = Vec::with_capacity(self.batches.len());
        for b in &self.batches {
            let a = b
                .column_by_name(name)
                .ok_or_else(|| self.malformed(format!("no column {name:?}")))?;
            if a.null_count() > 0 {
                return Err(self.malformed(format!("column {name:?} has null values")));
            }
            out.push(Arc::clone(a));
        }
        Ok(out)
    }

    /// Names of the columns of strings.
    pub fn string_column_names(&self) -> Vec<String> {
        let Some(b) = self.batches.first() else {
            return Vec::new();
        };
        b.schema()
            .fields()
            .iter()
            .filter(|f| matches!(f.data_type(), DataType::Utf8 | DataType::LargeUtf8))
            .map(|f| f.name().clone())
            .collect()
    }

    /// An integer column as non-negative integers.
    pub fn u64s(&self, name: &str) -> Result<Vec<u64>, LerobotError> {
        let mut out = Vec::with_capacity(self.rows());
        for a in self.arrays(name)? {
            let ints: Vec<i128> = match a.data_type() {
                DataType::Int64 => a
                    .as_primitive::<Int64Type>()
                    .values()
                    .iter()
                    .map(|&v| v as i128)
                    .collect(),
                DataType::Int32 => a
                    .as_primitive::<Int32Type>()
                    .values()
                    .iter()
                    .map(|&v| v as i128)
                    .collect(),
                DataType::Int16 => a
                    .as_primitive::<Int16Type>()
                    .values()
                    .iter()
                    .map(|&v| v as i128)
                    .collect(),
                DataType::Int8 => a
                    .as_primitive::<Int8Type>()
                    .values()
                    .iter()
                    .map(|&v| v as i128)
                    .collect(),
                DataType::UInt64 => a
                    .as_primitive::<UInt64Type>()
                    .values()
                    .iter()
                    .map(|&v| v as i128)
                    .collect(),
                DataType::UInt32 => a
                    .as_primitive::<UInt32Type>()
                    .values()
                    .iter()
                    .map(|&v| v as i128)
                    .collect(),
                DataType::UInt16 => a
                    .as_primitive::<UInt16Type>()
                    .values()
                    .iter()
                    .map(|&v| v as i128)
                    .collect(),
                DataType::UInt8 => a
                    .as_primitive::<UInt8Type>()
                    .values()
                    .iter()
                    .map(|&v| v as i128)
                    .collect(),
                t => {
                    return Err(self.malformed(format!("column {name:?} is {t}, expected integers")))
                }
            };
            for v in ints {
                out.push(u64::try_from(v).map_err(|_| {
                    self.malformed(format!("column {name:?} holds the negative value {v}"))
                })?);
            }
        }
        Ok(out)
    }

    /// A float column (f32 or f64) as f64.
    pub fn f64s(&self, name: &str) -> Result<Vec<f64>, LerobotError> {
        let mut out = Vec::with_capacity(self.rows());
        for a in self.arrays(name)? {
            match a.data_type() {
                DataType::Float64 => out.extend(a.as_primitive::<Float64Type>().values().iter()),
                DataType::Float32 => out.extend(
                    a.as_primitive::<Float32Type>()
                        .values()
                        .iter()
                        .map(|&v| f64::from(v)),
                ),
                t => return Err(self.malformed(format!("column {name:?} is {t}, expected floats"))),
            }
        }
        if let Some(k) = out.iter().position(|v| !v.is_finite()) {
            return Err(self.malformed(format!(
                "column {name:?}, row {k}: {} is not finite",
                out[k]
            )));
        }
        Ok(out)
    }

    /// A string column.
    pub fn strings(&self, name: &str) -> Result<Vec<String>, LerobotError> {
        let mut out = Vec::with_capacity(self.rows());
        for a in self.arrays(name)? {
            match a.data_type() {
                DataType::Utf8 => out.extend(
                    a.as_string::<i32>()
                        .iter()
                        .map(|s| s.unwrap_or_default().to_string()),
                ),
                DataType::LargeUtf8 => out.extend(
                    a.as_string::<i64>()
                        .iter()
                        .map(|s| s.unwrap_or_default().to_string()),
                ),
                t => {
                    return Err(self.malformed(format!("column {name:?} is {t}, expected strings")))
                }
            }
        }
        Ok(out)
    }

    /// A column of lists of strings (the episodes table's `tasks`).
    pub fn string_lists(&self, name: &str) -> Result<Vec<Vec<String>>, LerobotError> {
        let mut out = Vec::with_capacity(self.rows());
        for a in self.arrays(name)? {
            for row in 0..a.len() {
                let item = list_item(&a, row).ok_or_else(|| {
                    self.malformed(format!(
                        "column {name:?} is {}, expected lists of strings",
                        a.data_type()
                    ))
                })?;
                let strings: Vec<String> = match item.data_type() {
                    DataType::Utf8 => item
                        .as_string::<i32>()
                        .iter()
                        .map(|s| s.unwrap_or_default().to_string())
                        .collect(),
                    DataType::LargeUtf8 => item
                        .as_string::<i64>()
                        .iter()
                        .map(|s| s.unwrap_or_default().to_string())
                        .collect(),
                    t => {
                        return Err(self.malformed(format!(
                            "column {name:?} holds lists of {t}, expected strings"
                        )))
                    }
                };
                out.push(strings);
            }
        }
        Ok(out)
    }

    /// A column of float vectors (list, large list or fixed-size list of f32 or f64), each
    /// row one vector.
    pub fn vectors(&self, name: &str) -> Result<Vec<Vec<f32>>, LerobotError> {
        let mut out = Vec::with_capacity(self.rows());
        for a in self.arrays(name)? {
            for row in 0..a.len() {
                let item = list_item(&a, row).ok_or_else(|| {
                    self.malformed(format!(
                        "column {name:?} is {}, expected a list of floats per row",
                        a.data_type()
                    ))
                })?;
                let v: Vec<f32> = match item.data_type() {
                    DataType::Float32 => item.as_primitive::<Float32Type>().values().to_vec(),
                    DataType::Float64 => item
                        .as_primitive::<Float64Type>()
                        .values()
                        .iter()
                        .map(|&x| x as f32)
                        .collect(),
                    t => {
                        return Err(self.malformed(format!(
                            "column {name:?} holds lists of {t}, expected floats"
                        )))
                    }
                };
                out.push(v);
            }
        }
        Ok(out)
    }
}

/// Row `row` of a list-typed array, as the array of its items.
fn list_item(a: &ArrayRef, row: usize) -> Option<ArrayRef> {
    match a.data_type() {
        DataType::List(_) => Some(a.as_list::<i32>().value(row)),
        DataType::LargeList(_) => Some(a.as_list::<i64>().value(row)),
        DataType::FixedSizeList(..) => Some(a.as_fixed_size_list().value(row)),
        _ => None,
    }
}

/// One episode's rows of the data files, sorted by `frame_index`.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameTable {
    /// Seconds from the episode's start.
    pub timestamp: Vec<f64>,
    pub frame_index: Vec<u64>,
    /// Dataset-wide frame index.
    pub index: Vec<u64>,
    pub task_index: Vec<u64>,
    /// The precomputed embedding of each frame, when an embedding column was asked for.
    pub embedding: Option<Vec<Vec<f32>>>,
}

/// Reads episodes' rows from the data files, keeping the last file read: in v3.0 one file
/// holds many consecutive episodes.
#[derive(Debug, Default)]
pub struct DataFiles {
    cached: Option<(PathBuf, HashMap<u64, FrameTable>)>,
}

impl DataFiles {
    /// The rows of episode `ep`, checked against its metadata: as many as its `length`,
    /// `frame_index` running 0, 1, …, and `index − frame_index` the same on every row (and
    /// equal to `dataset_from_index` where the metadata records it).
    pub fn episode(
        &mut self,
        dataset: &Dataset,
        ep: &EpisodeMeta,
        embedding_column: Option<&str>,
    ) -> Result<FrameTable, LerobotError> {
        let path = dataset.root.join(&ep.data_file);
        if self.cached.as_ref().is_none_or(|(p, _)| *p != path) {
            self.cached = None;
            let by_episode = read_data_file(&path, embedding_column, ep.episode_index)?;
            self.cached = Some((path.clone(), by_episode));
        }
        let by_episode = self.cached.as_mut().map(|(_, m)| m);
        let table = by_episode
            .and_then(|m| m.remove(&ep.episode_index))
            .ok_or_else(|| LerobotError::Episode {
                episode: ep.episode_index,
                reason: format!(
                    "its data file {} has no row of this episode",
                    path.display()
                ),
            })?;
        check_episode_rows(&table, ep, &path)?;
        Ok(table)
    }
}

fn read_data_file(
    path: &Path,
    embedding_column: Option<&str>,
    episode: u64,
) -> Result<HashMap<u64, FrameTable>, LerobotError> {
    if !path.is_file() {
        return Err(LerobotError::Episode {
            episode,
            reason: format!("its data file {} is missing", path.display()),
        });
    }
    let mut names: Vec<&str> = FRAME_COLUMNS.to_vec();
    if let Some(c) = embedding_column {
        let all = column_names(path)?;
        if !all.iter().any(|n| n == c) {
            return Err(LerobotError::UnknownColumn {
                column: c.to_string(),
                known: all,
            });
        }
        names.push(c);
    }
    let cols = read_columns(path, &names)?;
    let timestamp = cols.f64s("timestamp")?;
    let frame_index = cols.u64s("frame_index")?;
    let episode_index = cols.u64s("episode_index")?;
    let index = cols.u64s("index")?;
    let task_index = cols.u64s("task_index")?;
    let mut embedding = match embedding_column {
        Some(c) => Some(cols.vectors(c)?.into_iter()),
        None => None,
    };
    let mut out: HashMap<u64, FrameTable> = HashMap::new();
    for r in 0..timestamp.len() {
        let t = out.entry(episode_index[r]).or_insert_with(|| FrameTable {
            timestamp: Vec::new(),
            frame_index: Vec::new(),
            index: Vec::new(),
            task_index: Vec::new(),
            embedding: embedding_column.map(|_| Vec::new()),
        });
        t.timestamp.push(timestamp[r]);
        t.frame_index.push(frame_index[r]);
        t.index.push(index[r]);
        t.task_index.push(task_index[r]);
        if let (Some(it), Some(e)) = (embedding.as_mut(), t.embedding.as_mut()) {
            e.extend(it.next());
        }
    }
    for t in out.values_mut() {
        sort_by_frame(t);
    }
    Ok(out)
}

fn sort_by_frame(t: &mut FrameTable) {
    if t.frame_index.windows(2).all(|w| w[0] < w[1]) {
        return;
    }
    let mut order: Vec<usize> = (0..t.frame_index.len()).collect();
    order.sort_by_key(|&i| t.frame_index[i]);
    let pick = |v: &[f64]| order.iter().map(|&i| v[i]).collect::<Vec<_>>();
    let pick_u = |v: &[u64]| order.iter().map(|&i| v[i]).collect::<Vec<_>>();
    t.timestamp = pick(&t.timestamp);
    t.frame_index = pick_u(&t.frame_index);
    t.index = pick_u(&t.index);
    t.task_index = pick_u(&t.task_index);
    if let Some(e) = t.embedding.take() {
        t.embedding = Some(order.iter().map(|&i| e[i].clone()).collect());
    }
}

fn check_episode_rows(t: &FrameTable, ep: &EpisodeMeta, path: &Path) -> Result<(), LerobotError> {
    let bad = |reason: String| LerobotError::Episode {
        episode: ep.episode_index,
        reason: format!("{reason} (data file {})", path.display()),
    };
    let n = t.frame_index.len() as u64;
    if n != ep.length {
        return Err(bad(format!(
            "the metadata gives length {} but the data file holds {n} frames of it",
            ep.length
        )));
    }
    if let Some(k) = (0..t.frame_index.len()).find(|&k| t.frame_index[k] != k as u64) {
        return Err(bad(format!(
            "frame_index should run 0, 1, … but row {k} has {}",
            t.frame_index[k]
        )));
    }
    let from = t.index.first().copied().unwrap_or_default();
    if let Some(k) = (0..t.index.len()).find(|&k| t.index[k] != from + k as u64) {
        return Err(bad(format!(
            "index − frame_index changes within the episode (frame {k} has index {})",
            t.index[k]
        )));
    }
    if let Some(meta_from) = ep.dataset_from_index {
        if meta_from != from {
            return Err(bad(format!(
                "the metadata gives dataset_from_index {meta_from} but its frame 0 has index {from}"
            )));
        }
    }
    if let Some(k) = (1..t.timestamp.len()).find(|&k| t.timestamp[k] <= t.timestamp[k - 1]) {
        return Err(bad(format!(
            "timestamps must increase, but frame {k} is at {} s after {} s",
            t.timestamp[k],
            t.timestamp[k - 1]
        )));
    }
    Ok(())
}
