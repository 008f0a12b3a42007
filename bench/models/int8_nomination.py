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

import numpy as np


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
    with open(a.corpus) as f:
        for line in f:
            if len(eps) == a.episodes:
                break
            r = json.loads(line)
            e = np.asarray(r["embeddings"], dtype=np.float64)
            e /= np.linalg.norm(e, axis=1, keepdims=True)
            n = len(e)
            idx = np.asarray(r.get("frame_index") or range(n), dtype=np.float64)
            eps.append((e, (idx + 1) / (r.get("num_frames") or n), quantise(e)))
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
