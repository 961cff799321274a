//! Flow targets and confidences for dense bundle adjustment: the "update operator".
//!
//! DROID-SLAM gets, for every edge (i → j) of the keyframe graph and every pixel of keyframe i's
//! 1/8 grid, a corrected target position in keyframe j and a confidence from a learned recurrent
//! operator. Scout has no such weights, so the operator is a trait ([`UpdateOperator`]) with a
//! classical implementation ([`ClassicalOperator`]): coarse-to-fine, inverse-compositional
//! Lucas–Kanade alignment of a patch around every grid cell, starting at the geometric
//! reprojection the caller computed, with a confidence from the alignment residual, the patch
//! texture and forward–backward consistency (docs/DESIGN.md §4.4).
//!
//! Coordinates: full-resolution ("processing image") pixel centres are integers; grid pixel
//! `(u, v)` is centred on full-resolution `(8u + 3.5, 8v + 3.5)`, which is what
//! `PinholeCamera::scaled(1.0 / 8.0)` assumes ([`GRID_STRIDE`], [`grid_to_full`],
//! [`full_to_grid`]).

mod operator;
mod patch_lk;
#[cfg(test)]
mod tests;

pub use operator::{ClassicalOperator, ClassicalOperatorConfig, OperatorStats};

use crate::image::ImageF32;
use crate::image::pyramid::{MIN_LEVEL_SIZE, downsample_gray};

/// Full-resolution pixels per grid pixel.
pub const GRID_STRIDE: f32 = 8.0;

/// Full-resolution coordinate of grid coordinate `g` (either axis): `8g + 3.5`.
#[inline]
pub fn grid_to_full(g: f32) -> f32 {
    GRID_STRIDE * g + 0.5 * (GRID_STRIDE - 1.0)
}

/// Grid coordinate of full-resolution coordinate `x` (either axis); the inverse of
/// [`grid_to_full`].
#[inline]
pub fn full_to_grid(x: f32) -> f32 {
    (x - 0.5 * (GRID_STRIDE - 1.0)) / GRID_STRIDE
}

/// One pyramid level of a [`FlowImage`]. Gradients are not stored: a template takes them as
/// central differences of its own patch, which costs less than interpolating two more images.
#[derive(Debug, Clone)]
pub(crate) struct FlowLevel {
    /// Intensity.
    pub(crate) gray: ImageF32,
}

/// Grayscale pyramid of one frame at processing resolution, built once per
/// keyframe / frame and shared by every edge that frame takes part in.
///
/// Level 0 is the input; level `l + 1` halves level `l` with a 2×2 box filter, so level-`l`
/// pixel `x` is centred on full-resolution `2^l (x + 0.5) − 0.5` (the convention of
/// [`crate::image::pyramid`]).
#[derive(Debug, Clone)]
pub struct FlowImage {
    levels: Vec<FlowLevel>,
}

impl FlowImage {
    /// Builds up to `levels` levels (at least one) from a grayscale image; stops early when a level
    /// would be smaller than [`MIN_LEVEL_SIZE`] on either side.
    pub fn new(gray: &ImageF32, levels: usize) -> Self {
        let wanted = levels.max(1);
        let mut out = Vec::with_capacity(wanted);
        let mut current = gray.clone();
        loop {
            let next_fits = current.width.div_ceil(2) >= MIN_LEVEL_SIZE && current.height.div_ceil(2) >= MIN_LEVEL_SIZE;
            let next = (out.len() + 1 < wanted && next_fits).then(|| downsample_gray(&current));
            out.push(FlowLevel { gray: current });
            match next {
                Some(image) => current = image,
                None => break,
            }
        }
        Self { levels: out }
    }

    /// Width of level 0 (the processing image), pixels.
    pub fn width(&self) -> u32 {
        self.levels[0].gray.width
    }

    /// Height of level 0 (the processing image), pixels.
    pub fn height(&self) -> u32 {
        self.levels[0].gray.height
    }

    /// Level 0, the processing-size intensity the pyramid was built from (what a checkpoint keeps).
    pub fn base(&self) -> &ImageF32 {
        &self.levels[0].gray
    }

    /// Number of pyramid levels built (at least 1).
    pub fn level_count(&self) -> usize {
        self.levels.len()
    }

    /// Approximate heap bytes held by the pyramid.
    pub fn heap_bytes(&self) -> usize {
        self.levels.iter().map(|l| l.gray.data.len() * 4).sum()
    }

    pub(crate) fn level(&self, level: usize) -> &FlowLevel {
        &self.levels[level]
    }
}

/// Per-edge output of an [`UpdateOperator`]: one entry per grid pixel of the source keyframe,
/// row-major (`v * grid_width + u`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FlowTargets {
    /// Target position f̃_ij(p) in the target keyframe's grid coordinates. Always finite: where
    /// nothing could be measured it is the initial prediction (or the source position when that
    /// was NaN), with weight 0.
    pub target_px: Vec<[f32; 2]>,
    /// Confidence of the target's x and y coordinate, `≥ 0`; `0` means "don't use". Scaled so a
    /// perfect, well-textured, consistent match is close to 1.
    pub weight: Vec<[f32; 2]>,
}

/// Turns geometric flow predictions into measured flow targets with confidences (DROID's update
/// operator, in the role docs/DESIGN.md §4.4 gives it).
pub trait UpdateOperator: Send {
    /// Refines `initial` (grid coords in the target; NaN = no prediction → weight 0) into targets
    /// with confidences. `initial` has `grid_width * grid_height` entries, row-major; missing
    /// entries count as NaN. The result has exactly `grid_width * grid_height` entries.
    fn update(
        &mut self,
        source: &FlowImage,
        target: &FlowImage,
        grid_width: u32,
        grid_height: u32,
        initial: &[[f32; 2]],
    ) -> FlowTargets;
}
