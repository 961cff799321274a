// The trajectory plots: top-down and a fixed oblique 3-D view with keyframe frusta.

import { mulVec, quatToMat, type Vec3 } from "./camera";
import type { Point, SessionTrack } from "./store";
import { label, prepare } from "./ui";

/** Fits points (world x, z) into a canvas: top-down, x right, z up the screen. */
export function drawTopDown(canvas: HTMLCanvasElement, track: SessionTrack): void {
  const context = prepare(canvas);
  const { width, height } = canvas;
  canvas.dataset.points = String(track.points.length);
  if (track.points.length === 0) {
    return;
  }
  const xs = track.points.map((p) => p.pose.t[0]);
  const zs = track.points.map((p) => p.pose.t[2]);
  const [x0, x1] = [Math.min(...xs), Math.max(...xs)];
  const [z0, z1] = [Math.min(...zs), Math.max(...zs)];
  const span = Math.max(x1 - x0, z1 - z0, 0.05);
  const scale = (Math.min(width, height) - 24) / span;
  const cx = (x0 + x1) / 2;
  const cz = (z0 + z1) / 2;
  const at = (p: Point): [number, number] => [width / 2 + (p.pose.t[0] - cx) * scale, height / 2 - (p.pose.t[2] - cz) * scale];
  context.strokeStyle = "#4ea1ff";
  context.lineWidth = 2;
  context.beginPath();
  track.points.forEach((p, i) => (i === 0 ? context.moveTo(...at(p)) : context.lineTo(...at(p))));
  context.stroke();
  context.fillStyle = "#ffb347";
  for (const p of track.points.filter((p) => p.keyframe)) {
    const [x, y] = at(p);
    context.fillRect(x - 2, y - 2, 4, 4);
  }
  label(context, `top-down (x–z), ${span.toFixed(2)} m across`);
}

/** The trajectory in 3-D from a fixed oblique view, each keyframe drawn as a small frustum. */
export function draw3d(canvas: HTMLCanvasElement, track: SessionTrack): void {
  const context = prepare(canvas);
  const { width, height } = canvas;
  if (track.points.length === 0) {
    return;
  }
  const centre: Vec3 = [0, 0, 0];
  for (const p of track.points) {
    for (let k = 0; k < 3; k++) centre[k] += p.pose.t[k] / track.points.length;
  }
  let radius = 0.1;
  for (const p of track.points) {
    radius = Math.max(radius, Math.hypot(p.pose.t[0] - centre[0], p.pose.t[1] - centre[1], p.pose.t[2] - centre[2]));
  }
  // A view from above and behind the first camera: yaw 35°, pitch 30° (y is down in the API).
  const yaw = (35 * Math.PI) / 180;
  const pitch = (30 * Math.PI) / 180;
  const project = (p: Vec3): [number, number] => {
    const d: Vec3 = [p[0] - centre[0], p[1] - centre[1], p[2] - centre[2]];
    const x = Math.cos(yaw) * d[0] - Math.sin(yaw) * d[2];
    const z = Math.sin(yaw) * d[0] + Math.cos(yaw) * d[2];
    const y = Math.cos(pitch) * d[1] - Math.sin(pitch) * z;
    const scale = (Math.min(width, height) * 0.42) / radius;
    return [width / 2 + x * scale, height / 2 + y * scale];
  };
  context.strokeStyle = "#4ea1ff";
  context.lineWidth = 1.5;
  context.beginPath();
  track.points.forEach((p, i) => (i === 0 ? context.moveTo(...project(p.pose.t)) : context.lineTo(...project(p.pose.t))));
  context.stroke();
  const size = radius * 0.06;
  context.strokeStyle = "#ffb347";
  for (const pose of track.keyframes.values()) {
    const r = quatToMat(pose.q);
    const corner = (u: number, v: number): Vec3 => {
      const c = mulVec(r, [u * size, v * size * 0.75, size]);
      return [pose.t[0] + c[0], pose.t[1] + c[1], pose.t[2] + c[2]];
    };
    const corners = [corner(-1, -1), corner(1, -1), corner(1, 1), corner(-1, 1)];
    const origin = project(pose.t);
    context.beginPath();
    for (const c of corners) {
      context.moveTo(...origin);
      context.lineTo(...project(c));
    }
    corners.forEach((c, i) => (i === 0 ? context.moveTo(...project(c)) : context.lineTo(...project(c))));
    context.closePath();
    context.stroke();
  }
  label(context, `3-D, ${track.keyframes.size} keyframes`);
}
