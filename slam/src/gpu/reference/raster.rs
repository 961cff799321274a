//! Per-pixel front-to-back alpha compositing of the splats of the pixel's tile, and its
//! vector-Jacobian product.
//!
//! For the contributing splats `i` of a pixel, in depth order: `α_i = min(0.99, o_i G_i)` with
//! `G_i = exp(-½ dᵀ Σ₂⁻¹ d)`, `d = mean2d - pixel`; splats with `o_i G_i < 1/255` are skipped, and
//! compositing stops before `T` would fall below 1e-4. `T_i = Π_{j<i} (1 - α_j)`,
//! `rgb = Σ c_i α_i T_i`, `depth = Σ z_i α_i T_i`, `alpha = 1 - T_final`.

use nalgebra::{Vector2, Vector3};

use super::{AlphaCutoff, Image64, Projected, ProjectedGrad, TileBins};
use crate::gpu::types::{ALPHA_MAX, ALPHA_MIN, TILE_SIZE, TRANSMITTANCE_MIN};

/// Alpha of one splat at one pixel and what its derivative needs.
struct AlphaEval {
    /// The alpha that is composited.
    alpha: f64,
    /// `o G`, before cut-off and clamp.
    raw: f64,
    /// `dα/d raw`.
    dalpha_draw: f64,
    /// `G`.
    gauss: f64,
    /// `mean2d - pixel`.
    d: Vector2<f64>,
}

fn eval_alpha(p: &Projected, pixel: Vector2<f64>, cutoff: AlphaCutoff) -> Option<AlphaEval> {
    let d = p.mean2d - pixel;
    let [a, b, c] = p.conic;
    let power = -0.5 * (a * d.x * d.x + c * d.y * d.y) - b * d.x * d.y;
    let gauss = power.exp();
    let raw = p.opacity * gauss;
    if raw.is_nan() || raw < ALPHA_MIN {
        return None;
    }
    let (weighted, dweighted) = match cutoff {
        AlphaCutoff::Hard => (raw, 1.0),
        AlphaCutoff::Smooth => {
            let s = ((raw - ALPHA_MIN) / ALPHA_MIN).clamp(0.0, 1.0);
            let w = s * s * (3.0 - 2.0 * s);
            let dw = 6.0 * s * (1.0 - s) / ALPHA_MIN;
            (raw * w, w + raw * dw)
        }
    };
    let (alpha, dalpha_draw) = if weighted > ALPHA_MAX { (ALPHA_MAX, 0.0) } else { (weighted, dweighted) };
    Some(AlphaEval { alpha, raw, dalpha_draw, gauss, d })
}

/// One splat that was composited into a pixel.
struct Contribution {
    splat: u32,
    eval: AlphaEval,
    /// Transmittance in front of the splat.
    t_before: f64,
}

/// Composites one pixel; returns the contributions front to back and the final transmittance.
fn composite(
    projected: &[Option<Projected>],
    list: &[u32],
    pixel: Vector2<f64>,
    cutoff: AlphaCutoff,
) -> (Vec<Contribution>, f64) {
    let mut t = 1.0;
    let mut out = Vec::new();
    for &i in list {
        let Some(p) = &projected[i as usize] else { continue };
        let Some(eval) = eval_alpha(p, pixel, cutoff) else { continue };
        let next_t = t * (1.0 - eval.alpha);
        if next_t < TRANSMITTANCE_MIN {
            break;
        }
        out.push(Contribution { splat: i, eval, t_before: t });
        t = next_t;
    }
    (out, t)
}

/// Pixel `(x, y)` of a `width`-wide image, with the index of its tile.
fn pixel_tile(x: u32, y: u32, tiles_x: u32) -> usize {
    ((y / TILE_SIZE) * tiles_x + x / TILE_SIZE) as usize
}

/// Renders RGB, unnormalised expected depth and alpha.
pub fn rasterize_forward(
    projected: &[Option<Projected>],
    bins: &TileBins,
    width: u32,
    height: u32,
    cutoff: AlphaCutoff,
) -> Image64 {
    let mut image = Image64::zeros(width, height);
    for y in 0..height {
        for x in 0..width {
            let pix = (y * width + x) as usize;
            let list = bins.tile(pixel_tile(x, y, bins.tiles_x));
            let (contribs, t_final) = composite(projected, list, Vector2::new(f64::from(x), f64::from(y)), cutoff);
            let mut rgb = Vector3::zeros();
            let mut depth = 0.0;
            for c in &contribs {
                let Some(p) = &projected[c.splat as usize] else { continue };
                let weight = c.eval.alpha * c.t_before;
                rgb += p.color * weight;
                depth += p.depth * weight;
            }
            image.rgb[3 * pix..3 * pix + 3].copy_from_slice(rgb.as_slice());
            image.depth[pix] = depth;
            image.alpha[pix] = 1.0 - t_final;
        }
    }
    image
}

/// Given the cotangents of [`rasterize_forward`]'s outputs, the gradient with respect to every
/// splat's projected values (zero for splats that touched no pixel).
pub fn rasterize_backward(
    projected: &[Option<Projected>],
    bins: &TileBins,
    cotangents: &Image64,
    cutoff: AlphaCutoff,
) -> Vec<ProjectedGrad> {
    let (width, height) = (cotangents.width, cotangents.height);
    let mut grads = vec![ProjectedGrad::default(); projected.len()];
    for y in 0..height {
        for x in 0..width {
            let pix = (y * width + x) as usize;
            let list = bins.tile(pixel_tile(x, y, bins.tiles_x));
            let pixel = Vector2::new(f64::from(x), f64::from(y));
            let (contribs, t_final) = composite(projected, list, pixel, cutoff);
            let g_rgb = Vector3::from_column_slice(&cotangents.rgb[3 * pix..3 * pix + 3]);
            let g_depth = cotangents.depth[pix];
            let g_alpha = cotangents.alpha[pix];
            // Colour and depth composited behind the current splat: T_j of every later splat
            // carries a factor (1 - α_i), which is where α_i's gradient picks them up.
            let mut rgb_behind = Vector3::zeros();
            let mut depth_behind = 0.0;
            for c in contribs.iter().rev() {
                let Some(p) = &projected[c.splat as usize] else { continue };
                let e = &c.eval;
                let weight = e.alpha * c.t_before;
                let one_minus = 1.0 - e.alpha;
                let g_a = g_rgb.dot(&(p.color * c.t_before - rgb_behind / one_minus))
                    + g_depth * (p.depth * c.t_before - depth_behind / one_minus)
                    + g_alpha * t_final / one_minus;
                let g = &mut grads[c.splat as usize];
                g.color += g_rgb * weight;
                g.depth += g_depth * weight;
                let g_raw = g_a * e.dalpha_draw;
                g.opacity += g_raw * e.gauss;
                let g_power = g_raw * e.raw;
                let [ca, cb, cc] = p.conic;
                let d = e.d;
                g.conic[0] += g_power * (-0.5 * d.x * d.x);
                g.conic[1] += g_power * (-d.x * d.y);
                g.conic[2] += g_power * (-0.5 * d.y * d.y);
                g.mean2d += g_power * Vector2::new(-(ca * d.x + cb * d.y), -(cc * d.y + cb * d.x));
                rgb_behind += p.color * weight;
                depth_behind += p.depth * weight;
            }
        }
    }
    grads
}
