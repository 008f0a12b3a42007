//! The LeRobot progress sidecar: one parquet file in LeRobot's versioned frame-signal format
//! (`lerobot.frame_signals`, schema version 1, read by `lerobot.rewards.scoring`'s
//! `read_frame_signals`), whose progress column is also the one LeRobot's RA-BC loader
//! (`RABCWeights`, `--rabc_head_mode=sparse`) reads. One row per dataset frame of every
//! exported episode ([`super::resolution`]), sorted by `episode_index` then `frame_index`:
//!
//! | column | type | value |
//! | --- | --- | --- |
//! | `index` | int64 | the frame's dataset-wide index (frame 0's `index` + `frame_index`) |
//! | `episode_index` | int64 | the episode's index in the LeRobot dataset |
//! | `frame_index` | int64 | the frame's index in its episode |
//! | `progress_sparse` | double | corrected progress ĝ (RA-BC's `progress_{head_mode}`) |
//! | `progress_time` | double | time label g = (k + 1) / T |
//! | `advantage` | double | horizon advantage r on the dataset frames |
//! | `advantage_positive` | bool | the top-q positive label |
//! | `measured` | bool | the frame was embedded (its ĝ is not interpolated) |
//!
//! The frame-signal contract, as LeRobot's reader validates it: the reserved columns are
//! non-null int64, rows are ordered by episode, `index` strictly increases and `index −
//! frame_index` is constant within an episode, every other column has a descriptor
//! (description, direction, bounds, unit, missing values, comparison scope) in the key
//! `lerobot.reward_scoring.descriptors`, with `.format`, `.schema_version`, `.provenance` and
//! `.episode_indices` beside it, all canonical JSON (sorted keys, no spaces). The `urvc.*`
//! keys repeat the corpus version, parameters and episode ids for urvc's own readers.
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

use super::resolution::{dense_labels, DenseLabels};
use super::{created_by, ExportCorpus, ExportEpisode, ExportError, LerobotPlace};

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

/// The frame-signal format's name and schema version (`lerobot.rewards.scoring.schema`).
pub const FRAME_SIGNALS_FORMAT: &str = "lerobot.frame_signals";
/// See [`FRAME_SIGNALS_FORMAT`].
pub const FRAME_SIGNALS_SCHEMA_VERSION: u32 = 1;

/// What one signal column means, as LeRobot's `SignalDescriptor` states it.
struct Descriptor {
    name: &'static str,
    description: &'static str,
    direction: &'static str,
    bounds: Option<(f64, f64)>,
    comparison_scope: &'static str,
}

const DESCRIPTORS: [Descriptor; 5] = [
    Descriptor {
        name: "progress_sparse",
        description: "UR-VC corrected progress: the mean time label of the most similar frames of the other episodes of the task, interpolated linearly in frame index between embedded frames",
        direction: "higher",
        bounds: Some((0.0, 1.0)),
        comparison_scope: "task",
    },
    Descriptor {
        name: "progress_time",
        description: "Time label (frame_index + 1) / episode length, the progress proxy UR-VC corrects",
        direction: "higher",
        bounds: Some((0.0, 1.0)),
        comparison_scope: "episode",
    },
    Descriptor {
        name: "advantage",
        description: "Horizon advantage of the corrected progress: its gain over max(1, round(h * length)) frames, rescaled to that horizon near the episode's end",
        direction: "higher",
        bounds: None,
        comparison_scope: "task",
    },
    Descriptor {
        name: "advantage_positive",
        description: "Whether the frame is among the top q of its task's frames by advantage (the 'Advantage: positive' prompt)",
        direction: "higher",
        bounds: None,
        comparison_scope: "task",
    },
    Descriptor {
        name: "measured",
        description: "Whether the frame was embedded and matched; false where its progress is interpolated",
        direction: "none",
        bounds: None,
        comparison_scope: "none",
    },
];

/// The descriptors key's JSON: an object by signal name, each with every field of LeRobot's
/// `SignalDescriptor` (serde_json's map keeps keys sorted, as `json.dumps(sort_keys=True)`).
fn descriptors_json() -> String {
    let mut all = serde_json::Map::new();
    for d in &DESCRIPTORS {
        all.insert(
            d.name.into(),
            serde_json::json!({
                "description": d.description,
                "direction": d.direction,
                "bounds": d.bounds.map(|(lo, hi)| vec![lo, hi]),
                "unit": serde_json::Value::Null,
                "missing_values": "forbidden",
                "comparison_scope": d.comparison_scope,
            }),
        );
    }
    serde_json::Value::Object(all).to_string()
}

/// Exported episodes with their places, in `episode_index` order; refuses places that would
/// break the frame-signal contract (a frame-0 `index` inside the previous episode's rows),
/// naming both episodes.
pub(crate) fn in_dataset_order<'a>(
    corpus: &'a ExportCorpus,
    places: &HashMap<String, LerobotPlace>,
) -> Result<Vec<(LerobotPlace, &'a ExportEpisode)>, ExportError> {
    let mut eps: Vec<(LerobotPlace, &ExportEpisode)> = corpus
        .episodes_in_order()
        .into_iter()
        .filter_map(|(_, e)| places.get(&e.labels.episode_id).map(|p| (*p, e)))
        .collect();
    eps.sort_by_key(|(p, _)| p.episode_index);
    for w in eps.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        let end = a.0.from_index.checked_add(a.1.num_frames);
        if end.is_none_or(|end| b.0.from_index < end) {
            return Err(ExportError::OverlappingIndex {
                first: a.1.labels.episode_id.clone(),
                first_range: (a.0.from_index, end.unwrap_or(u64::MAX)),
                second: b.1.labels.episode_id.clone(),
                second_from: b.0.from_index,
            });
        }
    }
    // Every place is inside 0 … 2^53 − 1 (`lerobot_places`), so the int64 casts below are exact.
    Ok(eps)
}

/// The sidecar file's bytes.
pub fn sidecar(
    corpus: &ExportCorpus,
    places: &HashMap<String, LerobotPlace>,
) -> Result<Vec<u8>, ExportError> {
    let eps = in_dataset_order(corpus, places)?;
    let dense: HashMap<String, DenseLabels> = dense_labels(corpus)?;
    let n: usize = eps.iter().map(|(_, e)| e.num_frames as usize).sum();
    let mut index = Vec::with_capacity(n);
    let mut episode_index = Vec::with_capacity(n);
    let mut frame_index = Vec::with_capacity(n);
    let mut progress = Vec::with_capacity(n);
    let mut progress_time = Vec::with_capacity(n);
    let mut advantage = Vec::with_capacity(n);
    let mut positive = Vec::with_capacity(n);
    let mut measured = Vec::with_capacity(n);
    let mut indices = Vec::with_capacity(eps.len());
    for (p, e) in &eps {
        let Some(d) = dense.get(&e.labels.episode_id) else {
            continue;
        };
        indices.push(p.episode_index);
        for k in 0..d.len() {
            index.push((p.from_index + k as u64) as i64);
            episode_index.push(p.episode_index as i64);
            frame_index.push(k as i64);
        }
        progress.extend_from_slice(&d.corrected);
        progress_time.extend_from_slice(&d.time);
        advantage.extend_from_slice(&d.advantage);
        positive.extend_from_slice(&d.positive);
        measured.extend_from_slice(&d.measured);
    }
    let mut metadata = common_metadata(corpus, "lerobot-frame-signals", places);
    let provenance = serde_json::json!({
        "producer": "urvc",
        "urvc_version": env!("CARGO_PKG_VERSION"),
        "method": "UR-VC (unsupervised robotic value correction)",
        "corpus_version": corpus.corpus_version,
        "params": serde_json::from_str::<serde_json::Value>(&corpus.params_json()).unwrap_or_default(),
        "resolution": "every dataset frame; progress interpolated linearly in frame index between embedded frames",
    });
    metadata.extend([
        (
            "lerobot.reward_scoring.format".to_string(),
            FRAME_SIGNALS_FORMAT.to_string(),
        ),
        (
            "lerobot.reward_scoring.schema_version".to_string(),
            FRAME_SIGNALS_SCHEMA_VERSION.to_string(),
        ),
        (
            "lerobot.reward_scoring.provenance".to_string(),
            provenance.to_string(),
        ),
        (
            "lerobot.reward_scoring.descriptors".to_string(),
            descriptors_json(),
        ),
        (
            "lerobot.reward_scoring.episode_indices".to_string(),
            serde_json::to_string(&indices).unwrap_or_default(),
        ),
    ]);
    write_parquet(
        &[
            ("index", Column::I64(index)),
            ("episode_index", Column::I64(episode_index)),
            ("frame_index", Column::I64(frame_index)),
            ("progress_sparse", Column::F64(progress)),
            ("progress_time", Column::F64(progress_time)),
            ("advantage", Column::F64(advantage)),
            ("advantage_positive", Column::Bool(positive)),
            ("measured", Column::Bool(measured)),
        ],
        metadata,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn descriptors_cover_every_signal_column_with_every_field() {
        let v: serde_json::Value = serde_json::from_str(&descriptors_json()).expect("json");
        let obj = v.as_object().expect("object");
        assert_eq!(obj.len(), DESCRIPTORS.len());
        for d in obj.values() {
            for key in [
                "description",
                "direction",
                "bounds",
                "unit",
                "missing_values",
                "comparison_scope",
            ] {
                assert!(d.get(key).is_some(), "{key} missing in {d}");
            }
        }
        // Canonical: no spaces after separators, keys sorted.
        let text = descriptors_json();
        assert!(!text.contains("\": ") && !text.contains(", \""), "{text}");
        let names: Vec<&String> = obj.keys().collect();
        let mut sorted = names.clone();
        sorted.sort();
        assert_eq!(names, sorted);
    }
}
