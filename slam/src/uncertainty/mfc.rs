//! Multi-view feature consistency (MFC), the signal the tracking adapter learns from, and its
//! negative log-likelihood.
//!
//! For an edge `(i, j)` of the keyframe graph, every cell `p_i` of `i`'s bundle-adjustment grid
//! is warped with the current poses and `i`'s inverse depth,
//! `p_ij = Π(T_j T_i⁻¹ Π⁻¹(p_i, d_i))` (`T` = camera from world), and
//!
//! ```text
//! c        = ⟨F̂_i(p_i), bilinear(F̂_j, p_ij)⟩, clamped to [0, 1], set to 0 below 0.5
//! MFC(p_i) = 1 − c
//! ```
//!
//! so a cell whose features disagree (cosine under 0.5) counts as fully inconsistent, `MFC = 1`,
//! exactly as the SCOUT code does (its CUDA kernel zeroes the *cosine* below 0.5). A cell is
//! *invalid*, `MFC = 0` and outside the count, where its inverse depth is not positive, the point
//! lies less than 0.25 m in front of camera `j`, `p_ij` falls outside `[0, W−1] × [0, H−1]`
//! (where bilinear sampling has all four neighbours), or its own feature is the zero vector.
//! The sampled target feature is not re-normalised (neither is the code's `grid_sample`).
//!
//! Two depth tests, on by default, go beyond the SCOUT code (they need the target keyframe's
//! inverse depth too): a cell is *invalid* where the target's surface around `p_ij` is in front
//! of the warped point (occluded: without the test, every static cell a person later walks in
//! front of is taught to be uncertain), and *fully inconsistent* where the target's surface is
//! behind it (the target sees through where the point was: it moved). See
//! [`MfcConfig::occlusion_margin`] and [`MfcConfig::free_space_margin`].
//!
//! The loss of one source keyframe over all its edges `E_i` is
//!
//! ```text
//! L_i = Σ_{e ∈ E_i} Σ_{p valid in e} ( MFC_e(p) / (u(p)² + 1e-6) + ln(u(p) + 1e-6) ) / n_i
//! ```
//!
//! with `n_i` the number of valid (edge, cell) pairs of that source (at least 1), and the TUA
//! minimises `Σ_i L_i` (summed, not averaged, over source keyframes, as the code does). Its
//! gradient with respect to `u` is `(−2u·MFC/(u²+1e-6)² + 1/(u+1e-6)) / n_i` summed over the
//! valid edges of each cell. Per cell the minimum is at `u² ≈ 2·MFC`.

use nalgebra::{Isometry3, Point3};

use crate::EngineError;
use crate::features::FeatureMap;
use crate::geom::PinholeCamera;

/// Smallest depth (metres) in the target camera for a warped cell to count (SCOUT code).
pub const DEFAULT_MIN_DEPTH_M: f64 = 0.25;
/// Cosines below this count as no match at all (SCOUT code).
pub const DEFAULT_COSINE_THRESHOLD: f32 = 0.5;
/// Default [`MfcConfig::occlusion_margin`].
pub const DEFAULT_OCCLUSION_MARGIN: f32 = 0.03;
/// Default [`MfcConfig::free_space_margin`].
pub const DEFAULT_FREE_SPACE_MARGIN: f32 = 0.1;
/// The ε in `u² + ε` and `ln(u + ε)` of the NLL (SCOUT code).
pub const NLL_EPSILON: f64 = 1e-6;

/// Settings of the MFC computation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MfcConfig {
    /// Default [`DEFAULT_MIN_DEPTH_M`]; `0` only requires the point in front of the target.
    pub min_depth_m: f64,
    /// Default [`DEFAULT_COSINE_THRESHOLD`].
    pub cosine_threshold: f32,
    /// Occlusion test: a warped cell is invalid where even the farthest of the target's four
    /// cells around `p_ij` is in front of the warped point, its inverse depth larger by more
    /// than this fraction: something else stands there (a person in front of the wall), and
    /// its features say nothing about the source cell. `None` off. Default
    /// [`DEFAULT_OCCLUSION_MARGIN`].
    pub occlusion_margin: Option<f32>,
    /// Free-space test: a warped cell is fully inconsistent (`MFC = 1`) where even the nearest
    /// of the four target cells is behind the warped point by more than this fraction: the
    /// target sees through where the source's surface was, so that surface has moved. `None`
    /// off. Default [`DEFAULT_FREE_SPACE_MARGIN`].
    pub free_space_margin: Option<f32>,
}

impl Default for MfcConfig {
    fn default() -> Self {
        Self {
            min_depth_m: DEFAULT_MIN_DEPTH_M,
            cosine_threshold: DEFAULT_COSINE_THRESHOLD,
            occlusion_margin: Some(DEFAULT_OCCLUSION_MARGIN),
            free_space_margin: Some(DEFAULT_FREE_SPACE_MARGIN),
        }
    }
}

/// What MFC needs of one keyframe.
#[derive(Debug, Clone, Copy)]
pub struct MfcFrame<'a> {
    /// Features at the bundle-adjustment grid resolution (`camera.width × camera.height`), L2
    /// normalised.
    pub grid_features: &'a FeatureMap,
    /// The keyframe's pose, camera from world.
    pub camera_from_world: &'a Isometry3<f64>,
    /// Inverse depth (1/m) per grid cell, row-major; the target's is read by the depth tests
    /// only.
    pub inverse_depth: &'a [f32],
}

/// The MFC map of one edge, on the source keyframe's grid.
#[derive(Debug, Clone, PartialEq)]
pub struct MfcEdge {
    /// Source keyframe index (as the caller numbers keyframes).
    pub source: usize,
    /// Target keyframe index.
    pub target: usize,
    /// `MFC ∈ [0, 1]` per grid cell, 0 where invalid.
    pub error: Vec<f32>,
    /// Whether each cell's warp was valid.
    pub valid: Vec<bool>,
}

impl MfcEdge {
    /// Number of valid cells.
    pub fn valid_count(&self) -> usize {
        self.valid.iter().filter(|v| **v).count()
    }

    /// Mean MFC over the valid cells, `None` without any.
    pub fn mean_error(&self) -> Option<f64> {
        let n = self.valid_count();
        (n > 0).then(|| {
            self.error.iter().zip(&self.valid).filter(|(_, v)| **v).map(|(e, _)| f64::from(*e)).sum::<f64>() / n as f64
        })
    }
}

fn check_frame(camera: &PinholeCamera, frame: &MfcFrame<'_>, what: &str) -> Result<(), EngineError> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let f = frame.grid_features;
    if f.width != w || f.height != h || f.data.len() != w * h * f.channels {
        return Err(EngineError::InvalidInput(format!(
            "{what} grid features are {}x{} ({} values), the grid is {w}x{h}",
            f.width,
            f.height,
            f.data.len()
        )));
    }
    Ok(())
}

/// The MFC map of edge `source → target` (indices only label the result).
pub fn edge_mfc(
    camera: &PinholeCamera,
    (source, target): (usize, usize),
    source_frame: &MfcFrame<'_>,
    target_frame: &MfcFrame<'_>,
    config: &MfcConfig,
) -> Result<MfcEdge, EngineError> {
    camera.validate()?;
    check_frame(camera, source_frame, "source")?;
    check_frame(camera, target_frame, "target")?;
    let (w, h) = (camera.width as usize, camera.height as usize);
    if source_frame.inverse_depth.len() != w * h {
        return Err(EngineError::InvalidInput(format!(
            "source inverse depth has {} cells, the grid has {}",
            source_frame.inverse_depth.len(),
            w * h
        )));
    }
    if source_frame.grid_features.channels != target_frame.grid_features.channels {
        return Err(EngineError::InvalidInput("source and target features differ in channels".into()));
    }
    let depth_tests = config.occlusion_margin.is_some() || config.free_space_margin.is_some();
    if depth_tests && target_frame.inverse_depth.len() != w * h {
        return Err(EngineError::InvalidInput(format!(
            "target inverse depth has {} cells, the grid has {} (the depth tests need it)",
            target_frame.inverse_depth.len(),
            w * h
        )));
    }
    let target_from_source = target_frame.camera_from_world * source_frame.camera_from_world.inverse();
    let min_depth = config.min_depth_m.max(1e-9);
    let (max_u, max_v) = ((w - 1) as f64, (h - 1) as f64);
    let mut error = vec![0.0f32; w * h];
    let mut valid = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let index = y * w + x;
            let d = f64::from(source_frame.inverse_depth[index]);
            if !(d > 0.0 && d.is_finite()) {
                continue;
            }
            let own = source_frame.grid_features.cell(x, y);
            if own.iter().all(|v| *v == 0.0) {
                continue;
            }
            let point: Point3<f64> = target_from_source * camera.unproject(x as f64, y as f64, 1.0 / d);
            if point.z < min_depth {
                continue;
            }
            let u = camera.fx * point.x / point.z + camera.cx;
            let v = camera.fy * point.y / point.z + camera.cy;
            if !(u >= 0.0 && u <= max_u && v >= 0.0 && v <= max_v) {
                continue;
            }
            let mut free_space = false;
            if depth_tests
                && let Some((farthest, nearest)) = surfaces(target_frame.inverse_depth, w, h, u as f32, v as f32)
            {
                let warped = (1.0 / point.z) as f32;
                if config.occlusion_margin.is_some_and(|m| farthest > warped * (1.0 + m)) {
                    continue;
                }
                free_space = config.free_space_margin.is_some_and(|m| nearest * (1.0 + m) < warped);
            }
            let cosine = if free_space {
                0.0
            } else {
                bilinear_dot(target_frame.grid_features, u as f32, v as f32, own).clamp(0.0, 1.0)
            };
            let cosine = if cosine < config.cosine_threshold { 0.0 } else { cosine };
            error[index] = 1.0 - cosine;
            valid[index] = true;
        }
    }
    Ok(MfcEdge { source, target, error, valid })
}

/// The four grid cells around `(u, v)` inside `[0, W−1] × [0, H−1]` and their bilinear weights.
/// The same corner choice as `FeatureMap::sample`: the last column/row interpolates from the
/// one before it with weight 1.
fn corners(w: usize, h: usize, u: f32, v: f32) -> [((usize, usize), f32); 4] {
    let x0 = (u.floor() as usize).min(w.saturating_sub(2));
    let y0 = (v.floor() as usize).min(h.saturating_sub(2));
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (tx, ty) = (u - x0 as f32, v - y0 as f32);
    [((x0, y0), (1.0 - tx) * (1.0 - ty)), ((x1, y0), tx * (1.0 - ty)), ((x0, y1), (1.0 - tx) * ty), ((x1, y1), tx * ty)]
}

/// The smallest and largest positive inverse depth (the farthest and the nearest surface) of
/// the four cells around `(u, v)`; `None` where none has a depth.
fn surfaces(inverse_depth: &[f32], w: usize, h: usize, u: f32, v: f32) -> Option<(f32, f32)> {
    corners(w, h, u, v).iter().map(|&((x, y), _)| inverse_depth[y * w + x]).filter(|d| *d > 0.0 && d.is_finite()).fold(
        None,
        |range, d| match range {
            None => Some((d, d)),
            Some((lo, hi)) => Some((d.min(lo), d.max(hi))),
        },
    )
}

/// `⟨own, bilinear(map, u, v)⟩` for `(u, v)` inside `[0, W−1] × [0, H−1]`, as four dot products
/// with the corner cells (the same value as sampling first, without the temporary vector).
fn bilinear_dot(map: &FeatureMap, u: f32, v: f32, own: &[f32]) -> f32 {
    corners(map.width, map.height, u, v)
        .iter()
        .filter(|(_, w)| *w != 0.0)
        .map(|&((x, y), w)| w * dot(own, map.cell(x, y)))
        .sum()
}

/// A dot product with eight independent partial sums, so the compiler can vectorise it (a
/// single running sum is one long dependency chain).
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let (a8, b8) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = a8.remainder().iter().zip(b8.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in a8.zip(b8) {
        for k in 0..8 {
            lanes[k] += x[k] * y[k];
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// The NLL of one source keyframe and its gradient.
#[derive(Debug, Clone, PartialEq)]
pub struct SourceNll {
    /// `L_i` (see the module documentation).
    pub value: f64,
    /// `∂L_i/∂u` per grid cell of the source.
    pub grad_u: Vec<f32>,
    /// `n_i`: valid (edge, cell) pairs.
    pub valid: usize,
}

/// `L_i` and `∂L_i/∂u` for the edges `edges` (all with the same source) and the source's `u`
/// on the grid. With no valid pair the loss and gradient are zero.
pub fn source_nll(edges: &[&MfcEdge], u_grid: &[f32]) -> Result<SourceNll, EngineError> {
    let cells = u_grid.len();
    if let Some(e) = edges.iter().find(|e| e.error.len() != cells || e.valid.len() != cells) {
        return Err(EngineError::InvalidInput(format!(
            "MFC edge {} -> {} has {} cells, u has {cells}",
            e.source,
            e.target,
            e.error.len()
        )));
    }
    if edges.windows(2).any(|pair| pair[0].source != pair[1].source) {
        return Err(EngineError::InvalidInput("source_nll needs edges of one source keyframe".into()));
    }
    let valid: usize = edges.iter().map(|e| e.valid_count()).sum();
    let mut grad = vec![0.0f64; cells];
    let mut sum = 0.0f64;
    for edge in edges {
        for ((&mfc, &ok), (&u, g)) in edge.error.iter().zip(&edge.valid).zip(u_grid.iter().zip(&mut grad)) {
            if !ok {
                continue;
            }
            let (m, u) = (f64::from(mfc), f64::from(u));
            let s = u * u + NLL_EPSILON;
            sum += m / s + (u + NLL_EPSILON).ln();
            *g += -2.0 * u * m / (s * s) + 1.0 / (u + NLL_EPSILON);
        }
    }
    let n = valid.max(1) as f64;
    Ok(SourceNll { value: sum / n, grad_u: grad.iter().map(|g| (g / n) as f32).collect(), valid })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
pub(crate) mod tests {
    use super::*;
    use crate::features::FeatureExtractor;
    use crate::features::classical::ClassicalExtractor;
    use crate::features::classical::test_images::{image_from, textured};
    use crate::image::RgbImage;
    use nalgebra::{Translation3, UnitQuaternion};

    /// A two-keyframe scene: a textured fronto-parallel plane at 2 m, the second camera moved
    /// sideways so the background shifts by `BACKGROUND_SHIFT_PX`, and a distinctive square
    /// "object" that moves by a different amount between the frames.
    pub(crate) struct MovingObjectPair {
        /// The two colour images.
        pub images: [RgbImage; 2],
        /// Camera from world of each frame.
        pub camera_from_world: [Isometry3<f64>; 2],
        /// Full-resolution camera.
        pub camera: PinholeCamera,
        /// Depth of the plane, metres.
        pub depth_m: f64,
        /// Object rectangle `(x0, y0, x1, y1)` in pixels of frame 0.
        pub object: [f32; 4],
    }

    /// Image shift of the background between the frames, pixels (frame 1 sees the content of
    /// frame-0 pixel x at x − shift).
    pub(crate) const BACKGROUND_SHIFT_PX: f32 = 16.0;
    /// Extra displacement of the object in frame 1, pixels (it moves against the background).
    pub(crate) const OBJECT_MOTION_PX: f32 = 40.0;

    /// The object's own texture: a reddish version of a different noise pattern, in object
    /// coordinates (so it moves with the object).
    fn object_colour(x: f32, y: f32) -> [u8; 3] {
        let [r, g, b] = textured(x, y, 99);
        let t = (u16::from(r) + u16::from(g) + u16::from(b)) / 3;
        [(110 + t / 2).min(255) as u8, (t / 3) as u8, (t / 2) as u8]
    }

    pub(crate) fn moving_object_pair(width: u32, height: u32) -> MovingObjectPair {
        let f = 0.9 * f64::from(width);
        let camera =
            PinholeCamera::new(f, f, f64::from(width) / 2.0 - 0.5, f64::from(height) / 2.0 - 0.5, width, height)
                .unwrap();
        let depth_m = 2.0;
        // Moving the camera by +t along x shifts the image content by −f t / Z.
        let t = f64::from(BACKGROUND_SHIFT_PX) * depth_m / f;
        let pose0 = Isometry3::identity();
        let pose1 = Isometry3::from_parts(Translation3::new(-t, 0.0, 0.0), UnitQuaternion::identity());
        let (w, h) = (width as f32, height as f32);
        let object = [0.2 * w, 0.25 * h, 0.55 * w, 0.75 * h];
        let frame = |shift: f32, object_x: f32| {
            image_from(width, height, move |x, y| {
                let ox = x - object_x;
                if ox >= 0.0 && ox < object[2] - object[0] && y >= object[1] && y < object[3] {
                    object_colour(ox, y - object[1])
                } else {
                    textured(x + shift, y, 5)
                }
            })
        };
        let images = [frame(0.0, object[0]), frame(BACKGROUND_SHIFT_PX, object[0] + OBJECT_MOTION_PX)];
        MovingObjectPair { images, camera_from_world: [pose0, pose1], camera, depth_m, object }
    }

    /// Per-frame patch and grid features of the pair, and the grid camera.
    pub(crate) fn pair_features(pair: &MovingObjectPair) -> ([FeatureMap; 2], [FeatureMap; 2], PinholeCamera) {
        let mut extractor = ClassicalExtractor::with_defaults();
        let grid_camera = pair.camera.scaled(1.0 / 8.0);
        let (gw, gh) = (grid_camera.width as usize, grid_camera.height as usize);
        let patch = [extractor.extract(&pair.images[0]).unwrap(), extractor.extract(&pair.images[1]).unwrap()];
        let grid = [patch[0].resized(gw, gh), patch[1].resized(gw, gh)];
        (patch, grid, grid_camera)
    }

    /// Whether grid cell `(x, y)` of frame 0 (centre at full resolution `8x + 3.5`) lies on the
    /// object with a margin of `margin_px`, or clearly off it.
    pub(crate) fn object_cell(pair: &MovingObjectPair, x: f32, y: f32, margin_px: f32) -> Option<bool> {
        let [x0, y0, x1, y1] = pair.object;
        let inside = x >= x0 + margin_px && x < x1 - margin_px && y >= y0 + margin_px && y < y1 - margin_px;
        // Off the object in frame 0 and off where it lands in frame 1 (occluded background).
        let reach = OBJECT_MOTION_PX + BACKGROUND_SHIFT_PX;
        let outside = x < x0 - margin_px || x >= x1 + reach + margin_px || y < y0 - margin_px || y >= y1 + margin_px;
        if inside {
            Some(true)
        } else if outside {
            Some(false)
        } else {
            None
        }
    }

    #[test]
    fn true_pose_warp_is_consistent_on_the_background_and_not_on_the_object() {
        let pair = moving_object_pair(256, 192);
        let (_, grid, grid_camera) = pair_features(&pair);
        let cells = (grid_camera.width * grid_camera.height) as usize;
        let inverse_depth = vec![(1.0 / pair.depth_m) as f32; cells];
        let frame = |k: usize| MfcFrame {
            grid_features: &grid[k],
            camera_from_world: &pair.camera_from_world[k],
            inverse_depth: &inverse_depth,
        };
        let edge = edge_mfc(&grid_camera, (0, 1), &frame(0), &frame(1), &MfcConfig::default()).unwrap();
        let (mut static_errors, mut object_errors) = (vec![], vec![]);
        for y in 0..grid_camera.height as usize {
            for x in 0..grid_camera.width as usize {
                let index = y * grid_camera.width as usize + x;
                if !edge.valid[index] {
                    continue;
                }
                let (px, py) = (8.0 * x as f32 + 3.5, 8.0 * y as f32 + 3.5);
                // Descriptors of the outer 2 cells see a clamped border and disagree after a shift.
                let (gw, gh) = (grid_camera.width as usize, grid_camera.height as usize);
                if x < 2 || y < 2 || x + 2 >= gw || y + 2 >= gh {
                    continue;
                }
                match object_cell(&pair, px, py, 24.0) {
                    Some(true) => object_errors.push(edge.error[index]),
                    Some(false) => static_errors.push(edge.error[index]),
                    None => {}
                }
            }
        }
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
        assert!(
            static_errors.len() > 80 && object_errors.len() >= 30,
            "{} {}",
            static_errors.len(),
            object_errors.len()
        );
        // Measured: background mean 0.03 (110 cells), object mean 0.85 (36 cells).
        assert!(mean(&static_errors) < 0.08, "static MFC {}", mean(&static_errors));
        assert!(mean(&object_errors) > 0.5, "object MFC {}", mean(&object_errors));
        // The background shifts left by exactly 2 grid cells: the two left-most columns have no
        // target, the third lands on the target's first column.
        assert!(!edge.valid[0] && !edge.valid[1] && edge.valid[2]);
    }

    #[test]
    fn invalid_geometry_is_excluded() {
        let camera = PinholeCamera::new(8.0, 8.0, 3.5, 2.5, 8, 6).unwrap();
        let mut features = FeatureMap::zeros(8, 6, 2);
        for y in 0..6 {
            for x in 0..8 {
                features.cell_mut(x, y).copy_from_slice(&[0.6, 0.8]);
            }
        }
        features.cell_mut(1, 1).copy_from_slice(&[0.0, 0.0]);
        let mut inverse_depth = vec![1.0f32; 48];
        inverse_depth[0] = 0.0;
        inverse_depth[2] = 1.0 / 0.2; // 0.2 m: too close to the (identical) target camera
        let identity = Isometry3::identity();
        let frame = MfcFrame { grid_features: &features, camera_from_world: &identity, inverse_depth: &inverse_depth };
        let edge = edge_mfc(&camera, (0, 1), &frame, &frame, &MfcConfig::default()).unwrap();
        assert!(!edge.valid[0] && !edge.valid[2] && !edge.valid[9]);
        assert!(edge.valid[3] && edge.error[3].abs() < 1e-6);
        assert_eq!(edge.valid_count(), 45);
        let small = FeatureMap::zeros(4, 3, 2);
        let bad = MfcFrame { grid_features: &small, ..frame };
        assert!(edge_mfc(&camera, (0, 1), &bad, &frame, &MfcConfig::default()).is_err());
    }

    #[test]
    fn depth_tests_drop_occluded_cells_and_flag_seen_through_ones() {
        // One camera, identical features everywhere: only the depths tell the cells apart. The
        // source sees a wall at 1 m; the target sees something at 0.5 m in columns 0–2 (it
        // stands in front of the wall) and a surface at 2 m in columns 5–7 (the wall has gone).
        let camera = PinholeCamera::new(8.0, 8.0, 3.5, 2.5, 8, 6).unwrap();
        let mut features = FeatureMap::zeros(8, 6, 2);
        features.data.chunks_mut(2).for_each(|c| c.copy_from_slice(&[0.6, 0.8]));
        let source_depth = vec![1.0f32; 48];
        let target_depth: Vec<f32> = (0..48)
            .map(|i| match i % 8 {
                0..=2 => 2.0,
                5..=7 => 0.5,
                _ => 1.0,
            })
            .collect();
        let identity = Isometry3::identity();
        let source = MfcFrame { grid_features: &features, camera_from_world: &identity, inverse_depth: &source_depth };
        let target = MfcFrame { inverse_depth: &target_depth, ..source };
        let edge = edge_mfc(&camera, (0, 1), &source, &target, &MfcConfig::default()).unwrap();
        for y in 0..6 {
            let row = |x: usize| (edge.valid[y * 8 + x], edge.error[y * 8 + x]);
            // Exactly on a cell the four corners are that cell and the next ones to the right
            // and below, so the columns next to a step see both sides.
            for x in 0..2 {
                assert!(!row(x).0, "occluded ({x}, {y}) stays out");
            }
            for x in 2..4 {
                assert_eq!(row(x), (true, 0.0), "({x}, {y}) has a corner at 1 m");
            }
            for x in 5..8 {
                assert_eq!(row(x), (true, 1.0), "({x}, {y}) is seen through");
            }
        }
        // With both tests off the depths are ignored: everything is valid and consistent.
        let off = MfcConfig { occlusion_margin: None, free_space_margin: None, ..MfcConfig::default() };
        let edge = edge_mfc(&camera, (0, 1), &source, &target, &off).unwrap();
        assert_eq!(edge.valid_count(), 48);
        assert!(edge.error.iter().all(|e| e.abs() < 1e-6));
        // The tests need the target's depth on the grid.
        let short = MfcFrame { inverse_depth: &target_depth[..10], ..source };
        assert!(edge_mfc(&camera, (0, 1), &source, &short, &MfcConfig::default()).is_err());
        assert!(edge_mfc(&camera, (0, 1), &source, &short, &off).is_ok());
    }

    #[test]
    fn low_cosines_count_as_fully_inconsistent() {
        // Target features at 60° to the source's: cosine 0.5 passes, at 70° (0.34) it is cut to 0.
        let camera = PinholeCamera::new(4.0, 4.0, 1.5, 1.5, 4, 4).unwrap();
        let fill = |angle: f32| {
            let mut map = FeatureMap::zeros(4, 4, 2);
            map.data.chunks_mut(2).for_each(|c| c.copy_from_slice(&[angle.cos(), angle.sin()]));
            map
        };
        let (source, near, far) = (fill(0.0), fill(59f32.to_radians()), fill(70f32.to_radians()));
        let identity = Isometry3::identity();
        let depth = vec![1.0f32; 16];
        let frame = |f| MfcFrame { grid_features: f, camera_from_world: &identity, inverse_depth: &depth };
        let config = MfcConfig::default();
        let e_near = edge_mfc(&camera, (0, 1), &frame(&source), &frame(&near), &config).unwrap();
        let e_far = edge_mfc(&camera, (0, 1), &frame(&source), &frame(&far), &config).unwrap();
        assert!((e_near.error[5] - (1.0 - 59f32.to_radians().cos())).abs() < 1e-5);
        assert_eq!(e_far.error[5], 1.0);
        assert!(e_far.valid[5]);
    }

    #[test]
    fn nll_gradient_matches_central_differences() {
        // Two edges of one source with overlapping valid sets; loss in f64, u perturbed by 1e-3.
        // Tolerance 1e-4 absolute + 1e-3 relative (f32 u, O(h²) truncation).
        let cells = 12;
        let make = |target: usize, seed: usize| MfcEdge {
            source: 3,
            target,
            error: (0..cells).map(|k| ((k * 7 + seed) % 10) as f32 / 10.0).collect(),
            valid: (0..cells).map(|k| !(k + seed).is_multiple_of(4)).collect(),
        };
        let (e1, e2) = (make(1, 0), make(2, 1));
        let edges = [&e1, &e2];
        let u: Vec<f32> = (0..cells).map(|k| 0.3 + 0.1 * k as f32).collect();
        let nll = source_nll(&edges, &u).unwrap();
        assert_eq!(nll.valid, e1.valid_count() + e2.valid_count());
        let h = 1e-3f32;
        for k in 0..cells {
            let mut plus = u.clone();
            plus[k] += h;
            let mut minus = u.clone();
            minus[k] -= h;
            let numeric = (source_nll(&edges, &plus).unwrap().value - source_nll(&edges, &minus).unwrap().value)
                / (2.0 * f64::from(h));
            let a = f64::from(nll.grad_u[k]);
            assert!((numeric - a).abs() < 1e-4 + 1e-3 * a.abs(), "cell {k}: analytic {a}, numeric {numeric}");
        }
        // The value by hand for one cell and one edge.
        let one = MfcEdge { source: 0, target: 1, error: vec![0.5], valid: vec![true] };
        let value = source_nll(&[&one], &[0.5]).unwrap().value;
        assert!((value - (0.5 / (0.25 + 1e-6) + (0.5f64 + 1e-6).ln())).abs() < 1e-9);
        let none = MfcEdge { source: 0, target: 1, error: vec![0.5], valid: vec![false] };
        assert_eq!(source_nll(&[&none], &[0.5]).unwrap().value, 0.0);
        assert!(source_nll(&[&e1], &[1.0]).is_err());
        let other_source = MfcEdge { source: 4, ..e2.clone() };
        assert!(source_nll(&[&e1, &other_source], &u).is_err());
    }
}
