//! The openpi / χ0 prompt form, as χ0's advantage discretisation writes it
//! (`stage_advantage/annotation/discretize_advantage.py` of OpenDriveLab/kai0, binary mode):
//!
//! - `meta/tasks.jsonl`: per task, `{"task_index": 2t, "task": "<task>, Advantage: negative"}`
//!   then `{"task_index": 2t+1, "task": "<task>, Advantage: positive"}` (t = the task's
//!   place in name order; one task gives χ0's exact 0 = negative, 1 = positive), written as
//!   Python's `json.dumps` writes them (`", "` and `": "` separators, non-ASCII escaped);
//! - `data/chunk-{episode_index / 1000:03}/episode_{episode_index:06}.parquet` (LeRobot
//!   v2.1's layout) with `index`, `episode_index`, `frame_index` (int64) and `task_index`
//!   (int32, as χ0 writes it), one row per dataset frame ([`super::resolution`]: the positive
//!   split of every frame of the recording, not only of the embedded ones);
//! - `meta/urvc_export.json`: the corpus version, the parameters and the episode ids.
//!
//! openpi's `prompt_from_task` maps each frame's `task_index` to its `tasks.jsonl` line, so
//! replacing a dataset's `meta/tasks.jsonl` and its frames' `task_index` with these gives the
//! advantage-conditioned prompts unchanged.

use std::collections::HashMap;

use super::lerobot::{common_metadata, in_dataset_order, write_parquet, Column};
use super::resolution::dense_labels;
use super::{ExportCorpus, ExportError, ExportFile, LerobotPlace};

/// LeRobot v2.1's episodes per data chunk.
const CHUNK_SIZE: u64 = 1000;

/// A string as Python's `json.dumps` (ensure_ascii) writes it.
pub(crate) fn py_json_string(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 2);
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            '\n' => out.push_str("\\n"),
            '\r' => out.push_str("\\r"),
            '\t' => out.push_str("\\t"),
            '\u{8}' => out.push_str("\\b"),
            '\u{c}' => out.push_str("\\f"),
            c if (c as u32) < 0x20 || (c as u32) > 0x7e => {
                let mut buf = [0u16; 2];
                for unit in c.encode_utf16(&mut buf) {
                    out.push_str(&format!("\\u{unit:04x}"));
                }
            }
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

/// The `task_index` of a frame of task number `t`.
pub fn task_index(t: usize, positive: bool) -> i32 {
    (2 * t + usize::from(positive)) as i32
}

/// The lines of `meta/tasks.jsonl`.
pub fn tasks_jsonl(corpus: &ExportCorpus) -> Vec<u8> {
    let mut out = String::new();
    for (t, name) in corpus.tasks.keys().enumerate() {
        for (positive, word) in [(false, "negative"), (true, "positive")] {
            out.push_str(&format!(
                "{{\"task_index\": {}, \"task\": {}}}\n",
                task_index(t, positive),
                py_json_string(&format!("{name}, Advantage: {word}"))
            ));
        }
    }
    out.into_bytes()
}

/// Every file of the export.
pub fn files(
    corpus: &ExportCorpus,
    places: &HashMap<String, LerobotPlace>,
) -> Result<Vec<ExportFile>, ExportError> {
    let task_no: HashMap<&str, usize> = corpus
        .tasks
        .keys()
        .enumerate()
        .map(|(i, t)| (t.as_str(), i))
        .collect();
    let meta = common_metadata(corpus, "openpi-task-index", places);
    let eps = in_dataset_order(corpus, places)?;
    let dense = dense_labels(corpus)?;
    let mut out: Vec<ExportFile> = vec![("meta/tasks.jsonl".into(), tasks_jsonl(corpus))];
    let mut ids = serde_json::Map::new();
    for (p, e) in &eps {
        let l = &e.labels;
        let (Some(t), Some(d)) = (task_no.get(l.task.as_str()), dense.get(&l.episode_id)) else {
            continue;
        };
        let n = d.len();
        let parquet = write_parquet(
            &[
                (
                    "index",
                    Column::I64((0..n as u64).map(|k| (p.from_index + k) as i64).collect()),
                ),
                (
                    "episode_index",
                    Column::I64(vec![p.episode_index as i64; n]),
                ),
                ("frame_index", Column::I64((0..n as i64).collect())),
                (
                    "task_index",
                    Column::I32(d.positive.iter().map(|&pos| task_index(*t, pos)).collect()),
                ),
            ],
            meta.clone(),
        )?;
        out.push((
            format!(
                "data/chunk-{:03}/episode_{:06}.parquet",
                p.episode_index / CHUNK_SIZE,
                p.episode_index
            ),
            parquet,
        ));
        ids.insert(p.episode_index.to_string(), l.episode_id.clone().into());
    }
    let manifest = serde_json::json!({
        "created_by": super::created_by(),
        "format": "openpi-task-index",
        "corpus_version": corpus.corpus_version,
        "params": serde_json::from_str::<serde_json::Value>(&corpus.params_json()).unwrap_or_default(),
        "episode_ids": ids,
    });
    let mut text = serde_json::to_vec_pretty(&manifest).unwrap_or_default();
    text.push(b'\n');
    out.push(("meta/urvc_export.json".into(), text));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn task_strings_are_escaped_as_python_json_dumps_does() {
        assert_eq!(py_json_string("fold"), "\"fold\"");
        assert_eq!(py_json_string("a\"b\\c"), "\"a\\\"b\\\\c\"");
        assert_eq!(py_json_string("plié"), "\"pli\\u00e9\"");
        // Outside the BMP: a surrogate pair, as Python writes it.
        assert_eq!(py_json_string("🧺"), "\"\\ud83e\\uddfa\"");
    }

    #[test]
    fn one_task_gives_negative_zero_and_positive_one() {
        assert_eq!(task_index(0, false), 0);
        assert_eq!(task_index(0, true), 1);
        assert_eq!(task_index(2, true), 5);
    }
}
