//! The CPU backend: the `f64` reference behind the rasteriser API, single-threaded. The fallback
//! where no GPU adapter exists, and the baseline the GPU is tested against.

use nalgebra::Isometry3;

use super::backend::{RasterBackend, RasterResult, Viewpoint};
use super::context::RasterError;
use super::reference::{self, AdamState, AlphaCutoff, Image64, Projected, Splat, TileBins};
use super::types::{
    AdamConfig, Gaussian, Gradients, PixelCotangents, RenderOutput, check_gradients, flatten, unflatten,
};
use crate::geom::PinholeCamera;

/// What backward needs of the last forward.
#[derive(Debug, Clone)]
struct Frame {
    splats: Vec<Splat>,
    camera: PinholeCamera,
    camera_from_world: Isometry3<f64>,
    projected: Vec<Option<Projected>>,
    bins: TileBins,
}

/// The reference rasteriser with the same API as [`super::GpuRasterizer`].
#[derive(Debug, Clone, Default)]
pub struct CpuRasterizer {
    cutoff: AlphaCutoff,
    frame: Option<Frame>,
    adam: AdamState,
}

fn narrow(values: &[f64]) -> Vec<f32> {
    values.iter().map(|v| *v as f32).collect()
}

fn widen(values: &[f32]) -> Vec<f64> {
    values.iter().map(|v| f64::from(*v)).collect()
}

impl CpuRasterizer {
    /// A rasteriser with the GPU's hard alpha cut-off.
    pub fn new() -> Self {
        Self::default()
    }

    /// A rasteriser with the given alpha cut-off ([`AlphaCutoff::Smooth`] for gradient checks).
    pub fn with_cutoff(cutoff: AlphaCutoff) -> Self {
        Self { cutoff, ..Self::default() }
    }
}

impl RasterBackend for CpuRasterizer {
    fn forward(&mut self, gaussians: &[Gaussian], view: &Viewpoint) -> RasterResult<RenderOutput> {
        let (camera, camera_from_world) = (view.camera(), view.camera_from_world());
        let splats: Vec<Splat> = gaussians.iter().map(Splat::from_gaussian).collect();
        let projected = reference::project(&splats, camera, camera_from_world);
        let bins = reference::bin_tiles(&projected, camera);
        let image = reference::rasterize_forward(&projected, &bins, camera.width, camera.height, self.cutoff);
        self.frame = Some(Frame { splats, camera: *camera, camera_from_world: *camera_from_world, projected, bins });
        Ok(RenderOutput {
            width: image.width,
            height: image.height,
            rgb: narrow(&image.rgb),
            depth: narrow(&image.depth),
            alpha: narrow(&image.alpha),
        })
    }

    fn backward(&mut self, cotangents: &PixelCotangents) -> RasterResult<Gradients> {
        let frame = self.frame.as_ref().ok_or_else(|| RasterError::InvalidInput("backward before forward".into()))?;
        let (width, height) = (frame.camera.width, frame.camera.height);
        cotangents.check_size(width, height)?;
        let cot = Image64 {
            width,
            height,
            rgb: widen(&cotangents.rgb),
            depth: widen(&cotangents.depth),
            alpha: widen(&cotangents.alpha),
        };
        let raster = reference::rasterize_backward(&frame.projected, &frame.bins, &cot, self.cutoff);
        let (grads, twist) =
            reference::project_backward(&frame.splats, &frame.camera, &frame.camera_from_world, &raster);
        Ok(Gradients {
            gaussians: grads.iter().map(Splat::to_gaussian).collect(),
            mean2d: raster.iter().map(|g| [g.mean2d.x as f32, g.mean2d.y as f32]).collect(),
            camera_twist: twist,
        })
    }

    fn adam_step(&mut self, gaussians: &mut [Gaussian], grads: &[Gaussian], config: &AdamConfig) -> RasterResult<()> {
        adam_step_gaussians(&mut self.adam, gaussians, grads, config)
    }
}

/// The reference's Adam step on whole Gaussians, with moments that restart from zero when the
/// number of Gaussians changes (both CPU backends use it; it is already `f32` in its state).
pub(super) fn adam_step_gaussians(
    adam: &mut AdamState,
    gaussians: &mut [Gaussian],
    grads: &[Gaussian],
    config: &AdamConfig,
) -> Result<(), RasterError> {
    check_gradients(gaussians, grads)?;
    let mut params = flatten(gaussians);
    if adam.m.len() != params.len() {
        *adam = AdamState::new(params.len());
    }
    reference::adam_step(&mut params, &flatten(grads), adam, config);
    gaussians.copy_from_slice(&unflatten(&params));
    Ok(())
}
