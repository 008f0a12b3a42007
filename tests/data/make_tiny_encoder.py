#!/usr/bin/env python3
"""Writes the tiny ONNX image encoders the tests run (a few KB each, seeded, no torch).

    python3 tests/data/make_tiny_encoder.py tests/data

The graph stands in for a SigLIP-2 vision tower: `pixel_values` [N,3,H,W] (NCHW, float32) ->
Conv(3->8, 3x3, stride 2) -> Tanh -> GlobalAveragePool -> Flatten -> `features` [N,8] ->
Gemm(8->12) -> `pooler_output` [N,12]. `pooler_output` comes first among the outputs, as the
embedding; `features` is there to test choosing an output by name.

- tiny_encoder.onnx fixes H = W = 32 (urvc must read the size from the model);
- tiny_encoder_dynamic.onnx leaves N, H and W symbolic (urvc must use its configured size).
"""
import os
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def build(spatial):
    rng = np.random.default_rng(20261212)
    conv_w = rng.normal(0.0, 0.4, size=(8, 3, 3, 3)).astype(np.float32)
    conv_b = rng.normal(0.0, 0.1, size=(8,)).astype(np.float32)
    gemm_w = rng.normal(0.0, 0.5, size=(8, 12)).astype(np.float32)
    gemm_b = rng.normal(0.0, 0.1, size=(12,)).astype(np.float32)
    h, w = spatial
    nodes = [
        helper.make_node("Conv", ["pixel_values", "conv_w", "conv_b"], ["conv"],
                         kernel_shape=[3, 3], strides=[2, 2], pads=[1, 1, 1, 1]),
        helper.make_node("Tanh", ["conv"], ["act"]),
        helper.make_node("GlobalAveragePool", ["act"], ["pooled"]),
        helper.make_node("Flatten", ["pooled"], ["features"], axis=1),
        helper.make_node("Gemm", ["features", "gemm_w", "gemm_b"], ["pooler_output"]),
    ]
    graph = helper.make_graph(
        nodes,
        "tiny_encoder",
        [helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, ["batch", 3, h, w])],
        [
            helper.make_tensor_value_info("pooler_output", TensorProto.FLOAT, ["batch", 12]),
            helper.make_tensor_value_info("features", TensorProto.FLOAT, ["batch", 8]),
        ],
        initializer=[
            numpy_helper.from_array(conv_w, "conv_w"),
            numpy_helper.from_array(conv_b, "conv_b"),
            numpy_helper.from_array(gemm_w, "gemm_w"),
            numpy_helper.from_array(gemm_b, "gemm_b"),
        ],
    )
    # IR 8 / opset 17: old enough for any ONNX Runtime >= 1.14, new enough for everything used.
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    model.producer_name = "urvc tests/data/make_tiny_encoder.py"
    onnx.checker.check_model(model)
    return model


def main():
    out = sys.argv[1] if len(sys.argv) > 1 else os.path.dirname(os.path.abspath(__file__))
    onnx.save(build((32, 32)), os.path.join(out, "tiny_encoder.onnx"))
    onnx.save(build(("height", "width")), os.path.join(out, "tiny_encoder_dynamic.onnx"))


if __name__ == "__main__":
    main()
