// Decoding the API's pixel encodings, and the heat map's range.
import { test } from "node:test";
import assert from "node:assert/strict";
import { f16le, f32le, halfToFloat, png8ToU, rgbToRgba } from "../src/pixels";
import { finiteRange, heatmap, turbo } from "../src/colormap";

test("half floats decode as the server encodes them", () => {
  assert.equal(halfToFloat(0x3c00), 1);
  assert.equal(halfToFloat(0xc000), -2);
  assert.equal(halfToFloat(0x3800), 0.5);
  assert.equal(halfToFloat(0x7bff), 65504);
  assert.equal(halfToFloat(0x7c00), Infinity);
  assert.ok(Number.isNaN(halfToFloat(0x7e00)));
  assert.equal(halfToFloat(0x0001), 2 ** -24);
  assert.deepEqual([...f16le(new Uint8Array([0x00, 0x3c, 0x00, 0x38]))], [1, 0.5]);
});

test("raw renders decode", () => {
  const bytes = new Uint8Array(new Float32Array([1.5, -2]).buffer);
  assert.deepEqual([...f32le(bytes)], [1.5, -2]);
  assert.deepEqual([...rgbToRgba(new Uint8Array([1, 2, 3, 4, 5, 6]), 2)], [1, 2, 3, 255, 4, 5, 6, 255]);
  assert.equal(png8ToU(255), 4);
});

test("heat maps span the finite values and leave the rest transparent", () => {
  assert.deepEqual(finiteRange([3, NaN, 1, Infinity]), [1, 3]);
  const rgba = heatmap([0, NaN, 1], 0, 1);
  assert.deepEqual([...rgba.slice(0, 4)], [...turbo(0), 255]);
  assert.equal(rgba[7], 0);
  assert.deepEqual([...rgba.slice(8, 12)], [...turbo(1), 255]);
  assert.notDeepEqual(turbo(0), turbo(1));
});
