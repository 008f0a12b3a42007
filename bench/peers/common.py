"""What the peer scripts share: reading a urvc corpus the way SPEC defines it, running a
timed process, and reading labels back."""
import json
import subprocess
import sys
import time

import numpy as np


def read_corpus(path):
    """The episodes of a JSON Lines corpus, in file order: (episode_id, task, embeddings as
    L2-normalised float32 rows, time labels g = (frame_index + 1) / num_frames)."""
    out = []
    with open(path) as f:
        for line in f:
            if not line.strip():
                continue
            rec = json.loads(line)
            emb = np.asarray(rec["embeddings"], dtype=np.float32)
            emb /= np.linalg.norm(emb, axis=1, keepdims=True)
            n = len(emb)
            idx = np.asarray(rec.get("frame_index") or range(n), dtype=np.float64)
            g = (idx + 1.0) / float(rec.get("num_frames") or n)
            out.append((rec["episode_id"], rec.get("task", "default"), emb, g))
    return out


def run(cmd, env=None):
    """Runs `cmd` to its end: (wall seconds, its stdout); exits naming it if it fails."""
    t0 = time.perf_counter()
    out = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    took = time.perf_counter() - t0
    if out.returncode != 0:
        sys.exit(f"{cmd[0]} failed ({out.returncode}): {out.stderr[-2000:]}")
    return took, out.stdout


def read_labels(path, *keys):
    """episode_id → the values of `keys` of each line of a labels file."""
    by_id = {}
    with open(path) as f:
        for line in f:
            r = json.loads(line)
            by_id[r["episode_id"]] = tuple(r[k] for k in keys)
    return by_id
