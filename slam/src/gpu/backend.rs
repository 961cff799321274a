//! The interface every rasteriser backend implements, and the checked viewpoint it renders from.
//!
//! [`super::Rasterizer`] picks a backend at run time and calls it through [`RasterBackend`];
//! tests and benchmarks call a backend directly the same way. A [`Viewpoint`] is checked when it
//! is built, so no backend checks the camera again.

use nalgebra::Isometry3;

use super::context::RasterError;
use super::types::{AdamConfig, Gaussian, Gradients, PixelCotangents, RenderOutput};
use crate::geom::PinholeCamera;

/// A rasteriser call's result.
pub type RasterResult<T> = Result<T, RasterError>;

/// A camera at a pose, with the camera's intrinsics checked ([`PinholeCamera::validate`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Viewpoint {
    camera: PinholeCamera,
    camera_from_world: Isometry3<f64>,
}

impl Viewpoint {
    /// `camera` at `camera_from_world`, or INVALID_INPUT when the camera is not usable.
    pub fn new(camera: &PinholeCamera, camera_from_world: &Isometry3<f64>) -> RasterResult<Self> {
        camera.validate().map_err(|e| RasterError::InvalidInput(e.to_string()))?;
        Ok(Self { camera: *camera, camera_from_world: *camera_from_world })
    }

    /// The camera (intrinsics and image size).
    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }

    /// The pose: world points into the camera frame.
    pub fn camera_from_world(&self) -> &Isometry3<f64> {
        &self.camera_from_world
    }
}

/// One differentiable rasteriser: render, the gradients of that render, an Adam step.
pub trait RasterBackend {
    /// Renders `gaussians` from `view` and keeps what [`Self::backward`] needs.
    fn forward(&mut self, gaussians: &[Gaussian], view: &Viewpoint) -> RasterResult<RenderOutput>;

    /// Gradients, at the last [`Self::forward`], of the loss whose per-pixel cotangents are given.
    fn backward(&mut self, cotangents: &PixelCotangents) -> RasterResult<Gradients>;

    /// One Adam step on `gaussians`; the moments live in the backend and restart from zero when
    /// the number of Gaussians changes.
    fn adam_step(&mut self, gaussians: &mut [Gaussian], grads: &[Gaussian], config: &AdamConfig) -> RasterResult<()>;
}
