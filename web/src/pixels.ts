// Decoding what the API sends: raw renders (RGB8, little-endian f32) and per-pixel uncertainty
// maps (PNG8 with u = value · 4 / 255, or little-endian half floats).

/** Interleaved RGB8 to RGBA. */
export function rgbToRgba(rgb: Uint8Array, pixels: number): Uint8ClampedArray {
  const out = new Uint8ClampedArray(pixels * 4);
  for (let i = 0; i < pixels; i++) {
    out[4 * i] = rgb[3 * i];
    out[4 * i + 1] = rgb[3 * i + 1];
    out[4 * i + 2] = rgb[3 * i + 2];
    out[4 * i + 3] = 255;
  }
  return out;
}

/** Little-endian f32 values. */
export function f32le(bytes: Uint8Array): Float32Array {
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const out = new Float32Array(Math.floor(bytes.byteLength / 4));
  for (let i = 0; i < out.length; i++) {
    out[i] = view.getFloat32(4 * i, true);
  }
  return out;
}

/** One IEEE half float from its bits. */
export function halfToFloat(bits: number): number {
  const sign = bits & 0x8000 ? -1 : 1;
  const exponent = (bits >> 10) & 0x1f;
  const fraction = bits & 0x3ff;
  if (exponent === 0) {
    return sign * fraction * 2 ** -24;
  }
  if (exponent === 31) {
    return fraction ? NaN : sign * Infinity;
  }
  return sign * (1 + fraction / 1024) * 2 ** (exponent - 15);
}

/** Little-endian half floats. */
export function f16le(bytes: Uint8Array): Float32Array {
  const out = new Float32Array(Math.floor(bytes.byteLength / 2));
  for (let i = 0; i < out.length; i++) {
    out[i] = halfToFloat(bytes[2 * i] | (bytes[2 * i + 1] << 8));
  }
  return out;
}

/** u from a PNG8 grey level (the server's clamp(u · 255 / 4)). */
export function png8ToU(level: number): number {
  return (level * 4) / 255;
}
