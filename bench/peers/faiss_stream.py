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

Prints JSON: the seconds of the stream (the corpus is read before, untimed), of which in
FAISS (search and add), and the frames.

The bookkeeping is vectorised per write (numpy over the write's candidates), so FAISS's
search and inserts are most of the time.
"""
import argparse
import json
import time

import numpy as np
import faiss

from common import read_corpus


class Task:
    """One task's graph and, per frame id, its best `m` representatives (one per other
    episode, most similar first) in fixed-width rows."""

    def __init__(self, dim, links, ef_construction, ef, m):
        self.index = faiss.IndexHNSWFlat(dim, links, faiss.METRIC_INNER_PRODUCT)
        self.index.hnsw.efConstruction = ef_construction
        self.index.hnsw.efSearch = ef
        self.m = m
        self.n = 0
        self.g = np.zeros(0)
        self.owner = np.zeros(0, dtype=np.int64)
        self.rep_s = np.zeros((0, m), dtype=np.float32)
        self.rep_g = np.zeros((0, m))
        self.count = np.zeros(0, dtype=np.int64)
        self.corrected = np.zeros(0)

    def grow(self, n):
        """Room for `n` more frames (capacity doubles, as a Vec's)."""
        need = self.n + n
        if need <= len(self.g):
            return
        cap = max(need, 2 * len(self.g), 1024)

        def widen(x, fill):
            out = np.full((cap,) + x.shape[1:], fill, dtype=x.dtype)
            out[: len(x)] = x
            return out

        self.g, self.owner = widen(self.g, 0.0), widen(self.owner, -1)
        self.rep_s, self.rep_g = widen(self.rep_s, -np.inf), widen(self.rep_g, 0.0)
        self.count, self.corrected = widen(self.count, 0), widen(self.corrected, 0.0)

    def offer(self, rows, sims, gs):
        """Offers each row (distinct) one representative from a new episode; keeps its best m."""
        if len(rows) == 0:
            return
        s = np.concatenate([self.rep_s[rows], sims[:, None].astype(np.float32)], axis=1)
        g = np.concatenate([self.rep_g[rows], gs[:, None]], axis=1)
        # Stable: among equal similarities the earlier episode (already in the row) stays first.
        order = np.argsort(-s, axis=1, kind="stable")[:, : self.m]
        self.rep_s[rows] = np.take_along_axis(s, order, axis=1)
        self.rep_g[rows] = np.take_along_axis(g, order, axis=1)
        self.count[rows] = np.minimum(self.count[rows] + 1, self.m)

    def relabel(self, rows):
        c = self.count[rows]
        mask = np.arange(self.m)[None, :] < c[:, None]
        sums = (self.rep_g[rows] * mask).sum(axis=1)
        self.corrected[rows] = np.where(c > 0, sums / np.maximum(c, 1), self.g[rows])


def best_per_group(keys, sims):
    """Positions of the most similar entry of each key (the first on ties)."""
    order = np.lexsort((-sims, keys))
    k = keys[order]
    first = np.concatenate(([True], k[1:] != k[:-1]))
    return order[first]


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
    # The corpus is read first and not timed: the service's stream (`urvc-bench scale`)
    # makes its episodes in process, and what is compared is the write path.
    arriving = read_corpus(a.input)
    t_start = time.perf_counter()
    t_faiss = 0.0
    tasks, order = {}, []
    for episode_id, name, emb, g in arriving:
        n = len(emb)
        t = tasks.get(name)
        if t is None:
            t = tasks[name] = Task(emb.shape[1], a.links, a.ef_construction, a.ef, a.top_m)
        ep = len(order)
        base = t.n
        order.append((episode_id, name, base, n))
        t.grow(n)
        t.g[base:base + n] = g
        t.owner[base:base + n] = ep
        changed = np.arange(base, base + n)
        if base > 0:
            t0 = time.perf_counter()
            sims, ids = t.index.search(emb, min(a.k, base))
            t_faiss += time.perf_counter() - t0
            i, col = np.nonzero((ids >= 0) & (sims >= a.rho))
            j, s = ids[i, col], sims[i, col]
            inside = np.abs(t.g[j] - g[i]) <= a.tau
            i, j, s = i[inside], j[inside], s[inside]
            # The new frames: per (frame, earlier episode) the most similar, then each
            # frame's best m of those (ties: the earlier episode).
            own = best_per_group(i * (ep + 1) + t.owner[j], s)
            oi, oj, osim = i[own], j[own], s[own]
            ranked = np.lexsort((t.owner[oj], -osim, oi))
            oi, oj, osim = oi[ranked], oj[ranked], osim[ranked]
            starts = np.flatnonzero(np.concatenate(([True], oi[1:] != oi[:-1])))
            rank = np.arange(len(oi)) - np.repeat(starts, np.diff(np.append(starts, len(oi))))
            top = rank < a.top_m
            t.rep_s[base + oi[top], rank[top]] = osim[top]
            t.rep_g[base + oi[top], rank[top]] = t.g[oj[top]]
            np.add.at(t.count, base + oi[top], 1)
            # The earlier frames: their representative in the new episode.
            theirs = best_per_group(j, s)
            t.offer(j[theirs], s[theirs], g[i[theirs]])
            changed = np.concatenate((changed, j[theirs]))
        t0 = time.perf_counter()
        t.index.add(emb)
        t_faiss += time.perf_counter() - t0
        t.n += n
        # Every label the write changed, as the service publishes them after each write.
        t.relabel(changed)
    t_stream = time.perf_counter() - t_start
    with open(a.output, "w") as out:
        for eid, name, base, n in order:
            t = tasks[name]
            rows = slice(base, base + n)
            out.write(json.dumps({"episode_id": eid, "task": name, "g": t.g[rows].tolist(),
                                  "corrected": t.corrected[rows].tolist(),
                                  "num_matches": t.count[rows].tolist()}) + "\n")
    print(json.dumps({"stream_s": t_stream, "faiss_s": t_faiss,
                      "frames": sum(t.n for t in tasks.values())}))


if __name__ == "__main__":
    main()
