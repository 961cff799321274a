//! The classical update operator: per-cell patch alignment with residual, texture and
//! forward–backward confidences.

use super::patch_lk::{AlignFailure, AlignParams, Template};
use super::{FlowImage, FlowTargets, UpdateOperator, full_to_grid, grid_to_full};

/// Settings of [`ClassicalOperator`]. Intensities are in the `[0, 1]` units of
/// `RgbImage::to_gray`; distances are full-resolution (processing image) pixels unless a field
/// says otherwise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClassicalOperatorConfig {
    /// Half the patch side: the patch is the `2r × 2r` pixels around the cell centre (which lies
    /// between pixels), `2r` samples per side at every pyramid level. `5` gives 10×10 patches;
    /// values below 1 are treated as 1.
    pub patch_radius: u32,
    /// Pyramid levels to align over, coarse to fine (at most what both [`FlowImage`]s hold; at
    /// least 1). Each level doubles the basin of convergence: about ±4 px at level 0 for
    /// smooth texture, ±16 px with 3 levels.
    pub levels: usize,
    /// Gauss–Newton iterations per level, at most (at least 1).
    pub iterations: u32,
    /// The finest level stops once the update is shorter than this, pixels.
    pub convergence_px: f32,
    /// A coarser level stops once the update is shorter than this, in that level's pixels (it
    /// only has to land in the next level's basin).
    pub coarse_convergence_px: f32,
    /// Pyramid levels of the backward (consistency) alignment, at most `levels`. It starts at
    /// the source cell centre, where a consistent match already is, so the finest level suffices.
    pub backward_levels: usize,
    /// RMS of the gain/offset-normalised residual (intensity) above which a match is rejected.
    pub max_residual: f32,
    /// Residual scale of the confidence: the residual factor is `1 / (1 + (rms / σ)²)`.
    pub residual_sigma: f32,
    /// Normalised cross-correlation of the aligned patches below which a match is rejected:
    /// a low-contrast patch can have a small residual and still match nothing.
    pub min_ncc: f32,
    /// The target patch aligned back into the source must land within this of the source cell
    /// centre; the confidence falls as `1 − (discrepancy / this)²`.
    pub forward_backward_px: f32,
    /// A match that moved farther than this from the initial prediction has diverged.
    pub max_displacement_px: f32,
    /// Smallest eigenvalue of the finest-level structure tensor per patch sample
    /// (intensity² / px²) for a cell to count as textured; below it the weight is 0.
    pub min_eigenvalue: f32,
    /// Per-sample information (intensity² / px²) along an axis at which that axis's texture
    /// factor is ½: axis weight factor `info / (info + texture_scale)`, with `info` the inverse
    /// of the translation covariance's diagonal (so an edge-like patch is confident across the
    /// edge and not along it).
    pub texture_scale: f32,
    /// Threads one update spreads its grid rows over (the cells are independent); 1 measures
    /// on the caller's thread only.
    pub threads: usize,
}

impl Default for ClassicalOperatorConfig {
    fn default() -> Self {
        Self {
            patch_radius: 5,
            levels: 3,
            iterations: 8,
            convergence_px: 0.01,
            coarse_convergence_px: 0.1,
            backward_levels: 1,
            max_residual: 0.08,
            residual_sigma: 0.02,
            min_ncc: 0.8,
            forward_backward_px: 1.0,
            max_displacement_px: 16.0,
            // 1e-5 intensity²/px² is a gradient of ~0.8 grey levels (of 255) per pixel: below it,
            // 8-bit quantisation and sensor noise dominate the gradient.
            min_eigenvalue: 1e-5,
            texture_scale: 1e-4,
            threads: std::thread::available_parallelism().map_or(1, |n| n.get()).min(4),
        }
    }
}

/// What happened to the cells of the last [`ClassicalOperator::update`] call: one counter per
/// outcome, summing to `cells`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct OperatorStats {
    /// Cells in the grid.
    pub cells: usize,
    /// Cells with weight > 0.
    pub accepted: usize,
    /// Cells whose initial prediction was NaN (or missing).
    pub no_prediction: usize,
    /// Cells whose centre or patch left the source or target image.
    pub outside: usize,
    /// Cells with too little texture (structure tensor's small eigenvalue below the minimum).
    pub textureless: usize,
    /// Cells whose match moved more than `max_displacement_px` from the prediction, or did not
    /// converge within the iterations.
    pub diverged: usize,
    /// Cells rejected for a large residual, a low correlation or no contrast in the target.
    pub residual: usize,
    /// Cells whose backward alignment failed or did not return to the start.
    pub forward_backward: usize,
}

/// Grid rows a thread of [`ClassicalOperator::update`] takes at a time: small enough that
/// uneven rows balance across threads, large enough that taking them costs nothing beside
/// their alignment (a row of the default 64-cell grid is about half a millisecond).
const ROWS_PER_BAND: u32 = 2;

/// A forward alignment whose last update was longer than this (full-resolution px) ran out of
/// iterations before converging; its position is not a measurement.
const MAX_FINAL_STEP_PX: f32 = 0.1;

/// Convergence threshold of the backward alignment, px: it only has to tell a discrepancy from
/// `forward_backward_px` (~1 px), and its precision moves the weight by well under 1 %.
const BACKWARD_CONVERGENCE_PX: f32 = 0.05;

/// Why a cell got weight 0.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Reject {
    Outside,
    Textureless,
    Diverged,
    Residual,
    ForwardBackward,
}

/// The classical [`UpdateOperator`] of docs/DESIGN.md §4.4: coarse-to-fine inverse-compositional
/// Lucas–Kanade of a patch around each source grid cell, started at the caller's geometric
/// prediction, with gain/offset-invariant residuals and a forward–backward check.
///
/// Not thread-safe per instance (it reuses scratch buffers); use one per thread.
#[derive(Debug, Clone)]
pub struct ClassicalOperator {
    config: ClassicalOperatorConfig,
    forward: Template,
    backward: Template,
    stats: OperatorStats,
    /// Operators with their own scratch for the other threads of an update.
    helpers: Vec<ClassicalOperator>,
}

impl ClassicalOperator {
    /// An operator with `config`; out-of-range counts (`patch_radius`, `levels`, `iterations` of
    /// 0) are raised to 1.
    pub fn new(config: ClassicalOperatorConfig) -> Self {
        let config = ClassicalOperatorConfig {
            patch_radius: config.patch_radius.max(1),
            levels: config.levels.max(1),
            iterations: config.iterations.max(1),
            ..config
        };
        let side = 2 * config.patch_radius as usize;
        Self {
            config,
            forward: Template::new(side, config.levels),
            backward: Template::new(side, config.levels),
            stats: OperatorStats::default(),
            helpers: Vec::new(),
        }
    }

    /// The configuration in use (after the adjustments of [`Self::new`]).
    pub fn config(&self) -> &ClassicalOperatorConfig {
        &self.config
    }

    /// Outcome counts of the last [`UpdateOperator::update`] call, for logs and metrics.
    pub fn stats(&self) -> &OperatorStats {
        &self.stats
    }

    /// Measures one cell: the target (full-resolution) and the x/y weights, or why not.
    fn cell(
        &mut self,
        source: &FlowImage,
        target: &FlowImage,
        levels: usize,
        centre: [f32; 2],
        start: [f32; 2],
    ) -> Result<([f32; 2], [f32; 2]), Reject> {
        let c = &self.config;
        let params = AlignParams {
            iterations: c.iterations,
            convergence_px: c.convergence_px,
            coarse_convergence_px: c.coarse_convergence_px,
        };
        let inside = |image: &FlowImage, p: [f32; 2]| {
            p[0] >= 0.0 && p[1] >= 0.0 && p[0] <= (image.width() - 1) as f32 && p[1] <= (image.height() - 1) as f32
        };
        if !inside(source, centre) || !inside(target, start) {
            return Err(Reject::Outside);
        }

        self.forward.build(source, centre, levels, None, true);
        let [sxx, sxy, syy] = self.forward.structure().ok_or(Reject::Outside)?;
        let half_trace = 0.5 * (sxx + syy);
        let min_eigen = half_trace - (0.25 * (sxx - syy) * (sxx - syy) + sxy * sxy).sqrt();
        if min_eigen.is_nan() || min_eigen < c.min_eigenvalue {
            return Err(Reject::Textureless);
        }

        let forward = self.forward.align(target, start, params).map_err(|failure| match failure {
            AlignFailure::Outside => Reject::Outside,
            AlignFailure::Degenerate => Reject::Residual,
        })?;
        let found = forward.position;
        let moved = [found[0] - start[0], found[1] - start[1]];
        if !(moved[0].hypot(moved[1]) <= c.max_displacement_px && forward.last_step <= MAX_FINAL_STEP_PX) {
            return Err(Reject::Diverged);
        }
        if !inside(target, found) {
            return Err(Reject::Outside);
        }
        if !(forward.rms <= c.max_residual && forward.ncc >= c.min_ncc) {
            return Err(Reject::Residual);
        }

        // Backward: the target patch, aligned back into the source from the cell centre, must
        // stay there. A consistent match is a fixed point and converges in an iteration or
        // two; an occluded or ambiguous one is pulled towards whatever its content matches.
        self.backward.build(target, found, levels.min(c.backward_levels.max(1)), Some(&self.forward), false);
        let back_params = AlignParams { convergence_px: BACKWARD_CONVERGENCE_PX, ..params };
        let back = self.backward.align(source, centre, back_params).map_err(|_| Reject::ForwardBackward)?;
        let discrepancy = (back.position[0] - centre[0]).hypot(back.position[1] - centre[1]);
        if discrepancy.is_nan() || discrepancy > c.forward_backward_px {
            return Err(Reject::ForwardBackward);
        }

        let residual_factor = 1.0 / (1.0 + (forward.rms / c.residual_sigma).powi(2));
        let fb_factor = 1.0 - (discrepancy / c.forward_backward_px).powi(2);
        let confidence = residual_factor * fb_factor;
        // Information along each axis = 1 / (H⁻¹)_axis,axis: what is left after the other
        // axis is marginalised out.
        let det = sxx * syy - sxy * sxy;
        let info = [det / syy, det / sxx];
        let axis = |i: f32| i / (i + c.texture_scale);
        Ok((found, [confidence * axis(info[0]), confidence * axis(info[1])]))
    }
}

impl ClassicalOperator {
    /// Measures the cells of grid rows `rows`, appending to `out`.
    fn measure_rows(
        &mut self,
        source: &FlowImage,
        target: &FlowImage,
        levels: usize,
        grid_width: u32,
        rows: std::ops::Range<u32>,
        initial: &[[f32; 2]],
        out: &mut FlowTargets,
    ) -> OperatorStats {
        let mut stats = OperatorStats::default();
        for v in rows {
            for u in 0..grid_width {
                stats.cells += 1;
                let index = v as usize * grid_width as usize + u as usize;
                let prediction = initial.get(index).copied().unwrap_or([f32::NAN; 2]);
                if !(prediction[0].is_finite() && prediction[1].is_finite()) {
                    stats.no_prediction += 1;
                    out.target_px.push([u as f32, v as f32]);
                    out.weight.push([0.0; 2]);
                    continue;
                }
                let centre = [grid_to_full(u as f32), grid_to_full(v as f32)];
                let start = [grid_to_full(prediction[0]), grid_to_full(prediction[1])];
                match self.cell(source, target, levels, centre, start) {
                    Ok((found, weight)) => {
                        stats.accepted += 1;
                        out.target_px.push([full_to_grid(found[0]), full_to_grid(found[1])]);
                        out.weight.push(weight);
                    }
                    Err(reason) => {
                        match reason {
                            Reject::Outside => stats.outside += 1,
                            Reject::Textureless => stats.textureless += 1,
                            Reject::Diverged => stats.diverged += 1,
                            Reject::Residual => stats.residual += 1,
                            Reject::ForwardBackward => stats.forward_backward += 1,
                        }
                        out.target_px.push(prediction);
                        out.weight.push([0.0; 2]);
                    }
                }
            }
        }
        stats
    }
}

impl OperatorStats {
    fn add(&mut self, other: &OperatorStats) {
        self.cells += other.cells;
        self.accepted += other.accepted;
        self.no_prediction += other.no_prediction;
        self.outside += other.outside;
        self.textureless += other.textureless;
        self.diverged += other.diverged;
        self.residual += other.residual;
        self.forward_backward += other.forward_backward;
    }
}

impl UpdateOperator for ClassicalOperator {
    fn update(
        &mut self,
        source: &FlowImage,
        target: &FlowImage,
        grid_width: u32,
        grid_height: u32,
        initial: &[[f32; 2]],
    ) -> FlowTargets {
        let cells = grid_width as usize * grid_height as usize;
        if initial.len() != cells {
            tracing::warn!(expected = cells, got = initial.len(), "flow initial prediction has the wrong size");
        }
        let levels = self.config.levels.min(source.level_count()).min(target.level_count());
        let threads = self.config.threads.clamp(1, grid_height.max(1) as usize);
        let mut out = FlowTargets { target_px: Vec::with_capacity(cells), weight: Vec::with_capacity(cells) };
        if threads == 1 {
            self.stats = self.measure_rows(source, target, levels, grid_width, 0..grid_height, initial, &mut out);
            return out;
        }
        if self.helpers.len() != threads - 1 {
            let mut template = self.clone();
            template.helpers.clear();
            self.helpers = vec![template; threads - 1];
        }
        // Rows differ in cost (a textured band aligns every cell, a blank wall rejects them
        // early), so threads take small bands from a shared counter instead of one fixed share
        // each; the bands are put back in row order, so the result is that of one thread.
        let bands = grid_height.div_ceil(ROWS_PER_BAND);
        let next = std::sync::atomic::AtomicU32::new(0);
        let work = |operator: &mut ClassicalOperator| {
            let mut done: Vec<(u32, OperatorStats, FlowTargets)> = Vec::new();
            loop {
                let band = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if band >= bands {
                    return done;
                }
                let rows = band * ROWS_PER_BAND..((band + 1) * ROWS_PER_BAND).min(grid_height);
                let capacity = rows.len() * grid_width as usize;
                let mut part =
                    FlowTargets { target_px: Vec::with_capacity(capacity), weight: Vec::with_capacity(capacity) };
                let stats = operator.measure_rows(source, target, levels, grid_width, rows, initial, &mut part);
                done.push((band, stats, part));
            }
        };
        let mut helpers = std::mem::take(&mut self.helpers);
        let mut parts = std::thread::scope(|scope| {
            let work = &work;
            let handles: Vec<_> = helpers.iter_mut().map(|helper| scope.spawn(move || work(helper))).collect();
            let mut parts = work(self);
            for handle in handles {
                match handle.join() {
                    Ok(more) => parts.extend(more),
                    // A panicking helper is a bug; re-raise it on the caller's thread.
                    Err(panic) => std::panic::resume_unwind(panic),
                }
            }
            parts
        });
        self.helpers = helpers;
        parts.sort_unstable_by_key(|(band, _, _)| *band);
        let mut stats = OperatorStats::default();
        for (_, part_stats, part) in parts {
            stats.add(&part_stats);
            out.target_px.extend(part.target_px);
            out.weight.extend(part.weight);
        }
        self.stats = stats;
        out
    }
}
