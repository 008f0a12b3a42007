//! A LeRobot dataset's metadata, either layout, read into one [`Dataset`].

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;

use super::table::{self, Columns};
use super::LerobotError;

/// The on-disk layout, from `meta/info.json`'s `codebase_version`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// v2.0 and v2.1: a data file and an MP4 per episode, metadata as JSON Lines.
    V2,
    /// v3.0: data and video files shared by many episodes, metadata as parquet.
    V3,
}

/// Where one camera's frames of one episode are: the MP4 and the episode's span inside it.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoSpan {
    /// Relative to the dataset root.
    pub path: PathBuf,
    /// Seconds into the file where the episode's frame 0 is (0 in v2.x).
    pub from_timestamp: f64,
    /// Seconds into the file where the episode ends, when the metadata says (v3.0).
    pub to_timestamp: Option<f64>,
}

/// One episode as the metadata describes it.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeMeta {
    pub episode_index: u64,
    /// Frames of the episode.
    pub length: u64,
    /// Its task strings (LeRobot allows several; the first is the episode's task here).
    pub tasks: Vec<String>,
    /// The dataset-wide `index` of its frame 0, when the metadata records it (v3.0); v2.x
    /// datasets give it in the data file's `index` column.
    pub dataset_from_index: Option<u64>,
    /// Its data file, relative to the dataset root.
    pub data_file: PathBuf,
    /// Its video per camera (video feature key).
    pub videos: BTreeMap<String, VideoSpan>,
}

/// A dataset's metadata.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub root: PathBuf,
    pub layout: Layout,
    /// `codebase_version` as written (`v2.0`, `v2.1`, `v3.0`).
    pub codebase_version: String,
    pub fps: f64,
    /// `meta/info.json` as read (rewritten by the relabelled-dataset export).
    pub info: Value,
    /// Feature keys with `dtype: video`, in `info.json` order.
    pub video_keys: Vec<String>,
    /// The video features marked `video.is_depth_map` (not embedded unless asked for).
    pub depth_keys: Vec<String>,
    /// Every feature key, in `info.json` order.
    pub feature_keys: Vec<String>,
    /// Task strings by `task_index`.
    pub tasks: BTreeMap<u64, String>,
    /// Episodes in `episode_index` order.
    pub episodes: Vec<EpisodeMeta>,
}

impl Dataset {
    /// Reads the metadata of the dataset at `root`. Every problem names the file and what in
    /// it is wrong; nothing is written.
    pub fn open(root: &Path) -> Result<Dataset, LerobotError> {
        let info_path = root.join("meta/info.json");
        if !info_path.is_file() {
            return Err(LerobotError::NotADataset {
                dir: root.to_path_buf(),
            });
        }
        let text = std::fs::read_to_string(&info_path).map_err(|e| LerobotError::Read {
            path: info_path.clone(),
            reason: e.to_string(),
        })?;
        let info: Value = serde_json::from_str(&text).map_err(|e| LerobotError::Malformed {
            path: info_path.clone(),
            reason: format!("not JSON: {e}"),
        })?;
        let bad = |reason: String| LerobotError::Malformed {
            path: info_path.clone(),
            reason,
        };
        let version = info
            .get("codebase_version")
            .and_then(Value::as_str)
            .ok_or_else(|| bad("no codebase_version string".into()))?
            .to_string();
        let layout = match version.as_str() {
            "v2.0" | "v2.1" => Layout::V2,
            "v3.0" => Layout::V3,
            _ => {
                return Err(LerobotError::UnknownVersion {
                    path: info_path,
                    version,
                })
            }
        };
        let fps = info
            .get("fps")
            .and_then(Value::as_f64)
            .filter(|f| f.is_finite() && *f > 0.0)
            .ok_or_else(|| bad("fps must be a number > 0".into()))?;
        let features = info
            .get("features")
            .and_then(Value::as_object)
            .ok_or_else(|| bad("no features object".into()))?;
        let mut video_keys = Vec::new();
        let mut depth_keys = Vec::new();
        let mut feature_keys = Vec::new();
        for (key, f) in features {
            feature_keys.push(key.clone());
            if f.get("dtype").and_then(Value::as_str) == Some("video") {
                video_keys.push(key.clone());
                let depth = f
                    .pointer("/info/video.is_depth_map")
                    .and_then(Value::as_bool)
                    .unwrap_or(false);
                if depth {
                    depth_keys.push(key.clone());
                }
            }
        }
        let template = |key: &str| -> Result<String, LerobotError> {
            info.get(key)
                .and_then(Value::as_str)
                .map(str::to_string)
                .ok_or_else(|| bad(format!("no {key} template")))
        };
        let data_path = template("data_path")?;
        let video_path = if video_keys.is_empty() {
            None
        } else {
            Some(template("video_path")?)
        };
        let chunks_size = info
            .get("chunks_size")
            .and_then(Value::as_u64)
            .filter(|&c| c > 0)
            .unwrap_or(1000);
        let (tasks, episodes) = match layout {
            Layout::V2 => (
                read_tasks_jsonl(&root.join("meta/tasks.jsonl"))?,
                read_episodes_jsonl(
                    root,
                    &data_path,
                    video_path.as_deref(),
                    &video_keys,
                    chunks_size,
                )?,
            ),
            Layout::V3 => (
                read_tasks_parquet(&root.join("meta/tasks.parquet"))?,
                read_episodes_parquet(root, &data_path, video_path.as_deref(), &video_keys)?,
            ),
        };
        Ok(Dataset {
            root: root.to_path_buf(),
            layout,
            codebase_version: version,
            fps,
            info,
            video_keys,
            depth_keys,
            feature_keys,
            tasks,
            episodes,
        })
    }

    /// The episode with index `i`.
    pub fn episode(&self, i: u64) -> Option<&EpisodeMeta> {
        self.episodes
            .binary_search_by_key(&i, |e| e.episode_index)
            .ok()
            .map(|k| &self.episodes[k])
    }
}

/// Fills a LeRobot path template (a Python format string such as
/// `data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`) with `vars`: `{name}`
/// and `{name:0Nd}` (zero-padded to N digits) are what LeRobot writes.
pub fn fill_template(template: &str, vars: &[(&str, TemplateValue)]) -> Result<String, String> {
    let mut out = String::with_capacity(template.len() + 16);
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let Some(close) = rest[open..].find('}') else {
            return Err(format!("unclosed '{{' in {template:?}"));
        };
        let field = &rest[open + 1..open + close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        let value = vars
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| v)
            .ok_or_else(|| format!("unknown field {{{name}}} in {template:?}"))?;
        match (value, spec) {
            (TemplateValue::Str(s), "") => out.push_str(s),
            (TemplateValue::Int(i), "") | (TemplateValue::Int(i), "d") => {
                out.push_str(&i.to_string())
            }
            (TemplateValue::Int(i), spec) => {
                let width = spec
                    .strip_prefix('0')
                    .and_then(|w| w.strip_suffix('d'))
                    .and_then(|w| w.parse::<usize>().ok())
                    .ok_or_else(|| format!("unsupported format {{{field}}} in {template:?}"))?;
                out.push_str(&format!("{i:0width$}"));
            }
            (TemplateValue::Str(_), _) => {
                return Err(format!("unsupported format {{{field}}} in {template:?}"))
            }
        }
        rest = &rest[open + close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// A value for [`fill_template`].
#[derive(Debug, Clone, Copy)]
pub enum TemplateValue<'a> {
    Int(u64),
    Str(&'a str),
}

fn read_lines(path: &Path) -> Result<Vec<(usize, Value)>, LerobotError> {
    let text = std::fs::read_to_string(path).map_err(|e| LerobotError::Read {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v = serde_json::from_str(line).map_err(|e| LerobotError::Malformed {
            path: path.to_path_buf(),
            reason: format!("line {}: not JSON: {e}", n + 1),
        })?;
        out.push((n + 1, v));
    }
    Ok(out)
}

fn read_tasks_jsonl(path: &Path) -> Result<BTreeMap<u64, String>, LerobotError> {
    let mut tasks = BTreeMap::new();
    for (line, v) in read_lines(path)? {
        let i = v.get("task_index").and_then(Value::as_u64);
        let t = v.get("task").and_then(Value::as_str);
        match (i, t) {
            (Some(i), Some(t)) => {
                tasks.insert(i, t.to_string());
            }
            _ => {
                return Err(LerobotError::Malformed {
                    path: path.to_path_buf(),
                    reason: format!("line {line}: expected {{\"task_index\": int, \"task\": str}}"),
                })
            }
        }
    }
    Ok(tasks)
}

fn read_tasks_parquet(path: &Path) -> Result<BTreeMap<u64, String>, LerobotError> {
    let cols = table::read_all(path)?;
    let index = cols.u64s("task_index")?;
    // LeRobot writes the table with pandas, the task strings as its index: a column named
    // `task` in some writers, `__index_level_0__` in pandas' default.
    let names = cols.string_column_names();
    let name = ["task", "__index_level_0__"]
        .into_iter()
        .find(|n| names.iter().any(|m| m == n))
        .or_else(|| (names.len() == 1).then(|| names[0].as_str()))
        .ok_or_else(|| LerobotError::Malformed {
            path: path.to_path_buf(),
            reason: "no column of task strings (task or the pandas index)".into(),
        })?
        .to_string();
    let strings = cols.strings(&name)?;
    Ok(index.into_iter().zip(strings).collect())
}

fn read_episodes_jsonl(
    root: &Path,
    data_path: &str,
    video_path: Option<&str>,
    video_keys: &[String],
    chunks_size: u64,
) -> Result<Vec<EpisodeMeta>, LerobotError> {
    let path = root.join("meta/episodes.jsonl");
    let mut out = Vec::new();
    for (line, v) in read_lines(&path)? {
        let bad = |what: &str| LerobotError::Malformed {
            path: path.clone(),
            reason: format!("line {line}: {what}"),
        };
        let episode_index = v
            .get("episode_index")
            .and_then(Value::as_u64)
            .ok_or_else(|| bad("no episode_index"))?;
        let length = v
            .get("length")
            .and_then(Value::as_u64)
            .ok_or_else(|| bad("no length"))?;
        let tasks = v
            .get("tasks")
            .and_then(Value::as_array)
            .map(|a| {
                a.iter()
                    .filter_map(Value::as_str)
                    .map(str::to_string)
                    .collect()
            })
            .unwrap_or_default();
        let chunk = episode_index / chunks_size;
        let place = [
            ("episode_chunk", TemplateValue::Int(chunk)),
            ("episode_index", TemplateValue::Int(episode_index)),
        ];
        let data_file = fill_template(data_path, &place).map_err(|e| bad(&e))?;
        let mut videos = BTreeMap::new();
        if let Some(vp) = video_path {
            for key in video_keys {
                let vars = [place[0], place[1], ("video_key", TemplateValue::Str(key))];
                let p = fill_template(vp, &vars).map_err(|e| bad(&e))?;
                videos.insert(
                    key.clone(),
                    VideoSpan {
                        path: PathBuf::from(p),
                        from_timestamp: 0.0,
                        to_timestamp: None,
                    },
                );
            }
        }
        out.push(EpisodeMeta {
            episode_index,
            length,
            tasks,
            dataset_from_index: None,
            data_file: PathBuf::from(data_file),
            videos,
        });
    }
    sorted_unique(out, &path)
}

fn read_episodes_parquet(
    root: &Path,
    data_path: &str,
    video_path: Option<&str>,
    video_keys: &[String],
) -> Result<Vec<EpisodeMeta>, LerobotError> {
    let dir = root.join("meta/episodes");
    let files = table::parquet_files_under(&dir)?;
    if files.is_empty() {
        return Err(LerobotError::Malformed {
            path: dir,
            reason: "no episodes parquet file (chunk-*/file-*.parquet)".into(),
        });
    }
    let mut out = Vec::new();
    for path in files {
        let cols: Columns = table::read_all(&path)?;
        let index = cols.u64s("episode_index")?;
        let length = cols.u64s("length")?;
        let from = cols.u64s("dataset_from_index")?;
        let tasks = cols.string_lists("tasks")?;
        let data_chunk = cols.u64s("data/chunk_index")?;
        let data_file = cols.u64s("data/file_index")?;
        let mut per_camera = Vec::new();
        for key in video_keys {
            let c = |what: &str| format!("videos/{key}/{what}");
            per_camera.push((
                key,
                cols.u64s(&c("chunk_index"))?,
                cols.u64s(&c("file_index"))?,
                cols.f64s(&c("from_timestamp"))?,
                cols.f64s(&c("to_timestamp"))?,
            ));
        }
        for r in 0..index.len() {
            let bad = |e: String| LerobotError::Malformed {
                path: path.clone(),
                reason: format!("episode {}: {e}", index[r]),
            };
            let df = fill_template(
                data_path,
                &[
                    ("chunk_index", TemplateValue::Int(data_chunk[r])),
                    ("file_index", TemplateValue::Int(data_file[r])),
                ],
            )
            .map_err(bad)?;
            let mut videos = BTreeMap::new();
            if let Some(vp) = video_path {
                for (key, chunk, file, from_ts, to_ts) in &per_camera {
                    let p = fill_template(
                        vp,
                        &[
                            ("video_key", TemplateValue::Str(key)),
                            ("chunk_index", TemplateValue::Int(chunk[r])),
                            ("file_index", TemplateValue::Int(file[r])),
                        ],
                    )
                    .map_err(bad)?;
                    videos.insert(
                        (*key).clone(),
                        VideoSpan {
                            path: PathBuf::from(p),
                            from_timestamp: from_ts[r],
                            to_timestamp: Some(to_ts[r]),
                        },
                    );
                }
            }
            out.push(EpisodeMeta {
                episode_index: index[r],
                length: length[r],
                tasks: tasks[r].clone(),
                dataset_from_index: Some(from[r]),
                data_file: PathBuf::from(df),
                videos,
            });
        }
    }
    sorted_unique(out, &dir)
}

fn sorted_unique(
    mut episodes: Vec<EpisodeMeta>,
    path: &Path,
) -> Result<Vec<EpisodeMeta>, LerobotError> {
    episodes.sort_by_key(|e| e.episode_index);
    for w in episodes.windows(2) {
        if w[0].episode_index == w[1].episode_index {
            return Err(LerobotError::Malformed {
                path: path.to_path_buf(),
                reason: format!("episode {} is listed twice", w[0].episode_index),
            });
        }
    }
    Ok(episodes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_fill_as_python_format_does() {
        let p = fill_template(
            "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            &[
                ("chunk_index", TemplateValue::Int(2)),
                ("file_index", TemplateValue::Int(17)),
            ],
        );
        assert_eq!(p.as_deref(), Ok("data/chunk-002/file-017.parquet"));
        let p = fill_template(
            "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            &[
                ("episode_chunk", TemplateValue::Int(0)),
                ("episode_index", TemplateValue::Int(42)),
                ("video_key", TemplateValue::Str("observation.images.top")),
            ],
        );
        assert_eq!(
            p.as_deref(),
            Ok("videos/chunk-000/observation.images.top/episode_000042.mp4")
        );
        // Wider numbers than the padding are written whole.
        let p = fill_template("{i:03d}", &[("i", TemplateValue::Int(12345))]);
        assert_eq!(p.as_deref(), Ok("12345"));
        assert!(fill_template("{nope}", &[]).is_err());
        assert!(fill_template("{i:x}", &[("i", TemplateValue::Int(1))]).is_err());
        assert!(fill_template("{i", &[("i", TemplateValue::Int(1))]).is_err());
    }
}
