//! Ray casting one view: the scene with and without its moving objects, noise-free.
//!
//! One ray per pixel centre gives depth, the dynamic mask and colour; pixels on an edge between
//! two surfaces (object or face changes to a neighbour) are then re-shaded from 2×2 sub-pixel
//! rays, so silhouettes are anti-aliased while depth stays a single, unblended measurement as a
//! sensor gives. Shading is Lambertian under fixed lights (view-independent), so a static
//! surface point has the same colour in every frame: brightness constancy holds.

use nalgebra::Isometry3;

use super::config::TextureStyle;
use super::scene::{Hit, PersonPose, Scene, V3, intersect_people};
use super::texture::{albedo, is_glossy};
use scout_core::geom::PinholeCamera;

/// Noise-free render of one view.
#[derive(Debug, Clone)]
pub(crate) struct View {
    /// Colour of the full scene, linear RGB in `[0, 1]` per pixel.
    pub(crate) color: Vec<[f32; 3]>,
    /// Depth along the optical axis of the full scene, metres (0 where nothing was hit).
    pub(crate) depth_m: Vec<f32>,
    /// `|cos|` of the angle between ray and surface normal of the full scene (for dropouts).
    pub(crate) cos_incidence: Vec<f32>,
    /// Whether a moving object is the first hit.
    pub(crate) dynamic: Vec<bool>,
    /// Luma of the albedo (unlit surface colour) of the full scene's first hit at the pixel
    /// centre, 0 where nothing was hit (for depth holes on dark surfaces).
    pub(crate) albedo_luma: Vec<f32>,
    /// Whether the full scene's first hit at the pixel centre is glossy.
    pub(crate) glossy: Vec<bool>,
    /// Colour without moving objects.
    pub(crate) static_color: Vec<[f32; 3]>,
    /// Depth without moving objects, metres.
    pub(crate) static_depth_m: Vec<f32>,
}

/// Ambient light level.
const AMBIENT: f32 = 0.33;
/// A lamp under the ceiling: position, strength, and distance (m) at which it falls to half.
const LAMP: V3 = V3::new(0.4, 0.3, 2.7);
const LAMP_STRENGTH: f32 = 0.5;
const LAMP_HALF_M: f64 = 3.0;
/// Daylight from the left-hand window, travelling along this unit direction.
const SUN: V3 = V3::new(0.77, 0.26, -0.58);
const SUN_STRENGTH: f32 = 0.2;

/// Light arriving at a surface point (view-independent, no shadows, so appearance is stable).
fn irradiance(hit: &Hit) -> f32 {
    let to_lamp = LAMP - hit.point;
    let dist = to_lamp.norm();
    let lamp_cos = (hit.normal.dot(to_lamp) / dist.max(1e-9)).max(0.0) as f32;
    let falloff = (1.0 / (1.0 + (dist / LAMP_HALF_M).powi(2))) as f32;
    let sun_cos = (-hit.normal.dot(SUN)).max(0.0) as f32;
    AMBIENT + LAMP_STRENGTH * 2.0 * falloff * lamp_cos + SUN_STRENGTH * sun_cos
}

/// Shaded colour of a hit seen along `dir` (un-normalised, unit optical-axis component), and the
/// luma of its albedo.
fn shade_albedo(hit: &Hit, dir: V3, fx: f64, style: TextureStyle) -> ([f32; 3], f32) {
    let dir_len = dir.norm();
    let cos = (hit.normal.dot(dir) / dir_len).abs().max(0.05);
    // Pixel footprint on the surface: range / focal length, stretched by the slant. The square
    // root is a compromise between blurring grazing floors and aliasing them.
    let footprint_m = (hit.t * dir_len / fx / cos.sqrt()) as f32;
    let a = albedo(hit, footprint_m, style);
    let e = irradiance(hit);
    let luma = 0.299 * a[0] + 0.587 * a[1] + 0.114 * a[2];
    ([(a[0] * e).clamp(0.0, 1.0), (a[1] * e).clamp(0.0, 1.0), (a[2] * e).clamp(0.0, 1.0)], luma)
}

/// Shaded colour of a hit seen along `dir`.
fn shade(hit: &Hit, dir: V3, fx: f64, style: TextureStyle) -> [f32; 3] {
    shade_albedo(hit, dir, fx, style).0
}

/// Renders `world_from_camera`'s view of `scene` with `people` in it.
pub(crate) fn render_view(
    scene: &Scene,
    people: &[PersonPose],
    camera: &PinholeCamera,
    world_from_camera: &Isometry3<f64>,
) -> View {
    let width = camera.width as usize;
    let height = camera.height as usize;
    let n = width * height;
    let style = scene.texture;
    let r = world_from_camera.rotation.to_rotation_matrix();
    let m = r.matrix();
    let t = world_from_camera.translation.vector;
    let origin = V3::new(t.x, t.y, t.z);
    // Camera ray through pixel (u, v), in world axes, with unit component along the optical axis
    // so the ray parameter of a hit is its depth.
    let ray = |u: f64, v: f64| {
        let (x, y) = ((u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy);
        V3::new(
            m[(0, 0)] * x + m[(0, 1)] * y + m[(0, 2)],
            m[(1, 0)] * x + m[(1, 1)] * y + m[(1, 2)],
            m[(2, 0)] * x + m[(2, 1)] * y + m[(2, 2)],
        )
    };
    // Nearest hits: (static, dynamic-or-static).
    let cast = |dir: V3| {
        let static_hit = scene.intersect_static(origin, dir, dir.recip());
        let person_hit = intersect_people(people, origin, dir);
        let full = match (person_hit, static_hit) {
            (Some(p), Some(s)) if p.t < s.t => Some(p),
            (Some(p), None) => Some(p),
            (_, s) => s,
        };
        (static_hit, full)
    };

    let mut view = View {
        color: vec![[0.0; 3]; n],
        depth_m: vec![0.0; n],
        cos_incidence: vec![0.0; n],
        dynamic: vec![false; n],
        albedo_luma: vec![0.0; n],
        glossy: vec![false; n],
        static_color: vec![[0.0; 3]; n],
        static_depth_m: vec![0.0; n],
    };
    let mut full_id = vec![u32::MAX; n];
    let mut static_id = vec![u32::MAX; n];
    for y in 0..height {
        for x in 0..width {
            let i = y * width + x;
            let dir = ray(x as f64, y as f64);
            let (static_hit, full) = cast(dir);
            if let Some(hit) = static_hit {
                let (c, luma) = shade_albedo(&hit, dir, camera.fx, style);
                view.static_color[i] = c;
                view.static_depth_m[i] = hit.t as f32;
                static_id[i] = hit.id;
                if !full.is_some_and(|f| f.dynamic) {
                    view.color[i] = c;
                    view.albedo_luma[i] = luma;
                    view.glossy[i] = is_glossy(&hit);
                }
            }
            if let Some(hit) = full {
                if hit.dynamic {
                    let (c, luma) = shade_albedo(&hit, dir, camera.fx, style);
                    view.color[i] = c;
                    view.albedo_luma[i] = luma;
                    view.glossy[i] = is_glossy(&hit);
                }
                view.depth_m[i] = hit.t as f32;
                view.cos_incidence[i] = (hit.normal.dot(dir) / dir.norm()).abs() as f32;
                view.dynamic[i] = hit.dynamic;
                full_id[i] = hit.id;
            }
        }
    }

    // Anti-alias silhouettes and creases: 2×2 sub-pixel rays where an id differs from a neighbour.
    let on_edge = |ids: &[u32], x: usize, y: usize| {
        let id = ids[y * width + x];
        (x > 0 && ids[y * width + x - 1] != id)
            || (x + 1 < width && ids[y * width + x + 1] != id)
            || (y > 0 && ids[(y - 1) * width + x] != id)
            || (y + 1 < height && ids[(y + 1) * width + x] != id)
    };
    const OFFSETS: [(f64, f64); 4] = [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)];
    for y in 0..height {
        for x in 0..width {
            let i = y * width + x;
            let full_edge = on_edge(&full_id, x, y);
            let static_edge = on_edge(&static_id, x, y);
            if !full_edge && !static_edge {
                continue;
            }
            let (mut full_sum, mut static_sum) = ([0.0f32; 3], [0.0f32; 3]);
            for (dx, dy) in OFFSETS {
                let dir = ray(x as f64 + dx, y as f64 + dy);
                let (static_hit, full) = cast(dir);
                let static_c = static_hit.map(|h| shade(&h, dir, camera.fx, style)).unwrap_or([0.0; 3]);
                let full_c = match full {
                    Some(h) if h.dynamic => shade(&h, dir, camera.fx, style),
                    Some(_) => static_c,
                    None => [0.0; 3],
                };
                for c in 0..3 {
                    full_sum[c] += 0.25 * full_c[c];
                    static_sum[c] += 0.25 * static_c[c];
                }
            }
            if full_edge {
                view.color[i] = full_sum;
            }
            if static_edge {
                view.static_color[i] = static_sum;
            }
        }
    }
    view
}
