// The render viewer's virtual camera: an orbit around a target point, in the session's world
// frame with the camera convention of the API (x right, y down, z forward; a pose is
// world_from_camera). Pure maths, tested in test/camera.test.ts.

export type Vec3 = [number, number, number];
/** Unit quaternion (x, y, z, w). */
export type Quat = [number, number, number, number];
/** Row-major 3×3 rotation. */
export type Mat3 = [number, number, number, number, number, number, number, number, number];

export interface Pose {
  /** world_from_camera translation: the camera centre in the world. */
  t: Vec3;
  /** world_from_camera rotation. */
  q: Quat;
}

export function quatToMat([x, y, z, w]: Quat): Mat3 {
  return [
    1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
    2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
    2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
  ];
}

/** Shepperd's method (largest pivot), w ≥ 0. */
export function matToQuat(m: Mat3): Quat {
  const [m00, m01, m02, m10, m11, m12, m20, m21, m22] = m;
  const tr = m00 + m11 + m22;
  let q: Quat;
  if (tr > 0) {
    const s = Math.sqrt(tr + 1) * 2;
    q = [(m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s];
  } else if (m00 > m11 && m00 > m22) {
    const s = Math.sqrt(1 + m00 - m11 - m22) * 2;
    q = [0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s];
  } else if (m11 > m22) {
    const s = Math.sqrt(1 + m11 - m00 - m22) * 2;
    q = [(m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s];
  } else {
    const s = Math.sqrt(1 + m22 - m00 - m11) * 2;
    q = [(m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s];
  }
  const n = Math.hypot(...q);
  const sign = q[3] < 0 ? -1 : 1;
  return q.map((v) => (sign * v) / n) as Quat;
}

export function mulMat(a: Mat3, b: Mat3): Mat3 {
  const out = new Array<number>(9).fill(0);
  for (let r = 0; r < 3; r++) {
    for (let c = 0; c < 3; c++) {
      out[3 * r + c] = a[3 * r] * b[c] + a[3 * r + 1] * b[3 + c] + a[3 * r + 2] * b[6 + c];
    }
  }
  return out as Mat3;
}

export function mulVec(m: Mat3, [x, y, z]: Vec3): Vec3 {
  return [m[0] * x + m[1] * y + m[2] * z, m[3] * x + m[4] * y + m[5] * z, m[6] * x + m[7] * y + m[8] * z];
}

/** Rotation by `angle` radians about the unit axis 0 (x), 1 (y) or 2 (z). */
export function axisRotation(axis: 0 | 1 | 2, angle: number): Mat3 {
  const c = Math.cos(angle);
  const s = Math.sin(angle);
  switch (axis) {
    case 0:
      return [1, 0, 0, 0, c, -s, 0, s, c];
    case 1:
      return [c, 0, s, 0, 1, 0, -s, 0, c];
    default:
      return [c, -s, 0, s, c, 0, 0, 0, 1];
  }
}

/** Smallest orbit distance, metres: the viewer never passes through its target. */
export const MIN_DISTANCE_M = 0.05;

/**
 * A camera looking at `target` from `distance` metres along its own optical axis. Dragging
 * turns it about the target in its own frame (yaw about its y axis, pitch about its x axis),
 * panning moves camera and target together in the image plane, zooming scales the distance.
 */
export class Orbit {
  constructor(public target: Vec3, public rotation: Mat3, public distance: number) {}

  /** The orbit whose camera is at `pose`, looking at the point `distance` metres ahead. */
  static fromPose(pose: Pose, distance: number): Orbit {
    const rotation = quatToMat(pose.q);
    const forward = mulVec(rotation, [0, 0, distance]);
    return new Orbit([pose.t[0] + forward[0], pose.t[1] + forward[1], pose.t[2] + forward[2]], rotation, distance);
  }

  /** world_from_camera of the viewer. */
  pose(): Pose {
    const back = mulVec(this.rotation, [0, 0, this.distance]);
    return {
      t: [this.target[0] - back[0], this.target[1] - back[1], this.target[2] - back[2]],
      q: matToQuat(this.rotation),
    };
  }

  /** Turns about the target: `yaw` radians about the camera's y axis, then `pitch` about its x. */
  orbit(yaw: number, pitch: number): void {
    this.rotation = mulMat(mulMat(this.rotation, axisRotation(1, yaw)), axisRotation(0, pitch));
  }

  /** Moves camera and target by (`right`, `down`) metres in the image plane. */
  pan(right: number, down: number): void {
    const step = mulVec(this.rotation, [right, down, 0]);
    this.target = [this.target[0] + step[0], this.target[1] + step[1], this.target[2] + step[2]];
  }

  /** Scales the distance to the target by `factor` (< 1 comes closer). */
  zoom(factor: number): void {
    this.distance = Math.max(MIN_DISTANCE_M, this.distance * factor);
  }
}
