// Heat maps for u_track, u_map and depth: values to RGBA with the turbo colour map (Google's
// polynomial fit), and the colour bar beside them.

/** Turbo at `t` ∈ [0, 1] as [r, g, b] in 0–255. */
export function turbo(t: number): [number, number, number] {
  const x = Math.min(1, Math.max(0, t));
  const r = 0.13572138 + x * (4.6153926 + x * (-42.66032258 + x * (132.13108234 + x * (-152.94239396 + x * 59.28637943))));
  const g = 0.09140261 + x * (2.19418839 + x * (4.84296658 + x * (-14.18503333 + x * (4.27729857 + x * 2.82956604))));
  const b = 0.1066733 + x * (12.64194608 + x * (-60.58204836 + x * (110.36276771 + x * (-89.90310912 + x * 27.34824973))));
  const byte = (v: number) => Math.round(255 * Math.min(1, Math.max(0, v)));
  return [byte(r), byte(g), byte(b)];
}

/** RGBA pixels of `values` mapped from [lo, hi] by turbo; non-finite values are transparent. */
export function heatmap(values: ArrayLike<number>, lo: number, hi: number): Uint8ClampedArray {
  const out = new Uint8ClampedArray(values.length * 4);
  const span = hi > lo ? hi - lo : 1;
  for (let i = 0; i < values.length; i++) {
    const v = values[i];
    if (!Number.isFinite(v)) {
      continue;
    }
    const [r, g, b] = turbo((v - lo) / span);
    out.set([r, g, b, 255], 4 * i);
  }
  return out;
}

/** The range a heat map spans: [min, max] of the finite values (a small span if all equal). */
export function finiteRange(values: ArrayLike<number>): [number, number] {
  let lo = Infinity;
  let hi = -Infinity;
  for (let i = 0; i < values.length; i++) {
    const v = values[i];
    if (Number.isFinite(v)) {
      lo = Math.min(lo, v);
      hi = Math.max(hi, v);
    }
  }
  if (!(hi >= lo)) {
    return [0, 1];
  }
  return hi > lo ? [lo, hi] : [lo, lo + 1e-6];
}
