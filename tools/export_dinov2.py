#!/usr/bin/env python3
"""Exports DINOv2 ViT-S/14 with registers (or a FiT3D fine-tuned checkpoint) to ONNX for Scout.

Run this once on a machine that has PyTorch and can download (or already has) the weights; Scout
itself never downloads weights. It was written for, but could not be run in, Scout's build
environment (no torch, no network access to torch hub), so treat the first run as a test: the
script checks its own export with ONNX Runtime when ``onnxruntime`` is installed.

    pip install torch onnx onnxruntime
    python3 tools/export_dinov2.py --out dinov2_vits14_reg.onnx
    # FiT3D fine-tuned weights (the WildGS-SLAM / SCOUT features), loaded into the same network:
    python3 tools/export_dinov2.py --checkpoint dinov2_reg_small_fine.pth --out fit3d_vits14_reg.onnx

Contract of the ONNX file (what ``Dinov2Extractor`` in ``slam/src/features/dinov2.rs`` expects):

* input ``pixel_values``: ``[1, 3, H, W]`` float32 RGB, ImageNet mean/std normalised, H and W
  multiples of 14. Scout resizes its 384x512 processing frames to 378x504.
* output ``patch_tokens``: ``[1, (H/14)*(W/14), 384]`` float32, the last layer's patch tokens after
  the final LayerNorm (DINOv2's ``x_norm_patchtokens``), row-major over the patch grid. The CLS and
  register tokens are dropped here; Scout L2-normalises each token.

Height and width are dynamic axes by default. DINOv2 interpolates its 37x37 positional embedding
to the patch grid at run time; upstream does that with an *antialiased* bicubic resize, which ONNX
opset 17 cannot express, so the dynamic export replaces it with plain bicubic (the difference is in
the positional embedding only; the script prints how far the export is from the original model).
``--fixed-size 378x504`` instead bakes the exact upstream embedding for one size and exports
static axes: use it when you only ever run at that size (Scout's default) and want bit-faithful
features.
"""

import argparse
import inspect
import math
import sys
import types

import torch
import torch.nn.functional as F

PATCH = 14
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


def parse_size(text: str):
    try:
        height, width = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH, got {text!r}")
    if height % PATCH or width % PATCH or height <= 0 or width <= 0:
        raise argparse.ArgumentTypeError(f"{text}: both sides must be positive multiples of {PATCH}")
    return height, width


def load_backbone(args) -> torch.nn.Module:
    # With a checkpoint the hub's own weights are not needed: build the bare network.
    kwargs = {"pretrained": False} if args.checkpoint else {}
    model = torch.hub.load(args.hub_repo, args.hub_model, **kwargs)
    if args.checkpoint:
        state = torch.load(args.checkpoint, map_location="cpu")
        # Checkpoints wrap the weights in various ways; unwrap the common ones.
        for key in ("state_dict", "model", "teacher"):
            if isinstance(state, dict) and key in state and isinstance(state[key], dict):
                state = state[key]
        prefixes = ("module.", "backbone.", "model.")
        cleaned = {}
        for name, value in state.items():
            for prefix in prefixes:
                name = name.removeprefix(prefix)
            cleaned[name] = value
        # As strict as `strict=True` (a checkpoint for another architecture must stop the export),
        # but with a message that says what is wrong.
        missing, unexpected = model.load_state_dict(cleaned, strict=False)
        if missing or unexpected:
            sys.exit(
                f"checkpoint {args.checkpoint} does not fit {args.hub_repo}:{args.hub_model}: "
                f"missing {missing[:5]}..., unexpected {unexpected[:5]}... "
                "(a timm-format checkpoint needs its keys renamed to facebookresearch/dinov2's)"
            )
    return model.eval()


def plain_bicubic_pos_encoding(self, x, height_px, width_px):
    """DINOv2's ``interpolate_pos_encoding`` without antialiasing, traceable with dynamic sizes.

    DINOv2 calls this as ``(x, w, h)`` with ``w`` the image *height* (it unpacks ``B, nc, w, h``);
    the parameters are named for what they hold.
    """
    pos = self.pos_embed.float()
    class_pos, patch_pos = pos[:, :1], pos[:, 1:]
    side = int(math.sqrt(patch_pos.shape[1]))
    dim = pos.shape[-1]
    grid = patch_pos.reshape(1, side, side, dim).permute(0, 3, 1, 2)
    # `size` (not `scale_factor`) so the traced graph computes the grid from the input shape.
    grid = F.interpolate(grid, size=(height_px // self.patch_size, width_px // self.patch_size), mode="bicubic")
    return torch.cat([class_pos, grid.permute(0, 2, 3, 1).reshape(1, -1, dim)], dim=1).to(x.dtype)


def fixed_pos_encoding(model, height: int, width: int):
    """Replaces the embedding interpolation with its exact upstream result for one input size."""
    with torch.no_grad():
        tokens = torch.zeros(1, 1 + (height // PATCH) * (width // PATCH), model.embed_dim)
        table = model.interpolate_pos_encoding(tokens, height, width).detach().clone()

    def constant(self, x, height_px, width_px):
        return table.to(x.dtype)

    return constant


class PatchTokens(torch.nn.Module):
    """The backbone's last-layer, LayerNorm-ed patch tokens ``[1, h*w, C]``."""

    def __init__(self, backbone: torch.nn.Module):
        super().__init__()
        self.backbone = backbone

    def forward(self, pixel_values):
        features = self.backbone.forward_features(pixel_values)
        if isinstance(features, dict):  # facebookresearch/dinov2
            return features["x_norm_patchtokens"]
        # timm-style backbones return all tokens; the prefix (CLS + registers) comes first.
        return features[:, getattr(self.backbone, "num_prefix_tokens", 1) :]


def export(wrapper, args, sample):
    kwargs = {
        "input_names": ["pixel_values"],
        "output_names": ["patch_tokens"],
        "opset_version": 17,
        "do_constant_folding": True,
    }
    if args.fixed_size is None:
        kwargs["dynamic_axes"] = {"pixel_values": {2: "height", 3: "width"}, "patch_tokens": {1: "patches"}}
    # torch >= 2.9 defaults to the dynamo exporter; `dynamic_axes` belongs to the TorchScript one.
    if "dynamo" in inspect.signature(torch.onnx.export).parameters:
        kwargs["dynamo"] = False
    torch.onnx.export(wrapper, (sample,), args.out, **kwargs)
    print(f"wrote {args.out}")


def random_image(height, width, seed):
    generator = torch.Generator().manual_seed(seed)
    rgb = torch.rand(1, 3, height, width, generator=generator)
    return (rgb - torch.tensor(MEAN).view(1, 3, 1, 1)) / torch.tensor(STD).view(1, 3, 1, 1)


def verify(wrapper, reference, args, sizes):
    """Runs the ONNX file with ONNX Runtime and compares it with the exported module (must agree
    to float tolerance) and with the unmodified model (informational: the positional embedding)."""
    try:
        import onnxruntime
    except ImportError:
        print("onnxruntime not installed: skipping the check of the exported file")
        return
    session = onnxruntime.InferenceSession(args.out, providers=["CPUExecutionProvider"])
    for height, width in sizes:
        image = random_image(height, width, seed=height * 1000 + width)
        (onnx_tokens,) = session.run(None, {"pixel_values": image.numpy()})
        with torch.no_grad():
            exported = wrapper(image).numpy()
            original = reference(image).numpy()
        expected_shape = (1, (height // PATCH) * (width // PATCH), exported.shape[-1])
        if onnx_tokens.shape != expected_shape:
            sys.exit(f"{height}x{width}: ONNX output {onnx_tokens.shape}, expected {expected_shape}")
        diff = float(abs(onnx_tokens - exported).max())

        def cosine(a, b):
            a = a / (abs(a) ** 2).sum(-1, keepdims=True) ** 0.5
            b = b / (abs(b) ** 2).sum(-1, keepdims=True) ** 0.5
            return float((a * b).sum(-1).mean())

        print(
            f"{height}x{width}: shape {onnx_tokens.shape}, max |ONNX - torch| {diff:.2e}, "
            f"mean cosine to the unmodified model {cosine(onnx_tokens, original):.5f}"
        )
        if diff > 1e-3 * max(1.0, float(abs(exported).max())):
            sys.exit(f"{height}x{width}: the ONNX file does not match the torch module (was a size traced in?)")


def main():
    parser = argparse.ArgumentParser(description="Export DINOv2 ViT-S/14-reg patch tokens to ONNX for Scout.")
    parser.add_argument("--out", default="dinov2_vits14_reg.onnx", help="output ONNX file")
    parser.add_argument("--hub-repo", default="facebookresearch/dinov2", help="torch hub repository")
    parser.add_argument("--hub-model", default="dinov2_vits14_reg", help="torch hub entry point")
    parser.add_argument("--checkpoint", help="a state dict (e.g. FiT3D's dinov2_reg_small_fine) to load instead")
    parser.add_argument(
        "--fixed-size", type=parse_size, help="HEIGHTxWIDTH: static axes and the exact upstream positional embedding"
    )
    args = parser.parse_args()

    backbone = load_backbone(args)
    reference = PatchTokens(backbone)
    export_backbone = load_backbone(args)
    if hasattr(export_backbone, "interpolate_pos_encoding"):
        if args.fixed_size:
            patch = fixed_pos_encoding(export_backbone, *args.fixed_size)
        else:
            patch = plain_bicubic_pos_encoding
        export_backbone.interpolate_pos_encoding = types.MethodType(patch, export_backbone)
    wrapper = PatchTokens(export_backbone).eval()

    height, width = args.fixed_size or (378, 504)
    export(wrapper, args, random_image(height, width, seed=0))
    # A second size proves the dynamic axes really are dynamic.
    verify(wrapper, reference, args, [(height, width)] if args.fixed_size else [(378, 504), (224, 322)])


if __name__ == "__main__":
    main()
