//! One 16×16 tile's compositing and its vector-Jacobian product, in `f32`.
//!
//! The loops run splat-outer, pixel-inner: each splat visits only the pixels of its own ellipse
//! (row by row) clipped to the tile (the reference and the GPU test every pixel of the tile against every
//! splat of the tile), which is where most of the speed comes from. Per pixel the order of the
//! splats is still front to back, so the arithmetic is the reference's: `α = min(0.99, o G)`,
//! splats with `o G < 1/255` skipped, compositing stopped before `T` would fall below 1e-4. The
//! backward pass walks the tile's splats back to front from each pixel's last contributor and
//! recovers the transmittance in front of each splat by dividing out `1 - α` (as the GPU does).
//! A splat's gradient is summed over the tile's pixels in a register and written once, into
//! the slot of its intersection, so no two threads ever write the same value.

use wide::{CmpGe, f32x4};

use crate::gpu::types::{ALPHA_MAX, ALPHA_MIN, TILE_SIZE, TRANSMITTANCE_MIN};

/// dL/d one splat's projected values, as the backward pass sums them over a tile's pixels.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(super) struct SplatGrad {
    pub mean: [f32; 2],
    pub conic: [f32; 3],
    pub opacity: f32,
    pub color: [f32; 3],
    pub depth: f32,
}

impl SplatGrad {
    pub(super) fn add(&mut self, other: &Self) {
        for k in 0..2 {
            self.mean[k] += other.mean[k];
        }
        for k in 0..3 {
            self.conic[k] += other.conic[k];
            self.color[k] += other.color[k];
        }
        self.opacity += other.opacity;
        self.depth += other.depth;
    }
}

/// Slack on the pixel spans for the rounding of their `f32` ends. A pixel just outside the
/// exact span has an exponent below [`TileSplat::min_power`], itself below the alpha
/// threshold's, so the spans drop no pixel that the reference composites.
const SPAN_MARGIN_PX: f32 = 0.01;

/// Pixels per tile.
pub(super) const TILE_PIXELS: usize = (TILE_SIZE * TILE_SIZE) as usize;

/// One splat as a tile reads it, copied into intersection order so that a tile's splats are
/// contiguous in memory.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(super) struct TileSplat {
    pub mean: [f32; 2],
    pub conic: [f32; 3],
    pub opacity: f32,
    pub color: [f32; 3],
    pub depth: f32,
    /// Extent in pixels (see [`super::project::Splat2d::radius`]).
    pub radius: f32,
    /// Below this exponent `o exp(power) < ALPHA_MIN` for certain, so `exp` is not evaluated.
    pub min_power: f32,
}

impl TileSplat {
    /// Margin on [`Self::min_power`] for `f32` rounding: the alpha test itself decides near it.
    const POWER_MARGIN: f32 = 1e-3;

    pub(super) fn new(mean: [f32; 2], conic: [f32; 3], opacity: f32, color: [f32; 3], depth: f32, radius: f32) -> Self {
        let min_power = (ALPHA_MIN as f32 / opacity).ln() - Self::POWER_MARGIN;
        Self { mean, conic, opacity, color, depth, radius, min_power }
    }
}

/// What the forward pass leaves per pixel: the composited values, the final transmittance and
/// one past the tile-local index of the last contributing splat.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct PixelState {
    pub rgb: [f32; 3],
    pub depth: f32,
    pub transmittance: f32,
    pub last: u32,
}

impl Default for PixelState {
    fn default() -> Self {
        Self { rgb: [0.0; 3], depth: 0.0, transmittance: 1.0, last: 0 }
    }
}

/// The pixel rectangle of tile `tile` clipped to the image: `[x0, x1) × [y0, y1)`.
#[derive(Debug, Clone, Copy)]
pub(super) struct TileRect {
    pub x0: u32,
    pub x1: u32,
    pub y0: u32,
    pub y1: u32,
}

impl TileRect {
    pub(super) fn new(tile: u32, tiles_x: u32, width: u32, height: u32) -> Self {
        let (tx, ty) = (tile % tiles_x, tile / tiles_x);
        let (x0, y0) = (tx * TILE_SIZE, ty * TILE_SIZE);
        Self { x0, x1: (x0 + TILE_SIZE).min(width), y0, y1: (y0 + TILE_SIZE).min(height) }
    }

    /// The rows of the tile within `s`'s extent, or `None`.
    fn rows(&self, s: &TileSplat) -> Option<(u32, u32)> {
        pixel_range(s.mean[1] - s.radius - SPAN_MARGIN_PX, s.mean[1] + s.radius + SPAN_MARGIN_PX, self.y0, self.y1)
    }

    /// The pixels of row `y` in the tile where `s`'s exponent can reach [`TileSplat::min_power`]
    /// (the chord of its ellipse), or `None`. Solving the quadratic per row skips the corners of
    /// the bounding square, most of it for a thin splat.
    fn span(&self, s: &TileSplat, y: u32) -> Option<(u32, u32)> {
        let [a, b, c] = s.conic;
        let dy = s.mean[1] - y as f32;
        // power(dx) ≥ m  ⇔  a dx² + 2 b dy dx + (c dy² + 2 m) ≤ 0, with dx = mean.x - x.
        let half_b = b * dy;
        let disc = half_b * half_b - a * (c * dy * dy + 2.0 * s.min_power);
        if disc.is_nan() || disc < 0.0 {
            return None;
        }
        let root = disc.sqrt();
        // dx ∈ [(-half_b - root) / a, (-half_b + root) / a], so x = mean.x - dx.
        let x_lo = s.mean[0] - (-half_b + root) / a;
        let x_hi = s.mean[0] - (-half_b - root) / a;
        pixel_range(x_lo - SPAN_MARGIN_PX, x_hi + SPAN_MARGIN_PX, self.x0, self.x1)
    }

    /// Tile-local index of pixel `(x, y)`.
    fn local(&self, x: u32, y: u32) -> usize {
        ((y - self.y0) * TILE_SIZE + (x - self.x0)) as usize
    }

    fn pixels(&self) -> usize {
        ((self.x1 - self.x0) * (self.y1 - self.y0)) as usize
    }
}

/// The integer coordinates in `[lo, hi]` within `[first, end)`, as `[start, stop)`, or `None`.
/// (Truncation on clamped non-negative values: `floor` and `ceil` are library calls on the
/// baseline x86-64 target.)
#[inline(always)]
fn pixel_range(lo: f32, hi: f32, first: u32, end: u32) -> Option<(u32, u32)> {
    if hi.is_nan() || lo.is_nan() || hi < first as f32 || lo >= end as f32 {
        return None;
    }
    let lo = lo.max(first as f32);
    let start = lo as u32 + u32::from((lo as u32 as f32) < lo);
    let stop = (hi as u32 + 1).min(end);
    (start < stop).then_some((start, stop))
}

/// `o G` and `G` of splat `s` at the `n` pixels `x0, x0 + 1, ...` of row `y` (`n ≤ 16`):
/// `raw[j]` is 0 where `o G` is below [`ALPHA_MIN`] (or the exponent below `min_power`). Four
/// pixels at a time in SIMD lanes (SSE2 on the baseline x86-64 target; past the span's end they
/// are computed and ignored), so the compositing loop after it branches only on pixels that are
/// really skipped.
#[inline(always)]
fn row_alphas(s: &TileSplat, x0: u32, y: u32, n: usize, raw: &mut [f32; 16], gauss: &mut [f32; 16]) {
    let dy = s.mean[1] - y as f32;
    let [a, b, c] = s.conic;
    let (half_a, b_dy, half_c_dy2) = (f32x4::splat(0.5 * a), f32x4::splat(b * dy), f32x4::splat(0.5 * c * dy * dy));
    let (opacity, min_power) = (f32x4::splat(s.opacity), f32x4::splat(s.min_power));
    let alpha_min = f32x4::splat(ALPHA_MIN as f32);
    let dx0 = s.mean[0] - x0 as f32;
    for chunk in 0..n.div_ceil(4) {
        let first = (4 * chunk) as f32;
        let dx = f32x4::splat(dx0) - f32x4::from([first, first + 1.0, first + 2.0, first + 3.0]);
        let power = -(half_a * dx * dx + half_c_dy2) - b_dy * dx;
        // Clamped so that the exponential stays in its range; such pixels are dropped below.
        let e = power.max(f32x4::splat(-80.0)).min(f32x4::ZERO).exp();
        let value = opacity * e;
        let keep = power.cmp_ge(min_power) & value.cmp_ge(alpha_min);
        raw[4 * chunk..4 * chunk + 4].copy_from_slice(&keep.blend(value, f32x4::ZERO).to_array());
        gauss[4 * chunk..4 * chunk + 4].copy_from_slice(&e.to_array());
    }
}

/// Composites tile `rect`'s pixels from its splats (front to back) into `pixels` (tile-local,
/// [`TILE_PIXELS`] entries; those outside the image are left at their defaults).
pub(super) fn forward_tile(rect: &TileRect, splats: &[TileSplat], pixels: &mut [PixelState]) {
    pixels.fill(PixelState::default());
    let mut done = [false; TILE_PIXELS];
    let mut active = rect.pixels();
    let t_min = TRANSMITTANCE_MIN as f32;
    for (k, s) in splats.iter().enumerate() {
        if active == 0 {
            break;
        }
        let Some((y0, y1)) = rect.rows(s) else { continue };
        for y in y0..y1 {
            let Some((x0, x1)) = rect.span(s, y) else { continue };
            let n = (x1 - x0) as usize;
            let (mut raw, mut gauss) = ([0.0f32; TILE_SIZE as usize], [0.0f32; TILE_SIZE as usize]);
            row_alphas(s, x0, y, n, &mut raw, &mut gauss);
            let row = rect.local(x0, y);
            for j in 0..n {
                let i = row + j;
                if raw[j] == 0.0 || done[i] {
                    continue;
                }
                let alpha = raw[j].min(ALPHA_MAX as f32);
                let p = &mut pixels[i];
                let next_t = p.transmittance * (1.0 - alpha);
                if next_t < t_min {
                    done[i] = true;
                    active -= 1;
                    continue;
                }
                let weight = alpha * p.transmittance;
                for ch in 0..3 {
                    p.rgb[ch] += s.color[ch] * weight;
                }
                p.depth += s.depth * weight;
                p.transmittance = next_t;
                p.last = k as u32 + 1;
            }
        }
    }
}

/// The image-wide cotangents, row-major (`rgb` three per pixel).
#[derive(Debug, Clone, Copy)]
pub(super) struct Cotangents<'a> {
    pub width: u32,
    pub rgb: &'a [f32],
    pub depth: &'a [f32],
    pub alpha: &'a [f32],
}

/// The gradient of the loss with respect to each of the tile's splats (`grads[k]` for
/// `splats[k]`), given the forward pass's `pixels` and the cotangents.
pub(super) fn backward_tile(
    rect: &TileRect,
    splats: &[TileSplat],
    pixels: &[PixelState],
    cot: &Cotangents<'_>,
    grads: &mut [SplatGrad],
) {
    grads.fill(SplatGrad::default());
    let mut t = [1.0f32; TILE_PIXELS];
    let mut last = [0u32; TILE_PIXELS];
    let mut g_rgb = [[0.0f32; 3]; TILE_PIXELS];
    let mut g_depth = [0.0f32; TILE_PIXELS];
    // `g_alpha · T_final`, and the cotangent-weighted sum of what is composited behind the
    // current splat, `g_rgb · rgb_behind + g_depth · depth_behind`: one scalar per pixel.
    let mut alpha_term = [0.0f32; TILE_PIXELS];
    let mut behind = [0.0f32; TILE_PIXELS];
    let mut max_last = 0;
    for y in rect.y0..rect.y1 {
        for x in rect.x0..rect.x1 {
            let i = rect.local(x, y);
            let p = (y * cot.width + x) as usize;
            t[i] = pixels[i].transmittance;
            last[i] = pixels[i].last;
            max_last = max_last.max(last[i]);
            g_rgb[i] = [cot.rgb[3 * p], cot.rgb[3 * p + 1], cot.rgb[3 * p + 2]];
            g_depth[i] = cot.depth[p];
            alpha_term[i] = cot.alpha[p] * t[i];
        }
    }
    for k in (0..max_last as usize).rev() {
        let s = &splats[k];
        let Some((y0, y1)) = rect.rows(s) else { continue };
        let mut acc = SplatGrad::default();
        let [ca, cb, cc] = s.conic;
        for y in y0..y1 {
            let Some((x0, x1)) = rect.span(s, y) else { continue };
            let n = (x1 - x0) as usize;
            let (mut raw, mut gauss) = ([0.0f32; TILE_SIZE as usize], [0.0f32; TILE_SIZE as usize]);
            row_alphas(s, x0, y, n, &mut raw, &mut gauss);
            let row = rect.local(x0, y);
            let dy = s.mean[1] - y as f32;
            for j in 0..n {
                let i = row + j;
                if raw[j] == 0.0 || k as u32 >= last[i] {
                    continue;
                }
                let raw = raw[j];
                let (alpha, dalpha_draw) = if raw > ALPHA_MAX as f32 { (ALPHA_MAX as f32, 0.0) } else { (raw, 1.0) };
                let inv_one_minus = 1.0 / (1.0 - alpha);
                let t_before = t[i] * inv_one_minus;
                let weight = alpha * t_before;
                let gr = g_rgb[i];
                // dL/dα = T_before · q - (behind - g_alpha T_final) / (1 - α), with q the
                // cotangent-weighted value of this splat: each later splat's T carries (1 - α).
                let q = gr[0] * s.color[0] + gr[1] * s.color[1] + gr[2] * s.color[2] + g_depth[i] * s.depth;
                let g_a = t_before * q - (behind[i] - alpha_term[i]) * inv_one_minus;
                for ch in 0..3 {
                    acc.color[ch] += gr[ch] * weight;
                }
                acc.depth += g_depth[i] * weight;
                behind[i] += weight * q;
                let g_raw = g_a * dalpha_draw;
                acc.opacity += g_raw * gauss[j];
                let g_power = g_raw * raw;
                let dx = (s.mean[0] - x0 as f32) - j as f32;
                acc.conic[0] += g_power * (-0.5 * dx * dx);
                acc.conic[1] += g_power * (-dx * dy);
                acc.conic[2] += g_power * (-0.5 * dy * dy);
                acc.mean[0] += g_power * -(ca * dx + cb * dy);
                acc.mean[1] += g_power * -(cc * dy + cb * dx);
                t[i] = t_before;
            }
        }
        grads[k] = acc;
    }
}
