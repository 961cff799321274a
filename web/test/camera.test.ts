// The viewer's orbit maths: pose round trips, orbiting about the target, panning, zooming.
import { test } from "node:test";
import assert from "node:assert/strict";
import { MIN_DISTANCE_M, Orbit, matToQuat, mulVec, quatToMat, type Pose, type Quat, type Vec3 } from "../src/camera";

const close = (a: number[], b: number[], tol = 1e-9) =>
  a.forEach((v, i) => assert.ok(Math.abs(v - b[i]) < tol, `${a} vs ${b} at ${i}`));
const dist = (a: Vec3, b: Vec3) => Math.hypot(a[0] - b[0], a[1] - b[1], a[2] - b[2]);

function randomQuat(seed: number): Quat {
  let s = seed;
  const next = () => ((s = (s * 1103515245 + 12345) % 2147483648) / 2147483648) * 2 - 1;
  const q: Quat = [next(), next(), next(), next()];
  const n = Math.hypot(...q);
  return q.map((v) => v / n) as Quat;
}

test("quaternion to matrix and back is the identity (up to sign)", () => {
  for (let seed = 1; seed < 200; seed++) {
    const q = randomQuat(seed);
    const back = matToQuat(quatToMat(q));
    const sign = Math.sign(q[3]) || 1;
    close(back, q.map((v) => v * sign), 1e-9);
  }
});

test("an orbit from a pose gives that pose back", () => {
  const pose: Pose = { t: [0.3, -0.2, 1.5], q: randomQuat(7) };
  const orbit = Orbit.fromPose(pose, 2.0);
  const back = orbit.pose();
  close(back.t, pose.t);
  close(quatToMat(back.q), quatToMat(pose.q));
  // The target lies 2 m along the optical axis.
  close(orbit.target, pose.t.map((v, i) => v + mulVec(quatToMat(pose.q), [0, 0, 2])[i]));
});

test("orbiting keeps the distance to the target and a full turn returns", () => {
  const orbit = Orbit.fromPose({ t: [0, 0, 0], q: [0, 0, 0, 1] }, 1.5);
  const start = orbit.pose();
  for (let i = 0; i < 8; i++) {
    orbit.orbit((2 * Math.PI) / 8, 0);
    assert.ok(Math.abs(dist(orbit.pose().t, orbit.target) - 1.5) < 1e-9);
  }
  close(orbit.pose().t, start.t, 1e-9);
  orbit.orbit(0, 0.3);
  assert.ok(Math.abs(dist(orbit.pose().t, orbit.target) - 1.5) < 1e-9);
  assert.ok(dist(orbit.pose().t, start.t) > 0.1, "pitching moves the camera");
});

test("panning moves camera and target together in the image plane", () => {
  const orbit = Orbit.fromPose({ t: [1, 2, 3], q: [0, 0, 0, 1] }, 1);
  const before = orbit.pose().t;
  orbit.pan(0.5, -0.25);
  close(orbit.pose().t, [1.5, 1.75, 3]);
  close(orbit.target, [1.5, 1.75, 4]);
  assert.ok(Math.abs(dist(orbit.pose().t, before) - Math.hypot(0.5, 0.25)) < 1e-12);
});

test("zooming scales the distance and never reaches the target", () => {
  const orbit = Orbit.fromPose({ t: [0, 0, 0], q: [0, 0, 0, 1] }, 1);
  orbit.zoom(0.5);
  assert.ok(Math.abs(orbit.distance - 0.5) < 1e-12);
  close(orbit.pose().t, [0, 0, 0.5]);
  orbit.zoom(1e-6);
  assert.equal(orbit.distance, MIN_DISTANCE_M);
});
