#!/usr/bin/env python3
"""Generate the evo agreement fixtures for scout-slam's ATE (slam/tests/data/evo/).

What it does
------------
1. Writes a ground-truth TUM trajectory `gt.txt`: 200 poses at 30 Hz along a smooth, hand-held-like
   path (sums of slow sinusoids in position and roll/pitch/yaw), Unix-time stamps like TUM's.
2. Writes three estimates, each a different test of evo's conventions:
   - `est_rigid.txt`: the same stamps (with sub-millisecond jitter), the GT moved by a fixed rigid
     offset, plus ~5 mm position noise and small rotation noise. Same length as GT.
   - `est_scaled.txt`: the GT scaled by 0.5 and moved by another rigid offset, with noise; stamps
     jittered by up to ~12 ms (so some fall outside evo's 0.01 s window), 10 poses dropped and 25
     extra poses added near other poses, so it is LONGER than GT: evo then iterates the GT stamps
     (the shorter/longer swap) and several GT stamps compete for the same estimate.
   - `est_short.txt`: every third pose of `est_scaled.txt`, so it is SHORTER than GT and evo
     iterates the estimate.
3. Runs the real CLI, `evo_ape tum gt.txt EST.txt [-a [-s]] --save_results R.zip`, for every
   estimate in three modes (no alignment, `-a` = SE(3) Umeyama, `-a -s` = Sim(3) Umeyama), reads
   the statistics back from the result archives, and writes `expected.txt` with evo's version and
   one line per (estimate, mode): matched pose count, RMSE, mean, median, std, min, max (metres)
   and the alignment scale.

The Rust test `eval::ate::tests::agrees_with_evo_on_fixtures` reads these files and requires
agreement to 1e-6 m.

Usage
-----
    pip install evo numpy
    python3 bench/evo_reference.py            # writes slam/tests/data/evo/

Deterministic (fixed NumPy seed) and re-runnable: running it again rewrites identical trajectory
files; expected.txt changes only if evo's numbers change.
"""

import importlib.metadata
import io
import json
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from rotations import quat_xyzw

SEED = 20240531
RATE_HZ = 30.0
NUM_POSES = 200
T0 = 1305031453.0
OUT_DIR = Path(__file__).resolve().parent.parent / "slam" / "tests" / "data" / "evo"
MODES = {"none": [], "se3": ["-a"], "sim3": ["-a", "-s"]}


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def small_rotation(rng, sigma_rad):
    """exp of a Gaussian rotation vector (Rodrigues)."""
    w = rng.normal(0.0, sigma_rad, 3)
    th = np.linalg.norm(w)
    if th < 1e-15:
        return np.eye(3)
    k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / th
    return np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k


def gt_pose(t):
    """Smooth hand-held-like motion: slow drift plus a few incommensurate oscillations."""
    p = np.array(
        [
            1.2 + 0.35 * np.sin(0.6 * t) + 0.05 * np.sin(2.3 * t + 0.4),
            -0.1 + 0.25 * np.sin(0.45 * t + 1.0) + 0.03 * np.sin(3.1 * t),
            1.6 + 0.10 * np.sin(0.8 * t + 2.0) + 0.02 * np.cos(2.7 * t),
        ]
    )
    roll = 0.15 * np.sin(0.7 * t) + 0.02 * np.sin(4.0 * t)
    pitch = -0.4 + 0.2 * np.sin(0.5 * t + 0.3)
    yaw = 0.8 + 0.6 * np.sin(0.35 * t + 0.7)
    r = rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)
    return r, p


def write_tum(path, rows):
    with open(path, "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for t, r, p in rows:
            q = quat_xyzw(r)
            f.write(
                f"{t:.6f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n"
            )


def main():
    rng = np.random.default_rng(SEED)
    OUT_DIR.mkdir(parents=True, exist_ok=True)

    stamps = T0 + np.arange(NUM_POSES) / RATE_HZ
    gt = [(t, *gt_pose(t - T0)) for t in stamps]
    write_tum(OUT_DIR / "gt.txt", gt)

    # est_rigid: est = offset * gt (+ noise); the offset is what SE(3) alignment removes.
    off_r = rot_z(0.9) @ rot_x(-0.3)
    off_t = np.array([0.5, -2.0, 0.3])
    rigid = []
    for t, r, p in gt:
        jitter = rng.uniform(-0.0008, 0.0008)
        noisy_p = p + rng.normal(0.0, 0.005, 3)
        noisy_r = small_rotation(rng, 0.003) @ r
        rigid.append((t + jitter, off_r @ noisy_r, off_r @ noisy_p + off_t))
    write_tum(OUT_DIR / "est_rigid.txt", rigid)

    # est_scaled: est = s * off2 * gt (+ noise), messy stamps.
    off2_r = rot_y(-1.1) @ rot_z(0.4)
    off2_t = np.array([-0.2, 0.7, 1.5])
    scale = 0.5
    dropped = set(rng.choice(NUM_POSES, size=10, replace=False).tolist())
    scaled = []

    def est_at(t_true, t_stamp):
        r, p = gt_pose(t_true - T0)
        noisy_p = p + rng.normal(0.0, 0.008, 3)
        noisy_r = small_rotation(rng, 0.004) @ r
        return (t_stamp, off2_r @ noisy_r, scale * (off2_r @ noisy_p) + off2_t)

    for i, t in enumerate(stamps):
        if i in dropped:
            continue
        # Mostly a few ms of jitter, sometimes past the 10 ms window.
        jitter = rng.uniform(-0.012, 0.012) if rng.uniform() < 0.15 else rng.uniform(-0.004, 0.004)
        scaled.append(est_at(t, t + jitter))
    for i in rng.choice(NUM_POSES, size=25, replace=False):
        # An extra pose 2-9 ms from a GT stamp: it competes with that stamp's own estimate.
        d = rng.uniform(0.002, 0.009) * (1 if rng.uniform() < 0.5 else -1)
        scaled.append(est_at(stamps[i] + d, stamps[i] + d))
    scaled.sort(key=lambda row: row[0])
    write_tum(OUT_DIR / "est_scaled.txt", scaled)
    write_tum(OUT_DIR / "est_short.txt", scaled[::3])

    evo_version = importlib.metadata.version("evo")

    lines = [
        "# Written by bench/evo_reference.py: evo_ape's APE (translation part) on these fixtures.",
        f"evo_version {evo_version}",
        "# case mode matched rmse_m mean_m median_m std_m min_m max_m scale",
    ]
    with tempfile.TemporaryDirectory() as tmp:
        for case in ["est_rigid", "est_scaled", "est_short"]:
            for mode, flags in MODES.items():
                zip_path = Path(tmp) / f"{case}_{mode}.zip"
                cmd = ["evo_ape", "tum", str(OUT_DIR / "gt.txt"), str(OUT_DIR / f"{case}.txt"), *flags,
                       "--save_results", str(zip_path), "--no_warnings"]
                subprocess.run(cmd, check=True, capture_output=True)
                with zipfile.ZipFile(zip_path) as z:
                    stats = json.loads(z.read("stats.json"))
                    names = z.namelist()
                    errors = np.load(io.BytesIO(z.read("error_array.npy")))
                    s = 1.0
                    if "alignment_transformation_sim3.npy" in names:
                        m = np.load(io.BytesIO(z.read("alignment_transformation_sim3.npy")))
                        s = float(np.cbrt(np.linalg.det(m[:3, :3])))
                lines.append(
                    f"{case} {mode} {len(errors)} {stats['rmse']:.12f} {stats['mean']:.12f} "
                    f"{stats['median']:.12f} {stats['std']:.12f} {stats['min']:.12f} {stats['max']:.12f} {s:.12f}"
                )
    (OUT_DIR / "expected.txt").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
