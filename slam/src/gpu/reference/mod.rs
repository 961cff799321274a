//! The CPU reference of every rasteriser stage, in `f64`, written for clarity rather than speed.
//!
//! Each function here is the specification its WGSL kernel is tested against, and the
//! [`crate::gpu::CpuRasterizer`] backend runs them when there is no GPU. The stages:
//!
//! 1. [`project`]: world-space Gaussians to screen-space splats (cull, EWA covariance, conic,
//!    opacity-aware extent, tile rectangle).
//! 2. [`bin_tiles`]: one intersection per (splat, tile) sorted by tile then depth, and each tile's
//!    range in that list.
//! 3. [`rasterize_forward`]: front-to-back compositing per pixel.
//! 4. [`rasterize_backward`]: the vector-Jacobian product of stage 3 with respect to the splats.
//! 5. [`project_backward`]: the vector-Jacobian product of stage 1 with respect to the Gaussians
//!    and the camera pose.
//! 6. [`adam_step`]: the optimiser.
//!
//! Gradients are checked against central finite differences in `tests.rs`, with
//! [`AlphaCutoff::Smooth`] making the render C¹ in its parameters.

mod adam;
mod project;
mod raster;
mod tiles;

#[cfg(test)]
pub(crate) mod tests;

pub use adam::{AdamState, adam_step};
pub use project::{
    ProjectionPoint, ProjectionVjp, WorldCovariance, footprint, project, project_backward, project_splat,
    project_splat_backward, quat_to_matrix, quat_to_matrix_vjp,
};
pub use raster::{rasterize_backward, rasterize_forward};
pub use tiles::{TileBins, bin_tiles};

use nalgebra::{Vector2, Vector3};

use super::types::{GAUSSIAN_PARAMS, Gaussian};

/// One Gaussian in `f64`, the reference's working precision (see [`Gaussian`] for the meaning of
/// each field).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Splat {
    /// Centre in world coordinates.
    pub mean: Vector3<f64>,
    /// Log standard deviations along the local axes.
    pub log_scale: Vector3<f64>,
    /// Quaternion `[w, x, y, z]`, not necessarily unit.
    pub rotation: [f64; 4],
    /// Opacity before the sigmoid.
    pub opacity_logit: f64,
    /// Raw RGB colour.
    pub color: Vector3<f64>,
}

impl Splat {
    /// The parameters in [`Gaussian::to_array`] order.
    pub fn to_array(&self) -> [f64; GAUSSIAN_PARAMS] {
        let (m, s, q, c) = (self.mean, self.log_scale, self.rotation, self.color);
        [m.x, m.y, m.z, s.x, s.y, s.z, q[0], q[1], q[2], q[3], self.opacity_logit, c.x, c.y, c.z]
    }

    /// Inverse of [`Self::to_array`].
    pub fn from_array(p: &[f64; GAUSSIAN_PARAMS]) -> Self {
        Self {
            mean: Vector3::new(p[0], p[1], p[2]),
            log_scale: Vector3::new(p[3], p[4], p[5]),
            rotation: [p[6], p[7], p[8], p[9]],
            opacity_logit: p[10],
            color: Vector3::new(p[11], p[12], p[13]),
        }
    }

    /// Widens a [`Gaussian`] to `f64`.
    pub fn from_gaussian(g: &Gaussian) -> Self {
        Self::from_array(&g.to_array().map(f64::from))
    }

    /// Narrows to a [`Gaussian`] (rounding to `f32`).
    pub fn to_gaussian(&self) -> Gaussian {
        Gaussian::from_array(&self.to_array().map(|v| v as f32))
    }
}

/// A Gaussian after projection: what the rasteriser needs of it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projected {
    /// Projected centre in pixels.
    pub mean2d: Vector2<f64>,
    /// The inverse 2D covariance `[A, B, C]` with `power = -½(A dx² + C dy²) - B dx dy`.
    pub conic: [f64; 3],
    /// `sigmoid(opacity_logit)`.
    pub opacity: f64,
    /// Camera-frame z of the centre, metres.
    pub depth: f64,
    /// Colour, passed through.
    pub color: Vector3<f64>,
    /// Screen-space radius beyond which alpha < [`super::types::ALPHA_MIN`], pixels.
    pub radius: f64,
    /// First tile covered, `[x, y]`.
    pub tile_min: [u32; 2],
    /// One past the last tile covered, `[x, y]`; non-empty for every projected splat.
    pub tile_max: [u32; 2],
}

impl Projected {
    /// Number of tiles the splat's extent touches.
    pub fn tile_count(&self) -> u32 {
        (self.tile_max[0] - self.tile_min[0]) * (self.tile_max[1] - self.tile_min[1])
    }
}

/// The gradient of a loss with respect to one splat's [`Projected`] values.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ProjectedGrad {
    /// dL/d mean2d.
    pub mean2d: Vector2<f64>,
    /// dL/d conic `[A, B, C]`.
    pub conic: [f64; 3],
    /// dL/d opacity (activated).
    pub opacity: f64,
    /// dL/d colour.
    pub color: Vector3<f64>,
    /// dL/d depth.
    pub depth: f64,
}

/// How alpha is cut off near [`super::types::ALPHA_MIN`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AlphaCutoff {
    /// The 3DGS rule: alpha below the threshold is dropped. What the GPU does.
    #[default]
    Hard,
    /// Alpha is multiplied by a smoothstep that rises from 0 at `ALPHA_MIN` to 1 at `2·ALPHA_MIN`,
    /// so the render is C¹ in the parameters and finite differences converge. For tests.
    Smooth,
}

/// A render or its cotangents in `f64` (layout of [`super::types::RenderOutput`]).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Image64 {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Three values per pixel.
    pub rgb: Vec<f64>,
    /// One value per pixel.
    pub depth: Vec<f64>,
    /// One value per pixel.
    pub alpha: Vec<f64>,
}

impl Image64 {
    /// A zero image.
    pub fn zeros(width: u32, height: u32) -> Self {
        let n = width as usize * height as usize;
        Self { width, height, rgb: vec![0.0; 3 * n], depth: vec![0.0; n], alpha: vec![0.0; n] }
    }
}
