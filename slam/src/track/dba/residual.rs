//! The flow residual of one edge pixel and its analytic Jacobians, plus the public reprojection
//! helpers built on the same projection.
//!
//! A source pixel `p = (u, v)` with inverse depth `d` is the homogeneous point
//! `X̄ = [q; d]`, `q = [(u − cx)/fx, (v − cy)/fy, 1]` (the point `q / d` scaled by `d`, which the
//! projection ignores). In the target camera it is `P = R q + t d` with `[R | t] = T_j T_i⁻¹`, so
//! `P` is linear in `d` (DROID's trick) and the true target depth is `Z_j = P_z / d`.
//! The residual is `r = f̃ − Π(P)`.
//!
//! Jacobians are of `Π(P)` (the residual's are their negatives) under left perturbations
//! `T ← exp(δ) T`, `δ = [ρ; ω]`:
//! - `∂P/∂δ_j = [d I, −[P]×]`, so `∂Π/∂δ_j` has the familiar rows
//!   `fx [d/z, 0, −d x/z, −x y, 1 + x², −y]` and `fy [0, d/z, −d y/z, −(1 + y²), x y, x]`
//!   with `x = P_x/P_z`, `y = P_y/P_z`, `z = P_z`;
//! - `T_j T_i⁻¹` becomes `exp(δ_j) exp(−Ad(T_j T_i⁻¹) δ_i) T_j T_i⁻¹`, so
//!   `∂Π/∂δ_i = −(∂Π/∂δ_j) Ad(T_j T_i⁻¹)`: the solver never forms it per pixel, it moves whole
//!   per-edge blocks with the adjoint;
//! - `∂Π/∂d = J_Π t`.

use nalgebra::{Isometry3, Matrix6};

use crate::geom::{PinholeCamera, se3};

/// A point counts as in front of a camera only beyond this depth (same units as the scene):
/// the projection divides by it. Matches [`PinholeCamera::project`].
const MIN_FRONT_DEPTH: f64 = 1e-9;

/// Half a pixel: the grid's pixel centres are at integer coordinates, so the image covers
/// `[−0.5, W − 0.5] × [−0.5, H − 0.5]`.
const HALF_PIXEL: f64 = 0.5;

/// The relative pose of an edge, `T_j T_i⁻¹`, in the form the per-pixel loop wants.
#[derive(Debug, Clone)]
pub(crate) struct EdgeGeometry {
    /// Rotation of `T_j T_i⁻¹`, row-major.
    pub(crate) rotation: [[f64; 3]; 3],
    /// Translation of `T_j T_i⁻¹`.
    pub(crate) translation: [f64; 3],
    /// `Ad(T_j T_i⁻¹)`, which maps the target-pose Jacobian to the source-pose one.
    pub(crate) adjoint: Matrix6<f64>,
}

impl EdgeGeometry {
    /// The geometry of the edge from `source_from_world` (T_i) to `target_from_world` (T_j).
    pub(crate) fn new(source_from_world: &Isometry3<f64>, target_from_world: &Isometry3<f64>) -> Self {
        let target_from_source = target_from_world * source_from_world.inverse();
        let r = target_from_source.rotation.to_rotation_matrix().into_inner();
        let t = target_from_source.translation.vector;
        Self {
            rotation: [
                [r[(0, 0)], r[(0, 1)], r[(0, 2)]],
                [r[(1, 0)], r[(1, 1)], r[(1, 2)]],
                [r[(2, 0)], r[(2, 1)], r[(2, 2)]],
            ],
            translation: [t.x, t.y, t.z],
            adjoint: se3::adjoint(&target_from_source),
        }
    }

    /// `P = R q + t d` for the normalised source ray `q = [qx, qy, 1]`.
    #[inline(always)]
    fn transform(&self, q: [f64; 2], d: f64) -> [f64; 3] {
        let r = &self.rotation;
        let t = &self.translation;
        [
            r[0][0] * q[0] + r[0][1] * q[1] + r[0][2] + t[0] * d,
            r[1][0] * q[0] + r[1][1] * q[1] + r[1][2] + t[1] * d,
            r[2][0] * q[0] + r[2][1] * q[1] + r[2][2] + t[2] * d,
        ]
    }
}

/// Which projections count as valid residuals.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Gate {
    /// Smallest allowed target depth `Z_j`.
    min_depth: f64,
    /// Largest allowed `u` (the smallest is `−0.5`).
    max_u: f64,
    /// Largest allowed `v`.
    max_v: f64,
}

impl Gate {
    /// The gate for a grid camera and an optional metric minimum depth.
    pub(crate) fn new(camera: &PinholeCamera, min_depth_m: Option<f64>) -> Self {
        Self {
            min_depth: min_depth_m.unwrap_or(0.0).max(MIN_FRONT_DEPTH),
            max_u: f64::from(camera.width) - HALF_PIXEL,
            max_v: f64::from(camera.height) - HALF_PIXEL,
        }
    }
}

/// The pinhole intrinsics as plain numbers, and the normalised ray of a grid pixel.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Intrinsics {
    pub(crate) fx: f64,
    pub(crate) fy: f64,
    pub(crate) cx: f64,
    pub(crate) cy: f64,
    pub(crate) width: usize,
}

impl Intrinsics {
    /// The intrinsics of `camera` (distortion is ignored: the grid is rectified).
    pub(crate) fn new(camera: &PinholeCamera) -> Self {
        Self { fx: camera.fx, fy: camera.fy, cx: camera.cx, cy: camera.cy, width: camera.width as usize }
    }

    /// `[(u − cx)/fx, (v − cy)/fy]` of the row-major grid pixel `index`.
    #[inline(always)]
    pub(crate) fn ray(&self, index: usize) -> [f64; 2] {
        let u = (index % self.width) as f64;
        let v = (index / self.width) as f64;
        [(u - self.cx) / self.fx, (v - self.cy) / self.fy]
    }

    /// The grid coordinates of pixel `index`.
    #[inline(always)]
    fn pixel(&self, index: usize) -> [f64; 2] {
        [(index % self.width) as f64, (index / self.width) as f64]
    }
}

/// The projection of one edge pixel and its Jacobians (of the projection, not the residual).
#[derive(Debug, Clone, Copy)]
pub(crate) struct PixelJacobian {
    /// `Π(P)`, pixels in the target grid.
    pub(crate) projected: [f64; 2],
    /// `∂Π_u/∂δ_j`.
    pub(crate) du_dpose: [f64; 6],
    /// `∂Π_v/∂δ_j`.
    pub(crate) dv_dpose: [f64; 6],
    /// `[∂Π_u/∂d, ∂Π_v/∂d]`.
    pub(crate) d_ddepth: [f64; 2],
}

/// Projects ray `q` at inverse depth `d` through the edge; `None` where the gate rejects it.
#[inline(always)]
pub(crate) fn project(k: &Intrinsics, edge: &EdgeGeometry, gate: &Gate, q: [f64; 2], d: f64) -> Option<[f64; 2]> {
    let p = edge.transform(q, d);
    // `P_z = d Z_j` with `d > 0`, so the depth test needs no division.
    let deep_enough = p[2] > gate.min_depth * d;
    if !deep_enough {
        return None;
    }
    let inv_z = 1.0 / p[2];
    let u = k.fx * p[0] * inv_z + k.cx;
    let v = k.fy * p[1] * inv_z + k.cy;
    let inside = u >= -HALF_PIXEL && u <= gate.max_u && v >= -HALF_PIXEL && v <= gate.max_v;
    inside.then_some([u, v])
}

/// [`project`] with the Jacobians with respect to the target pose and the inverse depth.
#[inline(always)]
pub(crate) fn project_with_jacobian(
    k: &Intrinsics,
    edge: &EdgeGeometry,
    gate: &Gate,
    q: [f64; 2],
    d: f64,
) -> Option<PixelJacobian> {
    let p = edge.transform(q, d);
    let deep_enough = p[2] > gate.min_depth * d;
    if !deep_enough {
        return None;
    }
    let inv_z = 1.0 / p[2];
    let x = p[0] * inv_z;
    let y = p[1] * inv_z;
    let u = k.fx * x + k.cx;
    let v = k.fy * y + k.cy;
    let inside = u >= -HALF_PIXEL && u <= gate.max_u && v >= -HALF_PIXEL && v <= gate.max_v;
    if !inside {
        return None;
    }
    let a = k.fx * inv_z;
    let b = k.fy * inv_z;
    let t = &edge.translation;
    Some(PixelJacobian {
        projected: [u, v],
        du_dpose: [a * d, 0.0, -a * d * x, -k.fx * x * y, k.fx * (1.0 + x * x), -k.fx * y],
        dv_dpose: [0.0, b * d, -b * d * y, -k.fy * (1.0 + y * y), k.fy * x * y, k.fy * x],
        d_ddepth: [a * (t[0] - x * t[2]), b * (t[1] - y * t[2])],
    })
}

/// The projection of an edge pixel and its residual Jacobians `(Π, ∂r/∂δ_i, ∂r/∂δ_j, ∂r/∂d)`.
#[cfg(test)]
pub(crate) type ResidualJacobians =
    ([f64; 2], nalgebra::Matrix2x6<f64>, nalgebra::Matrix2x6<f64>, nalgebra::Vector2<f64>);

/// The full residual Jacobians of one edge pixel as matrices — `∂r/∂δ_i`, `∂r/∂δ_j`, `∂r/∂d` —
/// with the residual `r = f̃ − Π`. The solver uses the per-row form; tests and reference
/// assemblies use this.
#[cfg(test)]
pub(crate) fn residual_jacobians(
    k: &Intrinsics,
    edge: &EdgeGeometry,
    gate: &Gate,
    q: [f64; 2],
    d: f64,
) -> Option<ResidualJacobians> {
    let j = project_with_jacobian(k, edge, gate, q, d)?;
    let mut d_target = nalgebra::Matrix2x6::zeros();
    for c in 0..6 {
        d_target[(0, c)] = -j.du_dpose[c];
        d_target[(1, c)] = -j.dv_dpose[c];
    }
    let d_source = -d_target * edge.adjoint;
    Some((j.projected, d_source, d_target, -nalgebra::Vector2::new(j.d_ddepth[0], j.d_ddepth[1])))
}

/// The reprojection of every grid pixel of keyframe `source` into keyframe `target` under the
/// given poses (camera from world) and the source's inverse depths: for initialising flow targets
/// and for mean-flow keyframe decisions. A pixel is `[NaN, NaN]` where its inverse depth is not
/// positive and finite or its point is not in front of the target camera; pixels landing outside
/// the target image are returned as they are (the solver ignores them).
pub fn reproject(
    camera: &PinholeCamera,
    source_from_world: &Isometry3<f64>,
    target_from_world: &Isometry3<f64>,
    inverse_depth: &[f32],
) -> Vec<[f32; 2]> {
    let k = Intrinsics::new(camera);
    let edge = EdgeGeometry::new(source_from_world, target_from_world);
    inverse_depth
        .iter()
        .enumerate()
        .map(|(index, &d)| {
            reproject_pixel(&k, &edge, index, f64::from(d)).map_or([f32::NAN; 2], |[u, v]| [u as f32, v as f32])
        })
        .collect()
}

/// Mean flow magnitude (pixels at grid resolution) of reprojecting `source` into `target`
/// against the identity, over the pixels [`reproject`] finds valid; `None` without any.
pub fn mean_flow(
    camera: &PinholeCamera,
    source_from_world: &Isometry3<f64>,
    target_from_world: &Isometry3<f64>,
    inverse_depth: &[f32],
) -> Option<f64> {
    let k = Intrinsics::new(camera);
    let edge = EdgeGeometry::new(source_from_world, target_from_world);
    let (sum, count) = inverse_depth.iter().enumerate().fold((0.0, 0usize), |(sum, count), (index, &d)| {
        match reproject_pixel(&k, &edge, index, f64::from(d)) {
            Some([u, v]) => {
                let [u0, v0] = k.pixel(index);
                (sum + (u - u0).hypot(v - v0), count + 1)
            }
            None => (sum, count),
        }
    });
    (count > 0).then(|| sum / count as f64)
}

/// One pixel of [`reproject`]: no image-bounds test, only positivity and front-of-camera.
fn reproject_pixel(k: &Intrinsics, edge: &EdgeGeometry, index: usize, d: f64) -> Option<[f64; 2]> {
    let usable = d > 0.0 && d.is_finite();
    if !usable {
        return None;
    }
    let p = edge.transform(k.ray(index), d);
    let in_front = p[2] > MIN_FRONT_DEPTH * d;
    if !in_front {
        return None;
    }
    Some([k.fx * p[0] / p[2] + k.cx, k.fy * p[1] / p[2] + k.cy])
}
