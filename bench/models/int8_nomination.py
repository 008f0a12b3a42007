#!/usr/bin/env python3
"""A numpy model of int8 products that nominate and f32 products that decide, for the exact
engine's band kernel: checks the error bound on every in-band pair and counts what the bound
leaves in doubt.

    python3 bench/models/int8_nomination.py --corpus C.jsonl [--episodes 24] [--tau 0.3] [--keep 0.9]

Per-vector symmetric quantisation: q = round(x / s), s = max|x| / 127, residual δ = x − s·q.
For unit vectors a, b: a·b − ã·b̃ = a·δb + δa·b − δa·δb, so |a·b − ã·b̃| ≤ ‖δb‖ + ‖δa‖ +
‖δa‖‖δb‖ (Cauchy–Schwarz; ã·b̃ = s_a s_b (q_a·q_b) with an exact integer product).
Prints JSON: the mean bound, the share of in-band candidates that cannot be ruled out of their
row's best, the share of frames whose keep decision is in doubt, and the share of the kernel's
(row, 8-frame strip) cells that would still need f32 products (a cell is skipped only when no
product in it can be its row's or its column's best).
"""
import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "peers"))
from common import read_corpus  # noqa: E402


def quantise(x):
    s = np.abs(x).max(axis=1) / 127.0
    q = np.round(x / s[:, None])
    return q, s, np.linalg.norm(x - q * s[:, None], axis=1)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--corpus", required=True)
    p.add_argument("--episodes", type=int, default=24)
    p.add_argument("--tau", type=float, default=0.3)
    p.add_argument("--keep", type=float, default=0.9)
    a = p.parse_args()
    eps = []
    for _, _, e, g in read_corpus(a.corpus)[: a.episodes]:
        # Unit in f64, as the bound assumes.
        e = e.astype(np.float64)
        e /= np.linalg.norm(e, axis=1, keepdims=True)
        eps.append((e, g, quantise(e)))
    pairs = survivors = frames = doubt = cells = cells_needed = 0
    bound_sum = 0.0
    for i, (ea, ga, (qa, sa, da)) in enumerate(eps):
        for j, (eb, gb, (qb, sb, db)) in enumerate(eps):
            if i == j:
                continue
            exact = ea @ eb.T
            approx = (qa @ qb.T) * sa[:, None] * sb[None, :]
            bound = da[:, None] + db[None, :] + da[:, None] * db[None, :]
            band = np.abs(ga[:, None] - gb[None, :]) <= a.tau
            assert (np.abs(exact - approx)[band] <= bound[band] + 1e-12).all(), "bound broken"
            lo = np.where(band, approx - bound, -np.inf)
            hi = np.where(band, approx + bound, -np.inf)
            row_lo = lo.max(axis=1)
            has = band.any(axis=1)
            pairs += band.sum()
            bound_sum += bound[band].sum()
            survivors += (band & (hi >= row_lo[:, None])).sum()
            frames += has.sum()
            top = np.argmax(np.where(band, approx, -np.inf), axis=1)
            at = np.arange(len(ga))
            doubt += (has & (np.abs(approx[at, top] - a.keep) <= bound[at, top])).sum()
            if i < j:
                col_lo = lo.max(axis=0)
                useful = band & ((hi >= row_lo[:, None]) | (hi >= col_lo[None, :]))
                for j0 in range(0, len(gb), 8):
                    cells += band[:, j0:j0 + 8].any(axis=1).sum()
                    cells_needed += useful[:, j0:j0 + 8].any(axis=1).sum()
    print(json.dumps({
        "in_band_pairs": int(pairs), "mean_bound": bound_sum / pairs,
        "candidates_not_ruled_out": survivors / pairs, "frames_keep_in_doubt": doubt / frames,
        "strip_cells_needing_f32": cells_needed / cells,
    }, indent=1))


if __name__ == "__main__":
    main()
