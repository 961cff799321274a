#!/usr/bin/env python3
"""Writes the tiny ONNX models and expected outputs that `scout-slam`'s ONNX tests load.

The real models (DINOv2 ViT-S/14 with registers, Metric3D v2) cannot be downloaded here, so the
tests exercise the same loading and pre/post-processing code with small models that honour the
same input/output contracts:

* ``tiny_vit_tokens.onnx`` -- the DINOv2 export's contract: input ``pixel_values`` ``[1, 3, H, W]``
  (H, W dynamic, multiples of 14), output ``last_hidden_state`` ``[1, 5 + h*w, C]`` (a CLS token and
  four register tokens first, then the patch tokens, as DINOv2-reg's ``x_norm`` holds them).
  The "ViT" is a 14x14 stride-14 patch-embedding Conv, a C x C linear layer and tanh.
* ``tiny_vit_nchw.onnx`` -- the same function with a ``[1, C, h, w]`` output (a 1x1 Conv stands for
  the linear layer), so both output layouts the extractor accepts give the same features.
* ``tiny_depth.onnx`` -- a Metric3D-style depth net with a static input ``image`` ``[1, 3, 120, 160]``:
  3x3 Conv, softplus (positive "canonical depth"), 2x2 average pool, output ``predicted_depth``
  ``[1, 1, 60, 80]`` (half resolution, so the resampling back to the processing size is exercised).
* ``wrong_input.onnx`` -- a model whose only input is ``[1, 10]``: not an image model.

Expected outputs are computed here with numpy in float64, replicating the Rust pre-processing
exactly (half-pixel bilinear resize, ImageNet mean/std), for one fixed synthetic 384x512 image whose
pixel values are given by :func:`test_image` (the Rust test builds the same image):

* ``tiny_features_expected.bin`` -- 27 x 36 x C float32 little-endian, row-major HWC, L2-normalised.
* ``tiny_depth_expected.bin`` -- the 384x512 metric depth sampled every 8th pixel in x and y
  (48 x 64 float32 little-endian), for fx = 500 px at 384x512 and canonical focal 1000 px.

Weights are drawn from ``numpy.random.default_rng`` with fixed seeds, so re-running this script
rewrites the same files. Needs only ``onnx`` and ``numpy`` (no torch)::

    python3 tools/make_tiny_onnx.py --out slam/tests/data/onnx
"""

import argparse
import pathlib

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

PATCH = 14
CHANNELS = 32
PREFIX_TOKENS = 5  # CLS + 4 registers, as in dinov2_vits14_reg
IMAGE_H, IMAGE_W = 384, 512
DEPTH_IN_H, DEPTH_IN_W = 120, 160
FX_PX = 500.0
CANONICAL_FOCAL_PX = 1000.0
MEAN = np.array([0.485, 0.456, 0.406])
STD = np.array([0.229, 0.224, 0.225])
# ONNX Runtime 1.31 reads IR 8 / opset 17 models; pinning both keeps the files loadable by older
# runtimes too, whatever IR version the installed `onnx` package would default to.
OPSET = 17
IR_VERSION = 8


def test_image() -> np.ndarray:
    """The fixed 384x512 RGB test image (uint8, HWC); the Rust test computes the same formula."""
    y, x = np.mgrid[0:IMAGE_H, 0:IMAGE_W].astype(np.int64)
    r = (x * 7 + y * 3) % 256
    g = (x * y) % 256
    b = (x + 2 * y * y) % 256
    return np.stack([r, g, b], axis=-1).astype(np.uint8)


def bilinear(img: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """Half-pixel bilinear resize (``align_corners=False``, no antialiasing) of an HxWxC array."""
    in_h, in_w = img.shape[:2]

    def axis(out_n, in_n):
        src = np.clip((np.arange(out_n) + 0.5) * in_n / out_n - 0.5, 0, in_n - 1)
        i0 = np.floor(src).astype(np.int64)
        i1 = np.minimum(i0 + 1, in_n - 1)
        return i0, i1, src - i0

    y0, y1, ty = axis(out_h, in_h)
    x0, x1, tx = axis(out_w, in_w)
    ty = ty[:, None, None]
    tx = tx[None, :, None]
    top = img[y0][:, x0] * (1 - tx) + img[y0][:, x1] * tx
    bottom = img[y1][:, x0] * (1 - tx) + img[y1][:, x1] * tx
    return top * (1 - ty) + bottom * ty


def normalise(rgb_hwc: np.ndarray) -> np.ndarray:
    """uint8-range RGB (HWC, float) to ImageNet-normalised CHW."""
    return ((rgb_hwc / 255.0 - MEAN) / STD).transpose(2, 0, 1)


def save(model: onnx.ModelProto, path: pathlib.Path) -> None:
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    print(f"wrote {path} ({path.stat().st_size} bytes)")


def feature_weights():
    rng = np.random.default_rng(14)
    w1 = (rng.standard_normal((CHANNELS, 3, PATCH, PATCH)) / np.sqrt(3 * PATCH * PATCH)).astype(np.float32)
    b1 = (0.1 * rng.standard_normal(CHANNELS)).astype(np.float32)
    w2 = (rng.standard_normal((CHANNELS, CHANNELS)) / np.sqrt(CHANNELS)).astype(np.float32)
    b2 = (0.1 * rng.standard_normal(CHANNELS)).astype(np.float32)
    prefix = rng.standard_normal((1, PREFIX_TOKENS, CHANNELS)).astype(np.float32)
    return w1, b1, w2, b2, prefix


def feature_models(out: pathlib.Path) -> None:
    w1, b1, w2, b2, prefix = feature_weights()
    pixel_values = helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, [1, 3, "height", "width"])
    patch_embed = helper.make_node(
        "Conv", ["pixel_values", "w1", "b1"], ["embed"], kernel_shape=[PATCH, PATCH], strides=[PATCH, PATCH]
    )

    # Token layout: [1, C, h, w] -> [1, h*w, C], linear, tanh, then the CLS/register prefix.
    tokens_nodes = [
        patch_embed,
        helper.make_node("Reshape", ["embed", "flat_shape"], ["embed_flat"]),
        helper.make_node("Transpose", ["embed_flat"], ["tokens"], perm=[0, 2, 1]),
        helper.make_node("MatMul", ["tokens", "w2"], ["mixed"]),
        helper.make_node("Add", ["mixed", "b2"], ["biased"]),
        helper.make_node("Tanh", ["biased"], ["patch_tokens"]),
        helper.make_node("Concat", ["prefix", "patch_tokens"], ["last_hidden_state"], axis=1),
    ]
    tokens_graph = helper.make_graph(
        tokens_nodes,
        "tiny_vit_tokens",
        [pixel_values],
        [helper.make_tensor_value_info("last_hidden_state", TensorProto.FLOAT, [1, "tokens", CHANNELS])],
        initializer=[
            numpy_helper.from_array(w1, "w1"),
            numpy_helper.from_array(b1, "b1"),
            numpy_helper.from_array(np.array([1, CHANNELS, -1], dtype=np.int64), "flat_shape"),
            numpy_helper.from_array(w2, "w2"),
            numpy_helper.from_array(b2, "b2"),
            numpy_helper.from_array(prefix, "prefix"),
        ],
    )
    save(helper.make_model(tokens_graph, opset_imports=[helper.make_opsetid("", OPSET)]), out / "tiny_vit_tokens.onnx")

    # NCHW layout: the linear layer as a 1x1 Conv (weight[out, in] = w2[in, out]).
    nchw_nodes = [
        patch_embed,
        helper.make_node("Conv", ["embed", "w2c", "b2"], ["mixed"], kernel_shape=[1, 1]),
        helper.make_node("Tanh", ["mixed"], ["features"]),
    ]
    nchw_graph = helper.make_graph(
        nchw_nodes,
        "tiny_vit_nchw",
        [pixel_values],
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, [1, CHANNELS, "h", "w"])],
        initializer=[
            numpy_helper.from_array(w1, "w1"),
            numpy_helper.from_array(b1, "b1"),
            numpy_helper.from_array(np.ascontiguousarray(w2.T).reshape(CHANNELS, CHANNELS, 1, 1), "w2c"),
            numpy_helper.from_array(b2, "b2"),
        ],
    )
    save(helper.make_model(nchw_graph, opset_imports=[helper.make_opsetid("", OPSET)]), out / "tiny_vit_nchw.onnx")

    # Expected features for the test image, replicating Dinov2Extractor: 384x512 -> 378x504.
    h, w = IMAGE_H // PATCH, IMAGE_W // PATCH
    x = normalise(bilinear(test_image().astype(np.float64), h * PATCH, w * PATCH))
    patches = x.reshape(3, h, PATCH, w, PATCH).transpose(1, 3, 0, 2, 4).reshape(h, w, 3 * PATCH * PATCH)
    embed = patches @ w1.astype(np.float64).reshape(CHANNELS, -1).T + b1
    feats = np.tanh(embed @ w2.astype(np.float64) + b2)
    feats /= np.linalg.norm(feats, axis=-1, keepdims=True)
    path = out / "tiny_features_expected.bin"
    feats.astype("<f4").tofile(path)
    print(f"wrote {path} ({h}x{w}x{CHANNELS})")


def depth_model(out: pathlib.Path) -> None:
    rng = np.random.default_rng(1000)
    wd = (0.3 * rng.standard_normal((1, 3, 3, 3))).astype(np.float32)
    bd = np.array([1.0], dtype=np.float32)
    nodes = [
        helper.make_node("Conv", ["image", "wd", "bd"], ["conv"], kernel_shape=[3, 3], pads=[1, 1, 1, 1]),
        helper.make_node("Softplus", ["conv"], ["positive"]),
        helper.make_node("AveragePool", ["positive"], ["predicted_depth"], kernel_shape=[2, 2], strides=[2, 2]),
    ]
    graph = helper.make_graph(
        nodes,
        "tiny_depth",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, DEPTH_IN_H, DEPTH_IN_W])],
        [helper.make_tensor_value_info("predicted_depth", TensorProto.FLOAT, [1, 1, DEPTH_IN_H // 2, DEPTH_IN_W // 2])],
        initializer=[numpy_helper.from_array(wd, "wd"), numpy_helper.from_array(bd, "bd")],
    )
    save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)]), out / "tiny_depth.onnx")

    # Expected metric depth: 384x512 has the model's 3:4 aspect, so the letterbox is a plain resize
    # (scale 160/512 = 0.3125, no padding) and fx at the network input is 500 * 0.3125 px.
    x = normalise(bilinear(test_image().astype(np.float64), DEPTH_IN_H, DEPTH_IN_W))
    padded = np.pad(x, ((0, 0), (1, 1), (1, 1)))
    conv = np.full((DEPTH_IN_H, DEPTH_IN_W), float(bd[0]))
    for c in range(3):
        for ky in range(3):
            for kx in range(3):
                conv += float(wd[0, c, ky, kx]) * padded[c, ky : ky + DEPTH_IN_H, kx : kx + DEPTH_IN_W]
    positive = np.log1p(np.exp(conv))
    pred = positive.reshape(DEPTH_IN_H // 2, 2, DEPTH_IN_W // 2, 2).mean(axis=(1, 3))
    metric = pred * (FX_PX * DEPTH_IN_W / IMAGE_W) / CANONICAL_FOCAL_PX
    full = bilinear(metric[:, :, None], IMAGE_H, IMAGE_W)[:, :, 0]
    path = out / "tiny_depth_expected.bin"
    full[::8, ::8].astype("<f4").tofile(path)
    print(f"wrote {path} ({IMAGE_H // 8}x{IMAGE_W // 8}, every 8th pixel)")


def wrong_input_model(out: pathlib.Path) -> None:
    graph = helper.make_graph(
        [helper.make_node("Identity", ["vector"], ["same"])],
        "wrong_input",
        [helper.make_tensor_value_info("vector", TensorProto.FLOAT, [1, 10])],
        [helper.make_tensor_value_info("same", TensorProto.FLOAT, [1, 10])],
    )
    save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)]), out / "wrong_input.onnx")


def verify_with_onnxruntime(out: pathlib.Path) -> None:
    """Cross-checks the numpy references against ONNX Runtime, when it is installed."""
    try:
        import onnxruntime as ort
    except ImportError:
        print("onnxruntime not installed: skipping the cross-check")
        return
    h, w = IMAGE_H // PATCH, IMAGE_W // PATCH
    x = normalise(bilinear(test_image().astype(np.float64), h * PATCH, w * PATCH))[None].astype(np.float32)
    expected = np.fromfile(out / "tiny_features_expected.bin", dtype="<f4").reshape(h, w, CHANNELS)
    tokens = ort.InferenceSession(str(out / "tiny_vit_tokens.onnx")).run(None, {"pixel_values": x})[0]
    got = tokens[0, PREFIX_TOKENS:].reshape(h, w, CHANNELS)
    got /= np.linalg.norm(got, axis=-1, keepdims=True)
    nchw = ort.InferenceSession(str(out / "tiny_vit_nchw.onnx")).run(None, {"pixel_values": x})[0]
    got_nchw = nchw[0].transpose(1, 2, 0)
    got_nchw /= np.linalg.norm(got_nchw, axis=-1, keepdims=True)
    d = normalise(bilinear(test_image().astype(np.float64), DEPTH_IN_H, DEPTH_IN_W))[None].astype(np.float32)
    pred = ort.InferenceSession(str(out / "tiny_depth.onnx")).run(None, {"image": d})[0][0, 0]
    metric = pred * (FX_PX * DEPTH_IN_W / IMAGE_W) / CANONICAL_FOCAL_PX
    full = bilinear(metric[:, :, None].astype(np.float64), IMAGE_H, IMAGE_W)[::8, ::8, 0]
    expected_depth = np.fromfile(out / "tiny_depth_expected.bin", dtype="<f4").reshape(IMAGE_H // 8, IMAGE_W // 8)
    print(
        f"onnxruntime vs numpy, max |diff|: tokens {np.abs(got - expected).max():.2e}, nchw {np.abs(got_nchw - expected).max():.2e}, depth {np.abs(full - expected_depth).max():.2e}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("slam/tests/data/onnx"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    feature_models(args.out)
    depth_model(args.out)
    wrong_input_model(args.out)
    verify_with_onnxruntime(args.out)


if __name__ == "__main__":
    main()
