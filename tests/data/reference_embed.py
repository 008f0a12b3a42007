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


RESAMPLE = {"bilinear": Image.BILINEAR, "bicubic": Image.BICUBIC}


def model_size(sess, size):
    """The model's H, W when it fixes them, else `size` square."""
    dims = sess.get_inputs()[0].shape
    h = dims[2] if isinstance(dims[2], int) else size
    w = dims[3] if isinstance(dims[3], int) else size
    return h, w


def preprocess(rgb, h, w, resample):
    """One H x W x 3 RGB array (uint8 or float) to the CHW float32 input of the model."""
    rgb = np.asarray(rgb, dtype=np.float32)
    planes = [
        np.asarray(Image.fromarray(np.ascontiguousarray(rgb[:, :, c])).resize((w, h), resample),
                   dtype=np.float32)
        for c in range(3)
    ]
    x = np.stack(planes) * np.float32(1.0 / 255.0)
    return (x - np.float32(0.5)) / np.float32(0.5)


def embed(sess, pixels, output=None):
    """L2-normalised float64 embeddings of a batch of preprocessed images."""
    out_name = output or sess.get_outputs()[0].name
    (emb,) = sess.run([out_name], {sess.get_inputs()[0].name: np.stack(pixels).astype(np.float32)})
    emb = emb.reshape(emb.shape[0], -1).astype(np.float64)
    return emb / np.linalg.norm(emb, axis=1, keepdims=True)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--model", required=True)
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--output")
    p.add_argument("--filter", default="bilinear", choices=["bilinear", "bicubic"])
    p.add_argument("images", nargs="+")
    a = p.parse_args()

    sess = ort.InferenceSession(a.model, providers=["CPUExecutionProvider"])
    h, w = model_size(sess, a.size)
    batch = [preprocess(Image.open(path).convert("RGB"), h, w, RESAMPLE[a.filter]) for path in a.images]
    emb = embed(sess, batch, a.output)
    print(json.dumps({"size": [h, w], "embeddings": emb.tolist()}))


if __name__ == "__main__":
    main()
