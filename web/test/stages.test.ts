// The session view's stage breakdown: means over a bounded window, frames without stages skipped.
import { test } from "node:test";
import assert from "node:assert/strict";
import { StageMeans, type Stages } from "../src/stages";

const frame = (k: number): Stages => ({ prepareMs: k, uncertaintyMs: 2 * k, motionMs: 3 * k, refinementMs: 0, keyframeMs: 10 * k });

test("no summary before a frame with stages", () => {
  const means = new StageMeans(3);
  means.push(undefined);
  assert.equal(means.summary(), undefined);
  assert.equal(means.count, 0);
});

test("the means are over the newest frames only, in tracker order", () => {
  const means = new StageMeans(2);
  for (const k of [100, 1, 3]) {
    means.push(frame(k));
  }
  assert.equal(means.count, 2);
  assert.deepEqual(means.means(), [
    { name: "prepare", ms: 2 },
    { name: "own uncertainty", ms: 4 },
    { name: "motion-only BA", ms: 6 },
    { name: "refinement", ms: 0 },
    { name: "keyframe work", ms: 20 },
  ]);
  assert.equal(
    means.summary(),
    "tracking per frame (mean of the last 2): prepare 2.0 · own uncertainty 4.0 · motion-only BA 6.0 · refinement 0.0 · keyframe work 20.0 ms; total 32.0 ms",
  );
});
