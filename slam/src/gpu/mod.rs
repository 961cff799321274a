//! The differentiable 3D Gaussian Splatting rasteriser (docs/DESIGN.md §4.6).
//!
//! Two backends behind one API, [`Rasterizer`]: WGSL compute kernels on wgpu
//! ([`GpuRasterizer`], kernels in `gpu/shaders/`, one per stage), and the `f64` CPU reference they
//! are tested against ([`CpuRasterizer`], stages in [`reference`]). A call is
//! `forward(gaussians, camera, camera_from_world)` → RGB, unnormalised expected depth and alpha;
//! `backward(per-pixel cotangents)` → gradients for every Gaussian parameter and the 6-DoF camera
//! pose (left perturbation, `[ρ; ω]` as in [`crate::geom::se3`]); `adam_step` updates the
//! Gaussians. [`Rasterizer::auto`] takes the GPU when an adapter exists and the CPU otherwise.
//! The camera is an ideal pinhole: [`PinholeCamera::distortion`] is ignored, so renders are
//! compared with undistorted images. The GPU computes in `f32`, pose included: keep the scene
//! within a few hundred metres of the world origin.
//!
//! Stages, each with a kernel and a reference: project (cull, EWA covariance with the perspective
//! Jacobian, +0.3 px² dilation, opacity-aware extent `√(2 ln(255 o) λ_max)`, 16×16 tile counts),
//! prefix sum, radix sort by depth then stable sort by tile id, tile ranges, forward rasterise,
//! backward rasterise (float atomics: native `atomic<f32>` or a compare-exchange loop), project
//! backward with the pose gradient, Adam.

mod context;
mod cpu_backend;
mod kernels;
pub mod reference;
mod sort;
pub mod types;
mod wgpu_backend;

#[cfg(test)]
mod tests;

pub use context::{AdapterSummary, GpuContext, GpuOptions, RasterError};
pub use cpu_backend::CpuRasterizer;
pub use types::*;
pub use wgpu_backend::GpuRasterizer;

use nalgebra::Isometry3;

use crate::geom::PinholeCamera;

/// A rasteriser on either backend, with one API.
#[derive(Debug)]
pub enum Rasterizer {
    /// The `f64` reference on the CPU.
    Cpu(Box<CpuRasterizer>),
    /// The WGSL kernels on a wgpu device.
    Gpu(Box<GpuRasterizer>),
}

impl Rasterizer {
    /// The GPU backend on the default adapter if there is one, else the CPU backend (logged).
    pub fn auto() -> Self {
        match GpuContext::new().and_then(GpuRasterizer::new) {
            Ok(gpu) => Self::Gpu(Box::new(gpu)),
            Err(e) => {
                tracing::warn!(error = %e, "GPU rasteriser unavailable; using the CPU reference");
                Self::Cpu(Box::default())
            }
        }
    }

    /// "cpu", or the GPU adapter's name and backend.
    pub fn backend_name(&self) -> String {
        match self {
            Self::Cpu(_) => "cpu".into(),
            Self::Gpu(g) => {
                let info = g.context().adapter_info();
                format!("{} ({:?})", info.name, info.backend)
            }
        }
    }

    /// Renders `gaussians` seen by `camera` at `camera_from_world`.
    pub fn forward(
        &mut self,
        gaussians: &[Gaussian],
        camera: &PinholeCamera,
        camera_from_world: &Isometry3<f64>,
    ) -> Result<RenderOutput, RasterError> {
        match self {
            Self::Cpu(r) => r.forward(gaussians, camera, camera_from_world),
            Self::Gpu(r) => r.forward(gaussians, camera, camera_from_world),
        }
    }

    /// Gradients at the last [`Self::forward`] of the loss whose per-pixel cotangents are given.
    pub fn backward(&mut self, cotangents: &PixelCotangents) -> Result<Gradients, RasterError> {
        match self {
            Self::Cpu(r) => r.backward(cotangents),
            Self::Gpu(r) => r.backward(cotangents),
        }
    }

    /// One Adam step on `gaussians`; the moments live in the rasteriser and restart from zero
    /// when the number of Gaussians changes.
    pub fn adam_step(
        &mut self,
        gaussians: &mut [Gaussian],
        grads: &[Gaussian],
        config: &AdamConfig,
    ) -> Result<(), RasterError> {
        match self {
            Self::Cpu(r) => r.adam_step(gaussians, grads, config),
            Self::Gpu(r) => r.adam_step(gaussians, grads, config),
        }
    }
}
