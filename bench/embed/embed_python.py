#!/usr/bin/env python3
"""The Python side of `urvc bench embed`: onnxruntime on the same model and images.

    python3 bench/embed/embed_python.py --model M.onnx --threads 2 --batch 16 --repeats 3 IMAGE...

Prints JSON: model-only images/s (on pixels preprocessed beforehand, as urvc's model-only
figure), end-to-end images/s (PIL decode + the same float32 resize + normalise + run), and the
preprocessing seconds. Each figure is the best of `repeats` passes.
"""
import argparse
import json
import time

import numpy as np
import onnxruntime as ort
from PIL import Image


def preprocess(path, h, w):
    rgb = np.asarray(Image.open(path).convert("RGB"), dtype=np.float32)
    planes = [np.asarray(Image.fromarray(np.ascontiguousarray(rgb[:, :, c])).resize((w, h), Image.BILINEAR))
              for c in range(3)]
    return ((np.stack(planes) * np.float32(1 / 255) - np.float32(0.5)) / np.float32(0.5)).astype(np.float32)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--model", required=True)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("images", nargs="+")
    a = p.parse_args()
    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    sess = ort.InferenceSession(a.model, so, providers=["CPUExecutionProvider"])
    inp = sess.get_inputs()[0]
    h, w = inp.shape[2], inp.shape[3]
    out = sess.get_outputs()[0].name

    def run(pixels):
        for s in range(0, len(pixels), a.batch):
            sess.run([out], {inp.name: pixels[s:s + a.batch]})

    t = time.perf_counter()
    pixels = np.stack([preprocess(x, h, w) for x in a.images])
    pre_s = time.perf_counter() - t
    run(pixels[: a.batch])  # warm-up
    model_s = min(_timed(lambda: run(pixels)) for _ in range(a.repeats))
    e2e_s = min(_timed(lambda: run(np.stack([preprocess(x, h, w) for x in a.images]))) for _ in range(a.repeats))
    n = len(a.images)
    print(json.dumps({"images": n, "model_images_per_s": n / model_s, "end_to_end_images_per_s": n / e2e_s,
                      "preprocess_seconds": pre_s, "onnxruntime": ort.__version__}))


def _timed(f):
    t = time.perf_counter()
    f()
    return time.perf_counter() - t


if __name__ == "__main__":
    main()
