#!/usr/bin/env python3
"""The same correction as `urvc correct` (SPEC section 2, uncapped), written with FAISS: the
peer `urvc-bench peer-correct` times urvc against.

    python3 bench/peers/faiss_correct.py --input CORPUS.jsonl --output LABELS.jsonl \
        [--tau 0.3] [--rho 0.9] [--threads 2]

Per task: every frame goes into one exact inner-product index (`IndexFlatIP`; the embeddings
are L2-normalised, so inner product is cosine); each frame's `range_search` at rho gives every
frame of the task at least that similar; those of other episodes inside the band
|g_j - g_i| <= tau are kept, and per other episode the most similar one (ties: smaller
|g_j - g_i|, then smaller k) is the representative. The corrected progress is the mean of the
representatives' time labels, or g_i without any.

The whole process is what is timed (reading the JSON included), as for `urvc correct`. Prints
JSON on stdout: seconds reading, searching, choosing, writing, and the frames and pairs seen.
"""
import argparse
import json
import time

import numpy as np
import faiss

from common import read_corpus


def correct_task(eps, tau, rho, block=4096):
    """eps: list of (id, embeddings float32 n x d, g float64 n). Returns {id: (corrected,
    matches)}, the seconds in FAISS's search and in choosing, and the representatives."""
    emb = np.ascontiguousarray(np.concatenate([e[1] for e in eps]))
    g = np.concatenate([e[2] for e in eps])
    owner = np.concatenate([np.full(len(e[2]), i, dtype=np.int64) for i, e in enumerate(eps)])
    local = np.concatenate([np.arange(len(e[2]), dtype=np.int64) for e in eps])
    n_eps = len(eps)
    index = faiss.IndexFlatIP(emb.shape[1])
    index.add(emb)
    sums = np.zeros(len(g))
    counts = np.zeros(len(g), dtype=np.int64)
    t_search = t_choose = 0.0
    reps = 0
    # Query blocks bound the result arrays (every frame at least rho similar, band or not).
    for b0 in range(0, len(g), block):
        b1 = min(b0 + block, len(g))
        t0 = time.perf_counter()
        lims, sims, ids = index.range_search(emb[b0:b1], float(rho))
        t_search += time.perf_counter() - t0
        t0 = time.perf_counter()
        ids = ids.astype(np.int64)
        q = np.repeat(np.arange(b0, b1, dtype=np.int64), np.diff(lims).astype(np.int64))
        keep = (owner[ids] != owner[q]) & (np.abs(g[ids] - g[q]) <= tau)
        q, nb, s = q[keep], ids[keep], sims[keep]
        # Per (query frame, other episode) group: FAISS lists a query's results in id order,
        # and an episode's frames have consecutive ids, so the groups are runs already (else
        # they are sorted into runs).
        group = q * n_eps + owner[nb]
        if len(group) > 1 and not (group[1:] >= group[:-1]).all():
            order = np.argsort(group, kind="stable")
            group, nb, s, q = group[order], nb[order], s[order], q[order]
        if len(group) == 0:
            t_choose += time.perf_counter() - t0
            continue
        starts = np.flatnonzero(np.concatenate(([True], group[1:] != group[:-1])))
        top = np.maximum.reduceat(s, starts)
        run_of = np.repeat(np.arange(len(starts)), np.diff(np.append(starts, len(group))))
        is_top = s == top[run_of]
        # The first row at the top of each run (every run has one): the smallest k among the
        # most similar.
        tops = np.flatnonzero(is_top)
        first_top = tops[np.concatenate(([True], run_of[tops[1:]] != run_of[tops[:-1]]))]
        chosen_q, chosen = q[first_top], nb[first_top].copy()
        # SPEC's ties (equal similarity: the nearer in time, then the smaller k), for the
        # rare runs whose top is tied.
        ties = np.bincount(run_of[is_top], minlength=len(starts)) > 1
        for r in np.flatnonzero(ties):
            lo = starts[r]
            hi = starts[r + 1] if r + 1 < len(starts) else len(group)
            cand = nb[lo:hi][is_top[lo:hi]]
            qq = q[lo]
            chosen[r] = min(cand, key=lambda j: (abs(g[j] - g[qq]), local[j]))
        sums += np.bincount(chosen_q, weights=g[chosen], minlength=len(g))
        counts += np.bincount(chosen_q, minlength=len(g))
        reps += len(first_top)
        t_choose += time.perf_counter() - t0
    corrected = np.where(counts > 0, sums / np.maximum(counts, 1), g)
    out, at = {}, 0
    for e in eps:
        n = len(e[2])
        out[e[0]] = (corrected[at:at + n], counts[at:at + n])
        at += n
    return out, t_search, t_choose, reps


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--input", required=True)
    p.add_argument("--output", required=True)
    p.add_argument("--tau", type=float, default=0.3)
    p.add_argument("--rho", type=float, default=0.9)
    p.add_argument("--threads", type=int, default=0)
    a = p.parse_args()
    if a.threads > 0:
        faiss.omp_set_num_threads(a.threads)
    t0 = time.perf_counter()
    tasks = {}
    for eid, task, emb, g in read_corpus(a.input):
        tasks.setdefault(task, []).append((eid, emb, g))
    t_read = time.perf_counter() - t0
    t_search = t_choose = 0.0
    reps = frames = 0
    t0 = time.perf_counter()
    with open(a.output, "w") as out:
        for name, eps in tasks.items():
            labels, ts, tc, r = correct_task(eps, a.tau, a.rho)
            t_search += ts
            t_choose += tc
            reps += r
            for eid, _, g in eps:
                c, n = labels[eid]
                frames += len(c)
                out.write(json.dumps({"episode_id": eid, "task": name, "g": g.tolist(),
                                      "corrected": c.tolist(), "num_matches": n.tolist()}) + "\n")
    t_rest = time.perf_counter() - t0 - t_search - t_choose
    print(json.dumps({"read_s": t_read, "search_s": t_search, "choose_s": t_choose,
                      "write_s": t_rest, "frames": frames, "representatives": reps}))


if __name__ == "__main__":
    main()
