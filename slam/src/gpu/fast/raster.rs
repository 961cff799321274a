//! One 16×16 tile's compositing and its vector-Jacobian product, in `f32`.
//!
//! The loops run splat-outer, pixel-inner: each splat visits only the pixels of its own ellipse's
//! bounding box clipped to the tile (the reference and the GPU test every pixel of the tile
//! against every splat of the tile), which is where most of the speed comes from. Per pixel the order of the
//! splats is still front to back, so the arithmetic is the reference's: `α = min(0.99, o G)`,
//! splats with `o G < 1/255` skipped, compositing stopped before `T` would fall below 1e-4. The
//! backward pass walks the tile's splats back to front from each pixel's last contributor and
//! recovers the transmittance in front of each splat by dividing out `1 - α` (as the GPU does).
//! A splat's gradient is summed over the tile's pixels in registers and written once, into
//! the slot of its intersection, so no two threads ever write the same value.
//!
//! Both passes work on neighbouring pixels of a row at once in SIMD lanes ([`Lanes`]: four
//! with SSE2, eight with AVX2 and FMA, whichever [`Simd`] the CPU has): the tile's pixel state
//! is a structure of arrays, a lane outside the ellipse or already finished is masked, never
//! branched on.
//!
//! The box, not the ellipse's chord per row, and no test for a group of lanes that are all
//! masked: both would skip work, but the branches they add depend on a square root and a
//! division per row and are mispredicted often; without them the loop runs the same number of
//! groups on every row of a splat. Measured (BENCHMARKS.md, session 19): 24 % more groups, and
//! the forward and backward passes 20–35 % faster.

use wide::f32x4;

#[cfg(target_arch = "x86_64")]
use super::lanes::F32x8;
use super::lanes::{Lanes, Simd};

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

/// Slack on a splat's pixel box for the rounding of its `f32` ends. A pixel just outside the
/// exact box has an exponent below [`TileSplat::min_power`], itself below the alpha
/// threshold's, so the box drops no pixel that the reference composites.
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
    /// Below this exponent `o exp(power) < ALPHA_MIN` for certain, so `exp` is not evaluated.
    pub min_power: f32,
    /// Half the width and half the height of the ellipse where the exponent reaches
    /// [`Self::min_power`], pixels: the splat's box, which bins it and bounds its loops.
    pub half_extent: [f32; 2],
}

impl TileSplat {
    /// Margin on [`Self::min_power`] for `f32` rounding: the alpha test itself decides near it.
    const POWER_MARGIN: f32 = 1e-3;

    /// `radius` (the extent along the major axis) bounds the box where the conic is degenerate.
    pub(super) fn new(mean: [f32; 2], conic: [f32; 3], opacity: f32, color: [f32; 3], depth: f32, radius: f32) -> Self {
        let min_power = (ALPHA_MIN as f32 / opacity).ln() - Self::POWER_MARGIN;
        let [a, b, c] = conic;
        let det = a * c - b * b;
        // The ellipse `dᵀ C d ≤ -2 m` spans `±√(-2 m Σ_xx)` in x and `±√(-2 m Σ_yy)` in y,
        // with `Σ = C⁻¹ = [c, -b; -b, a] / det`.
        let extent = |sigma: f32| (-2.0 * min_power * sigma / det).max(0.0).sqrt();
        let half_extent = if det > 0.0 { [extent(c), extent(a)] } else { [radius, radius] };
        Self { mean, conic, opacity, color, depth, min_power, half_extent }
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
        let h = s.half_extent[1] + SPAN_MARGIN_PX;
        pixel_range(s.mean[1] - h, s.mean[1] + h, self.y0, self.y1)
    }

    /// The columns of the tile within `s`'s extent, or `None`.
    fn columns(&self, s: &TileSplat) -> Option<(u32, u32)> {
        let h = s.half_extent[0] + SPAN_MARGIN_PX;
        pixel_range(s.mean[0] - h, s.mean[0] + h, self.x0, self.x1)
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

/// Per-pixel state of a tile while it is composited, one array per quantity (structure of
/// arrays) so that neighbouring pixels load into one SIMD register. Padded by a row: a box's
/// last group of lanes may reach past the tile's row (those lanes are masked).
const PADDED: usize = TILE_PIXELS + TILE_SIZE as usize;

/// One group of `L::WIDTH` pixels `x0 + j ..` of a row of a splat's box, as both passes see it:
/// `raw = o G` (0 where `o G` is below [`ALPHA_MIN`], the exponent below `min_power`, or the
/// pixel past the box's `n` pixels), `G` itself and `dx = mean.x - x`.
struct Group<L> {
    raw: L,
    gauss: L,
    dx: L,
}

/// The splat-constant factors of [`Group::of`] for one row.
struct RowSetup<L> {
    half_a: L,
    b_dy: L,
    half_c_dy2: L,
    opacity: L,
    min_power: L,
    dx0: f32,
    n: f32,
}

impl<L: Lanes> RowSetup<L> {
    #[inline(always)]
    fn new(s: &TileSplat, x0: u32, y: u32, n: usize) -> Self {
        let dy = s.mean[1] - y as f32;
        let [a, b, c] = s.conic;
        Self {
            half_a: L::splat(0.5 * a),
            b_dy: L::splat(b * dy),
            half_c_dy2: L::splat(0.5 * c * dy * dy),
            opacity: L::splat(s.opacity),
            min_power: L::splat(s.min_power),
            dx0: s.mean[0] - x0 as f32,
            n: n as f32,
        }
    }
}

impl<L: Lanes> Group<L> {
    /// The pixels `j .. j + L::WIDTH` of the row (`j` a multiple of the width below `n`).
    #[inline(always)]
    fn of(row: &RowSetup<L>, j: usize) -> Self {
        let offset = L::splat(j as f32) + L::offsets();
        let dx = L::splat(row.dx0) - offset;
        let power = -(row.half_a * dx * dx + row.half_c_dy2) - row.b_dy * dx;
        // Clamped so that the exponential stays in its range; such pixels are dropped below.
        let gauss = power.max(L::splat(-80.0)).min(L::splat(0.0)).exp_nonpositive();
        let value = row.opacity * gauss;
        let keep =
            power.cmp_ge(row.min_power) & value.cmp_ge(L::splat(ALPHA_MIN as f32)) & offset.cmp_lt(L::splat(row.n));
        Self { raw: keep.blend(value, L::splat(0.0)), gauss, dx }
    }
}

/// The composited quantities of a tile's pixels, [`PADDED`] entries each.
struct ForwardLanes {
    rgb: [[f32; PADDED]; 3],
    depth: [f32; PADDED],
    transmittance: [f32; PADDED],
    /// One past the last contributing splat's index, as `f32` (exact below 2²⁴ splats).
    last: [f32; PADDED],
    /// 1 once a pixel's compositing has stopped, else 0.
    done: [f32; PADDED],
}

/// Composites tile `rect`'s pixels from its splats (front to back) into `pixels` (tile-local,
/// [`TILE_PIXELS`] entries; those outside the image are left at their defaults), on the lanes
/// `simd` names.
pub(super) fn forward_tile(simd: Simd, rect: &TileRect, splats: &[TileSplat], pixels: &mut [PixelState]) {
    match simd {
        Simd::Sse2 => forward_lanes::<f32x4>(rect, splats, pixels),
        // SAFETY: an `Avx2Fma` exists only where the CPU has AVX2 and FMA.
        #[cfg(target_arch = "x86_64")]
        #[allow(unsafe_code)]
        Simd::Avx2Fma(_) => unsafe { forward_avx2(rect, splats, pixels) },
        #[cfg(not(target_arch = "x86_64"))]
        Simd::Avx2Fma(_) => forward_lanes::<f32x4>(rect, splats, pixels),
    }
}

/// Eight lanes: with a splat's whole box per row (a few to sixteen pixels) eight lanes took the
/// forward pass from 7.3 to 5.0 ms per iteration against four (BENCHMARKS.md, session 19).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn forward_avx2(rect: &TileRect, splats: &[TileSplat], pixels: &mut [PixelState]) {
    forward_lanes::<F32x8>(rect, splats, pixels);
}

/// [`forward_tile`] on lanes `L`; per lane the arithmetic is the scalar loop's.
#[inline(always)]
fn forward_lanes<L: Lanes>(rect: &TileRect, splats: &[TileSplat], pixels: &mut [PixelState]) {
    let mut px = ForwardLanes {
        rgb: [[0.0; PADDED]; 3],
        depth: [0.0; PADDED],
        transmittance: [1.0; PADDED],
        last: [0.0; PADDED],
        done: [0.0; PADDED],
    };
    let mut active = rect.pixels();
    let (t_min, alpha_max, one, zero) =
        (L::splat(TRANSMITTANCE_MIN as f32), L::splat(ALPHA_MAX as f32), L::splat(1.0), L::splat(0.0));
    for (k, s) in splats.iter().enumerate() {
        if active == 0 {
            break;
        }
        let Some((y0, y1)) = rect.rows(s) else { continue };
        let Some((x0, x1)) = rect.columns(s) else { continue };
        let (color, depth, index) = (s.color.map(L::splat), L::splat(s.depth), L::splat((k + 1) as f32));
        for y in y0..y1 {
            let n = (x1 - x0) as usize;
            let setup = RowSetup::<L>::new(s, x0, y, n);
            let row = rect.local(x0, y);
            for j in (0..n).step_by(L::WIDTH) {
                let i = row + j;
                // Finished pixels first: behind a saturated surface the exponentials are skipped.
                let open = L::load(&px.done, i).cmp_eq(zero);
                if open.none() {
                    continue;
                }
                let lanes = Group::of(&setup, j);
                let live = lanes.raw.cmp_gt(zero) & open;
                let alpha = lanes.raw.min(alpha_max);
                let t = L::load(&px.transmittance, i);
                let next_t = t * (one - alpha);
                let stop = live & next_t.cmp_lt(t_min);
                let add = live & !stop;
                let weight = alpha * t;
                for ch in 0..3 {
                    let v = L::load(&px.rgb[ch], i);
                    add.blend(v + color[ch] * weight, v).store(&mut px.rgb[ch], i);
                }
                let d = L::load(&px.depth, i);
                add.blend(d + depth * weight, d).store(&mut px.depth, i);
                add.blend(next_t, t).store(&mut px.transmittance, i);
                let last = L::load(&px.last, i);
                add.blend(index, last).store(&mut px.last, i);
                if stop.any() {
                    let done = L::load(&px.done, i);
                    stop.blend(one, done).store(&mut px.done, i);
                    active -= stop.count() as usize;
                }
            }
        }
    }
    for y in rect.y0..rect.y1 {
        for x in rect.x0..rect.x1 {
            let i = rect.local(x, y);
            pixels[i] = PixelState {
                rgb: [px.rgb[0][i], px.rgb[1][i], px.rgb[2][i]],
                depth: px.depth[i],
                transmittance: px.transmittance[i],
                last: px.last[i] as u32,
            };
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
/// `splats[k]`), given the forward pass's `pixels` and the cotangents, on the lanes `simd`
/// names.
pub(super) fn backward_tile(
    simd: Simd,
    rect: &TileRect,
    splats: &[TileSplat],
    pixels: &[PixelState],
    cot: &Cotangents<'_>,
    grads: &mut [SplatGrad],
) {
    match simd {
        Simd::Sse2 => backward_lanes::<f32x4>(rect, splats, pixels, cot, grads),
        // SAFETY: an `Avx2Fma` exists only where the CPU has AVX2 and FMA.
        #[cfg(target_arch = "x86_64")]
        #[allow(unsafe_code)]
        Simd::Avx2Fma(_) => unsafe { backward_avx2(rect, splats, pixels, cot, grads) },
        #[cfg(not(target_arch = "x86_64"))]
        Simd::Avx2Fma(_) => backward_lanes::<f32x4>(rect, splats, pixels, cot, grads),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn backward_avx2(
    rect: &TileRect,
    splats: &[TileSplat],
    pixels: &[PixelState],
    cot: &Cotangents<'_>,
    grads: &mut [SplatGrad],
) {
    backward_lanes::<F32x8>(rect, splats, pixels, cot, grads);
}

/// [`backward_tile`] on lanes `L`; a splat's sums are kept per lane and added at its end.
#[inline(always)]
fn backward_lanes<L: Lanes>(
    rect: &TileRect,
    splats: &[TileSplat],
    pixels: &[PixelState],
    cot: &Cotangents<'_>,
    grads: &mut [SplatGrad],
) {
    grads.fill(SplatGrad::default());
    let mut t = [1.0f32; PADDED];
    let mut last = [0.0f32; PADDED];
    let mut g_rgb = [[0.0f32; PADDED]; 3];
    let mut g_depth = [0.0f32; PADDED];
    // `g_alpha · T_final`, and the cotangent-weighted sum of what is composited behind the
    // current splat, `g_rgb · rgb_behind + g_depth · depth_behind`: one scalar per pixel.
    let mut alpha_term = [0.0f32; PADDED];
    let mut behind = [0.0f32; PADDED];
    let mut max_last = 0;
    for y in rect.y0..rect.y1 {
        for x in rect.x0..rect.x1 {
            let i = rect.local(x, y);
            let p = (y * cot.width + x) as usize;
            t[i] = pixels[i].transmittance;
            last[i] = pixels[i].last as f32;
            max_last = max_last.max(pixels[i].last);
            for ch in 0..3 {
                g_rgb[ch][i] = cot.rgb[3 * p + ch];
            }
            g_depth[i] = cot.depth[p];
            alpha_term[i] = cot.alpha[p] * t[i];
        }
    }
    let (alpha_max, one, zero) = (L::splat(ALPHA_MAX as f32), L::splat(1.0), L::splat(0.0));
    for k in (0..max_last as usize).rev() {
        let s = &splats[k];
        let Some((y0, y1)) = rect.rows(s) else { continue };
        let Some((x0, x1)) = rect.columns(s) else { continue };
        let index = L::splat(k as f32);
        let (color, depth) = (s.color.map(L::splat), L::splat(s.depth));
        let [ca, cb, cc] = s.conic.map(L::splat);
        let (mut acc_color, mut acc_depth, mut acc_opacity) = ([zero; 3], zero, zero);
        let (mut acc_conic, mut acc_mean) = ([zero; 3], [zero; 2]);
        for y in y0..y1 {
            let n = (x1 - x0) as usize;
            let setup = RowSetup::<L>::new(s, x0, y, n);
            let row = rect.local(x0, y);
            let dy = L::splat(s.mean[1] - y as f32);
            for j in (0..n).step_by(L::WIDTH) {
                let i = row + j;
                // Pixels whose compositing stopped in front of this splat first.
                let reached = index.cmp_lt(L::load(&last, i));
                if reached.none() {
                    continue;
                }
                let lanes = Group::of(&setup, j);
                let live = lanes.raw.cmp_gt(zero) & reached;
                let raw = lanes.raw;
                let clamped = raw.cmp_gt(alpha_max);
                let alpha = raw.min(alpha_max);
                let inv_one_minus = one / (one - alpha);
                let t_now = L::load(&t, i);
                let t_before = t_now * inv_one_minus;
                let weight = alpha * t_before;
                let gr = [L::load(&g_rgb[0], i), L::load(&g_rgb[1], i), L::load(&g_rgb[2], i)];
                let gd = L::load(&g_depth, i);
                // dL/dα = T_before · q - (behind - g_alpha T_final) / (1 - α), with q the
                // cotangent-weighted value of this splat: each later splat's T carries (1 - α).
                let q = gr[0] * color[0] + gr[1] * color[1] + gr[2] * color[2] + gd * depth;
                let behind_now = L::load(&behind, i);
                let g_a = t_before * q - (behind_now - L::load(&alpha_term, i)) * inv_one_minus;
                for ch in 0..3 {
                    acc_color[ch] += live.blend(gr[ch] * weight, zero);
                }
                acc_depth += live.blend(gd * weight, zero);
                live.blend(behind_now + weight * q, behind_now).store(&mut behind, i);
                let g_raw = live.blend(clamped.blend(zero, g_a), zero);
                acc_opacity += g_raw * lanes.gauss;
                let g_power = g_raw * raw;
                let dx = lanes.dx;
                acc_conic[0] += g_power * (L::splat(-0.5) * dx * dx);
                acc_conic[1] += g_power * -(dx * dy);
                acc_conic[2] += g_power * (L::splat(-0.5) * dy * dy);
                acc_mean[0] += g_power * -(ca * dx + cb * dy);
                acc_mean[1] += g_power * -(cc * dy + cb * dx);
                live.blend(t_before, t_now).store(&mut t, i);
            }
        }
        grads[k] = SplatGrad {
            mean: acc_mean.map(L::reduce_add),
            conic: acc_conic.map(L::reduce_add),
            opacity: acc_opacity.reduce_add(),
            color: acc_color.map(L::reduce_add),
            depth: acc_depth.reduce_add(),
        };
    }
}
