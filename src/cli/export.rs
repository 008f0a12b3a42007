//! `urvc export`: the labels of a stored corpus version, for training pipelines.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, ValueEnum};

use super::io::{check_new_dir, write_dir, write_lines};
use super::BadInput;

/// `urvc export`: the labels of a service's data directory at a corpus version.
#[derive(Args)]
pub struct ExportArgs {
    /// The service's data directory (read-only; a running `urvc serve` may be using it).
    #[arg(long)]
    data_dir: PathBuf,
    /// `lerobot`: a progress sidecar parquet file in LeRobot's frame-signal format, one row
    /// per dataset frame (RA-BC reads its progress_sparse); `lerobot-dataset`: a copy of
    /// --dataset whose tasks are χ0's advantage prompts; `openpi`: a directory with
    /// `meta/tasks.jsonl` and per-episode `task_index` parquet (χ0's layout); `jsonl`: the
    /// SPEC labels, one episode per line.
    #[arg(long, value_enum)]
    format: ExportFormat,
    /// Where to write: a file (`-` for stdout) for lerobot and jsonl, a new directory for
    /// openpi and lerobot-dataset.
    #[arg(long, short)]
    output: PathBuf,
    /// The LeRobot dataset to copy (lerobot-dataset only; read, never written).
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Only this task (default: every task).
    #[arg(long)]
    task: Option<String>,
    /// The corpus version to export (default: the latest). The same version gives the same
    /// bytes whenever it is exported: its episodes are those live at that version, their
    /// labels recomputed with the parameters and engine recorded then.
    #[arg(long)]
    version: Option<u64>,
    /// A JSON object mapping episode ids to LeRobot episode indices (`{"id": 17}` or
    /// `{"id": {"episode_index": 17, "dataset_from_index": 5120}}`); default `meta.episode_index`,
    /// else ingest order.
    #[arg(long)]
    episode_map: Option<PathBuf>,
    /// Worker threads for the recomputation (results do not depend on it; default all cores).
    #[arg(long)]
    threads: Option<usize>,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum ExportFormat {
    Lerobot,
    LerobotDataset,
    Openpi,
    Jsonl,
}

pub fn run(a: ExportArgs) -> Result<()> {
    use urvc::export::{render, EpisodeMap, ExportError, Format};
    let format = match a.format {
        ExportFormat::Lerobot => Format::Lerobot,
        ExportFormat::LerobotDataset => Format::LerobotDataset,
        ExportFormat::Openpi => Format::Openpi,
        ExportFormat::Jsonl => Format::Jsonl,
    };
    let bad = |e: ExportError| -> anyhow::Error {
        match e {
            ExportError::Parquet(_) | ExportError::Io { .. } => anyhow::Error::new(e),
            other => BadInput(other.to_string()).into(),
        }
    };
    let dataset = match (format, &a.dataset) {
        (Format::LerobotDataset, Some(d)) => {
            Some(urvc::ingest::lerobot::Dataset::open(d).map_err(|e| BadInput(e.to_string()))?)
        }
        (Format::LerobotDataset, None) => {
            return Err(BadInput(
                "--format lerobot-dataset copies a dataset: pass --dataset DIR (the LeRobot dataset the episodes were imported from)".into(),
            )
            .into())
        }
        (_, Some(_)) => {
            return Err(BadInput("--dataset is for --format lerobot-dataset only".into()).into())
        }
        (_, None) => None,
    };
    let map = match &a.episode_map {
        None => None,
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| BadInput(format!("cannot read --episode-map {}: {e}", p.display())))?;
            Some(
                EpisodeMap::parse(&text)
                    .map_err(|e| BadInput(format!("--episode-map {}: {e}", p.display())))?,
            )
        }
    };
    if format.is_directory() {
        check_new_dir(&a.output)?;
    }
    let threads = a
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let mut store = urvc::export::pinned::StoreAtRest::open(&a.data_dir).map_err(bad)?;
    let corpus = store
        .corpus_at(a.version, a.task.as_deref(), threads)
        .map_err(bad)?;
    if let Some(ds) = &dataset {
        let places = urvc::export::lerobot_places(&corpus, map.as_ref()).map_err(bad)?;
        let summary =
            urvc::export::dataset::relabel(&corpus, &places, ds, &a.output).map_err(bad)?;
        eprintln!(
            "urvc: wrote {} (corpus version {}): {} episodes, {} frames, {} positive; {} tasks; {} files rewritten, {} linked{}",
            a.output.display(),
            corpus.corpus_version,
            summary.episodes,
            summary.frames,
            summary.positive_frames,
            summary.tasks,
            summary.rewritten,
            summary.linked + summary.symlinked,
            if summary.symlinked > 0 {
                format!(" ({} as symlinks: another file system)", summary.symlinked)
            } else {
                String::new()
            }
        );
        return Ok(());
    }
    let files = render(&corpus, format, map.as_ref()).map_err(bad)?;
    if !format.is_directory() {
        let bytes = files.into_iter().next().map(|f| f.1).unwrap_or_default();
        write_lines(&a.output, |w| Ok(w.write_all(&bytes)?))?;
    } else {
        write_dir(&a.output, &files)?;
    }
    eprintln!(
        "urvc: exported corpus version {} ({} episodes) to {}",
        corpus.corpus_version,
        corpus.order.len(),
        a.output.display()
    );
    Ok(())
}
