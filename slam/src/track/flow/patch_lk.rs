//! Coarse-to-fine, inverse-compositional, translation-only Lucas–Kanade on square patches, with
//! the intensity gain and offset eliminated in closed form (the template and the warped patch are
//! both normalised to zero mean and the template's contrast), so a brightness change between the
//! frames costs nothing.
//!
//! The template (values, gradients and Hessian of every level) is built once per cell; each
//! iteration then samples the search image at `side²` points that share one fractional offset,
//! so the interpolation weights are computed once per iteration and each iteration is a separable 4-tap
//! cubic interpolation and five accumulations per pixel, without allocation.

use super::FlowImage;
use crate::image::ImageF32;

/// A level Hessian whose determinant is below this fraction of its squared trace cannot be
/// inverted reliably in `f32` (the patch only constrains one direction, or nothing).
const MIN_RELATIVE_DETERMINANT: f32 = 1e-4;

/// A warped patch whose intensity variance is below this (intensity²) has no contrast to
/// normalise: the gain would divide by ~0.
const MIN_SEARCH_VARIANCE: f32 = 1e-10;

/// Partial sums kept per quantity in the search loop (one SIMD register of f32 on AVX).
const LANES: usize = 8;

/// `Σ a·b` (or `Σ a` without `b`) with [`LANES`] partial sums, so it vectorises.
#[inline]
fn lane_dot(a: &[f32], b: Option<&[f32]>) -> f32 {
    let mut acc = [0.0f32; LANES];
    let chunks = a.len() / LANES;
    let mut total = 0.0;
    match b {
        Some(b) => {
            let b = &b[..a.len()];
            for c in 0..chunks {
                let (x, y) = (&a[c * LANES..(c + 1) * LANES], &b[c * LANES..(c + 1) * LANES]);
                for l in 0..LANES {
                    acc[l] += x[l] * y[l];
                }
            }
            for i in chunks * LANES..a.len() {
                total += a[i] * b[i];
            }
        }
        None => {
            for c in 0..chunks {
                let x = &a[c * LANES..(c + 1) * LANES];
                for l in 0..LANES {
                    acc[l] += x[l];
                }
            }
            total += a[chunks * LANES..].iter().sum::<f32>();
        }
    }
    total + acc.iter().sum::<f32>()
}

/// Level-`level` coordinate of full-resolution coordinate `x` (2×2 box pyramid convention).
#[inline]
pub(super) fn to_level(x: f32, level: usize) -> f32 {
    let scale = (1u32 << level) as f32;
    (x + 0.5) / scale - 0.5
}

/// Full-resolution coordinate of level-`level` coordinate `x`; inverse of [`to_level`].
#[inline]
pub(super) fn to_full(x: f32, level: usize) -> f32 {
    let scale = (1u32 << level) as f32;
    (x + 0.5) * scale - 0.5
}

/// Per-level constants of a [`Template`].
#[derive(Debug, Clone, Copy, Default)]
struct LevelTemplate {
    /// Whether the patch fits the image at this level (the fields below are filled).
    fits: bool,
    /// Whether the level can be used for alignment (it fits and the Hessian is invertible).
    valid: bool,
    /// Mean template intensity: the search sums are taken relative to it, so the f32 sums of
    /// squares do not cancel catastrophically.
    mean: f32,
    /// From the template centre to the first (top-left) sample, level pixels. Usually
    /// `−(side − 1)/2` on both axes; near the border the patch is shifted inwards, and the same
    /// shift is applied in the search image, so border cells still get a (slightly off-centre)
    /// measurement instead of none.
    offset: [f32; 2],
    /// Standard deviation of the template intensity.
    std: f32,
    /// `Σ ĝ s` (centred gradients times centred values).
    grad_dot_values: [f32; 2],
    /// Inverse of the Hessian `Σ ĝ ĝᵀ` as `[xx, xy, yy]`.
    hessian_inv: [f32; 3],
    /// The Hessian divided by the number of samples, `[xx, xy, yy]` (intensity² / px²).
    structure: [f32; 3],
}

/// A patch of one image around one point, at every pyramid level: centred intensities `s`,
/// centred gradients `ĝ` and the constants the alignment needs.
#[derive(Debug, Clone)]
pub(super) struct Template {
    side: usize,
    levels: usize,
    values: Vec<f32>,
    grad_x: Vec<f32>,
    grad_y: Vec<f32>,
    level_data: Vec<LevelTemplate>,
    /// Cubic interpolation at the finest level (see [`Self::build`]).
    precise: bool,
    /// Scratch: the horizontal pass of the cubic interpolation.
    rows: Vec<f32>,
    /// Scratch: the template patch with a one-pixel margin, for its gradients.
    wide: Vec<f32>,
    /// Scratch: the search patch of the current iteration.
    patch: Vec<f32>,
}

/// Sums over the patch that one alignment iteration needs, with `t' = T − reference`.
#[derive(Debug, Clone, Copy, Default)]
struct SearchSums {
    t: f32,
    tt: f32,
    ts: f32,
    gxt: f32,
    gyt: f32,
}

/// Why an alignment gave no result.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum AlignFailure {
    /// The patch left the search image at the finest level.
    Outside,
    /// No usable gradient or contrast at the finest level, or the estimate became non-finite.
    Degenerate,
}

/// The result of a converged (or iteration-limited) alignment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Alignment {
    /// Template centre's position in the search image, full-resolution pixels.
    pub(super) position: [f32; 2],
    /// RMS of the normalised residual at the finest level (intensity, template contrast).
    pub(super) rms: f32,
    /// Normalised cross-correlation at the finest level.
    pub(super) ncc: f32,
    /// Length of the last update at the finest level, full-resolution pixels: small when the
    /// alignment converged, not when it ran out of iterations.
    pub(super) last_step: f32,
}

/// Iteration controls of [`Template::align`].
#[derive(Debug, Clone, Copy)]
pub(super) struct AlignParams {
    /// Gauss–Newton iterations per level, at most.
    pub(super) iterations: u32,
    /// Stop the finest level once the update is shorter than this, level pixels.
    pub(super) convergence_px: f32,
    /// Stop a coarser level once the update is shorter than this, level pixels: a coarse level
    /// only has to bring the estimate into the next level's basin.
    pub(super) coarse_convergence_px: f32,
}

/// Samples a `side × side` patch, cubic or bilinear (half the cost). See [`sample_cubic`] for
/// the arguments.
#[inline]
fn sample_patch(
    image: &ImageF32,
    cubic: bool,
    x0: f32,
    y0: f32,
    side: usize,
    rows: &mut [f32],
    out: &mut [f32],
) -> bool {
    if cubic { sample_cubic(image, x0, y0, side, rows, out) } else { sample_bilinear(image, x0, y0, side, out) }
}

/// Bilinear version of [`sample_cubic`], with the same border rule (so a patch that fits one
/// fits the other).
fn sample_bilinear(image: &ImageF32, x0: f32, y0: f32, side: usize, out: &mut [f32]) -> bool {
    let (ix, iy, ax, ay) = match start_patch(image, x0, y0, side, out) {
        PatchStart::Outside => return false,
        PatchStart::Copied => return true,
        PatchStart::Fractional { ix, iy, ax, ay } => (ix, iy, ax, ay),
    };
    let w = image.width as usize;
    let [w00, w10, w01, w11] = [(1.0 - ax) * (1.0 - ay), ax * (1.0 - ay), (1.0 - ax) * ay, ax * ay];
    for (k, out_row) in out.chunks_exact_mut(side).take(side).enumerate() {
        let start = (iy + k) * w + ix;
        let row0 = &image.data[start..start + side + 1];
        let row1 = &image.data[start + w..start + w + side + 1];
        for m in 0..side {
            out_row[m] = w00 * row0[m] + w10 * row0[m + 1] + w01 * row1[m] + w11 * row1[m + 1];
        }
    }
    true
}

/// Where a `side × side` patch starting at `(x0, y0)` lies, for both samplers.
enum PatchStart {
    /// Unless `x0, y0 ≥ 1` and the patch plus two pixels fits: the support both samplers need.
    Outside,
    /// At integer coordinates: the pixels are already copied out.
    Copied,
    /// At integer origin `(ix, iy)` plus the fractions `(ax, ay) ∈ [0, 1)²`, not both zero.
    Fractional { ix: usize, iy: usize, ax: f32, ay: f32 },
}

/// Locates the patch, copying it out directly when its origin is integer.
#[inline]
fn start_patch(image: &ImageF32, x0: f32, y0: f32, side: usize, out: &mut [f32]) -> PatchStart {
    if !(x0 >= 1.0 && y0 >= 1.0) {
        return PatchStart::Outside;
    }
    // Truncation is the floor for positive values, and avoids a libm call.
    let (ix, iy) = (x0 as usize, y0 as usize);
    if ix + side + 1 >= image.width as usize || iy + side + 1 >= image.height as usize {
        return PatchStart::Outside;
    }
    let (ax, ay) = (x0 - ix as f32, y0 - iy as f32);
    if ax == 0.0 && ay == 0.0 {
        copy_patch(image, ix, iy, side, out);
        return PatchStart::Copied;
    }
    PatchStart::Fractional { ix, iy, ax, ay }
}

/// Copies the `side × side` pixels at integer `(ix, iy)` (both samplers at a zero fraction).
#[inline]
fn copy_patch(image: &ImageF32, ix: usize, iy: usize, side: usize, out: &mut [f32]) {
    let w = image.width as usize;
    for (k, out_row) in out.chunks_exact_mut(side).take(side).enumerate() {
        let start = (iy + k) * w + ix;
        out_row.copy_from_slice(&image.data[start..start + side]);
    }
}

/// Catmull–Rom weights of the taps at `−1, 0, 1, 2` for a fractional offset `t ∈ [0, 1)`.
///
/// Cubic rather than bilinear interpolation: bilinear interpolation low-passes the search image
/// by an amount that depends on the fractional offset, which biases a translation estimate by
/// up to ~0.1 px on ordinary texture; the cubic's error is an order smaller.
#[inline]
fn cubic_weights(t: f32) -> [f32; 4] {
    let t2 = t * t;
    let t3 = t2 * t;
    [-0.5 * t3 + t2 - 0.5 * t, 1.5 * t3 - 2.5 * t2 + 1.0, -1.5 * t3 + 2.0 * t2 + 0.5 * t, 0.5 * t3 - 0.5 * t2]
}

/// Samples `side × side` points starting at `(x0, y0)` with unit spacing into `out` by separable
/// Catmull–Rom interpolation. All points share the fractional offset, so the weights are
/// computed once; `rows` is scratch for the horizontal pass (`(side + 3) · side` values).
/// `false` (and `out` unspecified) when the 4×4 support of any point leaves the image.
fn sample_cubic(image: &ImageF32, x0: f32, y0: f32, side: usize, rows: &mut [f32], out: &mut [f32]) -> bool {
    let (ix, iy, ax, ay) = match start_patch(image, x0, y0, side, out) {
        PatchStart::Outside => return false,
        PatchStart::Copied => return true,
        PatchStart::Fractional { ix, iy, ax, ay } => (ix, iy, ax, ay),
    };
    let w = image.width as usize;
    let wx = cubic_weights(ax);
    let wy = cubic_weights(ay);
    let support = side + 3;
    for (r, row_out) in rows.chunks_exact_mut(side).take(support).enumerate() {
        let start = (iy - 1 + r) * w + ix - 1;
        let row = &image.data[start..start + side + 3];
        for m in 0..side {
            row_out[m] = wx[0] * row[m] + wx[1] * row[m + 1] + wx[2] * row[m + 2] + wx[3] * row[m + 3];
        }
    }
    for (k, out_row) in out.chunks_exact_mut(side).take(side).enumerate() {
        let r0 = &rows[k * side..(k + 1) * side];
        let r1 = &rows[(k + 1) * side..(k + 2) * side];
        let r2 = &rows[(k + 2) * side..(k + 3) * side];
        let r3 = &rows[(k + 3) * side..(k + 4) * side];
        for m in 0..side {
            out_row[m] = wy[0] * r0[m] + wy[1] * r1[m] + wy[2] * r2[m] + wy[3] * r3[m];
        }
    }
    true
}

impl Template {
    /// An empty template for `side × side` patches over up to `max_levels` levels; buffers are
    /// allocated here, once, and reused by every [`Self::build`] and [`Self::align`].
    pub(super) fn new(side: usize, max_levels: usize) -> Self {
        let n = side * side * max_levels;
        Self {
            side,
            levels: 0,
            precise: true,
            values: vec![0.0; n],
            grad_x: vec![0.0; n],
            grad_y: vec![0.0; n],
            level_data: vec![LevelTemplate::default(); max_levels],
            rows: vec![0.0; (side + 5) * (side + 2)],
            wide: vec![0.0; (side + 2) * (side + 2)],
            patch: vec![0.0; side * side],
        }
    }

    /// Fills the template from `image` around full-resolution `centre`, for `levels` levels (at
    /// most the capacity and the image's level count).
    ///
    /// The patch is centred on `centre` and shifted inwards where it would cross the border;
    /// with `like`, it instead uses the same offsets from the centre as `like` does (so a
    /// backward alignment compares the very pixels the forward one did), and a level where that
    /// does not fit is unusable.
    ///
    /// `precise` selects cubic interpolation at the finest level, for the template and for the
    /// alignment, where the accuracy is decided; everything else is bilinear: coarse levels only
    /// initialise the finest, and a consistency check needs no better than ~0.1 px.
    pub(super) fn build(
        &mut self,
        image: &FlowImage,
        centre: [f32; 2],
        levels: usize,
        like: Option<&Template>,
        precise: bool,
    ) {
        self.precise = precise;
        let side = self.side;
        let n = side * side;
        self.levels = levels.min(self.level_data.len()).min(image.level_count());
        if let Some(other) = like {
            self.levels = self.levels.min(other.levels);
        }
        let half = 0.5 * (side as f32 - 1.0);
        for level in 0..self.levels {
            self.level_data[level] = LevelTemplate::default();
            let data = image.level(level);
            let (w, h) = (data.gray.width as f32, data.gray.height as f32);
            // Room for the one-pixel gradient margin and the cubic support beyond it.
            let (min, max_x, max_y) = (2.0, w - side as f32 - 3.0, h - side as f32 - 3.0);
            let c = [to_level(centre[0], level), to_level(centre[1], level)];
            let first = match like {
                Some(other) => {
                    let o = &other.level_data[level];
                    if !o.fits {
                        continue;
                    }
                    [c[0] + o.offset[0], c[1] + o.offset[1]]
                }
                None => {
                    if max_x < min || max_y < min {
                        continue;
                    }
                    [(c[0] - half).clamp(min, max_x), (c[1] - half).clamp(min, max_y)]
                }
            };
            // Sample a one-pixel wider patch and take the gradients as central differences of
            // it: one interpolation instead of three (intensity, ∂x, ∂y).
            let ext = side + 2;
            let cubic = precise && level == 0;
            if !sample_patch(&data.gray, cubic, first[0] - 1.0, first[1] - 1.0, ext, &mut self.rows, &mut self.wide) {
                continue;
            }
            let range = level * n..(level + 1) * n;
            let wide = &self.wide;
            for k in 0..side {
                let above = &wide[k * ext..(k + 1) * ext];
                let row = &wide[(k + 1) * ext..(k + 2) * ext];
                let below = &wide[(k + 2) * ext..(k + 3) * ext];
                let out = level * n + k * side;
                let values = &mut self.values[out..out + side];
                values.copy_from_slice(&row[1..side + 1]);
                let gx = &mut self.grad_x[out..out + side];
                for m in 0..side {
                    gx[m] = 0.5 * (row[m + 2] - row[m]);
                }
                let gy = &mut self.grad_y[out..out + side];
                for m in 0..side {
                    gy[m] = 0.5 * (below[m + 1] - above[m + 1]);
                }
            }
            let inv_n = 1.0 / n as f32;
            let centre_values = |buffer: &mut [f32]| {
                let mean = lane_dot(buffer, None) * inv_n;
                buffer.iter_mut().for_each(|v| *v -= mean);
                mean
            };
            let mean = centre_values(&mut self.values[range.clone()]);
            centre_values(&mut self.grad_x[range.clone()]);
            centre_values(&mut self.grad_y[range.clone()]);

            let (values, gx, gy) = (&self.values[range.clone()], &self.grad_x[range.clone()], &self.grad_y[range]);
            let (hxx, hxy, hyy) = (lane_dot(gx, Some(gx)), lane_dot(gx, Some(gy)), lane_dot(gy, Some(gy)));
            let (ss, gs_x, gs_y) =
                (lane_dot(values, Some(values)), lane_dot(gx, Some(values)), lane_dot(gy, Some(values)));
            let mut lt = LevelTemplate {
                fits: true,
                valid: false,
                mean,
                offset: [first[0] - c[0], first[1] - c[1]],
                std: (ss * inv_n).sqrt(),
                grad_dot_values: [gs_x, gs_y],
                hessian_inv: [0.0; 3],
                structure: [hxx * inv_n, hxy * inv_n, hyy * inv_n],
            };
            let det = hxx * hyy - hxy * hxy;
            let trace = hxx + hyy;
            if trace > 0.0 && det > MIN_RELATIVE_DETERMINANT * trace * trace && lt.std > 0.0 {
                lt.hessian_inv = [hyy / det, -hxy / det, hxx / det];
                lt.valid = true;
            }
            self.level_data[level] = lt;
        }
    }

    /// The finest level's structure tensor per sample, `[xx, xy, yy]` (intensity² / px²), or
    /// `None` when the patch did not fit the image.
    pub(super) fn structure(&self) -> Option<[f32; 3]> {
        let lt = self.level_data.first()?;
        (self.levels > 0 && lt.fits).then_some(lt.structure)
    }

    /// Sums over the search patch starting at `(x0, y0)` of level `level`, or `None` if it leaves
    /// the image.
    #[inline]
    fn search_sums(&mut self, image: &ImageF32, level: usize, x0: f32, y0: f32, reference: f32) -> Option<SearchSums> {
        let side = self.side;
        if !sample_patch(image, self.precise && level == 0, x0, y0, side, &mut self.rows, &mut self.patch) {
            return None;
        }
        let n = side * side;
        let base = level * n;
        let values = &self.values[base..base + n];
        let gxs = &self.grad_x[base..base + n];
        let gys = &self.grad_y[base..base + n];
        // Eight independent partial sums per quantity, so the compiler can keep them in SIMD
        // registers (a single f32 accumulator is a serial dependency chain it may not reorder).
        let mut acc = [[0.0f32; LANES]; 5];
        let chunks = n / LANES;
        for c in 0..chunks {
            let range = c * LANES..(c + 1) * LANES;
            let (t, s, gx, gy) = (&self.patch[range.clone()], &values[range.clone()], &gxs[range.clone()], &gys[range]);
            for l in 0..LANES {
                let v = t[l] - reference;
                acc[0][l] += v;
                acc[1][l] += v * v;
                acc[2][l] += v * s[l];
                acc[3][l] += v * gx[l];
                acc[4][l] += v * gy[l];
            }
        }
        let mut total = acc.map(|lanes| lanes.iter().sum::<f32>());
        for i in chunks * LANES..n {
            let v = self.patch[i] - reference;
            total[0] += v;
            total[1] += v * v;
            total[2] += v * values[i];
            total[3] += v * gxs[i];
            total[4] += v * gys[i];
        }
        let sums = SearchSums { t: total[0], tt: total[1], ts: total[2], gxt: total[3], gyt: total[4] };
        Some(sums)
    }

    /// Aligns the template into `search`, coarse to fine, starting with its centre at
    /// full-resolution `start`.
    ///
    /// A coarse level that the patch leaves, or that has no invertible Hessian, is skipped (the
    /// finer levels still refine the estimate); the finest level must succeed.
    pub(super) fn align(
        &mut self,
        search: &FlowImage,
        start: [f32; 2],
        params: AlignParams,
    ) -> Result<Alignment, AlignFailure> {
        let levels = self.levels.min(search.level_count());
        if levels == 0 {
            return Err(AlignFailure::Degenerate);
        }
        let inv_n = 1.0 / (self.side * self.side) as f32;
        let mut position = start;
        for level in (0..levels).rev() {
            let lt = self.level_data[level];
            let finest = level == 0;
            if !lt.valid {
                if finest {
                    return Err(AlignFailure::Degenerate);
                }
                continue;
            }
            let image = &search.level(level).gray;
            let mut p = [to_level(position[0], level), to_level(position[1], level)];
            let mut last: Option<(f32, f32)> = None;
            let mut step = f32::INFINITY;
            let threshold = if finest { params.convergence_px } else { params.coarse_convergence_px };
            let convergence_sq = threshold * threshold;
            for _ in 0..params.iterations {
                let Some(sums) = self.search_sums(image, level, p[0] + lt.offset[0], p[1] + lt.offset[1], lt.mean)
                else {
                    if finest {
                        return Err(AlignFailure::Outside);
                    }
                    break;
                };
                let mean_t = sums.t * inv_n;
                let var_t = sums.tt * inv_n - mean_t * mean_t;
                if var_t.is_nan() || var_t <= MIN_SEARCH_VARIANCE {
                    if finest {
                        return Err(AlignFailure::Degenerate);
                    }
                    break;
                }
                let std_t = var_t.sqrt();
                // Σ s = 0, so Σ t' s is n × the covariance, whatever the reference.
                let cov = sums.ts * inv_n;
                let ncc = (cov / (lt.std * std_t)).clamp(-1.0, 1.0);
                last = Some((ncc, lt.std * (2.0 * (1.0 - ncc)).max(0.0).sqrt()));
                // Residual r = gain (T − μ_T) − s with gain = σ_S / σ_T; the centred gradients
                // sum to zero, so Σ ĝ r = gain Σ ĝ t' − Σ ĝ s.
                let gain = lt.std / std_t;
                let e = [gain * sums.gxt - lt.grad_dot_values[0], gain * sums.gyt - lt.grad_dot_values[1]];
                let [ixx, ixy, iyy] = lt.hessian_inv;
                let delta = [ixx * e[0] + ixy * e[1], ixy * e[0] + iyy * e[1]];
                // Inverse composition for a translation: the template moved by Δ, so the
                // search position moves by −Δ.
                p = [p[0] - delta[0], p[1] - delta[1]];
                if !(p[0].is_finite() && p[1].is_finite()) {
                    return Err(AlignFailure::Degenerate);
                }
                let step_sq = delta[0] * delta[0] + delta[1] * delta[1];
                step = step_sq.sqrt();
                if step_sq < convergence_sq {
                    break;
                }
            }
            position = [to_full(p[0], level), to_full(p[1], level)];
            if finest {
                let (ncc, rms) = last.ok_or(AlignFailure::Degenerate)?;
                return Ok(Alignment { position, rms, ncc, last_step: step });
            }
        }
        Err(AlignFailure::Degenerate)
    }
}
