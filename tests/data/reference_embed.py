#!/usr/bin/env python3
"""Python onnxruntime's embeddings of image files, preprocessed the way urvc's encoder is.

    python3 tests/data/reference_embed.py --model M.onnx [--size 224] [--output NAME]
        [--filter bilinear|bicubic] IMAGE... > embeddings.json

Run by `tests/ingest_encoder.rs` on images it writes; prints {"size": [H, W], "embeddings": [[...], ...]}.

Preprocessing (SigLIP-2's, as in urvc::ingest::encoder): decode to RGB; resize each channel as
float32 with Pillow's antialiased convolution resampling (Image.BILINEAR / Image.BICUBIC on a
mode-"F" image, so no 8-bit rounding between the passes) to the model's H x W when the model
fixes them, else --size square; x / 255; (x - 0.5) / 0.5; NCHW float32. The embedding is the
first output (or --output), flattened after the batch axis and L2-normalised.
"""
import argparse
import json

import numpy as np
import onnxruntime as ort
from PIL import Image


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--model", required=True)
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--output")
    p.add_argument("--filter", default="bilinear", choices=["bilinear", "bicubic"])
    p.add_argument("images", nargs="+")
    a = p.parse_args()

    sess = ort.InferenceSession(a.model, providers=["CPUExecutionProvider"])
    inp = sess.get_inputs()[0]
    dims = inp.shape
    h = dims[2] if isinstance(dims[2], int) else a.size
    w = dims[3] if isinstance(dims[3], int) else a.size
    resample = {"bilinear": Image.BILINEAR, "bicubic": Image.BICUBIC}[a.filter]

    batch = []
    for path in a.images:
        rgb = np.asarray(Image.open(path).convert("RGB"), dtype=np.float32)
        planes = [
            np.asarray(Image.fromarray(np.ascontiguousarray(rgb[:, :, c])).resize((w, h), resample),
                       dtype=np.float32)
            for c in range(3)
        ]
        x = np.stack(planes) * np.float32(1.0 / 255.0)
        batch.append((x - np.float32(0.5)) / np.float32(0.5))
    pixels = np.stack(batch).astype(np.float32)

    out_name = a.output or sess.get_outputs()[0].name
    (emb,) = sess.run([out_name], {inp.name: pixels})
    emb = emb.reshape(emb.shape[0], -1).astype(np.float64)
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    print(json.dumps({"size": [h, w], "embeddings": emb.tolist()}))


if __name__ == "__main__":
    main()
