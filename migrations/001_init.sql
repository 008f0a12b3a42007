-- urvc store, schema 1. Applied by rusqlite_migration, tracked in PRAGMA user_version.
-- Embeddings are not here: they live in append-only segment files (segments/NNNNNN.vec),
-- and each episode row points at its vectors by (segment, offset). A row is only ever
-- committed after its vectors were fsynced, so a row never lacks its vectors.

-- One row per task: its embedding dimension is fixed by its first episode.
CREATE TABLE tasks (
    name TEXT PRIMARY KEY,
    dim  INTEGER NOT NULL
);

-- Episodes, live and deleted. `seq` is the ingest order (a re-POST after a deletion gets a
-- new seq, because ingest order is the order of the last acknowledgement).
CREATE TABLE episodes (
    seq             INTEGER PRIMARY KEY,
    episode_id      TEXT    NOT NULL,
    task            TEXT    NOT NULL REFERENCES tasks(name),
    dim             INTEGER NOT NULL,
    frames          INTEGER NOT NULL,
    num_frames      INTEGER NOT NULL,
    frame_index     BLOB    NOT NULL,  -- u64 little-endian per stored frame
    progress_true   BLOB,              -- f64 little-endian per stored frame, or NULL
    meta            TEXT,              -- JSON, or NULL
    content_hash    TEXT    NOT NULL,  -- FNV-1a 64 over the validated episode, hex
    segment         INTEGER NOT NULL,
    byte_offset     INTEGER NOT NULL,
    version_added   INTEGER NOT NULL,
    state           TEXT    NOT NULL DEFAULT 'live' CHECK (state IN ('live', 'deleted')),
    version_deleted INTEGER
);
CREATE UNIQUE INDEX episodes_live_id ON episodes(episode_id) WHERE state = 'live';
CREATE INDEX episodes_segment ON episodes(segment);

-- One row per corpus version: what changed.
CREATE TABLE versions (
    version  INTEGER PRIMARY KEY,
    op       TEXT    NOT NULL CHECK (op IN ('ingest', 'delete')),
    episodes TEXT    NOT NULL,  -- JSON array of episode ids
    at_ms    INTEGER NOT NULL
);

-- Per-task stats at each version that changed the task (derived; rewritten at start).
CREATE TABLE stats_history (
    task    TEXT    NOT NULL,
    version INTEGER NOT NULL,
    stats   TEXT    NOT NULL,
    PRIMARY KEY (task, version)
);
