//! Inverse depth on the BA grid: from a depth image, warped from a keyframe, and its median.

use nalgebra::Isometry3;

use crate::geom::PinholeCamera;
use crate::image::DepthImage;

/// `source`'s inverse depth seen from `camera_from_world`: each grid pixel lifted, moved and
/// splatted to its nearest cell, the nearest surface winning; 0 where nothing lands.
pub(super) fn warp_inverse_depth(
    grid: &PinholeCamera,
    source_from_world: &Isometry3<f64>,
    source_inverse_depth: &[f32],
    camera_from_world: &Isometry3<f64>,
) -> Vec<f32> {
    let (width, height) = (grid.width as usize, grid.height as usize);
    let camera_from_source = camera_from_world * source_from_world.inverse();
    let mut out = vec![0.0f32; width * height];
    for v in 0..height {
        for u in 0..width {
            let d = source_inverse_depth[v * width + u];
            if !(d.is_finite() && d > 0.0) {
                continue;
            }
            let point = camera_from_source * grid.unproject(u as f64, v as f64, 1.0 / f64::from(d));
            let Some(pixel) = grid.project(&point) else { continue };
            let (x, y) = (pixel.x.round(), pixel.y.round());
            if x < 0.0 || y < 0.0 || x >= width as f64 || y >= height as f64 {
                continue;
            }
            let cell = &mut out[y as usize * width + x as usize];
            *cell = cell.max((1.0 / point.z) as f32);
        }
    }
    out
}

pub(super) fn median_positive(values: &[f32]) -> Option<f32> {
    let mut positive: Vec<f32> = values.iter().copied().filter(|v| *v > 0.0 && v.is_finite()).collect();
    if positive.is_empty() {
        return None;
    }
    let mid = positive.len() / 2;
    positive.select_nth_unstable_by(mid, f32::total_cmp);
    Some(positive[mid])
}

/// Inverse depth on the grid: the median of the valid depths in each 8×8 cell (0 where fewer
/// than a quarter of the cell is measured).
pub(super) fn grid_inverse_depth(
    depth: &DepthImage,
    grid_width: usize,
    grid_height: usize,
    max_depth_m: f32,
) -> Vec<f32> {
    let stride = depth.width as usize / grid_width;
    let mut out = vec![0.0; grid_width * grid_height];
    let mut cell = Vec::with_capacity(stride * stride);
    for gy in 0..grid_height {
        for gx in 0..grid_width {
            cell.clear();
            for y in gy * stride..(gy + 1) * stride {
                for x in gx * stride..(gx + 1) * stride {
                    let d = depth.at(x, y);
                    if d > 0.1 && d < max_depth_m {
                        cell.push(d);
                    }
                }
            }
            if cell.len() * 4 >= stride * stride {
                let mid = cell.len() / 2;
                cell.select_nth_unstable_by(mid, f32::total_cmp);
                out[gy * grid_width + gx] = 1.0 / cell[mid];
            }
        }
    }
    out
}
