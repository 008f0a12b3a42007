#!/usr/bin/env python3
"""Writes small LeRobot datasets in both on-disk layouts, with the real writers LeRobot uses:
pyarrow (and pandas for v3.0's tasks table) for the tables, PyAV's libsvtav1 (AV1) and libx264
(H.264) for the videos, yuv420p, keyframe every 2 frames as LeRobot encodes.

    python3 tests/data/make_lerobot_fixtures.py OUT_DIR
    python3 tests/data/make_lerobot_fixtures.py OUT_DIR --bench --episodes 8 --length 150 \
        --width 640 --height 480 --fps 30      # one v3.0 AV1 camera, for `urvc-bench import`

- OUT_DIR/v30_av1: codebase_version v3.0, 10 fps, two cameras (AV1), 5 episodes of two tasks;
  episodes 0-3 share data file chunk-000/file-000 and each camera's video file-000.mp4,
  episode 4 is alone in file-001 (data and videos); a float column observation.embedding.
- OUT_DIR/v21_h264: codebase_version v2.1, 10 fps, one camera (H.264), 4 episodes of one
  task, one data file and one MP4 per episode.

The scene: a block moves across the picture as the task progresses, with a slip (progress
drops and recovers) in some episodes, on a per-episode tinted background; the wrist camera
sees the same progress as a vertical bar. Deterministic (seeded).
"""
import argparse
import json
import os
from fractions import Fraction

import av
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

# The fixtures' size and rate; `--bench` changes them before anything is written.
W, H, FPS = 96, 72, 10
EMB_DIM = 8


def progress_of(length, slip, rng):
    """Ground-truth progress of an episode: a noisy ramp, with a slip when asked."""
    t = np.linspace(0.0, 1.0, length)
    p = t ** (0.8 + 0.4 * rng.random())
    if slip:
        a, b = int(0.45 * length), int(0.65 * length)
        p[a:b] -= np.linspace(0.0, 0.25, b - a)
        p[b:] -= np.linspace(0.25, 0.0, length - b)
    return np.clip(p, 0.0, 1.0)


# With --bench the background is a moving texture with grain, as a camera sees a scene, so
# that the codec and the decoder have real work; the fixtures keep flat colours.
TEXTURE = False


def top_frame(p, tint):
    img = np.zeros((H, W, 3), dtype=np.uint8)
    img[:, :] = tint
    yy, xx = np.mgrid[0:H, 0:W]
    if TEXTURE:
        t = 6.0 * p
        grain = ((xx * 7919) ^ (yy * 104729)) % 23
        for c, (a, b) in enumerate([(0.031, 0.017), (0.011, 0.043), (0.023, 0.029)]):
            img[..., c] = np.clip(128 + 100 * np.sin(xx * a + t) * np.cos(yy * b - t) + grain, 0, 255)
    img[..., 2] = (img[..., 2].astype(int) + (xx * 2) % 64).astype(np.uint8)
    bw = max(20, W // 5)
    x0 = int(p * (W - bw))
    img[H // 4 : H // 4 + bw, x0 : x0 + bw] = (230, 40, 30)
    return img


def wrist_frame(p, tint):
    img = np.zeros((H, W, 3), dtype=np.uint8)
    img[:, :] = (255 - tint[0], tint[1], 128)
    h = int(p * (H - 4)) + 4
    img[H - h :, 40:56] = (20, 200, 60)
    return img


def embedding_of(p, rng):
    k = np.arange(1, EMB_DIM // 2 + 1)
    v = np.concatenate([np.cos(np.pi * k * p), np.sin(np.pi * k * p)])
    return (v + 0.05 * rng.standard_normal(EMB_DIM)).astype(np.float32)


def write_video(path, frames, codec):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    out = av.open(path, "w")
    s = out.add_stream(codec, rate=FPS)
    s.width, s.height, s.pix_fmt = W, H, "yuv420p"
    if codec == "libsvtav1":
        s.options = {"g": "2", "crf": "30", "preset": "12"}
    else:
        s.options = {"g": "2", "crf": "23", "preset": "ultrafast"}
    for i, img in enumerate(frames):
        f = av.VideoFrame.from_ndarray(img, format="rgb24")
        f.pts = i
        f.time_base = Fraction(1, FPS)
        for pkt in s.encode(f):
            out.mux(pkt)
    for pkt in s.encode():
        out.mux(pkt)
    out.close()


def episodes_spec(n, tasks, rng):
    eps = []
    for e in range(n):
        length = int(18 + rng.integers(0, 14))
        eps.append(
            {
                "episode_index": e,
                "length": length,
                "task": tasks[e % len(tasks)],
                "progress": progress_of(length, slip=(e % 3 == 1), rng=rng),
                "tint": (int(40 + 30 * e) % 200, int(90 + 17 * e) % 200, 60),
            }
        )
    return eps


def frame_table(ep, from_index, task_index, rng, with_embedding):
    n = ep["length"]
    cols = {
        "observation.state": pa.array(
            [[float(k), float(ep["progress"][k])] for k in range(n)], type=pa.list_(pa.float32(), 2)
        ),
        "action": pa.array([[0.0, 0.0]] * n, type=pa.list_(pa.float32(), 2)),
        "timestamp": pa.array(np.arange(n, dtype=np.float32) / np.float32(FPS), type=pa.float32()),
        "frame_index": pa.array(np.arange(n), type=pa.int64()),
        "episode_index": pa.array([ep["episode_index"]] * n, type=pa.int64()),
        "index": pa.array(from_index + np.arange(n), type=pa.int64()),
        "task_index": pa.array([task_index] * n, type=pa.int64()),
    }
    if with_embedding:
        cols["observation.embedding"] = pa.array(
            [embedding_of(p, rng).tolist() for p in ep["progress"]], type=pa.list_(pa.float32(), EMB_DIM)
        )
    return pa.table(cols)


def features(cameras, codec, with_embedding):
    f = {
        "observation.state": {"dtype": "float32", "shape": [2], "names": ["step", "progress"]},
        "action": {"dtype": "float32", "shape": [2], "names": ["a", "b"]},
    }
    if with_embedding:
        f["observation.embedding"] = {"dtype": "float32", "shape": [EMB_DIM], "names": None}
    for cam in cameras:
        f[cam] = {
            "dtype": "video",
            "shape": [H, W, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": H,
                "video.width": W,
                "video.codec": codec,
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": FPS,
                "video.channels": 3,
                "has_audio": False,
            },
        }
    for name, dtype in [
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ]:
        f[name] = {"dtype": dtype, "shape": [1], "names": None}
    return f


def scalar_stats(values):
    v = np.asarray(values, dtype=np.float64)
    return {
        "min": [v.min()],
        "max": [v.max()],
        "mean": [v.mean()],
        "std": [v.std()],
        "count": [int(v.size)],
    }


def write_json(path, obj):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump(obj, f, indent=4)


def write_v30(root, rng, cameras=("observation.images.top", "observation.images.wrist"), episodes=5, files=None, length=None):
    cameras = list(cameras)
    tasks = ["fold the towel", "stack the cups"]
    eps = episodes_spec(episodes, tasks, rng)
    if length is not None:
        for ep in eps:
            ep["length"] = length
            ep["progress"] = progress_of(length, slip=(ep["episode_index"] % 3 == 1), rng=rng)
    files = files or {0: [0, 1, 2, 3], 1: [4]}  # file_index -> episodes
    episode_rows = []
    from_index = 0
    all_task_index = []
    for file_index, members in files.items():
        tables, videos = [], {c: [] for c in cameras}
        t_in_file = 0.0
        for e in members:
            ep = eps[e]
            ti = tasks.index(ep["task"])
            tables.append(frame_table(ep, from_index, ti, rng, with_embedding=True))
            for c in cameras:
                draw = top_frame if c.endswith("top") else wrist_frame
                videos[c].extend(draw(p, ep["tint"]) for p in ep["progress"])
            n = ep["length"]
            all_task_index += [ti] * n
            row = {
                "episode_index": e,
                "tasks": [ep["task"]],
                "length": n,
                "data/chunk_index": 0,
                "data/file_index": file_index,
                "dataset_from_index": from_index,
                "dataset_to_index": from_index + n,
            }
            for c in cameras:
                row[f"videos/{c}/chunk_index"] = 0
                row[f"videos/{c}/file_index"] = file_index
                row[f"videos/{c}/from_timestamp"] = t_in_file
                row[f"videos/{c}/to_timestamp"] = t_in_file + n / FPS
            st = scalar_stats([ti] * n)
            for k in ("min", "max", "count"):
                row[f"stats/task_index/{k}"] = [int(x) for x in st[k]]
            for k in ("mean", "std"):
                row[f"stats/task_index/{k}"] = st[k]
            row["stats/timestamp/mean"] = [float(np.mean(np.arange(n) / FPS))]
            row["meta/episodes/chunk_index"] = 0
            row["meta/episodes/file_index"] = 0
            episode_rows.append(row)
            from_index += n
            t_in_file += n / FPS
        data_path = os.path.join(root, f"data/chunk-000/file-{file_index:03d}.parquet")
        os.makedirs(os.path.dirname(data_path), exist_ok=True)
        pq.write_table(pa.concat_tables(tables), data_path, compression="snappy")
        for c in cameras:
            write_video(os.path.join(root, f"videos/{c}/chunk-000/file-{file_index:03d}.mp4"), videos[c], "libsvtav1")
    ep_table = pa.Table.from_pylist(episode_rows)
    ep_path = os.path.join(root, "meta/episodes/chunk-000/file-000.parquet")
    os.makedirs(os.path.dirname(ep_path), exist_ok=True)
    pq.write_table(ep_table, ep_path, compression="snappy")
    pd.DataFrame({"task_index": range(len(tasks))}, index=tasks).to_parquet(os.path.join(root, "meta/tasks.parquet"))
    total = sum(e["length"] for e in eps)
    write_json(
        os.path.join(root, "meta/info.json"),
        {
            "codebase_version": "v3.0",
            "robot_type": None,
            "total_episodes": len(eps),
            "total_frames": total,
            "total_tasks": len(tasks),
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": FPS,
            "splits": {"train": f"0:{len(eps)}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": features(cameras, "av1", with_embedding=True),
        },
    )
    write_json(
        os.path.join(root, "meta/stats.json"),
        {"task_index": {**scalar_stats(all_task_index), "q01": [0.0], "q50": [0.0], "q99": [1.0]}},
    )
    return eps


def write_v21(root, rng):
    cameras = ["observation.images.top"]
    tasks = ["fold the towel"]
    eps = episodes_spec(4, tasks, rng)
    from_index = 0
    ep_lines, stats_lines = [], []
    for ep in eps:
        e, n = ep["episode_index"], ep["length"]
        t = frame_table(ep, from_index, 0, rng, with_embedding=False)
        path = os.path.join(root, f"data/chunk-000/episode_{e:06d}.parquet")
        os.makedirs(os.path.dirname(path), exist_ok=True)
        pq.write_table(t, path, compression="snappy")
        write_video(
            os.path.join(root, f"videos/chunk-000/{cameras[0]}/episode_{e:06d}.mp4"),
            [top_frame(p, ep["tint"]) for p in ep["progress"]],
            "libx264",
        )
        ep_lines.append({"episode_index": e, "tasks": [ep["task"]], "length": n})
        stats_lines.append({"episode_index": e, "stats": {"task_index": scalar_stats([0] * n)}})
        from_index += n
    os.makedirs(os.path.join(root, "meta"), exist_ok=True)
    with open(os.path.join(root, "meta/tasks.jsonl"), "w") as f:
        for i, t in enumerate(tasks):
            f.write(json.dumps({"task_index": i, "task": t}) + "\n")
    with open(os.path.join(root, "meta/episodes.jsonl"), "w") as f:
        for line in ep_lines:
            f.write(json.dumps(line) + "\n")
    with open(os.path.join(root, "meta/episodes_stats.jsonl"), "w") as f:
        for line in stats_lines:
            f.write(json.dumps(line) + "\n")
    write_json(
        os.path.join(root, "meta/info.json"),
        {
            "codebase_version": "v2.1",
            "robot_type": None,
            "total_episodes": len(eps),
            "total_frames": from_index,
            "total_tasks": len(tasks),
            "total_videos": len(eps) * len(cameras),
            "total_chunks": 1,
            "chunks_size": 1000,
            "fps": FPS,
            "splits": {"train": f"0:{len(eps)}"},
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            "features": features(cameras, "h264", with_embedding=False),
        },
    )
    return eps


def main():
    global W, H, FPS, TEXTURE
    p = argparse.ArgumentParser()
    p.add_argument("out")
    p.add_argument("--bench", action="store_true", help="one larger v3.0 AV1 dataset, one camera")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--length", type=int, default=150)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fps", type=int, default=30)
    a = p.parse_args()
    out = a.out
    os.makedirs(out, exist_ok=True)
    rng = np.random.default_rng(20261221)
    if a.bench:
        W, H, FPS, TEXTURE = a.width, a.height, a.fps, True
        write_v30(out, rng, cameras=["observation.images.top"], episodes=a.episodes,
                  files={0: list(range(a.episodes))}, length=a.length)
        return
    eps30 = write_v30(os.path.join(out, "v30_av1"), rng)
    eps21 = write_v21(os.path.join(out, "v21_h264"), rng)
    truth = {
        "v30_av1": {str(e["episode_index"]): e["progress"].tolist() for e in eps30},
        "v21_h264": {str(e["episode_index"]): e["progress"].tolist() for e in eps21},
    }
    with open(os.path.join(out, "progress_true.json"), "w") as f:
        json.dump(truth, f)


if __name__ == "__main__":
    main()
