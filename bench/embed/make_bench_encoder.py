#!/usr/bin/env python3
"""A ViT-shaped ONNX image encoder with seeded random weights, for `urvc bench embed`.

    python3 bench/embed/make_bench_encoder.py OUT.onnx [--width 384] [--blocks 4]

pixel_values [N,3,224,224] -> 16x16 patch Conv (3->width) -> 196 tokens -> `blocks` x
(LayerNorm-free MLP: MatMul width->4*width, Tanh, MatMul 4*width->width, residual) ->
mean over tokens -> pooler_output [N,width]. About 1/10 of SigLIP-2 base's FLOPs at the
defaults (no real weights can be fetched here; throughput, not accuracy, is measured).
"""
import argparse

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def main():
    p = argparse.ArgumentParser()
    p.add_argument("out")
    p.add_argument("--width", type=int, default=384)
    p.add_argument("--blocks", type=int, default=4)
    a = p.parse_args()
    rng = np.random.default_rng(7)
    w = a.width
    init = [
        numpy_helper.from_array(rng.normal(0, 0.02, (w, 3, 16, 16)).astype(np.float32), "patch_w"),
        numpy_helper.from_array(np.zeros(w, np.float32), "patch_b"),
        numpy_helper.from_array(np.array([0, w, -1], np.int64), "tokens_shape"),
        numpy_helper.from_array(np.array([1], np.int64), "token_axis"),
    ]
    nodes = [
        helper.make_node("Conv", ["pixel_values", "patch_w", "patch_b"], ["patches"],
                         kernel_shape=[16, 16], strides=[16, 16]),
        helper.make_node("Reshape", ["patches", "tokens_shape"], ["tokens_t"]),
        helper.make_node("Transpose", ["tokens_t"], ["x0"], perm=[0, 2, 1]),
    ]
    x = "x0"
    for b in range(a.blocks):
        init += [
            numpy_helper.from_array(rng.normal(0, 0.02, (w, 4 * w)).astype(np.float32), f"up{b}"),
            numpy_helper.from_array(rng.normal(0, 0.02, (4 * w, w)).astype(np.float32), f"down{b}"),
        ]
        nodes += [
            helper.make_node("MatMul", [x, f"up{b}"], [f"h{b}"]),
            helper.make_node("Tanh", [f"h{b}"], [f"a{b}"]),
            helper.make_node("MatMul", [f"a{b}", f"down{b}"], [f"d{b}"]),
            helper.make_node("Add", [x, f"d{b}"], [f"x{b + 1}"]),
        ]
        x = f"x{b + 1}"
    nodes.append(helper.make_node("ReduceMean", [x, "token_axis"], ["pooler_output"], keepdims=0))
    graph = helper.make_graph(
        nodes, "bench_encoder",
        [helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, ["batch", 3, 224, 224])],
        [helper.make_tensor_value_info("pooler_output", TensorProto.FLOAT, ["batch", w])],
        initializer=init,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=8)
    onnx.checker.check_model(model)
    onnx.save(model, a.out)


if __name__ == "__main__":
    main()
