//! The projection of one Gaussian to a screen-space splat in `f32`, and its vector-Jacobian
//! product with the pose gradient: the same rules as the reference's `project.rs` (cull, EWA
//! covariance with the perspective Jacobian, dilation, opacity-aware extent, tile rectangle),
//! computed on the stack with no allocation.

use nalgebra::{Matrix2, Matrix2x3, Matrix3, Vector2, Vector3};

use super::raster::{SplatGrad, TileSplat};
use crate::gpu::reference::{ProjectionPoint, WorldCovariance, footprint};
use crate::gpu::types::{COV_DILATION_PX2, GUARD_BAND, Gaussian, NEAR_PLANE_M, TILE_SIZE};

/// The camera of one render in `f32`: intrinsics, image size in tiles, and `camera_from_world`.
#[derive(Debug, Clone, Copy)]
pub(super) struct View {
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    pub width: u32,
    pub height: u32,
    pub tiles_x: u32,
    pub tiles_y: u32,
    /// `camera_from_world` rotation.
    pub rotation: Matrix3<f32>,
    /// `camera_from_world` translation.
    pub translation: Vector3<f32>,
}

/// A Gaussian after projection; `visible == false` when it was culled (then nothing else is set).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(super) struct Splat2d {
    pub visible: bool,
    /// What the rasteriser reads of it.
    pub raster: TileSplat,
    /// First tile covered and one past the last, `[x, y]`.
    pub tile_min: [u32; 2],
    pub tile_max: [u32; 2],
}

/// What the backward pass needs again of the forward projection.
struct Geometry {
    t: Vector3<f32>,
    cov: WorldCovariance<f32>,
    j: Matrix2x3<f32>,
    conic: Matrix2<f32>,
    splat: Splat2d,
}

/// The tiles `[first, end)` that `centre ± radius` touches along one axis. (Clamped before
/// truncating, which is then `floor`: `floor` itself is a library call on baseline x86-64.)
fn tile_span(centre: f32, radius: f32, tiles: u32) -> (u32, u32) {
    let size = TILE_SIZE as f32;
    let clamp = |v: f32| v.clamp(0.0, tiles as f32) as u32;
    (clamp((centre - radius) / size), clamp((centre + radius) / size + 1.0))
}

fn geometry(g: &Gaussian, view: &View) -> Option<Geometry> {
    if !g.to_array().iter().all(|v| v.is_finite()) {
        return None;
    }
    let t = view.rotation * Vector3::from(g.mean) + view.translation;
    if t.z.is_nan() || t.z <= NEAR_PLANE_M as f32 {
        return None;
    }
    let (fx, fy) = (view.fx, view.fy);
    let mean = [fx * t.x / t.z + view.cx, fy * t.y / t.z + view.cy];
    let band = GUARD_BAND as f32;
    let outside = |v: f32, size: u32| v < -band * size as f32 || v > (1.0 + band) * size as f32;
    if outside(mean[0], view.width) || outside(mean[1], view.height) {
        return None;
    }
    let cov = WorldCovariance::new(Vector3::from(g.log_scale), g.rotation)?;
    let sigma3 = cov.sigma3;
    let j = Matrix2x3::new(fx / t.z, 0.0, -fx * t.x / (t.z * t.z), 0.0, fy / t.z, -fy * t.y / (t.z * t.z));
    let tm = j * view.rotation;
    let sigma2 = tm * sigma3 * tm.transpose() + Matrix2::identity() * COV_DILATION_PX2 as f32;
    let opacity = g.opacity();
    let (conic, radius) = footprint(&sigma2, opacity)?;
    let raster = TileSplat::new(mean, conic, opacity, g.color, t.z, radius);
    // The tiles of the ellipse's axis-aligned extent: for a thin, slanted splat fewer than the
    // square of its radius.
    let (x0, x1) = tile_span(mean[0], raster.half_extent[0], view.tiles_x);
    let (y0, y1) = tile_span(mean[1], raster.half_extent[1], view.tiles_y);
    if x0 >= x1 || y0 >= y1 {
        return None;
    }
    let splat = Splat2d { visible: true, raster, tile_min: [x0, y0], tile_max: [x1, y1] };
    let conic = Matrix2::new(conic[0], conic[1], conic[1], conic[2]);
    Some(Geometry { t, cov, j, conic, splat })
}

/// Projects one Gaussian (culled: `visible == false`).
pub(super) fn project(g: &Gaussian, view: &View) -> Splat2d {
    geometry(g, view).map_or_else(Splat2d::default, |geo| geo.splat)
}

/// The vector-Jacobian product of [`project`]: dL/d the Gaussian's parameters (in the field
/// layout of [`Gaussian`]) and its share of dL/dδ for `camera_from_world ← exp(δ) ·
/// camera_from_world` (`[ρ; ω]`). Zero for a culled Gaussian.
pub(super) fn project_backward(g: &Gaussian, view: &View, grad: &SplatGrad) -> (Gaussian, [f32; 6]) {
    let Some(geo) = geometry(g, view) else {
        return (Gaussian::default(), [0.0; 6]);
    };
    let point = ProjectionPoint {
        t: geo.t,
        w: view.rotation,
        j: geo.j,
        conic: geo.conic,
        sigma3: geo.cov.sigma3,
        focal: (view.fx, view.fy),
    };
    let vjp = point.vjp(&Vector2::from(grad.mean), grad.conic, grad.depth);
    let (g_log_scale, g_q) = geo.cov.backward(&vjp.sigma3);
    let o = geo.splat.raster.opacity;
    let out = Gaussian {
        mean: vjp.mean.into(),
        log_scale: g_log_scale.into(),
        rotation: g_q,
        opacity_logit: grad.opacity * o * (1.0 - o),
        color: grad.color,
    };
    (out, vjp.twist.into())
}
