//! The LeRobot progress sidecar: one parquet file, one row per stored frame, sorted by
//! `episode_index` then `frame_index`, with
//!
//! | column | type | value |
//! | --- | --- | --- |
//! | `index` | int64 | the frame's dataset-wide index (frame 0's `index` + `frame_index`) |
//! | `episode_index` | int64 | the episode's index in the LeRobot dataset |
//! | `frame_index` | int64 | the frame's index in its recording |
//! | `progress` | double | corrected progress ĝ |
//! | `progress_time` | double | time label g |
//! | `advantage` | double | horizon advantage r |
//! | `advantage_positive` | bool | the top-q positive label |
//!
//! and key-value metadata naming urvc, its version, the corpus version, the parameters of
//! each task and the episode ids behind each `episode_index`.
//!
//! Written with parquet's low-level writer (no arrow), uncompressed, one row group, a fixed
//! `created_by`: no byte depends on when or where the file was written.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use parquet::basic::Compression;
use parquet::data_type::{BoolType, DoubleType, Int32Type, Int64Type};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::parser::parse_message_type;

use super::{created_by, ExportCorpus, ExportError, LerobotPlace};

/// One column's values.
pub(crate) enum Column {
    I64(Vec<i64>),
    I32(Vec<i32>),
    F64(Vec<f64>),
    Bool(Vec<bool>),
}

impl Column {
    fn physical(&self) -> &'static str {
        match self {
            Column::I64(_) => "INT64",
            Column::I32(_) => "INT32",
            Column::F64(_) => "DOUBLE",
            Column::Bool(_) => "BOOLEAN",
        }
    }
}

/// Writes `columns` (all of one length, every value present) as a parquet file with
/// `metadata` in its footer.
pub(crate) fn write_parquet(
    columns: &[(&str, Column)],
    metadata: Vec<(String, String)>,
) -> Result<Vec<u8>, ExportError> {
    let fields: String = columns
        .iter()
        .map(|(name, c)| format!("  REQUIRED {} {name};\n", c.physical()))
        .collect();
    let schema = Arc::new(parse_message_type(&format!(
        "message urvc_labels {{\n{fields}}}"
    ))?);
    let props = WriterProperties::builder()
        .set_created_by(created_by())
        .set_compression(Compression::UNCOMPRESSED)
        .set_dictionary_enabled(false)
        .set_statistics_enabled(EnabledStatistics::Chunk)
        .set_key_value_metadata(Some(
            metadata
                .into_iter()
                .map(|(k, v)| KeyValue::new(k, v))
                .collect(),
        ))
        .build();
    let mut w = SerializedFileWriter::new(Vec::new(), schema, Arc::new(props))?;
    let mut rg = w.next_row_group()?;
    let mut it = columns.iter();
    while let Some(mut cw) = rg.next_column()? {
        let Some((_, col)) = it.next() else {
            break;
        };
        match col {
            Column::I64(v) => {
                cw.typed::<Int64Type>().write_batch(v, None, None)?;
            }
            Column::I32(v) => {
                cw.typed::<Int32Type>().write_batch(v, None, None)?;
            }
            Column::F64(v) => {
                cw.typed::<DoubleType>().write_batch(v, None, None)?;
            }
            Column::Bool(v) => {
                cw.typed::<BoolType>().write_batch(v, None, None)?;
            }
        }
        cw.close()?;
    }
    rg.close()?;
    Ok(w.into_inner()?)
}

/// The metadata every exported parquet file carries.
pub(crate) fn common_metadata(
    corpus: &ExportCorpus,
    format: &str,
    places: &HashMap<String, LerobotPlace>,
) -> Vec<(String, String)> {
    let ids: BTreeMap<u64, &str> = places
        .iter()
        .map(|(id, p)| (p.episode_index, id.as_str()))
        .collect();
    let ids: BTreeMap<String, &str> = ids.into_iter().map(|(i, id)| (i.to_string(), id)).collect();
    vec![
        ("urvc.created_by".into(), created_by()),
        ("urvc.version".into(), env!("CARGO_PKG_VERSION").into()),
        ("urvc.format".into(), format.into()),
        ("urvc.engine".into(), "exact".into()),
        (
            "urvc.corpus_version".into(),
            corpus.corpus_version.to_string(),
        ),
        ("urvc.params".into(), corpus.params_json()),
        (
            "urvc.episode_ids".into(),
            serde_json::to_string(&ids).unwrap_or_default(),
        ),
    ]
}

/// The sidecar file's bytes.
pub fn sidecar(
    corpus: &ExportCorpus,
    places: &HashMap<String, LerobotPlace>,
) -> Result<Vec<u8>, ExportError> {
    let mut eps: Vec<(LerobotPlace, &super::ExportEpisode)> = corpus
        .episodes_in_order()
        .into_iter()
        .filter_map(|(_, e)| places.get(&e.labels.episode_id).map(|p| (*p, e)))
        .collect();
    eps.sort_by_key(|(p, _)| p.episode_index);
    let n: usize = eps.iter().map(|(_, e)| e.labels.g.len()).sum();
    let mut index = Vec::with_capacity(n);
    let mut episode_index = Vec::with_capacity(n);
    let mut frame_index = Vec::with_capacity(n);
    let mut progress = Vec::with_capacity(n);
    let mut progress_time = Vec::with_capacity(n);
    let mut advantage = Vec::with_capacity(n);
    let mut positive = Vec::with_capacity(n);
    for (p, e) in &eps {
        let l = &e.labels;
        for k in 0..l.g.len() {
            index.push((p.from_index + l.frame_index[k]) as i64);
            episode_index.push(p.episode_index as i64);
            frame_index.push(l.frame_index[k] as i64);
            progress.push(l.corrected[k]);
            progress_time.push(l.g[k]);
            advantage.push(l.advantage[k]);
            positive.push(l.positive[k]);
        }
    }
    write_parquet(
        &[
            ("index", Column::I64(index)),
            ("episode_index", Column::I64(episode_index)),
            ("frame_index", Column::I64(frame_index)),
            ("progress", Column::F64(progress)),
            ("progress_time", Column::F64(progress_time)),
            ("advantage", Column::F64(advantage)),
            ("advantage_positive", Column::Bool(positive)),
        ],
        common_metadata(corpus, "lerobot-progress-sidecar", places),
    )
}
