#!/usr/bin/env python3
"""`urvc correct` against the FAISS peer (faiss_correct.py) on one corpus, whole processes,
alternated A B A B in this one script so that both see the same machine.

    pip install faiss-cpu==1.16.1 numpy
    python3 bench/peers/compare_correct.py --urvc target/release/urvc --corpus C.jsonl \
        [--runs 2] [--threads 2] [--baseline OTHER_URVC]

`--baseline` adds a third binary (an earlier build of urvc) to the rotation: the ratio of the
two builds is then measured in the same run too. Checks that the peer's corrected progress
equals urvc's: the largest |difference|, the frames that differ by more than 1e-9 and those
whose number of matches differs. The peer decides in FAISS's f32 products where urvc decides
near-ties in f64, so a frame can pick a neighbouring representative on a near-tie.
Prints JSON: each run's wall seconds, the medians and the ratios.
"""
import argparse
import json
import os
import statistics
import sys
import tempfile

from common import read_labels, run

HERE = os.path.dirname(os.path.abspath(__file__))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--urvc", required=True)
    p.add_argument("--baseline")
    p.add_argument("--corpus", required=True)
    p.add_argument("--runs", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    env = dict(os.environ, OMP_NUM_THREADS=str(a.threads))
    tmp = tempfile.mkdtemp(prefix="urvc-peer-")
    out = {name: os.path.join(tmp, name + ".jsonl") for name in ("urvc", "baseline", "faiss")}
    cmds = {
        "urvc": [a.urvc, "correct", "--input", a.corpus, "--output", out["urvc"],
                 "--threads", str(a.threads)],
        "faiss": [sys.executable, os.path.join(HERE, "faiss_correct.py"), "--input", a.corpus,
                  "--output", out["faiss"], "--threads", str(a.threads)],
    }
    if a.baseline:
        cmds["baseline"] = [a.baseline, "correct", "--input", a.corpus, "--output",
                            out["baseline"], "--threads", str(a.threads)]
    times = {k: [] for k in cmds}
    peer_phases = None
    for _ in range(a.runs):
        for name, cmd in cmds.items():
            took, stdout = run(cmd, env)
            times[name].append(took)
            if name == "faiss":
                peer_phases = json.loads(stdout)
    ours = read_labels(out["urvc"], "corrected", "num_matches")
    theirs = read_labels(out["faiss"], "corrected", "num_matches")
    max_diff, frames, matches_differ, differ = 0.0, 0, 0, 0
    for eid, (c, n) in ours.items():
        pc, pn = theirs[eid]
        for x, y, nx, ny in zip(c, pc, n, pn):
            max_diff = max(max_diff, abs(x - y))
            differ += abs(x - y) > 1e-9
            matches_differ += nx != ny
            frames += 1
    med = {k: statistics.median(v) for k, v in times.items()}
    report = {
        "corpus": a.corpus, "threads": a.threads, "runs": times, "median_s": med,
        "faiss_over_urvc": med["faiss"] / med["urvc"],
        "faiss_phases_last_run": peer_phases,
        "frames": frames, "max_abs_corrected_diff": max_diff, "frames_differing": differ,
        "frames_with_other_match_counts": matches_differ,
    }
    if a.baseline:
        report["baseline_over_urvc"] = med["baseline"] / med["urvc"]
        report["baseline_labels_identical"] = read_labels(out["baseline"], "corrected", "num_matches") == ours
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
