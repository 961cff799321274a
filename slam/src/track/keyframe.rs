//! The reference keyframe of frame-to-keyframe odometry: per pyramid level, a selection of
//! pixels with valid depth, back-projected once when the keyframe is made, plus a uniform sample
//! of its valid pixels for measuring the optical flow a relative pose induces.

use nalgebra::{Isometry3, Point3, Vector3};

use crate::geom::PinholeCamera;
use crate::image::pyramid::{PyramidLevel, RgbdPyramid};

/// Stride, in full-resolution pixels, of the grid of keyframe pixels over which the mean
/// induced flow is measured: dense enough to average out local depth, cheap to evaluate.
pub const FLOW_SAMPLE_STRIDE: usize = 8;

/// Selected pixels are kept this many pixels away from the border, where gradients are undefined.
const BORDER_PX: usize = 2;

/// One level's selected keyframe pixels, as structure-of-arrays for the tracking loop.
#[derive(Debug, Clone)]
pub struct KeyframeLevel {
    /// The camera of this level.
    pub camera: PinholeCamera,
    /// Back-projected points in the keyframe's camera frame, metres.
    pub points: Vec<Vector3<f64>>,
    /// Keyframe intensity at each point's pixel.
    pub intensity: Vec<f64>,
}

/// A reference keyframe for tracking.
#[derive(Debug, Clone)]
pub struct Keyframe {
    /// Levels from fine (0) to coarse, matching the pyramid it was made from.
    pub levels: Vec<KeyframeLevel>,
    /// Full-resolution camera.
    pub camera: PinholeCamera,
    /// Pixels of the flow sample (full resolution) and their back-projected points.
    pub flow_sample: Vec<([f64; 2], Vector3<f64>)>,
}

impl Keyframe {
    /// Selects up to `max_points_per_level` pixels per level (see [`select_pixels`]) and the
    /// flow sample from a frame's pyramid.
    pub fn from_pyramid(pyramid: &RgbdPyramid, max_points_per_level: usize) -> Self {
        Self::from_pyramid_where(pyramid, max_points_per_level, &|_, _, _| true)
    }

    /// As [`Keyframe::from_pyramid`], but a pixel is only selected where
    /// `keep(level, pixel index, back-projected point)` holds (e.g. not on a moving object).
    /// A level where `keep` would refuse more than [`MAX_REFUSED_FRACTION`] of the candidates
    /// ignores it: so many refusals mean the test, not the scene, is wrong.
    pub fn from_pyramid_where(
        pyramid: &RgbdPyramid,
        max_points_per_level: usize,
        keep: &dyn Fn(usize, usize, &Vector3<f64>) -> bool,
    ) -> Self {
        let levels = pyramid
            .levels
            .iter()
            .enumerate()
            .map(|(l, level)| {
                let camera = level.camera;
                let w = level.gray.width as usize;
                let point_at = |index: usize| {
                    let (x, y) = (index % w, index / w);
                    camera.unproject(x as f64, y as f64, f64::from(level.depth.data[index])).coords
                };
                let selected = select_pixels_where(level, max_points_per_level, &|i| keep(l, i, &point_at(i)));
                let mut points = Vec::with_capacity(selected.len());
                let mut intensity = Vec::with_capacity(selected.len());
                for index in selected {
                    let (x, y) = (index % w, index / w);
                    let depth_m = f64::from(level.depth.data[index]);
                    points.push(camera.unproject(x as f64, y as f64, depth_m).coords);
                    intensity.push(f64::from(level.gray.data[index]));
                }
                KeyframeLevel { camera, points, intensity }
            })
            .collect::<Vec<_>>();
        let mut flow_sample = Vec::new();
        let Some(full) = pyramid.levels.first() else {
            // An empty pyramid (only constructible by hand) gives a keyframe nothing can track.
            return Self { levels, camera: PinholeCamera { width: 0, height: 0, ..unit_camera() }, flow_sample };
        };
        let camera = full.camera;
        for y in (0..full.depth.height as usize).step_by(FLOW_SAMPLE_STRIDE) {
            for x in (0..full.depth.width as usize).step_by(FLOW_SAMPLE_STRIDE) {
                let depth_m = full.depth.at(x, y);
                if depth_m > 0.0 {
                    let (u, v) = (x as f64, y as f64);
                    flow_sample.push(([u, v], camera.unproject(u, v, f64::from(depth_m)).coords));
                }
            }
        }
        Self { levels, camera, flow_sample }
    }

    /// Mean optical flow, in full-resolution pixels, that `camera_from_keyframe` induces on the
    /// flow sample; `None` when no sample point lands in front of the camera.
    pub fn mean_flow_px(&self, camera_from_keyframe: &Isometry3<f64>) -> Option<f64> {
        let mut sum = 0.0;
        let mut count = 0usize;
        for (pixel, point) in &self.flow_sample {
            if let Some(q) = self.camera.project(&(camera_from_keyframe * Point3::from(*point))) {
                sum += ((q.x - pixel[0]).powi(2) + (q.y - pixel[1]).powi(2)).sqrt();
                count += 1;
            }
        }
        (count > 0).then(|| sum / count as f64)
    }

    /// Number of selected points at the finest level.
    pub fn point_count(&self) -> usize {
        self.levels.first().map_or(0, |l| l.points.len())
    }
}

/// A placeholder camera for a keyframe without levels.
fn unit_camera() -> PinholeCamera {
    PinholeCamera { fx: 1.0, fy: 1.0, cx: 0.0, cy: 0.0, width: 1, height: 1, distortion: None }
}

/// Picks pixels of one level for alignment: interior pixels whose depth and depth gradient are
/// defined (so not on a depth edge, where depth mixes two surfaces and occlusions start). When
/// more than `max_points` qualify, the level is tiled into `s × s` blocks and each block keeps its
/// candidate of largest intensity gradient: spatially spread (the geometric residual wants
/// coverage) while preferring texture (the photometric residual wants gradient). Returns
/// row-major pixel indices.
pub fn select_pixels(level: &PyramidLevel, max_points: usize) -> Vec<usize> {
    select_pixels_where(level, max_points, &|_| true)
}

/// Keyframe selection gives up on its `keep` test at a level where the test refuses more than
/// this fraction of the candidates (see [`Keyframe::from_pyramid_where`]).
pub const MAX_REFUSED_FRACTION: f64 = 0.7;

/// [`select_pixels`] among the candidates for which `keep(index)` holds, unless it refuses more
/// than [`MAX_REFUSED_FRACTION`] of them.
pub fn select_pixels_where(level: &PyramidLevel, max_points: usize, keep: &dyn Fn(usize) -> bool) -> Vec<usize> {
    let w = level.gray.width as usize;
    let h = level.gray.height as usize;
    if w <= 2 * BORDER_PX || h <= 2 * BORDER_PX || max_points == 0 {
        return Vec::new();
    }
    let is_candidate = |i: usize| level.depth_grad_x.data[i].is_finite() && level.depth_grad_y.data[i].is_finite();
    let score = |i: usize| level.gray_grad_x.data[i].powi(2) + level.gray_grad_y.data[i].powi(2);
    let mut candidates = Vec::new();
    for y in BORDER_PX..h - BORDER_PX {
        for x in BORDER_PX..w - BORDER_PX {
            let i = y * w + x;
            if is_candidate(i) {
                candidates.push(i);
            }
        }
    }
    let kept: Vec<usize> = candidates.iter().copied().filter(|&i| keep(i)).collect();
    if kept.len() as f64 >= (1.0 - MAX_REFUSED_FRACTION) * candidates.len() as f64 {
        candidates = kept;
    }
    if candidates.len() <= max_points {
        return candidates;
    }
    let mut block = ((candidates.len() as f64 / max_points as f64).sqrt().ceil() as usize).max(2);
    loop {
        let blocks_x = w.div_ceil(block);
        let mut best: Vec<Option<(usize, f32)>> = vec![None; blocks_x * h.div_ceil(block)];
        for &i in &candidates {
            let b = (i / w / block) * blocks_x + (i % w) / block;
            let s = score(i);
            if best[b].is_none_or(|(_, bs)| s > bs) {
                best[b] = Some((i, s));
            }
        }
        let mut selected: Vec<usize> = best.into_iter().flatten().map(|(i, _)| i).collect();
        if selected.len() <= max_points {
            selected.sort_unstable();
            return selected;
        }
        block += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::EngineError;
    use crate::image::ImageF32;

    fn pyramid(width: u32, height: u32, depth_m: f32) -> Result<RgbdPyramid, EngineError> {
        let camera = PinholeCamera::new(50.0, 50.0, f64::from(width) / 2.0, f64::from(height) / 2.0, width, height)?;
        let gray = ImageF32 {
            width,
            height,
            data: (0..width * height).map(|i| ((i % width) as f32 * 0.3).sin() * 0.5 + 0.5).collect(),
        };
        let depth = ImageF32 { width, height, data: vec![depth_m; (width * height) as usize] };
        RgbdPyramid::new(&camera, gray, depth, 2).map_err(EngineError::from)
    }

    #[test]
    fn selection_respects_the_cap_and_skips_missing_depth() -> Result<(), EngineError> {
        let pyr = pyramid(64, 48, 2.0)?;
        let all = select_pixels(&pyr.levels[0], usize::MAX);
        assert_eq!(all.len(), (64 - 2 * BORDER_PX) * (48 - 2 * BORDER_PX));
        let capped = select_pixels(&pyr.levels[0], 300);
        assert!(capped.len() <= 300 && capped.len() > 150, "{}", capped.len());
        assert!(select_pixels(&pyramid(64, 48, 0.0)?.levels[0], 300).is_empty());
        let empty = Keyframe::from_pyramid(&RgbdPyramid { levels: Vec::new() }, 300);
        assert_eq!((empty.point_count(), empty.mean_flow_px(&Isometry3::identity())), (0, None));
        Ok(())
    }

    #[test]
    fn identity_pose_induces_no_flow_and_a_shift_induces_the_expected_flow() -> Result<(), EngineError> {
        let pyr = pyramid(64, 48, 2.0)?;
        let kf = Keyframe::from_pyramid(&pyr, 1000);
        assert_eq!(kf.levels.len(), 2);
        assert!(kf.point_count() > 0);
        assert_eq!(kf.mean_flow_px(&Isometry3::identity()), Some(0.0));
        // 4 cm sideways at 2 m with f = 50 px: 1 px of flow everywhere.
        let shifted = Isometry3::translation(0.04, 0.0, 0.0);
        let flow = kf.mean_flow_px(&shifted).ok_or(EngineError::Numerical("no flow".into()))?;
        assert!((flow - 1.0).abs() < 1e-9, "{flow}");
        Ok(())
    }
}
