//! A relabelled copy of a LeRobot dataset: χ0's binary advantage split as its tasks.
//!
//! χ0 (`discretize_advantage.py` of OpenDriveLab/kai0, binary mode) conditions a policy on
//! `"<task>, Advantage: positive|negative"` prompts; LeRobot gives each frame the task string
//! of its `task_index`, and openpi's `PromptFromLeRobotTask` makes that string the prompt. So
//! the copy holds, for each original task `t` (in `task_index` order, rank `r`), the tasks
//! `2r = "<t>, Advantage: negative"` and `2r + 1 = "<t>, Advantage: positive"`, and every
//! frame's `task_index` is the one of its own task and its positive label at dataset
//! resolution ([`super::resolution`]). With one task this is χ0's 0 = negative, 1 = positive.
//!
//! What changes, per layout (everything else is the original's):
//!
//! | file | v2.1 | v3.0 |
//! | --- | --- | --- |
//! | tasks | `meta/tasks.jsonl` | `meta/tasks.parquet` (the original's schema) |
//! | per-frame `task_index` | `data/chunk-*/episode_*.parquet` | `data/chunk-*/file-*.parquet` |
//! | per-episode task list | `meta/episodes.jsonl` `tasks` | `meta/episodes/*.parquet` `tasks` |
//! | `task_index` statistics | `meta/episodes_stats.jsonl`, `meta/stats.json` | `stats/task_index/*` columns, `meta/stats.json` |
//! | `total_tasks` | `meta/info.json` | `meta/info.json` |
//!
//! Parquet files are rewritten through arrow with their schema and key-value metadata (the
//! `huggingface` features, pandas' index) as they were; videos and every other file are
//! hard-linked (symlinked across file systems), never re-encoded. The copy is built beside
//! the output and renamed into place, so a failed export leaves nothing, and the original is
//! only read.
//!
//! One file, though long: the files a relabelled copy changes (tasks, frames, episodes,
//! statistics, info) must change together to stay one loadable dataset.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{Float64Builder, Int64Builder, ListBuilder, StringBuilder};
use arrow_array::cast::AsArray;
use arrow_array::types::Int64Type;
use arrow_array::{
    Array, ArrayRef, Int32Array, Int64Array, LargeStringArray, RecordBatch, StringArray,
};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::Value;

use super::resolution::{dense_labels, DenseLabels};
use super::{ExportCorpus, ExportError, LerobotPlace};
use crate::ingest::lerobot::{Dataset, Layout};

/// What the copy holds.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct DatasetSummary {
    pub episodes: usize,
    pub frames: u64,
    pub positive_frames: u64,
    pub tasks: usize,
    /// Files rewritten (tables and metadata).
    pub rewritten: usize,
    /// Files hard-linked, and symlinked where a hard link was refused.
    pub linked: usize,
    pub symlinked: usize,
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> ExportError {
    ExportError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// The task string χ0 gives a frame of task `task` with the positive label `positive`.
pub fn advantage_prompt(task: &str, positive: bool) -> String {
    format!(
        "{task}, Advantage: {}",
        if positive { "positive" } else { "negative" }
    )
}

/// Writes the relabelled copy of `dataset` to `out` (which must not exist or be empty).
/// `places` maps each exported episode to its dataset episode; every episode of the dataset
/// must have labels, and only the dataset's episodes may be exported.
pub fn relabel(
    corpus: &ExportCorpus,
    places: &HashMap<String, LerobotPlace>,
    dataset: &Dataset,
    out: &Path,
) -> Result<DatasetSummary, ExportError> {
    super::check_ranges(corpus)?;
    let dense = dense_labels(corpus)?;
    let labels = labels_by_dataset_episode(corpus, places, dataset, &dense)?;
    let ranks: BTreeMap<u64, usize> = dataset
        .tasks
        .keys()
        .enumerate()
        .map(|(r, &i)| (i, r))
        .collect();
    let new_tasks: Vec<String> = dataset
        .tasks
        .values()
        .flat_map(|t| [advantage_prompt(t, false), advantage_prompt(t, true)])
        .collect();

    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = out
        .file_name()
        .ok_or_else(|| io_err(out, "not a directory path"))?;
    let tmp = parent.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&tmp);
    let built = (|| {
        let mut job = Copy {
            dataset,
            tmp: &tmp,
            labels: &labels,
            ranks: &ranks,
            new_tasks: &new_tasks,
            new_task_index: BTreeMap::new(),
            summary: DatasetSummary::default(),
        };
        job.run()?;
        if out.exists() {
            std::fs::remove_dir(out).map_err(|e| io_err(out, e))?;
        }
        std::fs::rename(&tmp, out).map_err(|e| io_err(out, e))?;
        Ok(job.summary)
    })();
    if built.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    built
}

/// Each dataset episode's dense labels; refuses a dataset episode without labels, a labelled
/// episode that is not in the dataset, and one whose length differs, naming them.
fn labels_by_dataset_episode<'a>(
    corpus: &ExportCorpus,
    places: &HashMap<String, LerobotPlace>,
    dataset: &Dataset,
    dense: &'a HashMap<String, DenseLabels>,
) -> Result<BTreeMap<u64, &'a DenseLabels>, ExportError> {
    let mut out = BTreeMap::new();
    for (_, e) in corpus.episodes_in_order() {
        let id = &e.labels.episode_id;
        let Some(p) = places.get(id) else { continue };
        let Some(ep) = dataset.episode(p.episode_index) else {
            return Err(ExportError::NotInDataset {
                id: id.clone(),
                episode_index: p.episode_index,
            });
        };
        if ep.length != e.num_frames {
            return Err(ExportError::LengthMismatch {
                id: id.clone(),
                episode_index: p.episode_index,
                stored: e.num_frames,
                dataset: ep.length,
            });
        }
        if let Some(d) = dense.get(id) {
            out.insert(p.episode_index, d);
        }
    }
    let missing: Vec<u64> = dataset
        .episodes
        .iter()
        .map(|e| e.episode_index)
        .filter(|i| !out.contains_key(i))
        .collect();
    if !missing.is_empty() {
        return Err(ExportError::Unlabelled { missing });
    }
    Ok(out)
}

/// One copy in progress.
struct Copy<'a> {
    dataset: &'a Dataset,
    tmp: &'a Path,
    labels: &'a BTreeMap<u64, &'a DenseLabels>,
    ranks: &'a BTreeMap<u64, usize>,
    new_tasks: &'a [String],
    /// Each episode's new `task_index` per frame, as the data files were rewritten.
    new_task_index: BTreeMap<u64, Vec<i64>>,
    summary: DatasetSummary,
}

impl Copy<'_> {
    fn run(&mut self) -> Result<(), ExportError> {
        let root = &self.dataset.root;
        let files = walk(root)?;
        // Data files first: the episodes' statistics are those of the rewritten frames.
        let (data, rest): (Vec<PathBuf>, Vec<PathBuf>) = files
            .into_iter()
            .partition(|rel| rel.starts_with("data") && is_parquet(rel));
        for rel in &data {
            self.rewrite_data_file(rel)?;
        }
        for (i, labels) in self.labels {
            if !self.new_task_index.contains_key(i) {
                return Err(ExportError::Io {
                    path: root.display().to_string(),
                    message: format!(
                        "episode {i} has labels but no rows in the data files ({} frames expected)",
                        labels.len()
                    ),
                });
            }
        }
        for rel in &rest {
            let s = rel.to_string_lossy();
            match s.as_ref() {
                "meta/info.json" => self.write_info(rel)?,
                "meta/tasks.jsonl" if self.dataset.layout == Layout::V2 => {
                    self.write_tasks_jsonl(rel)?
                }
                "meta/tasks.parquet" if self.dataset.layout == Layout::V3 => {
                    self.write_tasks_parquet(rel)?
                }
                "meta/episodes.jsonl" if self.dataset.layout == Layout::V2 => {
                    self.write_episodes_jsonl(rel)?
                }
                "meta/episodes_stats.jsonl" => self.write_episodes_stats_jsonl(rel)?,
                "meta/stats.json" => self.write_stats_json(rel)?,
                _ if self.dataset.layout == Layout::V3
                    && rel.starts_with("meta/episodes")
                    && is_parquet(rel) =>
                {
                    self.rewrite_episodes_parquet(rel)?
                }
                _ => self.link(rel)?,
            }
        }
        self.summary.episodes = self.labels.len();
        self.summary.frames = self.labels.values().map(|d| d.len() as u64).sum();
        self.summary.positive_frames = self
            .labels
            .values()
            .map(|d| d.positive.iter().filter(|&&p| p).count() as u64)
            .sum();
        self.summary.tasks = self.new_tasks.len();
        Ok(())
    }

    fn target(&self, rel: &Path) -> Result<PathBuf, ExportError> {
        let p = self.tmp.join(rel);
        if let Some(d) = p.parent() {
            std::fs::create_dir_all(d).map_err(|e| io_err(d, e))?;
        }
        Ok(p)
    }

    fn write(&mut self, rel: &Path, bytes: &[u8]) -> Result<(), ExportError> {
        let p = self.target(rel)?;
        std::fs::write(&p, bytes).map_err(|e| io_err(&p, e))?;
        self.summary.rewritten += 1;
        Ok(())
    }

    fn link(&mut self, rel: &Path) -> Result<(), ExportError> {
        let src = self.dataset.root.join(rel);
        let dst = self.target(rel)?;
        match std::fs::hard_link(&src, &dst) {
            Ok(()) => self.summary.linked += 1,
            Err(_) => {
                let abs = src.canonicalize().map_err(|e| io_err(&src, e))?;
                std::os::unix::fs::symlink(&abs, &dst).map_err(|e| io_err(&dst, e))?;
                self.summary.symlinked += 1;
            }
        }
        Ok(())
    }

    /// The new `task_index` of a frame whose original task index is `orig`.
    fn new_index(&self, orig: u64, positive: bool, rel: &Path) -> Result<i64, ExportError> {
        let r = self.ranks.get(&orig).ok_or_else(|| ExportError::Io {
            path: self.dataset.root.join(rel).display().to_string(),
            message: format!("a frame has task_index {orig}, which the tasks table does not list"),
        })?;
        Ok((2 * r + usize::from(positive)) as i64)
    }

    fn rewrite_data_file(&mut self, rel: &Path) -> Result<(), ExportError> {
        let src = self.dataset.root.join(rel);
        let (schema, batches) = read_batches(&src)?;
        let col = |name: &str| {
            schema
                .index_of(name)
                .map_err(|_| io_err(&src, format!("no column {name:?}")))
        };
        let (ti, ei, fi) = (
            col("task_index")?,
            col("episode_index")?,
            col("frame_index")?,
        );
        let mut out = Vec::with_capacity(batches.len());
        for b in batches {
            let eps = int_values(b.column(ei), &src, "episode_index")?;
            let frames = int_values(b.column(fi), &src, "frame_index")?;
            let orig = int_values(b.column(ti), &src, "task_index")?;
            let mut new = Vec::with_capacity(b.num_rows());
            for r in 0..b.num_rows() {
                let (e, f) = (eps[r] as u64, frames[r] as usize);
                let d = self.labels.get(&e).ok_or_else(|| {
                    io_err(
                        &src,
                        format!("rows of episode {e}, which the metadata does not list"),
                    )
                })?;
                let positive = *d.positive.get(f).ok_or_else(|| {
                    io_err(
                        &src,
                        format!(
                            "episode {e} has a row with frame_index {f}, past its {} frames",
                            d.len()
                        ),
                    )
                })?;
                let v = self.new_index(orig[r] as u64, positive, rel)?;
                new.push(v);
                self.new_task_index.entry(e).or_default().push(v);
            }
            let column: ArrayRef = match b.column(ti).data_type() {
                DataType::Int32 => Arc::new(Int32Array::from(
                    new.iter().map(|&v| v as i32).collect::<Vec<_>>(),
                )),
                _ => Arc::new(Int64Array::from(new)),
            };
            let mut cols = b.columns().to_vec();
            cols[ti] = column;
            out.push(RecordBatch::try_new(Arc::clone(&schema), cols).map_err(|e| io_err(&src, e))?);
        }
        let bytes = write_batches(&schema, &out, &src)?;
        self.write(rel, &bytes)
    }

    fn write_info(&mut self, rel: &Path) -> Result<(), ExportError> {
        let mut info = self.dataset.info.clone();
        info["total_tasks"] = Value::from(self.new_tasks.len());
        let mut text = serde_json::to_string_pretty(&info).map_err(|e| io_err(rel, e))?;
        text.push('\n');
        self.write(rel, text.as_bytes())
    }

    fn write_tasks_jsonl(&mut self, rel: &Path) -> Result<(), ExportError> {
        let mut text = String::new();
        for (i, t) in self.new_tasks.iter().enumerate() {
            text.push_str(&format!(
                "{{\"task_index\": {i}, \"task\": {}}}\n",
                super::openpi::py_json_string(t)
            ));
        }
        self.write(rel, text.as_bytes())
    }

    fn write_tasks_parquet(&mut self, rel: &Path) -> Result<(), ExportError> {
        let src = self.dataset.root.join(rel);
        let (schema, _) = read_batches(&src)?;
        let mut cols: Vec<ArrayRef> = Vec::with_capacity(schema.fields().len());
        for f in schema.fields() {
            let a: ArrayRef = match f.data_type() {
                DataType::Int64 if f.name() == "task_index" => Arc::new(Int64Array::from(
                    (0..self.new_tasks.len() as i64).collect::<Vec<_>>(),
                )),
                DataType::Utf8 => Arc::new(StringArray::from(self.new_tasks.to_vec())),
                DataType::LargeUtf8 => Arc::new(LargeStringArray::from(self.new_tasks.to_vec())),
                t => {
                    return Err(io_err(
                        &src,
                        format!(
                            "unexpected column {:?} of type {t} in the tasks table",
                            f.name()
                        ),
                    ))
                }
            };
            cols.push(a);
        }
        let batch = RecordBatch::try_new(Arc::clone(&schema), cols).map_err(|e| io_err(&src, e))?;
        let bytes = write_batches(&schema, &[batch], &src)?;
        self.write(rel, &bytes)
    }

    /// The new task strings episode `i`'s frames carry, in `task_index` order.
    fn episode_tasks(&self, i: u64) -> Vec<String> {
        let mut idx: Vec<i64> = self.new_task_index.get(&i).cloned().unwrap_or_default();
        idx.sort_unstable();
        idx.dedup();
        idx.into_iter()
            .filter_map(|k| self.new_tasks.get(k as usize).cloned())
            .collect()
    }

    fn write_episodes_jsonl(&mut self, rel: &Path) -> Result<(), ExportError> {
        let src = self.dataset.root.join(rel);
        let text = std::fs::read_to_string(&src).map_err(|e| io_err(&src, e))?;
        let mut out = String::with_capacity(text.len() * 2);
        for line in text.lines().filter(|l| !l.trim().is_empty()) {
            let mut v: Value = serde_json::from_str(line).map_err(|e| io_err(&src, e))?;
            if let Some(i) = v.get("episode_index").and_then(Value::as_u64) {
                v["tasks"] = Value::from(self.episode_tasks(i));
            }
            out.push_str(&v.to_string());
            out.push('\n');
        }
        self.write(rel, out.as_bytes())
    }

    fn write_episodes_stats_jsonl(&mut self, rel: &Path) -> Result<(), ExportError> {
        let src = self.dataset.root.join(rel);
        let text = std::fs::read_to_string(&src).map_err(|e| io_err(&src, e))?;
        let mut out = String::with_capacity(text.len());
        for line in text.lines().filter(|l| !l.trim().is_empty()) {
            let mut v: Value = serde_json::from_str(line).map_err(|e| io_err(&src, e))?;
            if let Some(i) = v.get("episode_index").and_then(Value::as_u64) {
                if let Some(s) = v.get_mut("stats").and_then(|s| s.get_mut("task_index")) {
                    update_stats(
                        s,
                        self.new_task_index.get(&i).map_or(&[][..], Vec::as_slice),
                    );
                }
            }
            out.push_str(&v.to_string());
            out.push('\n');
        }
        self.write(rel, out.as_bytes())
    }

    fn write_stats_json(&mut self, rel: &Path) -> Result<(), ExportError> {
        let src = self.dataset.root.join(rel);
        let text = std::fs::read_to_string(&src).map_err(|e| io_err(&src, e))?;
        let mut v: Value = serde_json::from_str(&text).map_err(|e| io_err(&src, e))?;
        let all: Vec<i64> = self.new_task_index.values().flatten().copied().collect();
        if let Some(s) = v.get_mut("task_index") {
            update_stats(s, &all);
        }
        let mut text = serde_json::to_string_pretty(&v).map_err(|e| io_err(&src, e))?;
        text.push('\n');
        self.write(rel, text.as_bytes())
    }

    fn rewrite_episodes_parquet(&mut self, rel: &Path) -> Result<(), ExportError> {
        let src = self.dataset.root.join(rel);
        let (schema, batches) = read_batches(&src)?;
        let ei = schema
            .index_of("episode_index")
            .map_err(|_| io_err(&src, "no column \"episode_index\""))?;
        let mut out = Vec::with_capacity(batches.len());
        for b in batches {
            let eps = int_values(b.column(ei), &src, "episode_index")?;
            let mut cols = b.columns().to_vec();
            for (c, field) in schema.fields().iter().enumerate() {
                let name = field.name();
                if name == "tasks" {
                    cols[c] = string_lists(
                        field,
                        eps.iter().map(|&e| self.episode_tasks(e as u64)),
                        &src,
                    )?;
                } else if let Some(stat) = name.strip_prefix("stats/task_index/") {
                    let values: Vec<Value> = eps
                        .iter()
                        .map(|&e| {
                            let mut s = serde_json::json!({ stat: [] });
                            update_stats(
                                &mut s,
                                self.new_task_index
                                    .get(&(e as u64))
                                    .map_or(&[][..], Vec::as_slice),
                            );
                            s[stat].clone()
                        })
                        .collect();
                    cols[c] = number_lists(field, &values, &src)?;
                }
            }
            out.push(RecordBatch::try_new(Arc::clone(&schema), cols).map_err(|e| io_err(&src, e))?);
        }
        let bytes = write_batches(&schema, &out, &src)?;
        self.write(rel, &bytes)
    }
}

/// Every file under `root`, relative to it, sorted (symlinks followed as files).
fn walk(root: &Path) -> Result<Vec<PathBuf>, ExportError> {
    let mut out = Vec::new();
    let mut stack = vec![PathBuf::new()];
    while let Some(rel) = stack.pop() {
        let dir = root.join(&rel);
        for entry in std::fs::read_dir(&dir).map_err(|e| io_err(&dir, e))? {
            let entry = entry.map_err(|e| io_err(&dir, e))?;
            let name = entry.file_name();
            let child = rel.join(&name);
            let path = entry.path();
            if path.is_dir() {
                // LeRobot's local caches, not part of the dataset.
                if name == ".cache" {
                    continue;
                }
                stack.push(child);
            } else {
                out.push(child);
            }
        }
    }
    out.sort();
    Ok(out)
}

fn is_parquet(rel: &Path) -> bool {
    rel.extension().is_some_and(|x| x == "parquet")
}

fn read_batches(path: &Path) -> Result<(Arc<Schema>, Vec<RecordBatch>), ExportError> {
    let file = File::open(path).map_err(|e| io_err(path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| io_err(path, e))?;
    let schema = Arc::clone(builder.schema());
    let reader = builder.build().map_err(|e| io_err(path, e))?;
    let mut batches = Vec::new();
    for b in reader {
        batches.push(b.map_err(|e| io_err(path, e))?);
    }
    Ok((schema, batches))
}

/// Parquet bytes of `batches`, snappy-compressed as LeRobot writes its tables, with
/// `schema`'s metadata (and so the original's key-value metadata) kept.
fn write_batches(
    schema: &Arc<Schema>,
    batches: &[RecordBatch],
    src: &Path,
) -> Result<Vec<u8>, ExportError> {
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_created_by(super::created_by())
        .build();
    let mut buf = Vec::new();
    let mut w = ArrowWriter::try_new(&mut buf, Arc::clone(schema), Some(props))
        .map_err(|e| io_err(src, e))?;
    for b in batches {
        w.write(b).map_err(|e| io_err(src, e))?;
    }
    w.close().map_err(|e| io_err(src, e))?;
    Ok(buf)
}

fn int_values(a: &ArrayRef, path: &Path, name: &str) -> Result<Vec<i64>, ExportError> {
    match a.data_type() {
        DataType::Int64 => Ok(a.as_primitive::<Int64Type>().values().to_vec()),
        DataType::Int32 => Ok(a
            .as_primitive::<arrow_array::types::Int32Type>()
            .values()
            .iter()
            .map(|&v| i64::from(v))
            .collect()),
        t => Err(io_err(
            path,
            format!("column {name:?} is {t}, expected integers"),
        )),
    }
}

/// A list-of-strings column of `field`'s type.
fn string_lists(
    field: &Field,
    rows: impl Iterator<Item = Vec<String>>,
    path: &Path,
) -> Result<ArrayRef, ExportError> {
    let DataType::List(item) = field.data_type() else {
        return Err(io_err(
            path,
            format!(
                "column {:?} is {}, expected a list of strings",
                field.name(),
                field.data_type()
            ),
        ));
    };
    let mut b = ListBuilder::new(StringBuilder::new()).with_field(Arc::clone(item));
    for row in rows {
        for s in row {
            b.values().append_value(s);
        }
        b.append(true);
    }
    Ok(Arc::new(b.finish()))
}

/// A list-of-numbers column of `field`'s type (int64 or double items), one list per value.
fn number_lists(field: &Field, values: &[Value], path: &Path) -> Result<ArrayRef, ExportError> {
    let bad = || {
        io_err(
            path,
            format!(
                "column {:?} is {}, expected a list of numbers",
                field.name(),
                field.data_type()
            ),
        )
    };
    let DataType::List(item) = field.data_type() else {
        return Err(bad());
    };
    match item.data_type() {
        DataType::Int64 => {
            let mut b = ListBuilder::new(Int64Builder::new()).with_field(Arc::clone(item));
            for v in values {
                for x in v.as_array().into_iter().flatten() {
                    b.values()
                        .append_value(x.as_f64().unwrap_or_default() as i64);
                }
                b.append(true);
            }
            Ok(Arc::new(b.finish()))
        }
        DataType::Float64 => {
            let mut b = ListBuilder::new(Float64Builder::new()).with_field(Arc::clone(item));
            for v in values {
                for x in v.as_array().into_iter().flatten() {
                    b.values().append_value(x.as_f64().unwrap_or_default());
                }
                b.append(true);
            }
            Ok(Arc::new(b.finish()))
        }
        _ => Err(bad()),
    }
}

/// Replaces the statistics LeRobot keeps of a feature (the keys `stats` has: `min`, `max`,
/// `mean`, `std`, `count`, `qNN`) with those of `values`, each a one-element list as LeRobot
/// writes a one-dimensional feature's. `std` is the population deviation (numpy's default),
/// quantiles are urvc's one rule ([`crate::correct::metrics::quantile`]).
pub fn update_stats(stats: &mut Value, values: &[i64]) {
    let Some(obj) = stats.as_object_mut() else {
        return;
    };
    let n = values.len();
    if n == 0 {
        return;
    }
    let mut sorted = values.to_vec();
    sorted.sort_unstable();
    let mean = values.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
    let var = values
        .iter()
        .map(|&v| (v as f64 - mean).powi(2))
        .sum::<f64>()
        / n as f64;
    let quantile =
        |q: f64| crate::correct::metrics::quantile(&sorted, q).unwrap_or_default() as f64;
    for (key, v) in obj.iter_mut() {
        let new = match key.as_str() {
            "min" => Value::from(sorted[0]),
            "max" => Value::from(sorted[n - 1]),
            "mean" => Value::from(mean),
            "std" => Value::from(var.sqrt()),
            "count" => Value::from(n),
            k => match k.strip_prefix('q').and_then(|d| d.parse::<u32>().ok()) {
                Some(pct) => Value::from(quantile(f64::from(pct) / 100.0)),
                None => continue,
            },
        };
        *v = Value::from(vec![new]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prompts_are_chi0s() {
        assert_eq!(
            advantage_prompt("fold the towel", true),
            "fold the towel, Advantage: positive"
        );
        assert_eq!(advantage_prompt("x", false), "x, Advantage: negative");
    }

    #[test]
    fn statistics_are_recomputed_for_the_keys_present() {
        let mut s = serde_json::json!({
            "min": [7], "max": [7], "mean": [7.0], "std": [0.0], "count": [3],
            "q01": [0.0], "q50": [0.0], "q99": [0.0], "other": "kept"
        });
        update_stats(&mut s, &[0, 1, 1, 3]);
        assert_eq!(s["min"], serde_json::json!([0]));
        assert_eq!(s["max"], serde_json::json!([3]));
        assert_eq!(s["mean"], serde_json::json!([1.25]));
        assert_eq!(s["count"], serde_json::json!([4]));
        // Population std of 0, 1, 1, 3: sqrt(((1.25)² + 2·(0.25)² + (1.75)²) / 4).
        let std = s["std"][0].as_f64().expect("std");
        assert!((std - 1.0897247358851685).abs() < 1e-12, "{std}");
        // Ranks round(3 · 0.5) = 2 and round(3 · 0.99) = 3 of 0, 1, 1, 3.
        assert_eq!(s["q50"], serde_json::json!([1.0]));
        assert_eq!(s["q99"], serde_json::json!([3.0]));
        assert_eq!(s["other"], "kept");
    }
}
