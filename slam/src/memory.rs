//! How much compute memory a session needs, estimated from its configuration before it starts,
//! so a host can admit or refuse it against a device memory budget.
//!
//! [`estimate_session_memory`] is an upper bound of the session's working set: everything the
//! rasteriser keeps on its device (or, on the CPU reference, in host memory) plus the tracker's
//! and the mapper's buffers that feed it, because on the CPU path they all share one memory. The
//! terms, with `P` pixels of the processing camera (the bundle tracker's input size, else the
//! session's camera), `P_m = P · mapping_scale²` at the mapping camera, `P_g = P / 64` grid
//! pixels, `C = ⌊W/14⌋·⌊H/14⌋` feature cells and `G` = [`MapperConfig::max_gaussians`]:
//!
//! | term | bytes |
//! |---|---|
//! | tracker, odometry | `P ·` [`ODOMETRY_BYTES_PER_PIXEL`] (two 4-level pyramids, residuals and Jacobians) |
//! | tracker, bundle adjustment | `window · (16/3 P + 12 P_g + features) + history · 16 P_g + edges + 16 P`; features `1536 (P_g + C)` per window keyframe when uncertainty is on |
//! | Gaussians | `G · (`[`HOST_BYTES_PER_GAUSSIAN`] `+` [`RASTER_BYTES_PER_GAUSSIAN`] `+ 16 T)`, `T = (⌈2 r / 16⌉ + 1)²` tiles a Gaussian of the densifier's largest screen radius `r` covers |
//! | mapping images | `P_m ·` [`MAP_BYTES_PER_PIXEL`] (render, cotangents, loss and D-SSIM buffers) |
//! | mapper keyframes | [`BUDGETED_MAP_KEYFRAMES`] `· (16 P_m + 1540 C)` (colour and depth; patch features and confidence with uncertainty) |
//!
//! `G` is a hard cap (initialisation and densification stop there; `map/densify.rs`), so the
//! Gaussian term, the largest one, is a true bound. Two terms rest on assumptions: the
//! intersections per Gaussian (Gaussians grow between densification steps, which prune those
//! past `r`), and the number of keyframes the mapper holds (it keeps every keyframe;
//! [`BUDGETED_MAP_KEYFRAMES`] is the bundle tracker's dense history). Renders at a size other
//! than the mapping camera's are transient and not counted.

use crate::geom::PinholeCamera;
use crate::gpu::GAUSSIAN_PARAMS;
use crate::map::MapperConfig;
use crate::pipeline::{PipelineConfig, TrackerKind};

/// Bytes per input pixel of the direct odometry: keyframe and frame pyramids (intensity, depth,
/// two gradients: 16 B × 4/3 each), residuals with their 6-vector Jacobians and weights
/// (photometric and depth, f64: 128 B at most one point per pixel), the decoded frame (7 B).
pub const ODOMETRY_BYTES_PER_PIXEL: u64 = 2 * 22 + 128 + 7;

/// Host bytes per Gaussian: parameters and their gradients (14 f32 each), Adam's two moments and
/// step count, anchor, birth iteration, densification statistics, visibility, screen radius and
/// the screen-space gradient.
pub const HOST_BYTES_PER_GAUSSIAN: u64 = (4 * GAUSSIAN_PARAMS as u64) * 4 + 4 + 4 + 8 + 4 + 4 + 1 + 4 + 8;

/// Rasteriser bytes per Gaussian, the larger backend: the CPU reference keeps each splat, its
/// projection and both gradient sets in f64 (464 B); the GPU's buffers (parameters, projected
/// splat, tile rectangle, counts, two depth-sort key and order buffers, offsets, raster and
/// parameter gradients) take 240 B.
pub const RASTER_BYTES_PER_GAUSSIAN: u64 = 464;

/// Bytes per (Gaussian, tile) intersection: tile ids and splat ids, both double-buffered for the
/// radix sort (u32 each).
pub const BYTES_PER_INTERSECTION: u64 = 16;

/// Bytes per mapping pixel: the device's pixel output (6 floats), last contributor and
/// cotangents (5 floats); the host's render (5 floats), loss cotangents and weights, `u_map`,
/// the exposed colour and the D-SSIM blur buffers.
pub const MAP_BYTES_PER_PIXEL: u64 = 192;

/// Keyframes the estimate lets the mapper hold (the bundle tracker's dense history, 200).
pub const BUDGETED_MAP_KEYFRAMES: u64 = 200;

/// Feature channels (DINOv2 ViT-S/14 and the classical descriptor: 384 f32).
const FEATURE_BYTES: u64 = 384 * 4;

/// Patch size of the feature extractors, pixels.
const FEATURE_CELL_PX: u64 = 14;

/// A session's estimated memory, by part; [`Self::total_bytes`] is what admission reserves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct MemoryEstimate {
    /// The tracker's pyramids, keyframe window and history, features.
    pub tracker_bytes: u64,
    /// The Gaussians at the cap with optimiser state and rasteriser buffers.
    pub gaussian_bytes: u64,
    /// Per-pixel render and loss buffers at the mapping camera.
    pub map_image_bytes: u64,
    /// The mapper's keyframes (images and features).
    pub map_keyframe_bytes: u64,
    /// The Gaussian cap the estimate assumed (0 without mapping).
    pub gaussians: u64,
}

impl MemoryEstimate {
    /// Everything.
    pub fn total_bytes(&self) -> u64 {
        self.tracker_bytes + self.mapping_bytes()
    }

    /// The mapping part.
    pub fn mapping_bytes(&self) -> u64 {
        self.gaussian_bytes + self.map_image_bytes + self.map_keyframe_bytes
    }
}

/// The processing camera of a pipeline: the bundle tracker's input size, or the session's.
fn processing_size(camera: &PinholeCamera, config: &PipelineConfig) -> (u64, u64) {
    if uses_bundle(config) {
        (u64::from(config.bundle.input.width), u64::from(config.bundle.input.height))
    } else {
        (u64::from(camera.width), u64::from(camera.height))
    }
}

fn uses_bundle(config: &PipelineConfig) -> bool {
    config.tracker == TrackerKind::Bundle || config.monocular
}

fn feature_cells(width: u64, height: u64) -> u64 {
    (width / FEATURE_CELL_PX) * (height / FEATURE_CELL_PX)
}

/// Tiles (16 px) a splat of screen radius `radius_px` can overlap: its bounding box spans
/// `⌈2r/16⌉ + 1` tiles a side at the worst alignment.
fn tiles_per_gaussian(radius_px: f32) -> u64 {
    let side = (2.0 * f64::from(radius_px.max(0.0)) / 16.0).ceil() as u64 + 1;
    side * side
}

/// The memory a session of `camera` with `config` needs; `mapper` is the mapper's resolved
/// configuration when the session maps (the preset its rasteriser picks), `None` otherwise. See
/// the module documentation for the formula.
pub fn estimate_session_memory(
    camera: &PinholeCamera,
    config: &PipelineConfig,
    mapper: Option<&MapperConfig>,
) -> MemoryEstimate {
    let (width, height) = processing_size(camera, config);
    let pixels = width * height;
    let uncertainty = uses_bundle(config) && config.bundle.uncertainty.is_some();
    let cells = feature_cells(width, height);
    let tracker_bytes = if uses_bundle(config) {
        let grid = pixels / 64;
        let bundle = &config.bundle;
        let window = bundle.window as u64;
        let features = if uncertainty { FEATURE_BYTES * (grid + cells) + 4 * cells } else { 0 };
        let per_window_keyframe = pixels * 16 / 3 + 12 * grid + features;
        let history = bundle.history_keyframes as u64;
        // Active edges: 24 B per grid pixel; retired ones 6 B, ~3 per keyframe of the history.
        let edges = bundle.max_edges as u64 * grid * 24 + 3 * history * grid * 6;
        window * per_window_keyframe + history * 16 * grid + edges + 16 * pixels
    } else {
        pixels * ODOMETRY_BYTES_PER_PIXEL
    };
    let Some(mapper) = mapper else {
        return MemoryEstimate { tracker_bytes, ..MemoryEstimate::default() };
    };
    let processing = PinholeCamera { width: width as u32, height: height as u32, ..*camera };
    let map_camera = processing.scaled(mapper.mapping_scale);
    let map_pixels = u64::from(map_camera.width) * u64::from(map_camera.height);
    let gaussians = mapper.max_gaussians as u64;
    let per_gaussian = HOST_BYTES_PER_GAUSSIAN
        + RASTER_BYTES_PER_GAUSSIAN
        + BYTES_PER_INTERSECTION * tiles_per_gaussian(mapper.densify.max_screen_radius_px);
    let keyframe_features = if uncertainty { (FEATURE_BYTES + 4) * cells } else { 0 };
    MemoryEstimate {
        tracker_bytes,
        gaussian_bytes: gaussians * per_gaussian,
        map_image_bytes: map_pixels * MAP_BYTES_PER_PIXEL,
        map_keyframe_bytes: BUDGETED_MAP_KEYFRAMES * (16 * map_pixels + keyframe_features),
        gaussians,
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn camera(width: u32, height: u32) -> PinholeCamera {
        PinholeCamera::new(
            0.8 * f64::from(width),
            0.8 * f64::from(width),
            0.5 * f64::from(width),
            0.5 * f64::from(height),
            width,
            height,
        )
        .unwrap()
    }

    #[test]
    fn the_formula_by_part() {
        let odometry = PipelineConfig::default();
        let cam = camera(320, 240);
        let tracking = estimate_session_memory(&cam, &odometry, None);
        assert_eq!(tracking.tracker_bytes, 320 * 240 * ODOMETRY_BYTES_PER_PIXEL);
        assert_eq!(tracking.mapping_bytes(), 0);
        assert_eq!(tracking.total_bytes(), tracking.tracker_bytes);

        let cpu = MapperConfig::cpu();
        let mapped = estimate_session_memory(&cam, &odometry, Some(&cpu));
        assert_eq!(mapped.tracker_bytes, tracking.tracker_bytes);
        assert_eq!(mapped.gaussians, 30_000);
        // r = 10 px: 3×3 tiles.
        assert_eq!(mapped.gaussian_bytes, 30_000 * (HOST_BYTES_PER_GAUSSIAN + RASTER_BYTES_PER_GAUSSIAN + 16 * 9));
        assert_eq!(mapped.map_image_bytes, 80 * 60 * MAP_BYTES_PER_PIXEL);
        assert_eq!(mapped.map_keyframe_bytes, BUDGETED_MAP_KEYFRAMES * 16 * 80 * 60);
        assert_eq!(HOST_BYTES_PER_GAUSSIAN, 261);
        assert_eq!(tiles_per_gaussian(20.0), 16);
        assert_eq!(tiles_per_gaussian(0.0), 1);
    }

    #[test]
    fn the_paper_preset_and_uncertainty_cost_more() {
        let cam = camera(640, 480);
        let mut bundle = PipelineConfig { tracker: TrackerKind::Bundle, ..PipelineConfig::default() };
        let plain = estimate_session_memory(&cam, &bundle, Some(&MapperConfig::paper()));
        bundle.bundle.uncertainty = Some(Default::default());
        let uncertain = estimate_session_memory(&cam, &bundle, Some(&MapperConfig::paper()));
        assert!(uncertain.tracker_bytes > plain.tracker_bytes);
        assert!(uncertain.map_keyframe_bytes > plain.map_keyframe_bytes);
        // The bundle tracker maps at its processing size (512×384), not the camera's.
        assert_eq!(plain.map_image_bytes, 512 * 384 * MAP_BYTES_PER_PIXEL);
        let cpu = estimate_session_memory(&cam, &bundle, Some(&MapperConfig::cpu()));
        assert!(cpu.gaussian_bytes * 50 < uncertain.gaussian_bytes);
        assert_eq!(cpu.tracker_bytes, uncertain.tracker_bytes);
        assert_eq!(uncertain.gaussians, 2_000_000);
        let mib = |e: &MemoryEstimate| e.total_bytes() as f64 / (1024.0 * 1024.0);
        let small = estimate_session_memory(&camera(320, 240), &PipelineConfig::default(), Some(&MapperConfig::cpu()));
        eprintln!(
            "estimates: odometry 320x240 + cpu preset {:.1} MiB; bundle + paper {:.1} MiB, with uncertainty {:.1} MiB; \
             bundle + cpu preset {:.1} MiB",
            mib(&small),
            mib(&plain),
            mib(&uncertain),
            mib(&cpu)
        );
    }
}
