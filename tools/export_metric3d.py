#!/usr/bin/env python3
"""Exports Metric3D v2 (ViT-S by default) to ONNX as Scout's monocular metric depth prior.

Run this once on a machine that has PyTorch and can download (or already has) the weights; Scout
itself never downloads weights. It was written for, but could not be run in, Scout's build
environment (no torch, no network access to torch hub), so treat the first run as a test: the
script checks its own export with ONNX Runtime when ``onnxruntime`` is installed.

    pip install torch onnx onnxruntime timm mmengine   # Metric3D's hub code imports the last two
    python3 tools/export_metric3d.py --out metric3d_vit_small.onnx

Contract of the ONNX file (what ``MetricDepthModel`` in ``slam/src/onnx/depth.rs`` expects):

* input ``image``: ``[1, 3, 616, 1064]`` float32 RGB, ImageNet mean/std normalised (Metric3D's
  mean 123.675/116.28/103.53 and std 58.395/57.12/57.375 on 0-255 values are the same numbers).
  The size is static: Metric3D's ViT models are trained and run at 616x1064, and Scout reads it from
  the file. Scout resizes each frame keeping its aspect ratio and pads the rest with the mean colour,
  as Metric3D's own demo does.
* output ``predicted_depth``: ``[1, 1, 616, 1064]`` float32 *canonical* depth: the depth the scene
  would have if seen by a camera with a focal length of 1000 px. Scout converts it to metres with
  ``depth_m = predicted_depth * fx_input / 1000``, where ``fx_input`` is the focal length in pixels
  at the network input (the frame's fx times the resize factor), crops the padding and resizes it
  back to the processing size. Keep the canonical focal length at 1000 in Scout's config for this
  export (``canonical_focal_px``).

Metric3D's confidence and normal outputs are left out: Scout does not use them.
"""

import argparse
import inspect
import sys

import torch

INPUT_HEIGHT, INPUT_WIDTH = 616, 1064
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


class CanonicalDepth(torch.nn.Module):
    """Metric3D's canonical-camera depth for an already normalised and padded image."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(self, image):
        depth, _confidence, _extra = self.model.inference({"input": image})
        return depth


def main():
    parser = argparse.ArgumentParser(description="Export Metric3D v2 canonical depth to ONNX for Scout.")
    parser.add_argument("--out", default="metric3d_vit_small.onnx", help="output ONNX file")
    parser.add_argument("--hub-repo", default="yvanyin/metric3d", help="torch hub repository")
    parser.add_argument(
        "--hub-model", default="metric3d_vit_small", help="torch hub entry point (metric3d_vit_small/large/giant2)"
    )
    args = parser.parse_args()

    model = torch.hub.load(args.hub_repo, args.hub_model, pretrain=True).eval()
    wrapper = CanonicalDepth(model).eval()
    generator = torch.Generator().manual_seed(0)
    rgb = torch.rand(1, 3, INPUT_HEIGHT, INPUT_WIDTH, generator=generator)
    sample = (rgb - torch.tensor(MEAN).view(1, 3, 1, 1)) / torch.tensor(STD).view(1, 3, 1, 1)

    kwargs = {
        "input_names": ["image"],
        "output_names": ["predicted_depth"],
        "opset_version": 17,
        "do_constant_folding": True,
    }
    # torch >= 2.9 defaults to the dynamo exporter; this export was laid out for the TorchScript one.
    if "dynamo" in inspect.signature(torch.onnx.export).parameters:
        kwargs["dynamo"] = False
    with torch.no_grad():
        torch.onnx.export(wrapper, (sample,), args.out, **kwargs)
        expected = wrapper(sample).numpy()
    print(f"wrote {args.out}")

    try:
        import onnxruntime
    except ImportError:
        print("onnxruntime not installed: skipping the check of the exported file")
        return
    session = onnxruntime.InferenceSession(args.out, providers=["CPUExecutionProvider"])
    (depth,) = session.run(None, {"image": sample.numpy()})
    if depth.shape != (1, 1, INPUT_HEIGHT, INPUT_WIDTH):
        sys.exit(f"ONNX output has shape {depth.shape}, expected (1, 1, {INPUT_HEIGHT}, {INPUT_WIDTH})")
    relative = float(abs(depth - expected).max() / max(float(abs(expected).max()), 1e-6))
    print(f"max |ONNX - torch| / max depth: {relative:.2e}")
    if relative > 1e-3:
        sys.exit("the ONNX file does not match the torch model")


if __name__ == "__main__":
    main()
