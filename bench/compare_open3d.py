#!/usr/bin/env python3
"""Compare Scout's tracker with Open3D's RGB-D odometry on the same sequences, in one run.

Install
-------
    pip install open3d-cpu numpy

Verified here with `open3d-cpu` 0.20.0 (the CPU-only wheel; the PyPI `open3d` wheel works the
same) and NumPy 2.4 on Python 3.11 / Debian 12. On a bare Debian the Open3D module also needs
the system library libusb: `apt-get install libusb-1.0-0` (otherwise `import open3d` fails with
"libusb-1.0.so.0: cannot open shared object file").

What it does
------------
For each sequence (a TUM-layout folder given with `--tum DIR`, or a generated one with
`--synth PRESET[:FRAMES]`, written first by `scout synth --preset PRESET --frames N --out DIR`):

1. Scout: `scout run --tum DIR --out EST --quiet`, timed (wall clock, including start-up and
   image decoding); its `... tracking X ms/frame` line gives the tracking time per frame.
2. Open3D: the same rgb/depth pairs (associations.txt if present, else rgb.txt and depth.txt
   associated by nearest timestamp within 0.02 s), intrinsics fx fy cx cy from calib.txt
   (Open3D has no distortion model, so k1 k2 p1 p2 k3 are ignored; Scout does undistort with
   them), depth scale 5000, `create_from_color_and_depth(..., convert_rgb_to_intensity=True)`,
   and `compute_rgbd_odometry(...)` with the hybrid (photometric + geometric) Jacobian, chained
   frame to frame. A failed call keeps the previous pose (counted as a failure). The time per
   frame is that of the `compute_rgbd_odometry` call alone (image decoding excluded, as in
   Scout's tracking time).
3. Both trajectories are evaluated by the same evaluator, `scout eval --gt groundtruth.txt
   --est EST` (SE(3) Umeyama alignment, evo's association; agrees with `evo_ape tum -a`); its
   `rmse` is the ATE reported.

Transform direction: `compute_rgbd_odometry(source, target, ...)` returns T with
p_target = T * p_source (source camera coordinates to target camera coordinates). With
source = the current frame i and target = the previous frame i-1, T is prev_from_curr, so
world_from_curr = world_from_prev @ T. `--check-direction` verifies this against ground truth:
it compares each estimated frame-to-frame motion with the ground truth's, for this composition
and for the inverted one. (ATE alone is no check: on a short, nearly straight path the inverted
trajectory is close to the true one rotated by 180 degrees, and the alignment hides that.)

Usage
-----
    cargo build --release -p scout-client --bin scout
    python3 bench/compare_open3d.py --tum tests/data/tum_fr1_desk_9 \\
        --synth static_xyz:300 --synth dynamic_walk:300 --synth static_halfsphere:300 \\
        --out open3d_comparison.md

Prints one line per sequence as it finishes, then a markdown table (also written to `--out`).
"""

from __future__ import annotations

import argparse
import bisect
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rotations import quat_xyzw

try:
    import open3d as o3d
except ImportError as error:  # pragma: no cover - depends on the machine
    sys.exit(
        f"compare_open3d.py: cannot import open3d ({error}); "
        "pip install open3d-cpu numpy (and apt-get install libusb-1.0-0 on a bare Debian)"
    )

MAX_ASSOC_DT_S = 0.02
DEPTH_SCALE = 5000.0


@dataclass
class Result:
    name: str
    frames: int
    scout_ate_m: float | None
    o3d_ate_m: float | None
    scout_ms: float | None
    o3d_ms: float
    scout_wall_s: float
    o3d_wall_s: float
    o3d_failures: int


# ---------------------------------------------------------------------------------------------
# Dataset reading


def data_lines(path: Path) -> list[list[str]]:
    """Non-comment, non-empty lines of a TUM text file, split on whitespace."""
    rows = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            rows.append(line.replace(",", " ").split())
    return rows


def associate(dataset: Path) -> list[tuple[float, Path, Path]]:
    """(rgb timestamp, rgb path, depth path) for every frame, in time order."""
    assoc = dataset / "associations.txt"
    if assoc.is_file():
        pairs = []
        for row in data_lines(assoc):
            # TUM's associate.py order: t_rgb rgb_file t_depth depth_file
            pairs.append((float(row[0]), dataset / row[1], dataset / row[3]))
        return sorted(pairs, key=lambda p: p[0])
    rgb = sorted((float(r[0]), r[1]) for r in data_lines(dataset / "rgb.txt"))
    depth = sorted((float(r[0]), r[1]) for r in data_lines(dataset / "depth.txt"))
    depth_t = [t for t, _ in depth]
    pairs = []
    for t, name in rgb:
        i = bisect.bisect_left(depth_t, t)
        best = min((j for j in (i - 1, i) if 0 <= j < len(depth)), key=lambda j: abs(depth_t[j] - t), default=None)
        if best is not None and abs(depth_t[best] - t) <= MAX_ASSOC_DT_S:
            pairs.append((t, dataset / name, dataset / depth[best][1]))
    return pairs


def read_calib(dataset: Path) -> tuple[float, float, float, float, list[float]]:
    path = dataset / "calib.txt"
    if not path.is_file():
        sys.exit(f"compare_open3d.py: {path} is missing (needs `fx fy cx cy [k1 k2 p1 p2 k3]`)")
    values = [float(v) for v in data_lines(path)[0]]
    return values[0], values[1], values[2], values[3], values[4:]


# ---------------------------------------------------------------------------------------------
# Scout


def run_scout(scout: Path, dataset: Path, est: Path, profile: str) -> tuple[float, float | None]:
    """Runs `scout run --profile PROFILE`; returns (wall seconds, tracking ms/frame if printed)."""
    start = time.perf_counter()
    proc = subprocess.run(
        [str(scout), "run", "--tum", str(dataset), "--out", str(est), "--quiet", "--profile", profile],
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        sys.exit(f"compare_open3d.py: scout run failed on {dataset}:\n{proc.stdout}{proc.stderr}")
    match = re.search(r"([0-9.]+)\s*ms/frame", proc.stdout)
    return wall, float(match.group(1)) if match else None


def scout_eval(scout: Path, gt: Path, est: Path) -> float | None:
    proc = subprocess.run(
        [str(scout), "eval", "--gt", str(gt), "--est", str(est)], capture_output=True, text=True
    )
    if proc.returncode != 0:
        print(f"  scout eval failed on {est}: {proc.stderr.strip()}", file=sys.stderr)
        return None
    match = re.search(r"^\s*rmse\s+([0-9.eE+-]+)", proc.stdout, re.MULTILINE)
    return float(match.group(1)) if match else None


def synthesize(scout: Path, preset: str, frames: int | None, work: Path) -> Path:
    out = work / (f"{preset}_{frames}" if frames else preset)
    if (out / "groundtruth.txt").is_file() and (out / "associations.txt").is_file():
        return out  # already generated in this work folder (deterministic generator)
    cmd = [str(scout), "synth", "--preset", preset, "--out", str(out)]
    if frames:
        cmd[4:4] = ["--frames", str(frames)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.exit(f"compare_open3d.py: scout synth failed:\n{proc.stdout}{proc.stderr}")
    return out


# ---------------------------------------------------------------------------------------------
# Open3D


def matrix_to_tum(t: float, m: np.ndarray) -> str:
    q = quat_xyzw(m[:3, :3])
    x, y, z = m[:3, 3]
    return f"{t:.6f} {x:.9f} {y:.9f} {z:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}"


def orthonormalize(m: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(m[:3, :3])
    r = u @ vt
    if np.linalg.det(r) < 0:
        u[:, -1] *= -1
        r = u @ vt
    out = m.copy()
    out[:3, :3] = r
    return out


def read_tum(path: Path) -> list[tuple[float, np.ndarray]]:
    out = []
    for row in data_lines(path):
        t, x, y, z, qx, qy, qz, qw = (float(v) for v in row[:8])
        m = np.eye(4)
        m[:3, :3] = [
            [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
            [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
            [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
        ]
        m[:3, 3] = [x, y, z]
        out.append((t, m))
    return sorted(out, key=lambda p: p[0])


def relative_motion_error(gt_path: Path, est_path: Path) -> float:
    """Mean translation error (m) of the frame-to-frame motions prev_from_curr against ground truth."""
    gt = read_tum(gt_path)
    gt_t = np.array([t for t, _ in gt])
    est = read_tum(est_path)

    def nearest(t):
        i = int(np.argmin(np.abs(gt_t - t)))
        return gt[i][1] if abs(gt_t[i] - t) <= MAX_ASSOC_DT_S else None

    errors = []
    for (t0, e0), (t1, e1) in zip(est, est[1:]):
        g0, g1 = nearest(t0), nearest(t1)
        if g0 is None or g1 is None:
            continue
        rel_est = np.linalg.inv(e0) @ e1
        rel_gt = np.linalg.inv(g0) @ g1
        errors.append(np.linalg.norm(rel_est[:3, 3] - rel_gt[:3, 3]))
    return float(np.mean(errors)) if errors else float("nan")


def run_open3d(
    dataset: Path, est: Path, depth_trunc: float, init_mode: str, invert: bool = False
) -> tuple[int, float, float, int]:
    """Chained frame-to-frame Open3D odometry; returns (frames, ms/frame, wall s, failures)."""
    pairs = associate(dataset)
    if not pairs:
        sys.exit(f"compare_open3d.py: no rgb/depth pairs in {dataset}")
    fx, fy, cx, cy, _distortion = read_calib(dataset)  # Open3D's pinhole model: distortion ignored
    first = o3d.io.read_image(str(pairs[0][1]))
    height, width = np.asarray(first).shape[:2]
    intrinsic = o3d.camera.PinholeCameraIntrinsic(width, height, fx, fy, cx, cy)
    option = o3d.pipelines.odometry.OdometryOption(
        iteration_number_per_pyramid_level=o3d.utility.IntVector([20, 10, 5]),
        depth_diff_max=0.07,
        depth_min=0.0,
        depth_max=depth_trunc,
    )
    jacobian = o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm()

    def load(pair):
        color = o3d.io.read_image(str(pair[1]))
        depth = o3d.io.read_image(str(pair[2]))
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            color, depth, depth_scale=DEPTH_SCALE, depth_trunc=depth_trunc, convert_rgb_to_intensity=True
        )

    wall_start = time.perf_counter()
    world_from_camera = np.eye(4)
    poses = [(pairs[0][0], world_from_camera.copy())]
    previous = load(pairs[0])
    prev_from_curr_last = np.eye(4)
    failures = 0
    odometry_s = 0.0
    for pair in pairs[1:]:
        current = load(pair)
        init = prev_from_curr_last if init_mode == "velocity" else np.eye(4)
        start = time.perf_counter()
        # source = current frame, target = previous frame: T maps current-camera points into the
        # previous camera's coordinates, i.e. T = prev_from_curr.
        success, transform, _info = o3d.pipelines.odometry.compute_rgbd_odometry(
            current, previous, intrinsic, init, jacobian, option
        )
        odometry_s += time.perf_counter() - start
        if success:
            prev_from_curr = np.asarray(transform)
            if invert:  # only for checking the direction: the wrong composition
                prev_from_curr = np.linalg.inv(prev_from_curr)
            world_from_camera = orthonormalize(world_from_camera @ prev_from_curr)
            prev_from_curr_last = prev_from_curr
        else:
            failures += 1  # keep the previous pose (zero motion for this frame)
            prev_from_curr_last = np.eye(4)
        poses.append((pair[0], world_from_camera.copy()))
        previous = current
    wall = time.perf_counter() - wall_start
    est.write_text("".join(matrix_to_tum(t, m) + "\n" for t, m in poses))
    steps = max(len(pairs) - 1, 1)
    return len(pairs), 1000.0 * odometry_s / steps, wall, failures


# ---------------------------------------------------------------------------------------------


def fmt(value: float | None, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def table(results: list[Result]) -> str:
    lines = [
        "| sequence | frames | Scout ATE (m) | Open3D ATE (m) | Scout ms/frame | Open3D ms/frame "
        "| Scout wall (s) | Open3D wall (s) | Open3D failures | better ATE |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in results:
        if r.scout_ate_m is None or r.o3d_ate_m is None:
            winner = "n/a"
        elif abs(r.scout_ate_m - r.o3d_ate_m) < 1e-6:
            winner = "tie"
        else:
            winner = "Scout" if r.scout_ate_m < r.o3d_ate_m else "Open3D"
            ratio = max(r.scout_ate_m, r.o3d_ate_m) / max(min(r.scout_ate_m, r.o3d_ate_m), 1e-12)
            winner += f" ({ratio:.1f}x)"
        lines.append(
            f"| {r.name} | {r.frames} | {fmt(r.scout_ate_m, '.4f')} | {fmt(r.o3d_ate_m, '.4f')} "
            f"| {fmt(r.scout_ms, '.1f')} | {r.o3d_ms:.1f} | {r.scout_wall_s:.2f} | {r.o3d_wall_s:.2f} "
            f"| {r.o3d_failures} | {winner} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scout", type=Path, default=Path("target/release/scout"), help="the scout binary")
    parser.add_argument("--tum", type=Path, action="append", default=[], help="TUM-layout dataset folder (repeatable)")
    parser.add_argument(
        "--synth", action="append", default=[], metavar="PRESET[:FRAMES]", help="generated sequence (repeatable)"
    )
    parser.add_argument("--out", type=Path, help="also write the markdown table here")
    parser.add_argument(
        "--profile",
        choices=["scout", "fast"],
        default="scout",
        help="Scout pipeline: scout (SCOUT-SLAM, the default) or fast (the odometry)",
    )
    parser.add_argument("--work-dir", type=Path, help="where synthetic sequences and estimates go (default: a temp dir)")
    parser.add_argument("--keep", action="store_true", help="keep the temporary work dir")
    parser.add_argument("--depth-trunc", type=float, default=5.0, help="Open3D depth truncation, metres (default 5)")
    parser.add_argument(
        "--o3d-init",
        choices=["identity", "velocity"],
        default="identity",
        help="Open3D initial guess: identity (Open3D's examples) or the previous relative motion",
    )
    parser.add_argument(
        "--check-direction",
        action="store_true",
        help="also run Open3D with the inverted transform and compare both frame-to-frame motions with ground truth",
    )
    args = parser.parse_args()
    if not args.tum and not args.synth:
        parser.error("give at least one --tum DIR or --synth PRESET[:FRAMES]")
    scout = args.scout.resolve()
    if not scout.is_file():
        sys.exit(f"compare_open3d.py: no scout binary at {scout} (cargo build --release -p scout-client --bin scout)")

    temp = None
    if args.work_dir:
        work = args.work_dir.resolve()
        work.mkdir(parents=True, exist_ok=True)
    else:
        temp = tempfile.mkdtemp(prefix="scout-o3d-")
        work = Path(temp)

    sequences: list[tuple[str, Path]] = [(d.resolve().name, d.resolve()) for d in args.tum]
    for spec in args.synth:
        preset, _, frames = spec.partition(":")
        n = int(frames) if frames else None
        print(f"generating {spec} ...", flush=True)
        sequences.append((spec, synthesize(scout, preset, n, work)))

    print(f"open3d {o3d.__version__}, numpy {np.__version__}, {os.cpu_count()} CPUs; Open3D init: {args.o3d_init}")
    results = []
    for index, (name, dataset) in enumerate(sequences):
        gt = dataset / "groundtruth.txt"
        stem = f"{index}_{re.sub(r'[^A-Za-z0-9_.-]', '_', name)}"
        scout_est = work / f"{stem}.scout.txt"
        o3d_est = work / f"{stem}.open3d.txt"
        scout_wall, scout_ms = run_scout(scout, dataset, scout_est, args.profile)
        frames, o3d_ms, o3d_wall, failures = run_open3d(dataset, o3d_est, args.depth_trunc, args.o3d_init)
        result = Result(
            name=name,
            frames=frames,
            scout_ate_m=scout_eval(scout, gt, scout_est),
            o3d_ate_m=scout_eval(scout, gt, o3d_est),
            scout_ms=scout_ms,
            o3d_ms=o3d_ms,
            scout_wall_s=scout_wall,
            o3d_wall_s=o3d_wall,
            o3d_failures=failures,
        )
        results.append(result)
        print(
            f"{name}: {frames} frames; Scout ATE {fmt(result.scout_ate_m, '.4f')} m, {fmt(scout_ms, '.1f')} ms/frame; "
            f"Open3D ATE {fmt(result.o3d_ate_m, '.4f')} m, {o3d_ms:.1f} ms/frame, {failures} failures",
            flush=True,
        )
        if args.check_direction:
            inv_est = work / f"{stem}.open3d_inverted.txt"
            run_open3d(dataset, inv_est, args.depth_trunc, args.o3d_init, invert=True)
            ok, bad = relative_motion_error(gt, o3d_est), relative_motion_error(gt, inv_est)
            print(
                f"  direction check: mean frame-to-frame translation error {1000 * ok:.2f} mm as composed, "
                f"{1000 * bad:.2f} mm inverted (ATE {fmt(scout_eval(scout, gt, inv_est), '.4f')} m) -> "
                + ("direction OK" if ok < bad else "DIRECTION WRONG?")
            )

    text = table(results)
    print()
    print(text, end="")
    print(
        "\nATE: `scout eval` RMSE after SE(3) Umeyama alignment (same evaluator for both). ms/frame: tracking "
        "only (Scout's own report; Open3D's compute_rgbd_odometry call). Wall: whole run incl. image I/O "
        "(Scout's includes process start-up). Open3D ignores lens distortion; Scout undistorts."
    )
    if args.out:
        args.out.write_text(text)
        print(f"table written to {args.out}")
    if temp and not args.keep:
        shutil.rmtree(temp, ignore_errors=True)
    elif temp:
        print(f"work dir kept: {work}")


if __name__ == "__main__":
    main()
