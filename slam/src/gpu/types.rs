//! The data model shared by both rasteriser backends: Gaussians, renders, per-pixel cotangents,
//! gradients, Adam settings, and the constants every stage (CPU reference and WGSL) agrees on.

use nalgebra::Vector6;

/// Side of a square screen tile in pixels; one GPU workgroup rasterises one tile.
pub const TILE_SIZE: u32 = 16;
/// Splats whose mean is closer to the camera than this (metres, camera z) are culled: the
/// perspective Jacobian blows up as z → 0.
pub const NEAR_PLANE_M: f64 = 0.01;
/// Splats whose projected mean lies further outside the image than this fraction of the image
/// size are culled. 3DGS clamps the Jacobian at 1.3 × the half field of view instead; culling keeps
/// the render differentiable everywhere it is non-zero.
pub const GUARD_BAND: f64 = 0.15;
/// Added to the diagonal of every 2D covariance (px²), as in 3DGS: a splat is never thinner than
/// about a pixel, which is a cheap low-pass filter.
pub const COV_DILATION_PX2: f64 = 0.3;
/// A splat contributes to a pixel only where its alpha is at least this (8-bit visibility).
pub const ALPHA_MIN: f64 = 1.0 / 255.0;
/// Alpha is clamped to this so that `1 - alpha` never vanishes: the backward pass divides by it.
pub const ALPHA_MAX: f64 = 0.99;
/// Compositing stops before a splat would take the transmittance below this.
pub const TRANSMITTANCE_MIN: f64 = 1e-4;
/// Number of `f32` parameters of one Gaussian (see [`Gaussian::to_array`] for their order).
pub const GAUSSIAN_PARAMS: usize = 14;

/// One 3D Gaussian, in the unconstrained parameters the optimiser updates.
///
/// Colour is SH degree 0 stored as raw linear RGB with no activation: the render is the
/// alpha-weighted sum of these values, unclamped, so a caller that wants `[0, 1]` clamps the
/// image, not the parameters.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Gaussian {
    /// Centre in world coordinates, metres.
    pub mean: [f32; 3],
    /// Natural logarithm of the standard deviations along the Gaussian's local axes, metres.
    pub log_scale: [f32; 3],
    /// Orientation as a quaternion `[w, x, y, z]`; need not be unit length (it is normalised
    /// where it is used, and the gradient accounts for that).
    pub rotation: [f32; 4],
    /// Opacity before the sigmoid.
    pub opacity_logit: f32,
    /// Raw linear RGB colour.
    pub color: [f32; 3],
}

impl Gaussian {
    /// The parameters flattened in the order of the GPU buffers: mean (0..3), log-scale (3..6),
    /// rotation wxyz (6..10), opacity logit (10), colour (11..14).
    pub fn to_array(&self) -> [f32; GAUSSIAN_PARAMS] {
        let [mx, my, mz] = self.mean;
        let [sx, sy, sz] = self.log_scale;
        let [qw, qx, qy, qz] = self.rotation;
        let [r, g, b] = self.color;
        [mx, my, mz, sx, sy, sz, qw, qx, qy, qz, self.opacity_logit, r, g, b]
    }

    /// Inverse of [`Self::to_array`].
    pub fn from_array(p: &[f32; GAUSSIAN_PARAMS]) -> Self {
        Self {
            mean: [p[0], p[1], p[2]],
            log_scale: [p[3], p[4], p[5]],
            rotation: [p[6], p[7], p[8], p[9]],
            opacity_logit: p[10],
            color: [p[11], p[12], p[13]],
        }
    }

    /// The activated opacity, `sigmoid(opacity_logit)`.
    pub fn opacity(&self) -> f32 {
        1.0 / (1.0 + (-self.opacity_logit).exp())
    }
}

/// Flattens Gaussians into the packed `f32` layout of [`Gaussian::to_array`].
pub fn flatten(gaussians: &[Gaussian]) -> Vec<f32> {
    gaussians.iter().flat_map(|g| g.to_array()).collect()
}

/// Inverse of [`flatten`]; a trailing partial record is ignored.
pub fn unflatten(values: &[f32]) -> Vec<Gaussian> {
    values
        .chunks_exact(GAUSSIAN_PARAMS)
        .map(|c| {
            let mut p = [0.0; GAUSSIAN_PARAMS];
            p.copy_from_slice(c);
            Gaussian::from_array(&p)
        })
        .collect()
}

/// A rendered view. Images are row-major, pixel `(x, y)` at index `y * width + x`, centres at
/// integer coordinates; the background is black and fully transparent.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RenderOutput {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Composited colour, three values per pixel: `Σ c_i α_i T_i`.
    pub rgb: Vec<f32>,
    /// Expected camera-z depth, not normalised: `Σ z_i α_i T_i` (metres). Divide by `alpha` for the
    /// depth of the visible surface; unnormalised keeps the gradient free of a division.
    pub depth: Vec<f32>,
    /// Accumulated opacity `1 - Π (1 - α_i)`.
    pub alpha: Vec<f32>,
}

/// The gradient of a scalar loss with respect to each output of a render (same layout as
/// [`RenderOutput`]).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PixelCotangents {
    /// dL/d rgb, three values per pixel.
    pub rgb: Vec<f32>,
    /// dL/d depth, one value per pixel.
    pub depth: Vec<f32>,
    /// dL/d alpha, one value per pixel.
    pub alpha: Vec<f32>,
}

impl PixelCotangents {
    /// INVALID_INPUT unless there is one cotangent per value of a `width × height` render.
    pub fn check_size(&self, width: u32, height: u32) -> Result<(), super::context::RasterError> {
        let n = width as usize * height as usize;
        if self.rgb.len() != 3 * n || self.depth.len() != n || self.alpha.len() != n {
            return Err(super::context::RasterError::InvalidInput(format!(
                "cotangents do not match the {width}x{height} render"
            )));
        }
        Ok(())
    }

    /// All-zero cotangents for a `width × height` image.
    pub fn zeros(width: u32, height: u32) -> Self {
        let n = width as usize * height as usize;
        Self { rgb: vec![0.0; 3 * n], depth: vec![0.0; n], alpha: vec![0.0; n] }
    }
}

/// Gradients of a loss with respect to the Gaussians and the camera pose.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Gradients {
    /// dL/d parameters, one record per Gaussian in the field layout of [`Gaussian`]; zero for
    /// culled Gaussians.
    pub gaussians: Vec<Gaussian>,
    /// dL/d projected 2D mean (pixels) per Gaussian: the screen-space gradient densification
    /// heuristics threshold.
    pub mean2d: Vec<[f32; 2]>,
    /// dL/dδ for the pose update `camera_from_world ← exp(δ) · camera_from_world`, with
    /// `δ = [ρ; ω]` in the convention of [`crate::geom::se3`].
    pub camera_twist: Vector6<f64>,
}

/// Settings of one Adam step (Kingma & Ba, bias-corrected), with a learning rate per parameter group.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    /// Learning rate of the means (metres per step, roughly).
    pub lr_mean: f32,
    /// Learning rate of the log-scales.
    pub lr_log_scale: f32,
    /// Learning rate of the quaternion components.
    pub lr_rotation: f32,
    /// Learning rate of the opacity logits.
    pub lr_opacity: f32,
    /// Learning rate of the colours.
    pub lr_color: f32,
    /// Decay of the first moment.
    pub beta1: f32,
    /// Decay of the second moment.
    pub beta2: f32,
    /// Added to the root of the second moment to avoid dividing by zero.
    pub eps: f32,
}

impl Default for AdamConfig {
    /// The learning rates of the 3DGS reference implementation (mean rate without its scene-extent
    /// schedule), which suit scenes of a few metres.
    fn default() -> Self {
        Self {
            lr_mean: 1.6e-4,
            lr_log_scale: 5e-3,
            lr_rotation: 1e-3,
            lr_opacity: 5e-2,
            lr_color: 2.5e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-15,
        }
    }
}

impl AdamConfig {
    /// The learning rate of each of the [`GAUSSIAN_PARAMS`] parameters, in [`Gaussian::to_array`] order.
    pub fn per_param_lr(&self) -> [f32; GAUSSIAN_PARAMS] {
        let mut lr = [0.0; GAUSSIAN_PARAMS];
        lr[0..3].fill(self.lr_mean);
        lr[3..6].fill(self.lr_log_scale);
        lr[6..10].fill(self.lr_rotation);
        lr[10] = self.lr_opacity;
        lr[11..14].fill(self.lr_color);
        lr
    }
}

/// Checks that an Adam step has one gradient per Gaussian (both backends take the same input).
pub(crate) fn check_gradients(gaussians: &[Gaussian], grads: &[Gaussian]) -> Result<(), super::context::RasterError> {
    if grads.len() != gaussians.len() {
        return Err(super::context::RasterError::InvalidInput(format!(
            "{} gradients for {} Gaussians",
            grads.len(),
            gaussians.len()
        )));
    }
    Ok(())
}
