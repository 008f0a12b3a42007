#!/usr/bin/env python3
"""A streaming peer of urvc's write path, written with FAISS's HNSW: episodes arrive one at a
time, each is matched against the earlier ones through the graph, and every label it changes
is updated, as `urvc-bench scale` streams a corpus through the service.

    pip install faiss-cpu==1.16.1 numpy
    python3 bench/peers/faiss_stream.py --input C.jsonl --output LABELS.jsonl \
        [--tau 0.3] [--rho 0.9] [--top-m 24] [--k 64] [--ef 128] [--links 16] [--threads 2]

Per task one `IndexHNSWFlat` (inner product) holds every frame so far. A new episode's frames
each ask the graph for their `k` most similar earlier frames; a neighbour of another episode
inside the band and at least rho similar is a candidate both ways: for the new frame in the
neighbour's episode and for the neighbour in the new episode. Per (frame, other episode) the
most similar candidate is the representative; each frame keeps its best `top-m` episodes
(urvc's hnsw engine caps at m = 24 too) and its corrected progress is the mean of their time
labels. Then the episode's frames join the graph.

Prints JSON: the total seconds, the seconds in FAISS (search and add), and the frames.

The bookkeeping of representatives is a Python loop over the candidates: on 40 episodes ×
300 frames × 768-d it was 7.1 s of the 9.4 s total (FAISS 2.3 s), and its label error against
`urvc correct --top-m 24` was MAE 0.0039 (k = 64, ef = 128). Vectorise it before quoting a
ratio against this peer.
"""
import argparse
import heapq
import json
import time

import numpy as np
import faiss


class Task:
    def __init__(self, dim, links, ef_construction, ef):
        self.index = faiss.IndexHNSWFlat(dim, links, faiss.METRIC_INNER_PRODUCT)
        self.index.hnsw.efConstruction = ef_construction
        self.index.hnsw.efSearch = ef
        self.g = []  # per frame id: time label
        self.owner = []  # per frame id: episode number
        # Per frame id: {episode number: (similarity, time label)} of its representatives.
        self.reps = []
        # Per frame id: (corrected progress, matches), current after every write.
        self.labels = {}


def base_of(task, n):
    """The first frame id of the episode of `n` frames that has just joined `task`."""
    return len(task.g) - n


def offer(reps, episode, sim, g):
    cur = reps.get(episode)
    if cur is None or sim > cur[0]:
        reps[episode] = (sim, g)


def corrected(reps, g, m):
    if not reps:
        return g, 0
    best = heapq.nlargest(m, reps.values(), key=lambda r: r[0]) if len(reps) > m else reps.values()
    best = list(best)
    return sum(r[1] for r in best) / len(best), len(best)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--input", required=True)
    p.add_argument("--output", required=True)
    p.add_argument("--tau", type=float, default=0.3)
    p.add_argument("--rho", type=float, default=0.9)
    p.add_argument("--top-m", type=int, default=24)
    p.add_argument("--k", type=int, default=64)
    p.add_argument("--ef", type=int, default=128)
    p.add_argument("--ef-construction", type=int, default=64)
    p.add_argument("--links", type=int, default=16)
    p.add_argument("--threads", type=int, default=0)
    a = p.parse_args()
    if a.threads > 0:
        faiss.omp_set_num_threads(a.threads)
    t_start = time.perf_counter()
    t_faiss = 0.0
    tasks, order = {}, []
    with open(a.input) as f:
        for line in f:
            if not line.strip():
                continue
            rec = json.loads(line)
            emb = np.asarray(rec["embeddings"], dtype=np.float32)
            emb /= np.linalg.norm(emb, axis=1, keepdims=True)
            n = len(emb)
            idx = np.asarray(rec.get("frame_index") or range(n), dtype=np.float64)
            g = (idx + 1.0) / float(rec.get("num_frames") or n)
            name = rec.get("task", "default")
            t = tasks.get(name)
            if t is None:
                t = tasks[name] = Task(emb.shape[1], a.links, a.ef_construction, a.ef)
            ep = len(order)
            order.append((rec["episode_id"], name, len(t.g), n))
            own = [dict() for _ in range(n)]
            changed = set()
            if t.index.ntotal > 0:
                t0 = time.perf_counter()
                sims, ids = t.index.search(emb, min(a.k, t.index.ntotal))
                t_faiss += time.perf_counter() - t0
                tg = np.asarray(t.g)
                ok = (ids >= 0) & (sims >= a.rho)
                ok &= np.abs(tg[np.maximum(ids, 0)] - g[:, None]) <= a.tau
                for i, col in zip(*np.nonzero(ok)):
                    j, s = int(ids[i, col]), float(sims[i, col])
                    offer(own[i], t.owner[j], s, t.g[j])
                    offer(t.reps[j], ep, s, float(g[i]))
                    changed.add(j)
            t0 = time.perf_counter()
            t.index.add(emb)
            t_faiss += time.perf_counter() - t0
            t.g.extend(g.tolist())
            t.owner.extend([ep] * n)
            t.reps.extend(own)
            # Every label the write changed, as the service publishes them after each write.
            changed.update(range(base_of(t, n), len(t.g)))
            for j in changed:
                t.labels[j] = corrected(t.reps[j], t.g[j], a.top_m)
    with open(a.output, "w") as out:
        for eid, name, base, n in order:
            t = tasks[name]
            labels = [t.labels[base + k] for k in range(n)]
            out.write(json.dumps({"episode_id": eid, "task": name, "g": t.g[base:base + n],
                                  "corrected": [c for c, _ in labels],
                                  "num_matches": [m for _, m in labels]}) + "\n")
    print(json.dumps({"total_s": time.perf_counter() - t_start, "faiss_s": t_faiss,
                      "frames": sum(len(t.g) for t in tasks.values())}))


if __name__ == "__main__":
    main()
