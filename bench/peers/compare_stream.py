#!/usr/bin/env python3
"""urvc's write path (`urvc-bench scale`) against the FAISS HNSW streaming peer
(faiss_stream.py) on the same synthetic corpus, alternated A B A B in this one script, and
both peers' label error against the exact engine with the same cap.

    pip install faiss-cpu==1.16.1 numpy
    python3 bench/peers/compare_stream.py --bin target/release --episodes 1000 [--runs 2] \
        [--threads 2] [--peer-k 64] [--peer-ef 128]

The corpus is `urvc synth --speed-jitter 0` with the benchmark's seed, so both stream the
episodes `urvc-bench scale` makes. urvc's labels are those of `urvc correct --engine hnsw`,
which equal the stream's (the service's guarantee, tested in tests/hnsw.rs); the reference
is `urvc correct --top-m 24` (exact). Prints JSON: the runs' seconds, the medians, the ratio
and each side's mean, p99 and max |label − exact|.
"""
import argparse
import json
import os
import statistics
import sys
import tempfile

from common import read_labels, run

HERE = os.path.dirname(os.path.abspath(__file__))


def error(labels, exact):
    diffs = sorted(abs(x - y) for eid, (c,) in exact.items() for x, y in zip(labels[eid][0], c))
    return {"mae": sum(diffs) / len(diffs), "p99": diffs[int(0.99 * (len(diffs) - 1))],
            "max": diffs[-1]}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--bin", required=True, help="the directory holding urvc and urvc-bench")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--runs", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--peer-k", type=int, default=64)
    p.add_argument("--peer-ef", type=int, default=128)
    a = p.parse_args()
    urvc, bench = os.path.join(a.bin, "urvc"), os.path.join(a.bin, "urvc-bench")
    tmp = tempfile.mkdtemp(prefix="urvc-stream-")
    corpus = os.path.join(tmp, "corpus.jsonl")
    run([urvc, "synth", "--episodes", str(a.episodes), "--frames", "150", "--dim", "768",
         "--seed", "0", "--speed-jitter", "0", "--output", corpus])
    env = dict(os.environ, OMP_NUM_THREADS=str(a.threads))
    peer_out = os.path.join(tmp, "peer.jsonl")
    times = {"urvc": [], "faiss": []}
    peer_last = None
    for _ in range(a.runs):
        _, out = run([bench, "scale", "--episodes", str(a.episodes), "--audit", "0",
                      "--threads", str(a.threads)])
        times["urvc"].append(json.loads(out)["total_seconds"])
        _, out = run([sys.executable, os.path.join(HERE, "faiss_stream.py"), "--input", corpus,
                      "--output", peer_out, "--threads", str(a.threads), "--k", str(a.peer_k),
                      "--ef", str(a.peer_ef)], env)
        peer_last = json.loads(out)
        times["faiss"].append(peer_last["stream_s"])
    exact_out, hnsw_out = os.path.join(tmp, "exact.jsonl"), os.path.join(tmp, "hnsw.jsonl")
    run([urvc, "correct", "--input", corpus, "--output", exact_out, "--top-m", "24",
         "--threads", str(a.threads)])
    run([urvc, "correct", "--input", corpus, "--output", hnsw_out, "--engine", "hnsw",
         "--threads", str(a.threads)])
    exact = read_labels(exact_out, "corrected")
    med = {k: statistics.median(v) for k, v in times.items()}
    print(json.dumps({
        "episodes": a.episodes, "threads": a.threads, "runs_s": times, "median_s": med,
        "faiss_over_urvc": med["faiss"] / med["urvc"], "faiss_last_run": peer_last,
        "urvc_label_error": error(read_labels(hnsw_out, "corrected"), exact),
        "faiss_label_error": error(read_labels(peer_out, "corrected"), exact),
    }, indent=1))


if __name__ == "__main__":
    main()
