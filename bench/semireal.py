#!/usr/bin/env python3
"""Semi-real dynamic RGB-D sequences: real 7-Scenes frames with composited 3-D movers.

Install
-------
    pip install numpy pillow

What it does
------------
Reads a range of real frames of the 7-Scenes "heads" data (colour JPEG 640x480, 16-bit depth in
millimetres, camera-to-world 4x4 pose per frame, fx = fy = 585, cx = 320, cy = 240) from the
public repository andyzeng/tsdf-fusion-python (a bare git mirror or a checkout with `data/`),
composites moving "figures" into it and writes the result in the TUM layout that `scout synth`
writes, so every Scout tool (`scout run`, `scout eval`, bench/compare_open3d.py) reads it:

    rgb/<t>.png  depth/<t>.png (16-bit, metres x 5000, 0 = missing)  rgb.txt  depth.txt
    associations.txt  groundtruth.txt (camera-to-world, qw >= 0)  calib.txt (fx fy cx cy)
    masks/<t>.png (255 where a mover is seen)  static/rgb/<t>.png  static/depth/<t>.png
    semireal.json (the parameters, the scale chosen and the coverage per frame)

`<t>` is 1305031453 + i/30 s with six decimals for the i-th output frame (30 Hz).

Each mover is a figure of three oriented boxes (legs, torso, head) whose size is set from the
scene's median depth and then calibrated so that a mover covers roughly 20-45 % of the view when
it is near, and never more than `--coverage-max` on average over the frames where it is seen.
Movers follow looping scripts in world coordinates, laid out in front of the mean camera position
along the mean viewing direction: `walk` (across the view and back), `stop_turn` (walks in,
stops, turns round to face the camera and away, walks out), `toward` (walks in at the back,
turns to the camera, walks toward it, stops, turns and walks away and out); `mix` gives the
movers these in turn. Every pixel is ray-cast against the boxes with the real pose and
intrinsics (slab test, numpy); a mover pixel is drawn only in front of the real surface (mover
depth < real depth - 1 cm, or real depth missing). Faces are textured with crops of real colour
frames from another part of frames 300-999 (fixed per mover, moving rigidly with the box) and
Lambert-shaded; mover depth gets Kinect-like noise (sigma = 1.5 mm * z^2), is quantised to
1/5000 m, and drops out at random on the silhouette edges. Everything is deterministic from
`--seed`. `--movers 0` writes the real static sequence (masks all zero).

Frames 0-299 are reserved for acceptance tests and are refused; frames are read at run time and
written only to the folder given (never inside this repository). The 7-Scenes data is under a
non-commercial licence: so is every sequence written from it.

Usage
-----
    python3 bench/semireal.py --frames 300:600 --movers 2 --scenario walk --out /tmp/semi_walk
    python3 bench/semireal.py --frames 600:900 --movers 3 --scenario mix --size 320x240 \\
        --out /tmp/semi_mix_320
    python3 bench/semireal.py --frames 300:600 --movers 0 --out /tmp/sevenscenes_static
"""

from __future__ import annotations

import argparse
import io
import json
import math
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from rotations import quat_xyzw

DEFAULT_MIRROR = Path("/work/.mirror/andyzeng+tsdf-fusion-python/repo")
FIRST_ALLOWED_FRAME = 300  # frames 0-299 are reserved for acceptance tests
LAST_FRAME_END = 1000  # the data holds frame-000000 .. frame-000999
FX, FY, CX, CY = 585.0, 585.0, 320.0, 240.0
FULL_W, FULL_H = 640, 480
DEPTH_SCALE = 5000.0  # PNG units per metre in the TUM layout
T0 = 1305031453.0
FPS = 30.0
NEAR = 0.05  # metres: nearer box hits are ignored (camera inside or touching a box)
OCCLUSION_MARGIN = 0.01  # a mover is drawn where it is this much in front of the real surface
EDGE_DROPOUT = 0.35  # probability that a silhouette-edge pixel loses its depth
SCENARIOS = ("walk", "stop_turn", "toward")
REPO_ROOT = Path(__file__).resolve().parent.parent


def die(message: str) -> None:
    sys.exit(f"semireal.py: {message}")


# ---------------------------------------------------------------------------------------------
# Reading 7-Scenes frames


def check_frame(index: int) -> None:
    """Refuses the reserved frames (and any outside the data)."""
    if index < FIRST_ALLOWED_FRAME:
        die(f"frame {index} refused: frames 0-{FIRST_ALLOWED_FRAME - 1} are reserved for acceptance tests; "
            f"use frames {FIRST_ALLOWED_FRAME}-{LAST_FRAME_END - 1}")
    if index >= LAST_FRAME_END:
        die(f"frame {index} does not exist (the data ends at frame {LAST_FRAME_END - 1})")


class FrameSource:
    """7-Scenes frames from a bare git mirror (read with `git cat-file --batch`) or a checkout."""

    def __init__(self, path: Path):
        self.path = path
        self.git = None
        if (path / "data").is_dir():
            self.data = path / "data"
        elif (path / "HEAD").is_file() and (path / "objects").is_dir():
            self.git = subprocess.Popen(
                ["git", f"--git-dir={path}", "cat-file", "--batch"], stdin=subprocess.PIPE, stdout=subprocess.PIPE
            )
        else:
            die(f"{path} is neither a checkout with data/ nor a bare git mirror of andyzeng/tsdf-fusion-python; "
                "get it with `git clone https://github.com/andyzeng/tsdf-fusion-python DIR` and pass --source DIR")

    def describe(self) -> str:
        if self.git is None:
            return str(self.data)
        rev = subprocess.run(["git", f"--git-dir={self.path}", "rev-parse", "HEAD"], capture_output=True, text=True)
        return f"{self.path} @ {rev.stdout.strip()}"

    def read(self, name: str) -> bytes:
        if self.git is None:
            return (self.data / name).read_bytes()
        assert self.git.stdin and self.git.stdout
        self.git.stdin.write(f"HEAD:data/{name}\n".encode())
        self.git.stdin.flush()
        header = self.git.stdout.readline().split()
        if len(header) != 3:
            die(f"data/{name} is missing from {self.path}")
        size = int(header[2])
        data = self.git.stdout.read(size)
        self.git.stdout.read(1)  # the newline after each object
        return data

    def color(self, index: int) -> np.ndarray:
        check_frame(index)
        return np.asarray(Image.open(io.BytesIO(self.read(f"frame-{index:06d}.color.jpg"))).convert("RGB"))

    def depth_mm(self, index: int) -> np.ndarray:
        """Depth in millimetres, 0 = missing (65535 is mapped to 0)."""
        check_frame(index)
        depth = np.array(Image.open(io.BytesIO(self.read(f"frame-{index:06d}.depth.png"))), dtype=np.uint16)
        depth[depth == 65535] = 0
        return depth

    def pose(self, index: int) -> np.ndarray:
        """Camera-to-world 4x4 (metres), rotation re-orthonormalised."""
        check_frame(index)
        m = np.loadtxt(io.StringIO(self.read(f"frame-{index:06d}.pose.txt").decode()))
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            die(f"frame {index}: the pose is not a finite 4x4 matrix")
        u, _, vt = np.linalg.svd(m[:3, :3])
        m[:3, :3] = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
        return m


# ---------------------------------------------------------------------------------------------
# Output size


@dataclass
class Camera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def rays(self, step: int = 1) -> np.ndarray:
        """Camera-frame rays (x, y, 1) through the pixel centres, shape (h/step, w/step, 3)."""
        xs = (np.arange(0, self.width, step) - self.cx) / self.fx
        ys = (np.arange(0, self.height, step) - self.cy) / self.fy
        gx, gy = np.meshgrid(xs, ys)
        return np.stack([gx, gy, np.ones_like(gx)], axis=-1)


def output_camera(size: str) -> Camera:
    if size == "640x480":
        return Camera(FULL_W, FULL_H, FX, FY, CX, CY)
    # 2x2 area downsampling: output pixel centre x' sits at input x = 2x' + 0.5
    return Camera(FULL_W // 2, FULL_H // 2, FX / 2, FY / 2, (CX - 0.5) / 2, (CY - 0.5) / 2)


def downsample_color(color: np.ndarray) -> np.ndarray:
    h, w = color.shape[0] // 2, color.shape[1] // 2
    blocks = color[: 2 * h, : 2 * w].reshape(h, 2, w, 2, 3).astype(np.float32)
    return np.round(blocks.mean(axis=(1, 3))).astype(np.uint8)


def downsample_depth(depth: np.ndarray) -> np.ndarray:
    """Minimum of the valid depths in each 2x2 block (0 where none is valid)."""
    h, w = depth.shape[0] // 2, depth.shape[1] // 2
    blocks = depth[: 2 * h, : 2 * w].reshape(h, 2, w, 2).astype(np.float64)
    blocks[blocks == 0] = np.inf
    out = blocks.min(axis=(1, 3))
    out[~np.isfinite(out)] = 0
    return out.astype(np.uint16)


def at_size(camera: Camera, color: np.ndarray | None, depth_mm: np.ndarray | None):
    if camera.width == FULL_W:
        return color, depth_mm
    return (None if color is None else downsample_color(color)), (None if depth_mm is None else downsample_depth(depth_mm))


# ---------------------------------------------------------------------------------------------
# Movers: figures of boxes following looping scripts


# (centre y, width, height, thickness) as fractions of the figure height H; y up, 0 = middle
FIGURE_BOXES = [
    (-0.27, 0.26, 0.46, 0.14),  # legs
    (0.10, 0.36, 0.30, 0.20),  # torso
    (0.36, 0.15, 0.17, 0.17),  # head
]


class Script:
    """A looping path in the walk plane: keys (time s, lateral x m, distance d m, heading rad).

    Heading phi: facing = cos(phi) * right + sin(phi) * forward, so 0 faces right, pi faces left
    and -pi/2 faces the camera."""

    def __init__(self, x: float, d: float, heading: float, speed: float):
        self.keys = [(0.0, x, d, heading)]
        self.speed = speed

    def _last(self):
        return self.keys[-1]

    def wait(self, seconds: float) -> "Script":
        t, x, d, h = self._last()
        self.keys.append((t + seconds, x, d, h))
        return self

    def turn(self, heading: float, seconds: float) -> "Script":
        t, x, d, _ = self._last()
        self.keys.append((t + seconds, x, d, heading))
        return self

    def walk_to(self, x1: float, d1: float) -> "Script":
        t, x, d, h = self._last()
        dist = math.hypot(x1 - x, d1 - d)
        if dist < 1e-9:
            return self
        target = math.atan2(d1 - d, x1 - x)
        target += 2 * math.pi * round((h - target) / (2 * math.pi))  # the nearest equivalent angle
        if abs(target - h) > 0.05:  # turn into the walking direction first
            self.turn(target, 0.3 * abs(target - h) / math.pi + 0.1)
            t = self._last()[0]
        self.keys.append((t + dist / self.speed, x1, d1, target))
        return self

    def close(self) -> "Script":
        """Returns to the start so that the loop is continuous."""
        _, x0, d0, h0 = self.keys[0]
        self.walk_to(x0, d0)
        h = self._last()[3]
        self.turn(h0 + 2 * math.pi * round((h - h0) / (2 * math.pi)), 0.4)
        return self

    def period(self) -> float:
        return self.keys[-1][0]

    def at(self, t: float) -> tuple[float, float, float]:
        t = t % self.period()
        times = [k[0] for k in self.keys]
        j = max(1, int(np.searchsorted(times, t, side="right")))
        j = min(j, len(self.keys) - 1)
        (ta, *a), (tb, *b) = self.keys[j - 1], self.keys[j]
        w = 0.0 if tb <= ta else (t - ta) / (tb - ta)
        return tuple(float(p + w * (q - p)) for p, q in zip(a, b))  # type: ignore[return-value]


@dataclass
class Layout:
    """World frame of the walk plane, from the real camera trajectory and depths."""

    origin: np.ndarray  # mean camera position
    view: np.ndarray  # mean viewing direction (unit)
    right: np.ndarray  # horizontal right (unit)
    forward: np.ndarray  # horizontal forward (unit)
    up: np.ndarray  # world up estimated from the cameras' -y axes
    depth_median: float
    depth_p10: float
    light: np.ndarray = field(default_factory=lambda: np.zeros(3))


def estimate_layout(poses: list[np.ndarray], depth_samples: np.ndarray) -> Layout:
    rot = np.array([p[:3, :3] for p in poses])
    origin = np.mean([p[:3, 3] for p in poses], axis=0)
    view = unit(rot[:, :, 2].mean(axis=0))
    up = unit(-rot[:, :, 1].mean(axis=0))
    right = unit(rot[:, :, 0].mean(axis=0) - up * (rot[:, :, 0].mean(axis=0) @ up))
    forward = unit(np.cross(up, right))
    layout = Layout(origin, view, right, forward, up, float(np.median(depth_samples)),
                    float(np.percentile(depth_samples, 10)))
    layout.light = unit(0.8 * up + 0.5 * right - 0.6 * forward)
    return layout


def unit(v: np.ndarray) -> np.ndarray:
    return v / max(np.linalg.norm(v), 1e-12)


@dataclass
class MoverPlan:
    """The random draws of one mover, fixed before the size calibration."""

    scenario: str
    lane: float  # distance along the mean view, as a fraction of the median depth
    phase: float  # seconds
    speed_jitter: float
    stop_x: float  # fraction of the half view width
    side: int  # +1 / -1: which side it enters from
    texture_frame: int


@dataclass
class Mover:
    plan: MoverPlan
    script: Script
    height: float
    texture: np.ndarray  # H x W x 3 uint8, the full real frame; faces use 3x2 cells of it

    def boxes(self, t: float, layout: Layout) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """(world_from_box rotation, centre, half extents) of each box at time t."""
        x, d, heading = self.script.at(t + self.plan.phase)
        centre = layout.origin + d * layout.view + x * layout.right
        facing = math.cos(heading) * layout.right + math.sin(heading) * layout.forward
        rot = np.stack([np.cross(layout.up, facing), layout.up, facing], axis=1)
        out = []
        for cy, w, h, th in FIGURE_BOXES:
            out.append((rot, centre + cy * self.height * layout.up, 0.5 * self.height * np.array([w, h, th])))
        return out


def plan_movers(count: int, scenario: str, rng: np.random.Generator, texture_frames: list[int]) -> list[MoverPlan]:
    plans = []
    for k in range(count):
        kind = SCENARIOS[k % len(SCENARIOS)] if scenario == "mix" else scenario
        plans.append(MoverPlan(
            scenario=kind,
            lane=0.45 + 0.12 * (k % 3) + rng.uniform(-0.03, 0.03),
            phase=float(rng.uniform(0, 4.0) + 3.0 * k),
            speed_jitter=float(rng.uniform(0.85, 1.15)),
            stop_x=float(rng.uniform(-0.25, 0.25)),
            side=1 if k % 2 == 0 else -1,
            texture_frame=texture_frames[k % len(texture_frames)],
        ))
    return plans


def build_script(plan: MoverPlan, layout: Layout, height: float, camera: Camera) -> Script:
    dmed = layout.depth_median
    speed = 0.6 * height * plan.speed_jitter  # figure heights per second: a slow walk
    half_fov = 0.5 * camera.width / camera.fx  # tan of the horizontal half field of view

    def outside(d: float) -> float:  # lateral offset where the figure is out of the mean view
        return half_fov * d + 0.35 * height

    s = plan.side
    if plan.scenario == "walk":
        d = plan.lane * dmed
        return (Script(-s * outside(d), d, 0.0 if s > 0 else math.pi, speed)
                .walk_to(s * outside(d), d).wait(0.7).walk_to(-s * outside(d), d).wait(0.7).close())
    if plan.scenario == "stop_turn":
        d = plan.lane * dmed
        face_in = 0.0 if s > 0 else math.pi
        via_camera = face_in - s * math.pi  # turning this way shows the front to the camera
        return (Script(-s * outside(d), d, face_in, speed)
                .walk_to(plan.stop_x * half_fov * d, d).wait(1.5).turn(via_camera, 1.2).wait(0.5)
                .walk_to(-s * outside(d), d).wait(1.0).close())
    # toward: enter at the back, face the camera, walk toward it, stop, turn, walk back and out
    far, near = 0.8 * dmed, max(0.3 * dmed, 0.35)
    x0 = plan.stop_x * half_fov * near
    return (Script(-s * outside(far), far, 0.0 if s > 0 else math.pi, speed)
            .walk_to(x0, far).turn(-math.pi / 2, 0.6).walk_to(x0, near).wait(1.0)
            .turn(math.pi / 2, 1.2).walk_to(x0, far).walk_to(-s * outside(far), far).wait(0.7).close())


def build_movers(plans, layout, height, camera, textures) -> list[Mover]:
    return [Mover(p, build_script(p, layout, height, camera), height, textures[p.texture_frame]) for p in plans]


# ---------------------------------------------------------------------------------------------
# Ray casting


def cast_box(rays: np.ndarray, cam_rot: np.ndarray, cam_pos: np.ndarray, box) -> tuple:
    """Slab test of camera rays (N, 3; z = 1, so the ray parameter is the depth) against one box.

    Returns (depth, hit mask, face axis, face sign, hit point in box coordinates)."""
    rot, centre, half = box
    origin = rot.T @ (cam_pos - centre)
    direction = rays @ (rot.T @ cam_rot).T
    direction = np.where(np.abs(direction) < 1e-12, 1e-12, direction)
    inv = 1.0 / direction
    t1 = (-half - origin) * inv
    t2 = (half - origin) * inv
    tmin = np.minimum(t1, t2)
    tnear = tmin.max(axis=1)
    tfar = np.maximum(t1, t2).min(axis=1)
    hit = (tnear <= tfar) & (tnear > NEAR)
    axis = tmin.argmax(axis=1)
    sign = -np.sign(np.take_along_axis(direction, axis[:, None], axis=1)[:, 0])
    point = origin + tnear[:, None] * direction
    return tnear, hit, axis, sign, point


def box_rect(camera: Camera, cam_rot, cam_pos, box) -> tuple[int, int, int, int] | None:
    """Pixel rectangle (y0, y1, x0, x1) that holds the box's projection; None if not in view."""
    rot, centre, half = box
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    corners_world = centre + (signs * half) @ rot.T
    corners = (corners_world - cam_pos) @ cam_rot  # camera coordinates
    if np.all(corners[:, 2] <= NEAR):
        return None
    if np.any(corners[:, 2] <= NEAR):
        return 0, camera.height, 0, camera.width  # straddles the camera plane: test every pixel
    u = camera.fx * corners[:, 0] / corners[:, 2] + camera.cx
    v = camera.fy * corners[:, 1] / corners[:, 2] + camera.cy
    x0, x1 = max(0, int(math.floor(u.min()))), min(camera.width, int(math.ceil(u.max())) + 1)
    y0, y1 = max(0, int(math.floor(v.min()))), min(camera.height, int(math.ceil(v.max())) + 1)
    return None if x0 >= x1 or y0 >= y1 else (y0, y1, x0, x1)


# in-plane (horizontal, vertical) box axes of the faces normal to x, y, z
FACE_AXES = {0: (2, 1), 1: (0, 2), 2: (0, 1)}


def shade_texture(mover: Mover, box_index: int, box, axis, sign, point, layout: Layout) -> np.ndarray:
    """Colour of hit points: the face's cell of the mover's texture frame, Lambert-shaded."""
    rot, _, half = box
    tex = mover.texture
    cell_h, cell_w = tex.shape[0] // 2, tex.shape[1] // 3
    out = np.empty((len(axis), 3), dtype=np.float32)
    for a, (ha, va) in FACE_AXES.items():
        for s in (-1.0, 1.0):
            sel = (axis == a) & (sign == s)
            if not np.any(sel):
                continue
            cell = (2 * a + (s > 0) + 2 * box_index) % 6
            u = np.clip((point[sel, ha] / half[ha] + 1) / 2, 0, 1 - 1e-6)
            v = np.clip((1 - point[sel, va] / half[va]) / 2, 0, 1 - 1e-6)
            px = (cell % 3) * cell_w + (u * cell_w).astype(int)
            py = (cell // 3) * cell_h + (v * cell_h).astype(int)
            normal = rot[:, a] * s
            shade = 0.35 + 0.65 * max(0.0, float(normal @ layout.light))
            out[sel] = tex[py, px].astype(np.float32) * shade
    return out


def render_movers(movers, t, layout, camera, cam_pose, rays_full, with_color=True):
    """Nearest mover depth per pixel (inf where none) and its colour (H, W, 3) or None."""
    cam_rot, cam_pos = cam_pose[:3, :3], cam_pose[:3, 3]
    zbuf = np.full((camera.height, camera.width), np.inf)
    color = np.zeros((camera.height, camera.width, 3), dtype=np.float32) if with_color else None
    for mover in movers:
        for b, box in enumerate(mover.boxes(t, layout)):
            rect = box_rect(camera, cam_rot, cam_pos, box)
            if rect is None:
                continue
            y0, y1, x0, x1 = rect
            rays = rays_full[y0:y1, x0:x1].reshape(-1, 3)
            depth, hit, axis, sign, point = cast_box(rays, cam_rot, cam_pos, box)
            sub = zbuf[y0:y1, x0:x1].reshape(-1)
            closer = hit & (depth < sub)
            if not np.any(closer):
                continue
            sub[closer] = depth[closer]
            zbuf[y0:y1, x0:x1] = sub.reshape(y1 - y0, x1 - x0)
            if with_color:
                patch = color[y0:y1, x0:x1].reshape(-1, 3)
                patch[closer] = shade_texture(mover, b, box, axis[closer], sign[closer], point[closer], layout)
                color[y0:y1, x0:x1] = patch.reshape(y1 - y0, x1 - x0, 3)
    return zbuf, color


def visible(zbuf: np.ndarray, real_depth_m: np.ndarray) -> np.ndarray:
    return np.isfinite(zbuf) & ((real_depth_m <= 0) | (zbuf < real_depth_m - OCCLUSION_MARGIN))


# ---------------------------------------------------------------------------------------------
# Size calibration on a coarse pixel grid


@dataclass
class Coverage:
    per_mover: list[np.ndarray]  # per frame, each mover alone
    union: np.ndarray

    @staticmethod
    def visible_mean(values: np.ndarray) -> float:
        seen = values[values > 0.005]
        return float(seen.mean()) if len(seen) else 0.0

    def peak(self) -> float:
        seen = [c[c > 0.005] for c in self.per_mover]
        return max((float(np.percentile(c, 90)) for c in seen if len(c)), default=0.0)

    def worst_mean(self) -> float:
        return max([self.visible_mean(c) for c in self.per_mover] + [self.visible_mean(self.union)])


def coarse_coverage(movers, layout, camera, poses, coarse_depths, step) -> Coverage:
    grid = Camera(len(range(0, camera.width, step)), len(range(0, camera.height, step)),
                  camera.fx / step, camera.fy / step, camera.cx / step, camera.cy / step)
    rays = camera.rays(step)
    per = [np.zeros(len(poses)) for _ in movers]
    union = np.zeros(len(poses))
    for i, (pose, depth) in enumerate(zip(poses, coarse_depths)):
        seen_any = np.zeros(depth.shape, dtype=bool)
        for k, mover in enumerate(movers):
            zbuf, _ = render_movers([mover], i / FPS, layout, grid, pose, rays, with_color=False)
            seen = visible(zbuf, depth)
            per[k][i] = seen.mean()
            seen_any |= seen
        union[i] = seen_any.mean()
    return Coverage(per, union)


def calibrate_height(plans, layout, camera, poses, coarse_depths, step, textures, coverage_max):
    """Figure height such that near movers cover ~35 % and no mean over visible frames exceeds the cap.

    Starts at 0.4 x the median scene depth and stays within 0.25-0.5 x of it (figures walking
    side-on past the camera never cover much, so they are not blown up to reach the target); the
    final loop shrinks below that range if the cap needs it."""
    height = 0.4 * layout.depth_median
    low, high = 0.25 * layout.depth_median, 0.5 * layout.depth_median
    target_peak = min(0.35, 0.85 * coverage_max)
    cov = None
    for _ in range(8):
        movers = build_movers(plans, layout, height, camera, textures)
        cov = coarse_coverage(movers, layout, camera, poses, coarse_depths, step)
        if cov.peak() <= 0:
            print("semireal.py: warning: the movers are never seen at this scale (paths behind the real surfaces?)")
            break
        factor = math.sqrt(target_peak / cov.peak())
        worst = cov.worst_mean()
        if worst > 0.95 * coverage_max:
            factor = min(factor, math.sqrt(0.9 * coverage_max / worst))
        factor = min(max(factor, 0.6), 1.5)
        new_height = min(max(height * factor, low), high)
        if abs(new_height / height - 1) < 0.03 and worst <= coverage_max:
            break
        height = new_height
    for _ in range(12):  # hard cap: shrink until every visible mean is under --coverage-max
        if cov is None or cov.worst_mean() <= coverage_max:
            break
        height *= 0.9
        movers = build_movers(plans, layout, height, camera, textures)
        cov = coarse_coverage(movers, layout, camera, poses, coarse_depths, step)
    return height, cov


# ---------------------------------------------------------------------------------------------
# Writing


def save_png(path: Path, array: np.ndarray) -> None:
    Image.fromarray(array).save(path, compress_level=1)


def prepare_out(out: Path) -> None:
    out = out.resolve()
    if out == REPO_ROOT or REPO_ROOT in out.parents:
        die(f"--out {out} is inside the repository {REPO_ROOT}: 7-Scenes frames must not be copied into it; "
            "write to a folder outside (e.g. under /tmp)")
    if out.exists() and any(out.iterdir()):
        if not (out / "semireal.json").is_file():
            die(f"--out {out} exists and is not empty (and was not written by semireal.py); pick another folder")
        for sub in ("rgb", "depth", "masks", "static"):
            shutil.rmtree(out / sub, ignore_errors=True)
    for sub in ("rgb", "depth", "masks", "static/rgb", "static/depth"):
        (out / sub).mkdir(parents=True, exist_ok=True)


def stamp(i: int) -> str:
    return f"{T0 + i / FPS:.6f}"


def write_lists(out: Path, stamps: list[str], poses: list[np.ndarray], camera: Camera, about: str) -> None:
    rgb = [f"# color images\n# {about}\n# timestamp filename\n"] + [f"{s} rgb/{s}.png\n" for s in stamps]
    depth = [f"# depth maps\n# {about}\n# timestamp filename\n"] + [f"{s} depth/{s}.png\n" for s in stamps]
    assoc = [f"{s} rgb/{s}.png {s} depth/{s}.png\n" for s in stamps]
    gt = [f"# ground truth trajectory\n# {about}\n# timestamp tx ty tz qx qy qz qw\n"]
    for s, pose in zip(stamps, poses):
        # repr of a Python float: the shortest decimal that reads back to the same double
        values = [float(v) for v in (*pose[:3, 3], *quat_xyzw(pose[:3, :3]))]
        gt.append(f"{s} " + " ".join(repr(v) for v in values) + "\n")
    (out / "rgb.txt").write_text("".join(rgb))
    (out / "depth.txt").write_text("".join(depth))
    (out / "associations.txt").write_text("".join(assoc))
    (out / "groundtruth.txt").write_text("".join(gt))
    (out / "calib.txt").write_text(" ".join(repr(float(v)) for v in (camera.fx, camera.fy, camera.cx, camera.cy)) + "\n")


def composite_frame(i, index, source, camera, pose, movers, layout, rays, seed):
    """(rgb, depth units, mask, static rgb, static depth units, mover depths seen) of output frame i."""
    color, depth_mm = at_size(camera, source.color(index), source.depth_mm(index))
    static_depth = np.minimum(depth_mm.astype(np.uint32) * 5, 65535).astype(np.uint16)  # mm -> 1/5000 m
    if not movers:
        return color, static_depth, np.zeros(depth_mm.shape, np.uint8), color, static_depth, np.empty(0)
    real_m = depth_mm.astype(np.float64) / 1000.0
    zbuf, mover_rgb = render_movers(movers, i / FPS, layout, camera, pose, rays)
    seen = visible(zbuf, real_m)
    rng = np.random.default_rng([seed, index, 7])
    z = zbuf[seen]
    noisy = z + rng.normal(0.0, 1.0, z.shape) * 0.0015 * z * z
    depth = static_depth.copy()
    depth[seen] = np.clip(np.round(noisy * DEPTH_SCALE), 1, 65535).astype(np.uint16)
    padded = np.pad(seen, 1)
    interior = padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:]
    edge = seen & ~interior
    depth[edge & (rng.random(seen.shape) < EDGE_DROPOUT)] = 0
    rgb = color.copy()
    rgb[seen] = np.clip(np.round(mover_rgb[seen]), 0, 255).astype(np.uint8)
    return rgb, depth, (seen * 255).astype(np.uint8), color, static_depth, z


# ---------------------------------------------------------------------------------------------


def parse_frames(text: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--frames {text!r}: expected A:B, e.g. 300:600")
    if a < FIRST_ALLOWED_FRAME:
        raise argparse.ArgumentTypeError(
            f"--frames {text}: frames below {FIRST_ALLOWED_FRAME} are reserved for acceptance tests and refused")
    if b > LAST_FRAME_END or b <= a:
        raise argparse.ArgumentTypeError(f"--frames {text}: need {FIRST_ALLOWED_FRAME} <= A < B <= {LAST_FRAME_END}")
    return a, b


def texture_frames(first: int, end: int, count: int, rng: np.random.Generator) -> list[int]:
    """Frames outside the sequence's range (at least 30 frames away) to texture the movers with."""
    candidates = [f for f in range(FIRST_ALLOWED_FRAME, LAST_FRAME_END, 10) if f < first - 30 or f >= end + 30]
    if not candidates:
        print("semireal.py: warning: the range covers all usable frames; textures come from inside it")
        candidates = list(range(FIRST_ALLOWED_FRAME, LAST_FRAME_END, 10))
    picks = rng.choice(len(candidates), size=min(count, len(candidates)), replace=False)
    return [candidates[p] for p in sorted(picks)]


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="Layout, compositing and licence: see the module docstring (python3 -c 'help(\"bench/semireal.py\")' "
               "or read the file) and bench/README.md.",
    )
    parser.add_argument("--frames", type=parse_frames, default=(300, 600), metavar="A:B",
                        help="real frame range, A inclusive, B exclusive (default 300:600; A >= 300, B <= 1000)")
    parser.add_argument("--stride", type=int, default=1, help="use every K-th real frame (default 1)")
    parser.add_argument("--out", type=Path, help="output folder (default /tmp/scout-semireal/<parameters>); "
                        "never inside this repository")
    parser.add_argument("--size", choices=["640x480", "320x240"], default="640x480",
                        help="output size; 320x240 area-downsamples colour, takes the min valid depth of each 2x2 "
                             "block and halves the intrinsics (default 640x480)")
    parser.add_argument("--movers", type=int, default=2, help="number of composited movers; 0 = the real static "
                        "sequence with all-zero masks (default 2)")
    parser.add_argument("--scenario", choices=[*SCENARIOS, "mix"], default="walk",
                        help="walk: across and back; stop_turn: walk in, stop, turn round, walk out; toward: walk "
                             "toward the camera, stop, walk away; mix: the movers take these in turn (default walk)")
    parser.add_argument("--coverage-max", type=float, default=0.45,
                        help="cap on a mover's mean image coverage over the frames where it is seen (default 0.45)")
    parser.add_argument("--seed", type=int, default=1, help="seed of every random choice and of the noise (default 1)")
    parser.add_argument("--source", type=Path, default=None,
                        help=f"andyzeng/tsdf-fusion-python: a checkout with data/ or a bare git mirror "
                             f"(default {DEFAULT_MIRROR})")
    args = parser.parse_args(argv)
    if args.stride < 1:
        parser.error("--stride must be >= 1")
    if args.movers < 0:
        parser.error("--movers must be >= 0")
    if not 0.05 <= args.coverage_max <= 1.0:
        parser.error("--coverage-max must be in [0.05, 1]")
    if args.source is None:
        if not DEFAULT_MIRROR.exists():
            parser.error(f"no 7-Scenes data at {DEFAULT_MIRROR}: clone https://github.com/andyzeng/tsdf-fusion-python "
                         "somewhere and pass --source DIR")
        args.source = DEFAULT_MIRROR
    if args.out is None:
        a, b = args.frames
        args.out = Path("/tmp/scout-semireal") / (
            f"7s_{a}-{b}_s{args.stride}_m{args.movers}_{args.scenario}_seed{args.seed}_{args.size}")
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    start_time = time.perf_counter()
    first, end = args.frames
    indices = list(range(first, end, args.stride))
    for index in indices:
        check_frame(index)
    source = FrameSource(args.source)
    camera = output_camera(args.size)
    prepare_out(args.out)
    rng = np.random.default_rng(args.seed)

    poses = [source.pose(index) for index in indices]
    step = 8 if camera.width == FULL_W else 4
    coarse_depths, samples = [], []
    for index in indices:  # pass 1: the depths, coarse, for the layout and the size calibration
        _, depth_mm = at_size(camera, None, source.depth_mm(index))
        coarse = depth_mm[::step, ::step].astype(np.float64) / 1000.0
        coarse_depths.append(coarse)
        samples.append(coarse[coarse > 0])
    samples = np.concatenate(samples)
    if len(samples) == 0:
        die("no valid depth in these frames")
    layout = estimate_layout(poses, samples)

    movers, height, cov = [], 0.0, None
    tex_frames: list[int] = []
    if args.movers > 0:
        tex_frames = texture_frames(first, end, args.movers, rng)
        textures = {f: source.color(f) for f in tex_frames}
        plans = plan_movers(args.movers, args.scenario, rng, tex_frames)
        height, cov = calibrate_height(plans, layout, camera, poses, coarse_depths, step, textures, args.coverage_max)
        movers = build_movers(plans, layout, height, camera, textures)

    rays = camera.rays()
    stamps = [stamp(i) for i in range(len(indices))]
    coverage, mover_z = [], []
    writer = ThreadPoolExecutor(max_workers=2)  # PNG encoding runs beside the compositing
    pending = []
    for i, (index, pose) in enumerate(zip(indices, poses)):
        rgb, depth, mask, srgb, sdepth, z = composite_frame(i, index, source, camera, pose, movers, layout, rays,
                                                            args.seed)
        s = stamps[i]
        for name, image in (("rgb", rgb), ("depth", depth), ("masks", mask), ("static/rgb", srgb),
                            ("static/depth", sdepth)):
            pending.append(writer.submit(save_png, args.out / f"{name}/{s}.png", image))
        if len(pending) > 40:
            for job in pending[:-20]:
                job.result()
            pending = pending[-20:]
        coverage.append(float((mask > 0).mean()))
        if len(z):
            mover_z.append((float(z.min()), float(z.max())))
        if (i + 1) % 50 == 0 or i + 1 == len(indices):
            print(f"semireal.py: {i + 1}/{len(indices)} frames ({time.perf_counter() - start_time:.1f} s)", flush=True)

    about = (f"scout semireal: 7-Scenes heads frames {first}:{end} stride {args.stride}, {camera.width}x"
             f"{camera.height}, {args.movers} movers ({args.scenario}), seed {args.seed}; non-commercial licence")
    for job in pending:
        job.result()
    writer.shutdown()
    write_lists(args.out, stamps, poses, camera, about)
    coverage_arr = np.array(coverage)
    seen = coverage_arr[coverage_arr > 0]
    summary = {
        "source": source.describe(),
        "frames": [first, end],
        "stride": args.stride,
        "real_frames": indices,
        "size": args.size,
        "movers": args.movers,
        "scenario": args.scenario,
        "seed": args.seed,
        "coverage_max": args.coverage_max,
        "intrinsics": [camera.fx, camera.fy, camera.cx, camera.cy],
        "texture_frames": tex_frames,
        "mover_scenarios": [m.plan.scenario for m in movers],
        "figure_height_m": height,
        "scene_depth_median_m": layout.depth_median,
        "scene_depth_p10_m": layout.depth_p10,
        "coverage_per_frame": coverage,
        "coverage_mean": float(coverage_arr.mean()),
        "coverage_max_frame": float(coverage_arr.max()),
        "coverage_mean_when_seen": float(seen.mean()) if len(seen) else 0.0,
        "frames_with_movers": int(len(seen)),
        "coarse_mover_mean_when_seen": [Coverage.visible_mean(c) for c in cov.per_mover] if cov else [],
        "coarse_mover_peak": [float(c.max()) for c in cov.per_mover] if cov else [],
        "coarse_mover_seen_fraction": [float((c > 0.005).mean()) for c in cov.per_mover] if cov else [],
        "elapsed_s": time.perf_counter() - start_time,
    }
    (args.out / "semireal.json").write_text(json.dumps(summary, indent=1) + "\n")
    print_summary(args, summary, samples, mover_z)


def print_summary(args, summary, samples, mover_z) -> None:
    print(f"wrote {len(summary['real_frames'])} frames ({args.size}, 7-Scenes {summary['frames'][0]}:"
          f"{summary['frames'][1]} stride {args.stride}) to {args.out} in {summary['elapsed_s']:.1f} s")
    print(f"  real depth: median {np.median(samples):.2f} m, 1-99 % {np.percentile(samples, 1):.2f}-"
          f"{np.percentile(samples, 99):.2f} m, max {samples.max():.2f} m")
    if args.movers == 0:
        print("  movers: none (real static sequence; masks all zero)")
        return
    print(f"  movers: {args.movers} ({', '.join(summary['mover_scenarios'])}), figure height "
          f"{summary['figure_height_m']:.2f} m, textures from frames {summary['texture_frames']}")
    print(f"  mask coverage: mean {summary['coverage_mean']:.3f} over all frames, "
          f"{summary['coverage_mean_when_seen']:.3f} over the {summary['frames_with_movers']} frames with movers, "
          f"max {summary['coverage_max_frame']:.3f}")
    per = ", ".join(f"{c:.3f}" for c in summary["coarse_mover_mean_when_seen"])
    peak = ", ".join(f"{c:.3f}" for c in summary["coarse_mover_peak"])
    seen = ", ".join(f"{c:.0%}" for c in summary["coarse_mover_seen_fraction"])
    print(f"  per mover (coarse grid, each alone): mean coverage while seen {per} (cap {args.coverage_max}); "
          f"peak {peak}; seen in {seen} of the frames")
    if mover_z:
        print(f"  mover depth: {min(z[0] for z in mover_z):.2f}-{max(z[1] for z in mover_z):.2f} m")


if __name__ == "__main__":
    main()
