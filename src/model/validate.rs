//! Validation: an episode record as it arrives becomes an [`Episode`] (embeddings decoded
//! and L2-normalised, frame indices checked), or an [`InputError`] that names what is wrong.

use super::*;

/// Whether `id` is 1–128 characters of `[A-Za-z0-9._:-]` (SPEC §4), and not only dots:
/// `.` and `..` are path segments that HTTP clients resolve away (RFC 3986 §5.2.4), so such
/// an episode could not be addressed as `/v1/episodes/{id}`.
pub fn is_valid_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= MAX_ID_LEN
        && !id.bytes().all(|b| b == b'.')
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b':' | b'-'))
}

/// Parses one episode from JSON text and validates it.
pub fn parse_episode(text: &str) -> Result<Episode, InputError> {
    let mut de = serde_json::Deserializer::from_str(text);
    // The plain deserializer first: tracking the path of every element cost as much as
    // parsing the numbers (a 439 MB corpus: ~0.5 s of ~4 s). Only a record that fails is
    // parsed again with the path tracked, which gives the same error with its field.
    let record = match EpisodeRecord::deserialize(&mut de) {
        Ok(record) => record,
        Err(_) => {
            let mut de = serde_json::Deserializer::from_str(text);
            return Err(
                match serde_path_to_error::deserialize::<_, EpisodeRecord>(&mut de) {
                    Err(e) => json_error(text, &e),
                    // Cannot happen (the same input, the same deserializer); said plainly if it does.
                    Ok(_) => InputError::new(InputErrorKind::BadJson, "not a valid episode record"),
                },
            );
        }
    };
    de.end().map_err(|e| {
        InputError::new(
            InputErrorKind::BadJson,
            format!("{}; one episode is one JSON object", plain(&e.to_string())),
        )
    })?;
    validate(record)
}

/// Turns a serde error into an [`InputError`] that names the field (and the frame, for an
/// element of a per-frame array) where the path says, and the episode if its id can still
/// be read.
fn json_error(text: &str, err: &serde_path_to_error::Error<serde_json::Error>) -> InputError {
    #[derive(Deserialize)]
    struct IdOnly {
        episode_id: Option<serde_json::Value>,
    }
    let inner = err.inner();
    let msg = plain(&inner.to_string());
    let kind = if msg.starts_with("unknown field") {
        InputErrorKind::UnknownField
    } else if msg.starts_with("missing field") {
        InputErrorKind::MissingField
    } else {
        InputErrorKind::BadJson
    };
    let mut e = InputError::new(kind, msg);
    let mut segments = err.path().iter();
    if let Some(serde_path_to_error::Segment::Map { key }) = segments.next() {
        e = e.field(key);
        // `embeddings[k][c]`, `frame_index[k]`, `progress_true[k]`: element k is frame k.
        if let Some(serde_path_to_error::Segment::Seq { index }) = segments.next() {
            e = e.frame(*index);
        }
    }
    if e.field.is_none() && kind == InputErrorKind::BadJson && inner.is_syntax() {
        e.message = format!(
            "{} (line {}, column {})",
            e.message,
            inner.line(),
            inner.column()
        );
    }
    if let Ok(IdOnly {
        episode_id: Some(serde_json::Value::String(id)),
    }) = serde_json::from_str::<IdOnly>(text)
    {
        e = e.episode(&id);
    }
    e
}

/// serde's message in the words of the format: without the position (the field is named
/// instead) and with JSON's names for Rust's types.
fn plain(msg: &str) -> String {
    let msg = match msg.rfind(" at line ") {
        Some(i) => &msg[..i],
        None => msg,
    };
    msg.replace("expected u64", "expected a non-negative integer")
        .replace("expected usize", "expected a non-negative integer")
        .replace("expected f32", "expected a number")
        .replace("expected f64", "expected a number")
        .replace("expected a sequence", "expected an array")
        .replace("expected struct EpisodeRecord", "expected a JSON object")
}

/// Validates a record: id, task, embeddings (decoded and L2-normalised), frame indices,
/// recording length and ground-truth progress.
pub fn validate(record: EpisodeRecord) -> Result<Episode, InputError> {
    let id = record.episode_id;
    let with_ep = |e: InputError| e.episode(&id);
    if !is_valid_id(&id) {
        return Err(with_ep(
            InputError::new(
                InputErrorKind::BadId,
                "must be 1–128 characters of A-Z a-z 0-9 . _ : -, not only dots",
            )
            .field("episode_id"),
        ));
    }
    let task = record.task.unwrap_or_else(|| DEFAULT_TASK.to_string());
    if task.is_empty() || task.len() > 256 || task.chars().any(char::is_control) {
        return Err(with_ep(
            InputError::new(
                InputErrorKind::BadTask,
                "must be 1–256 characters with no control characters",
            )
            .field("task"),
        ));
    }
    let (dim, mut embeddings) = match (record.embeddings, record.embeddings_b64) {
        (Some(_), Some(_)) => {
            return Err(with_ep(
                InputError::new(
                    InputErrorKind::BadEncoding,
                    "give either `embeddings` or `embeddings_b64`, not both",
                )
                .field("embeddings_b64"),
            ))
        }
        (None, None) => {
            return Err(with_ep(
                InputError::new(
                    InputErrorKind::MissingField,
                    "missing: give `embeddings` (nested arrays) or `embeddings_b64` with `dtype` and `dim`",
                )
                .field("embeddings"),
            ))
        }
        (Some(rows), None) => {
            if record.dtype.is_some() || record.dim.is_some() {
                let f = if record.dtype.is_some() { "dtype" } else { "dim" };
                return Err(with_ep(
                    InputError::new(
                        InputErrorKind::BadEncoding,
                        "only goes with `embeddings_b64`",
                    )
                    .field(f),
                ));
            }
            flatten_rows(rows).map_err(with_ep)?
        }
        (None, Some(b64)) => {
            decode_b64(&b64, record.dtype.as_deref(), record.dim).map_err(with_ep)?
        }
    };
    let n = embeddings.len() / dim.max(1);
    if n == 0 {
        return Err(with_ep(
            InputError::new(
                InputErrorKind::EmptyEpisode,
                "an episode needs at least one frame",
            )
            .field("embeddings"),
        ));
    }
    normalise_rows(&mut embeddings, dim).map_err(with_ep)?;

    let frame_index = match record.frame_index {
        None => (0..n as u64).collect(),
        Some(fi) => {
            if fi.len() != n {
                return Err(with_ep(
                    InputError::new(
                        InputErrorKind::BadFrameIndex,
                        format!("has {} entries but there are {n} embeddings", fi.len()),
                    )
                    .field("frame_index"),
                ));
            }
            if let Some(k) = (1..n).find(|&k| fi[k] <= fi[k - 1]) {
                return Err(with_ep(
                    InputError::new(
                        InputErrorKind::BadFrameIndex,
                        format!(
                            "must be strictly increasing, but {} follows {}",
                            fi[k],
                            fi[k - 1]
                        ),
                    )
                    .field("frame_index")
                    .frame(k),
                ));
            }
            fi
        }
    };
    let last = frame_index[n - 1];
    if last >= MAX_NUM_FRAMES {
        return Err(with_ep(
            InputError::new(
                InputErrorKind::BadFrameIndex,
                format!(
                    "is {last}; frame indices must be below {MAX_NUM_FRAMES} (2^24), the most frames a recording may have"
                ),
            )
            .field("frame_index")
            .frame(n - 1),
        ));
    }
    let num_frames = match record.num_frames {
        None => last + 1,
        Some(t) => {
            if t <= last {
                return Err(with_ep(
                    InputError::new(
                        InputErrorKind::BadNumFrames,
                        format!("is {t} but must exceed the largest frame_index, {last}"),
                    )
                    .field("num_frames"),
                ));
            }
            if t > MAX_NUM_FRAMES {
                return Err(with_ep(
                    InputError::new(
                        InputErrorKind::BadNumFrames,
                        format!("is {t}; a recording has at most {MAX_NUM_FRAMES} (2^24) frames"),
                    )
                    .field("num_frames"),
                ));
            }
            t
        }
    };
    check_lerobot_meta(record.meta.as_ref(), num_frames).map_err(with_ep)?;
    if let Some(p) = &record.progress_true {
        if p.len() != n {
            return Err(with_ep(
                InputError::new(
                    InputErrorKind::BadProgress,
                    format!("has {} entries but there are {n} embeddings", p.len()),
                )
                .field("progress_true"),
            ));
        }
        if let Some(k) = p.iter().position(|v| !v.is_finite()) {
            return Err(with_ep(
                InputError::new(InputErrorKind::BadProgress, "is not a finite number")
                    .field("progress_true")
                    .frame(k),
            ));
        }
    }
    Ok(Episode {
        id,
        task,
        dim,
        embeddings: Embeddings::F32(embeddings),
        frame_index,
        num_frames,
        progress_true: record.progress_true,
        meta: record.meta,
    })
}

/// `meta.episode_index` and `meta.dataset_from_index`, which the LeRobot and openpi exports
/// write as int64 indices, must be integers in range; the rest of `meta` is free-form.
fn check_lerobot_meta(meta: Option<&serde_json::Value>, num_frames: u64) -> Result<(), InputError> {
    let Some(meta) = meta.and_then(serde_json::Value::as_object) else {
        return Ok(());
    };
    let integer = |key: &str, max: u64, why: &str| -> Result<(), InputError> {
        let Some(v) = meta.get(key) else {
            return Ok(());
        };
        match v.as_u64() {
            Some(i) if i <= max => Ok(()),
            Some(i) => Err(InputError::new(
                InputErrorKind::BadMeta,
                format!("is {i}; it must be at most {max}{why}"),
            )
            .field(&format!("meta.{key}"))),
            None => Err(InputError::new(
                InputErrorKind::BadMeta,
                format!("is {v}; it must be an integer 0 … {max} (the episode's place in its LeRobot dataset)"),
            )
            .field(&format!("meta.{key}"))),
        }
    };
    integer(
        "episode_index",
        MAX_DATASET_INDEX,
        " (2^53 − 1, the largest integer JSON holds exactly)",
    )?;
    integer(
        "dataset_from_index",
        MAX_DATASET_INDEX + 1 - num_frames,
        &format!(" so that its {num_frames} frames' dataset indices stay at most 2^53 − 1"),
    )
}

fn flatten_rows(rows: Vec<Vec<f32>>) -> Result<(usize, Vec<f32>), InputError> {
    let dim = rows.first().map_or(0, Vec::len);
    if rows.is_empty() {
        return Ok((0, Vec::new()));
    }
    if dim == 0 {
        return Err(
            InputError::new(InputErrorKind::BadEmbedding, "is an empty vector")
                .field("embeddings")
                .frame(0),
        );
    }
    if dim > MAX_DIM {
        return Err(InputError::new(
            InputErrorKind::BadEmbedding,
            format!("has {dim} values; an embedding has at most {MAX_DIM}"),
        )
        .field("embeddings")
        .frame(0));
    }
    let mut flat = Vec::with_capacity(rows.len() * dim);
    for (k, row) in rows.into_iter().enumerate() {
        if row.len() != dim {
            return Err(InputError::new(
                InputErrorKind::DimensionMismatch,
                format!(
                    "has dimension {} but frame 0 has {dim}: expected dimension {dim}",
                    row.len()
                ),
            )
            .field("embeddings")
            .frame(k));
        }
        flat.extend_from_slice(&row);
    }
    Ok((dim, flat))
}

fn decode_b64(
    b64: &str,
    dtype: Option<&str>,
    dim: Option<usize>,
) -> Result<(usize, Vec<f32>), InputError> {
    let dim = match dim {
        Some(d) if (1..=MAX_DIM).contains(&d) => d,
        Some(d) => {
            return Err(InputError::new(
                InputErrorKind::BadEncoding,
                format!("is {d}; it must be 1 … {MAX_DIM}"),
            )
            .field("dim"))
        }
        None => {
            return Err(InputError::new(
                InputErrorKind::MissingField,
                "missing: `embeddings_b64` needs `dim`",
            )
            .field("dim"))
        }
    };
    let width = match dtype {
        Some("f32") => 4,
        Some("f16") => 2,
        Some(other) => {
            return Err(InputError::new(
                InputErrorKind::BadEncoding,
                format!("is {other:?}; expected \"f32\" or \"f16\""),
            )
            .field("dtype"))
        }
        None => {
            return Err(InputError::new(
                InputErrorKind::MissingField,
                "missing: `embeddings_b64` needs `dtype` (\"f32\" or \"f16\")",
            )
            .field("dtype"))
        }
    };
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(b64.trim())
        .map_err(|e| {
            InputError::new(InputErrorKind::BadEncoding, format!("is not base64: {e}"))
                .field("embeddings_b64")
        })?;
    // A hostile `dim` must not overflow (in release a wrapped 0 would divide by zero).
    let Some(row_bytes) = usize::checked_mul(width, dim) else {
        return Err(InputError::new(
            InputErrorKind::DimensionMismatch,
            format!("is {dim}; a row of that many values cannot exist"),
        )
        .field("dim"));
    };
    if bytes.len() % row_bytes != 0 {
        return Err(InputError::new(
            InputErrorKind::DimensionMismatch,
            format!(
                "holds {} bytes, not a whole number of {dim}-dimensional {} rows ({row_bytes} bytes each)",
                bytes.len(),
                dtype.unwrap_or_default()
            ),
        )
        .field("embeddings_b64"));
    }
    let values: Vec<f32> = if width == 4 {
        bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    } else {
        bytes
            .chunks_exact(2)
            .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect()
    };
    Ok((dim, values))
}

/// L2-normalises each row in place; refuses non-finite components and near-zero rows.
fn normalise_rows(flat: &mut [f32], dim: usize) -> Result<(), InputError> {
    for (k, row) in flat.chunks_exact_mut(dim).enumerate() {
        if let Some(c) = row.iter().position(|v| !v.is_finite()) {
            return Err(InputError::new(
                InputErrorKind::BadEmbedding,
                format!("component {c} is {} (not finite)", row[c]),
            )
            .field("embeddings")
            .frame(k));
        }
        let norm = row
            .iter()
            .map(|&v| f64::from(v) * f64::from(v))
            .sum::<f64>()
            .sqrt();
        if norm < MIN_NORM {
            return Err(InputError::new(
                InputErrorKind::BadEmbedding,
                format!("is a zero vector (norm {norm:e} < 1e-12)"),
            )
            .field("embeddings")
            .frame(k));
        }
        for v in row.iter_mut() {
            *v = (f64::from(*v) / norm) as f32;
        }
    }
    Ok(())
}

/// Reads JSON Lines episodes, validating each and refusing duplicate ids and, within a task,
/// a dimension that differs from the task's first episode. Blank lines are skipped.
/// Episodes come back in file order, which is their ingest order.
pub fn read_jsonl<R: BufRead>(reader: R) -> Result<Vec<Episode>, ReadError> {
    read_chunked(reader, READ_CHUNK_BYTES)
}

/// [`read_jsonl`], parsing about `chunk_bytes` of text at a time.
fn read_chunked<R: BufRead>(reader: R, chunk_bytes: usize) -> Result<Vec<Episode>, ReadError> {
    let mut episodes = Vec::new();
    let mut seen: HashMap<String, usize> = HashMap::new();
    let mut task_dim: HashMap<String, (usize, String)> = HashMap::new();
    let mut lines = reader.lines().enumerate();
    loop {
        // Lines are parsed a chunk at a time on every core, then checked in file order, so
        // the first bad line is the one reported, as line by line. A chunk holds at most
        // ~64 MiB of text beside the episodes parsed from it.
        let mut chunk: Vec<(usize, String)> = Vec::new();
        let mut bytes = 0usize;
        let mut failed = None;
        while bytes < chunk_bytes {
            match lines.next() {
                None => break,
                Some((i, Err(e))) => {
                    failed = Some(ReadError::Io(i + 1, e));
                    break;
                }
                Some((i, Ok(line))) => {
                    if line.trim().is_empty() {
                        continue;
                    }
                    bytes += line.len();
                    chunk.push((i + 1, line));
                }
            }
        }
        if chunk.is_empty() {
            return match failed {
                Some(e) => Err(e),
                None => Ok(episodes),
            };
        }
        let parsed: Vec<Result<Episode, InputError>> = {
            use rayon::prelude::*;
            chunk
                .par_iter()
                .map(|(lineno, line)| parse_episode(line).map_err(|e| e.at_line(*lineno)))
                .collect()
        };
        for ((lineno, _), ep) in chunk.iter().zip(parsed) {
            let lineno = *lineno;
            let ep = ep.map_err(ReadError::Input)?;
            check_next(&mut seen, &mut task_dim, &ep, lineno)?;
            episodes.push(ep);
        }
        if let Some(e) = failed {
            return Err(e);
        }
    }
}

/// Text of JSON Lines parsed at once by [`read_jsonl`].
const READ_CHUNK_BYTES: usize = 64 << 20;

/// Refuses the episode on `lineno` if its id was seen on an earlier line or its task has
/// another dimension; records it otherwise.
fn check_next(
    seen: &mut HashMap<String, usize>,
    task_dim: &mut HashMap<String, (usize, String)>,
    ep: &Episode,
    lineno: usize,
) -> Result<(), ReadError> {
    if let Some(first) = seen.get(&ep.id) {
        return Err(ReadError::Input(
            InputError::new(
                InputErrorKind::DuplicateEpisode,
                format!("duplicate episode_id; first seen on line {first}"),
            )
            .episode(&ep.id)
            .field("episode_id")
            .at_line(lineno),
        ));
    }
    check_task_dim(task_dim, ep).map_err(|e| ReadError::Input(e.at_line(lineno)))?;
    seen.insert(ep.id.clone(), lineno);
    Ok(())
}

/// Refuses `ep` if its task already has episodes of another dimension; records it otherwise.
pub fn check_task_dim(
    task_dim: &mut HashMap<String, (usize, String)>,
    ep: &Episode,
) -> Result<(), InputError> {
    match task_dim.get(&ep.task) {
        Some((d, first)) if *d != ep.dim => Err(InputError::new(
            InputErrorKind::DimensionMismatch,
            format!(
                "has dimension {} but task {:?} has dimension {d} (from episode {first:?}): expected dimension {d}",
                ep.dim, ep.task
            ),
        )
        .episode(&ep.id)
        .field("embeddings")),
        Some(_) => Ok(()),
        None => {
            task_dim.insert(ep.task.clone(), (ep.dim, ep.id.clone()));
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    /// What a read gives, comparable: the episodes' ids and vectors, or the error's text.
    fn outcome(r: Result<Vec<Episode>, ReadError>) -> Result<Vec<(String, Vec<f32>)>, String> {
        r.map(|eps| {
            eps.into_iter()
                .map(|e| (e.id.clone(), e.embeddings.view().f32().into_owned()))
                .collect()
        })
        .map_err(|e| e.to_string())
    }

    fn line(id: &str, task: &str, rows: &[&[f32]]) -> String {
        serde_json::json!({ "episode_id": id, "task": task, "embeddings": rows }).to_string()
    }

    /// Parsing a chunk of lines at once on every core gives what reading line by line gives,
    /// whatever the chunk size: the same episodes in file order, and the first bad line's
    /// error (a bad line, a duplicate id or a second dimension, in either order) by its line.
    #[test]
    fn chunked_parallel_reads_equal_line_by_line() {
        let good: Vec<String> = (0..7)
            .map(|i| line(&format!("e{i}"), "t", &[&[1.0, i as f32], &[0.5, 2.0]]))
            .collect();
        let mut inputs: Vec<Vec<String>> = vec![good.clone()];
        for at in [0usize, 3, 6] {
            let mut bad = good.clone();
            bad[at] = "{\"episode_id\": \"x\", \"embeddings\": [[1, \"a\"]]}".into();
            inputs.push(bad);
            let mut dup = good.clone();
            dup[at] = line("e1", "u", &[&[1.0]]);
            inputs.push(dup);
            let mut dim = good.clone();
            dim[at] = line(&format!("d{at}"), "t", &[&[1.0, 2.0, 3.0]]);
            inputs.push(dim);
        }
        // A duplicate before a bad line, and a bad line before a duplicate.
        let mut both = good.clone();
        both[2] = line("e0", "t", &[&[1.0, 0.0]]);
        both[4] = "{\"episode_id\": 5}".into();
        inputs.push(both.clone());
        both.swap(2, 4);
        inputs.push(both);
        for lines in inputs {
            let mut text = lines.join("\n\n");
            text.push('\n');
            let whole = outcome(read_chunked(Cursor::new(&text), usize::MAX));
            for chunk in [1, 40, 100, 1000] {
                let got = outcome(read_chunked(Cursor::new(&text), chunk));
                assert_eq!(got, whole, "chunk {chunk}: {text}");
            }
        }
        assert!(outcome(read_chunked(Cursor::new(good.join("\n")), 1)).is_ok_and(|e| e.len() == 7));
    }

    /// The fast path (no path tracking) and the error path agree: a bad record is refused
    /// with the field and frame the tracked parse names.
    #[test]
    fn a_refused_record_still_names_its_field_and_frame() {
        let e = parse_episode("{\"episode_id\": \"a\", \"embeddings\": [[1, 2], [3, \"x\"]]}")
            .expect_err("a string in an embedding");
        assert_eq!(e.field.as_deref(), Some("embeddings"));
        assert_eq!(e.frame, Some(1));
        assert!(e.message.contains("expected a number"), "{}", e.message);
    }
}
