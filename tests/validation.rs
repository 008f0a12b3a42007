//! Every validation error names its culprit: the episode, the field, the frame, the line.

use std::io::Cursor;

use base64::Engine as _;
use urvc::model::{parse_episode, read_jsonl, InputError, InputErrorKind, ReadError};

fn refuse(json: &str) -> InputError {
    match parse_episode(json) {
        Ok(e) => panic!("accepted {json}: {e:?}"),
        Err(e) => e,
    }
}

fn assert_names(err: &InputError, kind: InputErrorKind, needles: &[&str]) {
    assert_eq!(err.kind, kind, "{err}");
    let msg = err.to_string();
    for n in needles {
        assert!(msg.contains(n), "message {msg:?} does not name {n:?}");
    }
}

fn b64_f32(values: &[f32]) -> String {
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

#[test]
fn wrong_dimension_names_frame_and_expected_dimension() {
    let e = refuse(r#"{"episode_id":"ep1","embeddings":[[1,0,0],[0,1,0],[0,1]]}"#);
    assert_names(
        &e,
        InputErrorKind::DimensionMismatch,
        &["\"ep1\"", "frame 2", "expected dimension 3", "`embeddings`"],
    );
}

#[test]
fn non_finite_component_is_refused() {
    // 1e39 does not fit an f32: refused where it stands.
    let e = refuse(r#"{"episode_id":"ep1","embeddings":[[1,0],[1e39,0]]}"#);
    assert_names(
        &e,
        InputErrorKind::BadJson,
        &["\"ep1\"", "embeddings[1]", "out of range"],
    );
    // An f16 infinity (0x7C00) in base64.
    let inf = base64::engine::general_purpose::STANDARD.encode([0x00, 0x3C, 0x00, 0x7C]);
    let e = refuse(&format!(
        r#"{{"episode_id":"ep3","embeddings_b64":"{inf}","dtype":"f16","dim":1}}"#
    ));
    assert_names(
        &e,
        InputErrorKind::BadEmbedding,
        &["\"ep3\"", "frame 1", "inf"],
    );
    let nan = b64_f32(&[1.0, 0.0, f32::NAN, 1.0]);
    let e = refuse(&format!(
        r#"{{"episode_id":"ep2","embeddings_b64":"{nan}","dtype":"f32","dim":2}}"#
    ));
    assert_names(
        &e,
        InputErrorKind::BadEmbedding,
        &["\"ep2\"", "frame 1", "NaN"],
    );
}

#[test]
fn zero_vector_is_refused() {
    let e = refuse(r#"{"episode_id":"z","embeddings":[[1,0],[0,0],[0,1]]}"#);
    assert_names(
        &e,
        InputErrorKind::BadEmbedding,
        &["frame 1", "zero vector"],
    );
    let e = refuse(r#"{"episode_id":"z","embeddings":[[1e-13,0]]}"#);
    assert_names(
        &e,
        InputErrorKind::BadEmbedding,
        &["frame 0", "zero vector"],
    );
}

#[test]
fn non_increasing_frame_index_is_refused() {
    let e = refuse(r#"{"episode_id":"f","embeddings":[[1,0],[0,1],[1,1]],"frame_index":[0,5,5]}"#);
    assert_names(
        &e,
        InputErrorKind::BadFrameIndex,
        &["`frame_index`", "frame 2", "strictly increasing"],
    );
    let e = refuse(r#"{"episode_id":"f","embeddings":[[1,0],[0,1]],"frame_index":[3,1]}"#);
    assert_names(&e, InputErrorKind::BadFrameIndex, &["frame 1"]);
    let e = refuse(r#"{"episode_id":"f","embeddings":[[1,0],[0,1]],"frame_index":[0]}"#);
    assert_names(
        &e,
        InputErrorKind::BadFrameIndex,
        &["1 entries", "2 embeddings"],
    );
    let e = refuse(r#"{"episode_id":"f","embeddings":[[1,0]],"frame_index":[-1]}"#);
    assert_names(&e, InputErrorKind::BadJson, &["\"f\"", "invalid value"]);
}

#[test]
fn num_frames_too_small_is_refused() {
    let e = refuse(
        r#"{"episode_id":"n","embeddings":[[1,0],[0,1]],"frame_index":[0,9],"num_frames":9}"#,
    );
    assert_names(
        &e,
        InputErrorKind::BadNumFrames,
        &["`num_frames`", "is 9", "9"],
    );
}

#[test]
fn bad_ids_are_refused() {
    for id in ["", "a/b", "../x", "sp ace", "é", &"x".repeat(129)] {
        let e = refuse(&format!(r#"{{"episode_id":{id:?},"embeddings":[[1]]}}"#));
        assert_names(&e, InputErrorKind::BadId, &["`episode_id`", "A-Z a-z 0-9"]);
    }
}

#[test]
fn unknown_key_is_refused_by_name() {
    let e = refuse(r#"{"episode_id":"u","embeddings":[[1]],"embedding":[[1]]}"#);
    assert_names(&e, InputErrorKind::UnknownField, &["\"u\"", "`embedding`"]);
}

#[test]
fn missing_embeddings_and_bad_encodings_are_refused() {
    let e = refuse(r#"{"episode_id":"m"}"#);
    assert_names(&e, InputErrorKind::MissingField, &["\"m\"", "`embeddings`"]);
    let e = refuse(r#"{"embeddings":[[1]]}"#);
    assert_names(&e, InputErrorKind::MissingField, &["episode_id"]);
    let e = refuse(r#"{"episode_id":"m","embeddings_b64":"AAAA","dtype":"f64","dim":1}"#);
    assert_names(&e, InputErrorKind::BadEncoding, &["`dtype`", "f64"]);
    let e = refuse(r#"{"episode_id":"m","embeddings_b64":"%%%","dtype":"f32","dim":1}"#);
    assert_names(
        &e,
        InputErrorKind::BadEncoding,
        &["`embeddings_b64`", "base64"],
    );
    let three = b64_f32(&[1.0, 2.0, 3.0]);
    let e = refuse(&format!(
        r#"{{"episode_id":"m","embeddings_b64":"{three}","dtype":"f32","dim":2}}"#
    ));
    assert_names(
        &e,
        InputErrorKind::DimensionMismatch,
        &["12 bytes", "2-dimensional"],
    );
    let e = refuse(r#"{"episode_id":"m","embeddings_b64":"AAAA","dtype":"f32"}"#);
    assert_names(&e, InputErrorKind::MissingField, &["`dim`"]);
    let e = refuse(r#"{"episode_id":"m","embeddings":[[1]],"dim":1}"#);
    assert_names(&e, InputErrorKind::BadEncoding, &["`dim`"]);
    let e = refuse(r#"{"episode_id":"m","embeddings":[]}"#);
    assert_names(
        &e,
        InputErrorKind::EmptyEpisode,
        &["\"m\"", "at least one frame"],
    );
}

#[test]
fn type_error_inside_embeddings_names_the_frame() {
    let e = refuse(r#"{"episode_id":"t","embeddings":[[1,0],[0,null]]}"#);
    assert_names(&e, InputErrorKind::BadJson, &["\"t\"", "embeddings[1]"]);
    let e = refuse(r#"{"episode_id":"t","embeddings":[[1,0],"x"]}"#);
    assert_names(&e, InputErrorKind::BadJson, &["embeddings[1]"]);
}

#[test]
fn progress_true_is_checked() {
    let e = refuse(r#"{"episode_id":"p","embeddings":[[1],[1]],"progress_true":[0.5]}"#);
    assert_names(
        &e,
        InputErrorKind::BadProgress,
        &["`progress_true`", "1 entries"],
    );
}

#[test]
fn duplicate_id_and_task_dimension_are_refused_with_their_lines() {
    let input = "{\"episode_id\":\"a\",\"embeddings\":[[1,0]]}\n\n{\"episode_id\":\"a\",\"embeddings\":[[0,1]]}\n";
    match read_jsonl(Cursor::new(input)) {
        Err(ReadError::Input(e)) => assert_names(
            &e,
            InputErrorKind::DuplicateEpisode,
            &["line 3", "\"a\"", "first seen on line 1"],
        ),
        other => panic!("{other:?}"),
    }
    let input = concat!(
        "{\"episode_id\":\"a\",\"task\":\"fold\",\"embeddings\":[[1,0]]}\n",
        "{\"episode_id\":\"b\",\"task\":\"pour\",\"embeddings\":[[1,0,0]]}\n",
        "{\"episode_id\":\"c\",\"task\":\"fold\",\"embeddings\":[[1,0,0]]}\n",
    );
    match read_jsonl(Cursor::new(input)) {
        Err(ReadError::Input(e)) => assert_names(
            &e,
            InputErrorKind::DimensionMismatch,
            &["line 3", "\"c\"", "\"fold\"", "expected dimension 2"],
        ),
        other => panic!("{other:?}"),
    }
    let e = match read_jsonl(Cursor::new("{\"episode_id\":\"a\",\n")) {
        Err(ReadError::Input(e)) => e,
        other => panic!("{other:?}"),
    };
    assert_names(&e, InputErrorKind::BadJson, &["line 1"]);
}

#[test]
fn defaults_follow_the_spec() {
    let e = parse_episode(r#"{"episode_id":"d","embeddings":[[3,4],[0,2]]}"#).unwrap();
    assert_eq!(e.task, "default");
    assert_eq!(e.frame_index, vec![0, 1]);
    assert_eq!(e.num_frames, 2);
    assert_eq!(e.time_labels(), vec![0.5, 1.0]);
    assert_eq!(e.embeddings, vec![0.6, 0.8, 0.0, 1.0].into());
}
