#!/usr/bin/env python3
"""The Python peer of `urvc import lerobot`: a LeRobot dataset's frames decoded by PyAV and
embedded by Python onnxruntime, preprocessed as tests/data/reference_embed.py does.

    python3 tests/data/reference_lerobot_embed.py --dataset DIR --model M.onnx \
        --camera KEY [--camera KEY ...] --frames FRAMES.json [--bench REPEATS] > out.json

FRAMES.json maps an episode index to the frame indices to embed. A frame is found as LeRobot
finds it (lerobot/datasets/video_utils.py, pyav backend): seek to the key frame at or before
the first wanted time, decode forward, take the frame whose presentation time is nearest
from_timestamp + timestamp (ties: the earlier), within 1e-4 s, converted with PyAV's
`to_ndarray(format="rgb24")`. Each camera's embedding is L2-normalised and the cameras' are
concatenated, then the whole is normalised. Prints {"episodes": {"<index>": [[...], ...]},
"decode_secs": s (decoding and preprocessing), "embed_secs": s, "total_secs": s (the whole
loop over episodes, without start-up and model load), "frames": n}.
"""
import argparse
import json
import os
import sys
import time

import av
import numpy as np
import onnxruntime as ort
import pyarrow.parquet as pq

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from reference_embed import RESAMPLE, embed, model_size, preprocess  # noqa: E402


def dataset_episodes(root):
    """episode_index -> (data file, {camera: (video file, from_timestamp)}), both layouts."""
    info = json.load(open(os.path.join(root, "meta/info.json")))
    cams = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    out = {}
    if info["codebase_version"].startswith("v2"):
        chunks = info.get("chunks_size", 1000)
        for line in open(os.path.join(root, "meta/episodes.jsonl")):
            e = json.loads(line)["episode_index"]
            c = e // chunks
            data = info["data_path"].format(episode_chunk=c, episode_index=e)
            vids = {k: (info["video_path"].format(episode_chunk=c, episode_index=e, video_key=k), 0.0) for k in cams}
            out[e] = (data, vids)
    else:
        meta_dir = os.path.join(root, "meta/episodes")
        for dirpath, _, files in sorted(os.walk(meta_dir)):
            for name in sorted(files):
                for r in pq.read_table(os.path.join(dirpath, name)).to_pylist():
                    data = info["data_path"].format(chunk_index=r["data/chunk_index"], file_index=r["data/file_index"])
                    vids = {
                        k: (
                            info["video_path"].format(
                                video_key=k,
                                chunk_index=r[f"videos/{k}/chunk_index"],
                                file_index=r[f"videos/{k}/file_index"],
                            ),
                            r[f"videos/{k}/from_timestamp"],
                        )
                        for k in cams
                    }
                    out[r["episode_index"]] = (data, vids)
    return out


def decode_at(path, wanted, tolerance=1e-4):
    """RGB frames of `path` nearest each wanted time (seconds, ascending)."""
    c = av.open(path)
    s = c.streams.video[0]
    s.thread_type = "AUTO"
    if wanted[0] > 0:
        c.seek(int(wanted[0] / s.time_base), stream=s, backward=True, any_frame=False)
    frames, times = [], []
    for f in c.decode(s):
        times.append(float(f.pts * s.time_base))
        frames.append(f)
        if times[-1] >= wanted[-1]:
            break
    out = []
    times = np.asarray(times)
    for w in wanted:
        d = np.abs(times - w)
        i = int(np.argmin(d))
        if d[i] >= tolerance:
            raise SystemExit(f"{path}: no frame within {tolerance} s of {w}")
        out.append(frames[i].to_ndarray(format="rgb24"))
    c.close()
    return out


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--dataset", required=True)
    p.add_argument("--model", required=True)
    p.add_argument("--camera", action="append", required=True)
    p.add_argument("--frames", required=True)
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--threads", type=int, default=0)
    a = p.parse_args()

    opts = ort.SessionOptions()
    if a.threads:
        opts.intra_op_num_threads = a.threads
    sess = ort.InferenceSession(a.model, opts, providers=["CPUExecutionProvider"])
    h, w = model_size(sess, a.size)
    wanted = {int(k): v for k, v in json.load(open(a.frames)).items()}
    eps = dataset_episodes(a.dataset)
    decode_secs = embed_secs = 0.0
    n = 0
    result = {}
    loop_start = time.perf_counter()
    for e, frame_idx in sorted(wanted.items()):
        data, vids = eps[e]
        t = pq.read_table(os.path.join(a.dataset, data), columns=["episode_index", "frame_index", "timestamp"])
        rows = {fi: ts for ei, fi, ts in zip(*(t.column(c).to_pylist() for c in t.column_names)) if ei == e}
        per_cam = []
        for cam in a.camera:
            video, start = vids[cam]
            t0 = time.perf_counter()
            imgs = decode_at(os.path.join(a.dataset, video), [start + rows[k] for k in frame_idx])
            pixels = [preprocess(img, h, w, RESAMPLE["bilinear"]) for img in imgs]
            t1 = time.perf_counter()
            rows_emb = np.concatenate([embed(sess, pixels[i : i + a.batch]) for i in range(0, len(pixels), a.batch)])
            embed_secs += time.perf_counter() - t1
            decode_secs += t1 - t0
            per_cam.append(rows_emb)
            n += len(imgs)
        joined = np.concatenate(per_cam, axis=1)
        joined /= np.linalg.norm(joined, axis=1, keepdims=True)
        result[str(e)] = joined.tolist()
    total = time.perf_counter() - loop_start
    print(json.dumps({"episodes": result, "decode_secs": decode_secs, "embed_secs": embed_secs,
                      "total_secs": total, "frames": n, "onnxruntime": ort.__version__}))


if __name__ == "__main__":
    main()
