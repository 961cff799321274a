#!/usr/bin/env python3
"""Writes a DINOv2 ViT-S/14-with-registers-shaped ONNX graph with random weights, for timing.

The real weights cannot be downloaded here, but run time depends only on the architecture, so
this builds the same computation with the ``onnx`` helper API (no torch): 14x14 stride-14 patch
embedding, positional embedding, CLS + 4 register tokens, 12 pre-norm blocks (dim 384, 6 heads,
MLP 1536, GELU, LayerScale) and the final LayerNorm. Input ``pixel_values`` ``[1, 3, H, W]`` (static,
default 378x504), output ``last_hidden_state`` ``[1, 5 + h*w, 384]`` -- a layout Scout's
``Dinov2Extractor`` accepts. The features mean nothing; the file is ~85 MB, so write it outside
the repository::

    python3 tools/make_vits14_random.py --out /tmp/vits14_random.onnx
    SCOUT_ONNX_BENCH_MODEL=/tmp/vits14_random.onnx cargo test -p scout-slam --lib onnx_bench -- --ignored --nocapture
"""

import argparse
import pathlib

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

PATCH, DIM, HEADS, MLP, DEPTH, REGISTERS = 14, 384, 6, 1536, 12, 4


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("/tmp/vits14_random.onnx"))
    parser.add_argument("--height", type=int, default=378)
    parser.add_argument("--width", type=int, default=504)
    args = parser.parse_args()
    h, w = args.height // PATCH, args.width // PATCH
    tokens = 1 + REGISTERS + h * w
    head_dim = DIM // HEADS
    rng = np.random.default_rng(0)
    inits, nodes = [], []

    def weight(name, shape, scale=None):
        scale = scale if scale is not None else 1.0 / np.sqrt(shape[0] if len(shape) > 1 else 1.0)
        inits.append(numpy_helper.from_array((scale * rng.standard_normal(shape)).astype(np.float32), name))
        return name

    def const(name, value, dtype=np.float32):
        inits.append(numpy_helper.from_array(np.asarray(value, dtype=dtype), name))
        return name

    def node(op, inputs, output, **attrs):
        nodes.append(helper.make_node(op, inputs, [output], **attrs))
        return output

    def layer_norm(x, name):
        return node(
            "LayerNormalization",
            [x, const(f"{name}.g", np.ones(DIM)), const(f"{name}.b", np.zeros(DIM))],
            f"{name}.out",
            axis=-1,
            epsilon=1e-6,
        )

    def linear(x, name, fan_in, fan_out):
        y = node("MatMul", [x, weight(f"{name}.w", (fan_in, fan_out))], f"{name}.mm")
        return node("Add", [y, weight(f"{name}.bias", (fan_out,), 0.02)], f"{name}.out")

    # Patch embedding and the token sequence (CLS, registers, patches), as in DINOv2-reg.
    x = node(
        "Conv",
        [
            "pixel_values",
            weight("patch.w", (DIM, 3, PATCH, PATCH), 1 / np.sqrt(3 * PATCH * PATCH)),
            weight("patch.b", (DIM,), 0.02),
        ],
        "patch.out",
        kernel_shape=[PATCH, PATCH],
        strides=[PATCH, PATCH],
    )
    x = node("Reshape", [x, const("flat", [1, DIM, h * w], np.int64)], "patch.flat")
    x = node("Transpose", [x], "patch.tokens", perm=[0, 2, 1])
    x = node("Add", [x, weight("pos.patch", (1, h * w, DIM), 0.02)], "patch.pos")
    cls = node("Add", [weight("cls", (1, 1, DIM), 0.02), weight("pos.cls", (1, 1, DIM), 0.02)], "cls.pos")
    x = node("Concat", [cls, weight("registers", (1, REGISTERS, DIM), 0.02), x], "tokens0", axis=1)

    qkv_shape = const("qkv_shape", [1, tokens, 3, HEADS, head_dim], np.int64)
    merge_shape = const("merge_shape", [1, tokens, DIM], np.int64)
    scale = const("attn_scale", 1.0 / np.sqrt(head_dim))
    sqrt_half, half, one = const("inv_sqrt2", 1 / np.sqrt(2)), const("half", 0.5), const("one", 1.0)
    for i in range(DEPTH):
        b = f"block{i}"
        # Attention: qkv -> [3, 1, heads, tokens, head_dim] -> softmax(q k^T / sqrt(d)) v.
        y = linear(layer_norm(x, f"{b}.ln1"), f"{b}.qkv", DIM, 3 * DIM)
        y = node("Reshape", [y, qkv_shape], f"{b}.qkv5")
        y = node("Transpose", [y], f"{b}.qkvT", perm=[2, 0, 3, 1, 4])
        q, k, v = (
            node("Gather", [y, const(f"{b}.i{j}", j, np.int64)], f"{b}.{n}", axis=0) for j, n in enumerate("qkv")
        )
        kt = node("Transpose", [k], f"{b}.kT", perm=[0, 1, 3, 2])
        s = node("Mul", [node("MatMul", [q, kt], f"{b}.qk"), scale], f"{b}.scores")
        a = node("MatMul", [node("Softmax", [s], f"{b}.attn", axis=-1), v], f"{b}.av")
        a = node("Reshape", [node("Transpose", [a], f"{b}.avT", perm=[0, 2, 1, 3]), merge_shape], f"{b}.merged")
        a = node("Mul", [linear(a, f"{b}.proj", DIM, DIM), weight(f"{b}.ls1", (DIM,), 0.1)], f"{b}.ls1.out")
        x = node("Add", [x, a], f"{b}.res1")
        # MLP with exact (erf) GELU, as torch.onnx writes it at opset 17.
        m = linear(layer_norm(x, f"{b}.ln2"), f"{b}.fc1", DIM, MLP)
        erf = node("Erf", [node("Mul", [m, sqrt_half], f"{b}.gelu.s")], f"{b}.gelu.erf")
        m = node("Mul", [node("Mul", [m, half], f"{b}.gelu.h"), node("Add", [erf, one], f"{b}.gelu.1")], f"{b}.gelu")
        m = node("Mul", [linear(m, f"{b}.fc2", MLP, DIM), weight(f"{b}.ls2", (DIM,), 0.1)], f"{b}.ls2.out")
        x = node("Add", [x, m], f"{b}.res2")
    nodes.append(
        helper.make_node(
            "LayerNormalization",
            [x, const("norm.g", np.ones(DIM)), const("norm.b", np.zeros(DIM))],
            ["last_hidden_state"],
            axis=-1,
            epsilon=1e-6,
        )
    )

    graph = helper.make_graph(
        nodes,
        "vits14_reg_random",
        [helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, [1, 3, args.height, args.width])],
        [helper.make_tensor_value_info("last_hidden_state", TensorProto.FLOAT, [1, tokens, DIM])],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(args.out))
    params = sum(int(np.prod(t.dims)) for t in inits)
    print(f"wrote {args.out}: {params / 1e6:.1f} M parameters, {tokens} tokens")


if __name__ == "__main__":
    main()
