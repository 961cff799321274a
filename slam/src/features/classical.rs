//! A classical, hand-designed feature extractor: the fallback when no DINOv2 model is configured.
//!
//! It is **not** a learned feature and makes no claim to DINOv2's semantics; it is a fixed local
//! appearance descriptor, good enough for multi-view consistency of nearby views (the same surface
//! seen from a few centimetres away gives cosines above ~0.9) and for a small MLP to tell
//! textures and colours apart. What it computes, per image:
//!
//! 1. The image is resized (bilinear) to the largest multiple of the cell size (14 px, DINOv2's
//!    patch size: 384×512 → 378×504 → 27×36 cells), so the map has the same layout as DINOv2's.
//! 2. Per pixel: luminance `L = (R+G+B)/3`, opponent chroma `O1 = (R−G)/2`, `O2 = (R+G−2B)/4`
//!    (all in `[0, 1]` units), and eight *orientation energies*: the half-wave rectified
//!    derivative of `L` along the directions `k·45°` (as DAISY does; no `atan2`, and the energy
//!    varies smoothly with the gradient's angle).
//! 3. These 11 channels are averaged over half-cell sub-blocks (7×7 px) and the sub-block grid is
//!    smoothed with the binomial kernel `[1, 4, 6, 4, 1]/16`, so every sample pools about 35 px
//!    with soft edges: descriptors change smoothly under sub-cell shifts, which is what keeps
//!    the bilinearly sampled feature of a nearby view close to the source's.
//! 4. A cell's descriptor reads the 4×4 sub-block samples around its centre (samples 7 px apart,
//!    about ±28 px of support); its blocks are weighted ([`ORIENTATION_WEIGHT`] …) and the
//!    178-vector is L2-normalised:
//!    - orientation layout (16 × 8): mean-subtracted, divided by `max(norm, τ)` so that
//!      low-contrast noise cannot be blown up to a unit vector ([`ORIENTATION_FLOOR`]);
//!    - luminance layout (16): mean-subtracted, contrast-normalised the same way;
//!    - chroma layout (16 × 2): absolute opponent colour;
//!    - window mean luminance and luminance contrast (2).
//! 5. A fixed seeded random projection with orthonormal columns maps it to 384 channels. An
//!    orthonormal projection preserves every dot product exactly, so it adds no information and
//!    loses none: it only spreads the descriptor over all channels so MUNet's first layer sees
//!    inputs of comparable scale, as with DINOv2. The result is L2-normalised per cell.
//!
//! Everything is deterministic for a given [`ClassicalConfig`].

use std::sync::Arc;

use nalgebra::DMatrix;

use super::{CompactFeatures, FeatureExtractor, FeatureMap};
use crate::EngineError;
use crate::image::resize::resize_f32;
use crate::image::{ImageF32, RgbImage};
use crate::rng::SplitMix64;

/// Cell size in pixels of the resized image (DINOv2 ViT-S/14's patch size).
pub const DEFAULT_CELL_PX: u32 = 14;
/// Channels of the output map (DINOv2 ViT-S's width, what MUNet expects).
pub const DEFAULT_CHANNELS: usize = 384;
/// Seed of the default projection. Changing it changes every feature, so weights trained on one
/// seed do not transfer to another.
pub const DEFAULT_SEED: u64 = 0x5c07_c1a5_51ca_1001;

/// Orientation channels (directions `k·45°`, `k = 0..8`).
const ORIENTATIONS: usize = 8;
/// Per-pixel channels: 8 orientation energies, then `L`, `O1`, `O2`.
const PIXEL_CHANNELS: usize = ORIENTATIONS + 3;
/// Sub-blocks per side of a cell's descriptor window.
const WINDOW: usize = 4;
/// Sub-blocks in a window.
const WINDOW_BLOCKS: usize = WINDOW * WINDOW;
/// Length of the descriptor before projection: orientation, luminance and chroma layouts, and
/// mean luminance plus contrast.
pub const RAW_DIMS: usize = WINDOW_BLOCKS * ORIENTATIONS + WINDOW_BLOCKS + 2 * WINDOW_BLOCKS + 2;

/// Below this norm (orientation energy in luminance units per pixel, summed over the 128 entries)
/// the orientation block is not normalised up to unit length but scaled by `1/τ`: sensor noise on
/// a flat wall would otherwise become a random unit vector and two views of the wall would disagree.
pub const ORIENTATION_FLOOR: f32 = 0.08;
/// The same floor for the mean-subtracted luminance layout (luminance units, 16 entries).
pub const LUMINANCE_FLOOR: f32 = 0.08;
/// Weight of the (at most unit-norm) orientation block.
pub const ORIENTATION_WEIGHT: f32 = 1.0;
/// Weight of the (at most unit-norm) luminance layout.
pub const LUMINANCE_WEIGHT: f32 = 0.6;
/// Weight of each opponent-chroma entry (chroma is in `[-0.5, 0.5]`; a saturated colour gives a
/// block norm of a few tenths to one).
pub const CHROMA_WEIGHT: f32 = 0.9;
/// Weight of the window's mean luminance (minus 0.5).
pub const MEAN_WEIGHT: f32 = 1.2;
/// Weight of the window's luminance contrast (standard deviation of the sub-block means).
pub const CONTRAST_WEIGHT: f32 = 1.5;

/// Settings of [`ClassicalExtractor`].
#[derive(Debug, Clone, PartialEq)]
pub struct ClassicalConfig {
    /// Cell size in pixels (even, at least 4). Default [`DEFAULT_CELL_PX`].
    pub cell_px: u32,
    /// Output channels, at least [`RAW_DIMS`]. Default [`DEFAULT_CHANNELS`].
    pub channels: usize,
    /// Seed of the fixed projection. Default [`DEFAULT_SEED`].
    pub seed: u64,
}

impl Default for ClassicalConfig {
    fn default() -> Self {
        Self { cell_px: DEFAULT_CELL_PX, channels: DEFAULT_CHANNELS, seed: DEFAULT_SEED }
    }
}

/// The classical descriptor extractor (see the module documentation for what it computes).
#[derive(Debug, Clone)]
pub struct ClassicalExtractor {
    config: ClassicalConfig,
    /// `channels × RAW_DIMS` with orthonormal columns (the basis of every map's
    /// [`CompactFeatures`]).
    projection: Arc<DMatrix<f32>>,
}

impl ClassicalExtractor {
    /// Builds the extractor and its fixed projection.
    pub fn new(config: ClassicalConfig) -> Result<Self, EngineError> {
        if config.cell_px < 4 || !config.cell_px.is_multiple_of(2) {
            return Err(EngineError::InvalidInput(format!(
                "classical feature cell size {} px must be even and at least 4",
                config.cell_px
            )));
        }
        if config.channels < RAW_DIMS {
            return Err(EngineError::InvalidInput(format!(
                "classical features need at least {RAW_DIMS} channels, got {}",
                config.channels
            )));
        }
        let projection = Arc::new(orthonormal_projection(config.channels, RAW_DIMS, config.seed));
        Ok(Self { config, projection })
    }

    /// The extractor with [`ClassicalConfig::default`].
    pub fn with_defaults() -> Self {
        let config = ClassicalConfig::default();
        let projection = Arc::new(orthonormal_projection(config.channels, RAW_DIMS, config.seed));
        Self { config, projection }
    }

    /// The configuration.
    pub fn config(&self) -> &ClassicalConfig {
        &self.config
    }

    /// Size `(width, height)` in cells of the map for a `width × height` pixel image.
    pub fn map_size(&self, width: u32, height: u32) -> (usize, usize) {
        ((width / self.config.cell_px) as usize, (height / self.config.cell_px) as usize)
    }

    /// The raw (pre-projection) unit descriptors, one column per cell in row-major cell order.
    fn raw_descriptors(&self, image: &RgbImage) -> Result<(usize, usize, DMatrix<f32>), EngineError> {
        let (w, h) = (image.width as usize, image.height as usize);
        if image.data.len() != w * h * 3 {
            return Err(EngineError::InvalidInput(format!(
                "RGB image has {} bytes, expected {} for {w}x{h}",
                image.data.len(),
                w * h * 3
            )));
        }
        let cell = self.config.cell_px as usize;
        let (gw, gh) = self.map_size(image.width, image.height);
        if gw == 0 || gh == 0 {
            return Err(EngineError::InvalidInput(format!("image {w}x{h} is smaller than one {cell}-px feature cell")));
        }
        let planes = colour_planes(image, (gw * cell) as u32, (gh * cell) as u32);
        let blocks = sub_block_means(&planes, cell / 2, 2 * gw, 2 * gh);
        let smoothed = smooth_blocks(&blocks, 2 * gw, 2 * gh);
        let mut raw = DMatrix::<f32>::zeros(RAW_DIMS, gw * gh);
        for cy in 0..gh {
            for cx in 0..gw {
                let column = raw.column_mut(cy * gw + cx);
                describe_cell(&smoothed, 2 * gw, 2 * gh, cx, cy, column);
            }
        }
        Ok((gw, gh, raw))
    }
}

impl FeatureExtractor for ClassicalExtractor {
    fn name(&self) -> &str {
        "classical"
    }

    fn channels(&self) -> usize {
        self.config.channels
    }

    fn extract(&mut self, image: &RgbImage) -> Result<FeatureMap, EngineError> {
        let (gw, gh, raw) = self.raw_descriptors(image)?;
        // `channels × cells`, column-major: each column is one cell's vector, i.e. HWC order.
        let projected = &*self.projection * &raw;
        let mut map = FeatureMap::new(gw, gh, self.config.channels, projected.as_slice().to_vec());
        map.normalize();
        // The raw descriptors are unit vectors (or zero) and the projection keeps lengths, so
        // they are the map's vectors in the projection's basis.
        map.with_compact(CompactFeatures { basis: Arc::clone(&self.projection), coefficients: raw })
    }
}

/// `L`, `O1`, `O2` planes of `image` resized to `width × height`.
fn colour_planes(image: &RgbImage, width: u32, height: u32) -> [ImageF32; 3] {
    let n = image.width as usize * image.height as usize;
    let mut l = Vec::with_capacity(n);
    let mut o1 = Vec::with_capacity(n);
    let mut o2 = Vec::with_capacity(n);
    for p in image.data.chunks_exact(3) {
        let (r, g, b) = (f32::from(p[0]) / 255.0, f32::from(p[1]) / 255.0, f32::from(p[2]) / 255.0);
        l.push((r + g + b) / 3.0);
        o1.push(0.5 * (r - g));
        o2.push(0.25 * (r + g - 2.0 * b));
    }
    let (w, h) = (image.width, image.height);
    let resize = |data: Vec<f32>| {
        let plane = ImageF32 { width: w, height: h, data };
        if w == width && h == height { plane } else { resize_f32(&plane, width, height) }
    };
    [resize(l), resize(o1), resize(o2)]
}

/// Per sub-block of `side × side` pixels, the mean of the 11 per-pixel channels; returns
/// `blocks_w × blocks_h × PIXEL_CHANNELS`, row-major, channels innermost.
fn sub_block_means(planes: &[ImageF32; 3], side: usize, blocks_w: usize, blocks_h: usize) -> Vec<f32> {
    let [l, o1, o2] = planes;
    let (w, h) = (l.width as usize, l.height as usize);
    let mut sums = vec![0.0f32; blocks_w * blocks_h * PIXEL_CHANNELS];
    let diagonal = std::f32::consts::FRAC_1_SQRT_2;
    for y in 0..h {
        let row_up = &l.data[y.saturating_sub(1) * w..y.saturating_sub(1) * w + w];
        let row_down = &l.data[(y + 1).min(h - 1) * w..(y + 1).min(h - 1) * w + w];
        let row = &l.data[y * w..y * w + w];
        let by = (y / side).min(blocks_h - 1);
        for x in 0..w {
            let gx = 0.5 * (row[(x + 1).min(w - 1)] - row[x.saturating_sub(1)]);
            let gy = 0.5 * (row_down[x] - row_up[x]);
            let d = [gx, diagonal * (gx + gy), gy, diagonal * (gy - gx)];
            let bx = (x / side).min(blocks_w - 1);
            let s = &mut sums[(by * blocks_w + bx) * PIXEL_CHANNELS..][..PIXEL_CHANNELS];
            for k in 0..4 {
                s[k] += d[k].max(0.0);
                s[k + 4] += (-d[k]).max(0.0);
            }
            let i = y * w + x;
            s[8] += row[x];
            s[9] += o1.data[i];
            s[10] += o2.data[i];
        }
    }
    let inv = 1.0 / (side * side) as f32;
    sums.iter_mut().for_each(|s| *s *= inv);
    sums
}

/// Smooths the sub-block grid with the separable binomial `[1, 4, 6, 4, 1]/16` (borders clamped).
fn smooth_blocks(blocks: &[f32], bw: usize, bh: usize) -> Vec<f32> {
    let c = PIXEL_CHANNELS;
    let mut horizontal = vec![0.0f32; blocks.len()];
    for y in 0..bh {
        for x in 0..bw {
            let (xl, xr) = (x.saturating_sub(1), (x + 1).min(bw - 1));
            let (xll, xrr) = (x.saturating_sub(2), (x + 2).min(bw - 1));
            for k in 0..c {
                let at = |xx: usize| blocks[(y * bw + xx) * c + k];
                horizontal[(y * bw + x) * c + k] =
                    (at(xll) + 4.0 * at(xl) + 6.0 * at(x) + 4.0 * at(xr) + at(xrr)) / 16.0;
            }
        }
    }
    let mut out = vec![0.0f32; blocks.len()];
    for y in 0..bh {
        let (yu, yd) = (y.saturating_sub(1), (y + 1).min(bh - 1));
        let (yuu, ydd) = (y.saturating_sub(2), (y + 2).min(bh - 1));
        for x in 0..bw {
            for k in 0..c {
                let at = |yy: usize| horizontal[(yy * bw + x) * c + k];
                out[(y * bw + x) * c + k] = (at(yuu) + 4.0 * at(yu) + 6.0 * at(y) + 4.0 * at(yd) + at(ydd)) / 16.0;
            }
        }
    }
    out
}

/// Writes the unit raw descriptor of cell `(cx, cy)` into `out` (length [`RAW_DIMS`]).
fn describe_cell(
    blocks: &[f32],
    bw: usize,
    bh: usize,
    cx: usize,
    cy: usize,
    mut out: nalgebra::DVectorViewMut<'_, f32>,
) {
    // The cell spans sub-blocks 2c and 2c+1; its window is 2c−1 ..= 2c+2, clamped at the border.
    let mut window = [0usize; WINDOW_BLOCKS];
    for j in 0..WINDOW {
        let by = (2 * cy + j).saturating_sub(1).min(bh - 1);
        for i in 0..WINDOW {
            let bx = (2 * cx + i).saturating_sub(1).min(bw - 1);
            window[j * WINDOW + i] = (by * bw + bx) * PIXEL_CHANNELS;
        }
    }
    let out = out.as_mut_slice();
    let (orientation, rest) = out.split_at_mut(WINDOW_BLOCKS * ORIENTATIONS);
    let (luminance, rest) = rest.split_at_mut(WINDOW_BLOCKS);
    let (chroma, global) = rest.split_at_mut(2 * WINDOW_BLOCKS);
    for (b, &start) in window.iter().enumerate() {
        let s = &blocks[start..start + PIXEL_CHANNELS];
        orientation[b * ORIENTATIONS..(b + 1) * ORIENTATIONS].copy_from_slice(&s[..ORIENTATIONS]);
        luminance[b] = s[8];
        chroma[2 * b] = CHROMA_WEIGHT * s[9];
        chroma[2 * b + 1] = CHROMA_WEIGHT * s[10];
    }
    centre_and_scale(orientation, ORIENTATION_FLOOR, ORIENTATION_WEIGHT);
    let mean_l = luminance.iter().sum::<f32>() / WINDOW_BLOCKS as f32;
    let contrast = (luminance.iter().map(|v| (v - mean_l) * (v - mean_l)).sum::<f32>() / WINDOW_BLOCKS as f32).sqrt();
    centre_and_scale(luminance, LUMINANCE_FLOOR, LUMINANCE_WEIGHT);
    global[0] = MEAN_WEIGHT * (mean_l - 0.5);
    global[1] = CONTRAST_WEIGHT * contrast;
    let norm = out.iter().map(|v| v * v).sum::<f32>().sqrt();
    if norm > 1e-12 {
        out.iter_mut().for_each(|v| *v /= norm);
    }
}

/// Subtracts the mean of `block`, then scales it to `weight / max(norm, floor)`.
fn centre_and_scale(block: &mut [f32], floor: f32, weight: f32) {
    let mean = block.iter().sum::<f32>() / block.len() as f32;
    block.iter_mut().for_each(|v| *v -= mean);
    let norm = block.iter().map(|v| v * v).sum::<f32>().sqrt();
    let scale = weight / norm.max(floor);
    block.iter_mut().for_each(|v| *v *= scale);
}

/// A `rows × cols` matrix (`rows ≥ cols`) with orthonormal columns: modified Gram–Schmidt (two
/// passes, in `f64`) on uniform random columns from `seed`. Uniform rather than Gaussian entries
/// keep transcendental functions out of it, so the projection is bit-identical on every platform.
fn orthonormal_projection(rows: usize, cols: usize, seed: u64) -> DMatrix<f32> {
    let mut rng = SplitMix64::new(seed);
    let mut q = DMatrix::<f64>::from_fn(rows, cols, |_, _| rng.uniform(-1.0, 1.0));
    for j in 0..cols {
        for _pass in 0..2 {
            for k in 0..j {
                let dot = q.column(k).dot(&q.column(j));
                let qk = q.column(k).clone_owned();
                q.column_mut(j).axpy(-dot, &qk, 1.0);
            }
        }
        let norm = q.column(j).norm();
        q.column_mut(j).unscale_mut(norm);
    }
    q.map(|v| v as f32)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    use super::test_images::{image_from, texture};

    #[test]
    fn projection_is_orthonormal_and_maps_are_unit_length() {
        let extractor = ClassicalExtractor::with_defaults();
        let gram = extractor.projection.tr_mul(&extractor.projection);
        let identity = DMatrix::<f32>::identity(RAW_DIMS, RAW_DIMS);
        assert!((gram - identity).abs().max() < 1e-5);
        let mut extractor = extractor;
        let map = extractor.extract(&image_from(512, 384, texture)).unwrap();
        assert_eq!((map.width, map.height, map.channels), (36, 27, 384));
        for y in 0..map.height {
            for x in 0..map.width {
                let norm = map.cell(x, y).iter().map(|v| v * v).sum::<f32>().sqrt();
                assert!((norm - 1.0).abs() < 1e-4);
            }
        }
        // The map carries its raw descriptors as coefficients in the projection's basis.
        let compact = map.compact().expect("classical maps carry their raw descriptors");
        assert_eq!(compact.coefficients.shape(), (RAW_DIMS, 36 * 27));
        let rebuilt = &*compact.basis * &compact.coefficients;
        let worst = rebuilt.iter().zip(&map.data).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-6, "basis · coefficients differs from the map by {worst}");
    }

    #[test]
    fn rejects_bad_configs_and_tiny_images() {
        assert!(ClassicalExtractor::new(ClassicalConfig { cell_px: 7, ..ClassicalConfig::default() }).is_err());
        assert!(ClassicalExtractor::new(ClassicalConfig { channels: 100, ..ClassicalConfig::default() }).is_err());
        let mut extractor = ClassicalExtractor::with_defaults();
        assert!(extractor.extract(&image_from(10, 40, texture)).is_err());
        let broken = RgbImage { width: 20, height: 20, data: vec![0; 5] };
        assert!(extractor.extract(&broken).is_err());
    }

    /// Matching statistics of source cells against a target map.
    struct MatchStats {
        /// Cosine at the corresponding (bilinearly sampled) target location, per matched cell.
        corresponding: Vec<f32>,
        /// Cosines with every target cell at least 2 cells from the corresponding location.
        others: Vec<f32>,
        /// Cells whose corresponding cosine beats all of their `others`.
        wins: usize,
    }

    impl MatchStats {
        fn quantile(values: &[f32], q: f32) -> f32 {
            let mut sorted = values.to_vec();
            sorted.sort_by(f32::total_cmp);
            sorted[((sorted.len() - 1) as f32 * q) as usize]
        }
        fn win_rate(&self) -> f32 {
            self.wins as f32 / self.corresponding.len() as f32
        }
    }

    /// Matches every cell of `a` against `b`; `correspond(cx, cy)` gives the continuous cell
    /// coordinates in `b` of cell `(cx, cy)` of `a`, or `None` where it has none.
    fn match_stats(
        a: &FeatureMap,
        b: &FeatureMap,
        correspond: impl Fn(usize, usize) -> Option<(f32, f32)>,
    ) -> MatchStats {
        let mut stats = MatchStats { corresponding: vec![], others: vec![], wins: 0 };
        let mut sample = vec![0.0; b.channels];
        for cy in 0..a.height {
            for cx in 0..a.width {
                let Some((u, v)) = correspond(cx, cy) else { continue };
                if b.sample(u, v, &mut sample).is_none() {
                    continue;
                }
                let norm = sample.iter().map(|x| x * x).sum::<f32>().sqrt();
                let cosine = a.cosine(cx, cy, &sample) / norm.max(1e-12);
                stats.corresponding.push(cosine);
                let mut best = f32::NEG_INFINITY;
                for by in 0..b.height {
                    for bx in 0..b.width {
                        if (bx as f32 - u).abs() < 2.0 && (by as f32 - v).abs() < 2.0 {
                            continue;
                        }
                        let other = a.cosine(cx, cy, b.cell(bx, by));
                        best = best.max(other);
                        stats.others.push(other);
                    }
                }
                if cosine > best {
                    stats.wins += 1;
                }
            }
        }
        stats
    }

    /// Continuous cell coordinate of pixel coordinate `p` in a map of `cells` over `pixels`
    /// (pixel centres at integers on both, as `FeatureMap::resized` assumes).
    fn pixel_to_cell(p: f32, pixels: u32, cells: usize) -> f32 {
        (p + 0.5) * cells as f32 / pixels as f32 - 0.5
    }

    fn cell_to_pixel(c: usize, pixels: u32, cells: usize) -> f32 {
        (c as f32 + 0.5) * pixels as f32 / cells as f32 - 0.5
    }

    #[test]
    fn shifted_copy_matches_at_the_corresponding_cell() {
        // The target shows the source moved by `-shift` pixels (sub-cell and multi-cell shifts).
        let (w, h) = (512u32, 384u32);
        let mut extractor = ClassicalExtractor::with_defaults();
        let a = extractor.extract(&image_from(w, h, texture)).unwrap();
        for shift in [(3.0f32, 2.0f32), (7.0, 7.0), (20.0, -11.0)] {
            let b = extractor.extract(&image_from(w, h, |x, y| texture(x + shift.0, y + shift.1))).unwrap();
            let stats = match_stats(&a, &b, |cx, cy| {
                let px = cell_to_pixel(cx, w, a.width) - shift.0;
                let py = cell_to_pixel(cy, h, a.height) - shift.1;
                Some((pixel_to_cell(px, w, b.width), pixel_to_cell(py, h, b.height)))
            });
            let median = MatchStats::quantile(&stats.corresponding, 0.5);
            let p5 = MatchStats::quantile(&stats.corresponding, 0.05);
            let others = MatchStats::quantile(&stats.others, 0.5);
            // Measured: median ≥ 0.96, p5 ≥ 0.85, others' median ≈ 0.005, wins ≥ 95 %.
            assert!(median > 0.95 && p5 > 0.8, "shift {shift:?}: median {median}, p5 {p5}");
            assert!(others < 0.2, "shift {shift:?}: unrelated cells' median cosine {others}");
            assert!(stats.win_rate() > 0.9, "shift {shift:?}: win rate {}", stats.win_rate());
        }
    }

    /// Resizes an RGB image channel by channel.
    fn resize_rgb(image: &RgbImage, width: u32, height: u32) -> RgbImage {
        let planes: Vec<ImageF32> = (0..3)
            .map(|c| {
                let data = image.data.chunks_exact(3).map(|p| f32::from(p[c])).collect();
                resize_f32(&ImageF32 { width: image.width, height: image.height, data }, width, height)
            })
            .collect();
        let mut data = Vec::with_capacity((width * height * 3) as usize);
        for i in 0..(width * height) as usize {
            for plane in &planes {
                data.push(plane.data[i].round().clamp(0.0, 255.0) as u8);
            }
        }
        RgbImage { width, height, data }
    }

    #[test]
    fn real_consecutive_frames_match_through_ground_truth() {
        // TUM fr1/desk resized to 384×512: warp cell centres of frame 0 with sensor depth and the
        // mocap poses into frames 1 and 4 (about 1 and 4 cm of motion, hand-held).
        use crate::image::{ColorEncoding, DepthEncoding, decode_color, decode_depth};
        let Some(root) = crate::io::fixtures::tum_fr1_desk_9() else { return };
        let dataset = crate::io::tum::TumDataset::open(&root).unwrap();
        let gt = dataset.groundtruth.clone().unwrap();
        let pose_at = |t: f64| {
            gt.iter()
                .min_by(|a, b| (a.timestamp_s - t).abs().total_cmp(&(b.timestamp_s - t).abs()))
                .unwrap()
                .world_from_camera
        };
        let (w, h) = (512u32, 384u32);
        let camera = crate::geom::PinholeCamera::new(517.3, 516.5, 318.6, 255.3, 640, 480).unwrap().scaled(0.8);
        let load = |k: usize| {
            let frame = &dataset.frames[k];
            let rgb = decode_color(&std::fs::read(&frame.rgb_path).unwrap(), ColorEncoding::Png, 640, 480).unwrap();
            let depth_bytes = std::fs::read(frame.depth_path.as_ref().unwrap()).unwrap();
            let depth = decode_depth(&depth_bytes, DepthEncoding::Png16, 640, 480, 5000.0).unwrap();
            (resize_rgb(&rgb, w, h), crate::image::resize::resize_depth(&depth, w, h), pose_at(frame.timestamp_s))
        };
        let mut extractor = ClassicalExtractor::with_defaults();
        let (image0, depth0, world_from_0) = load(0);
        let a = extractor.extract(&image0).unwrap();
        for (k, min_median, min_wins) in [(1usize, 0.95f32, 0.75f32), (4, 0.93, 0.6)] {
            let (image_k, _, world_from_k) = load(k);
            let b = extractor.extract(&image_k).unwrap();
            let k_from_0 = world_from_k.inverse() * world_from_0;
            let stats = match_stats(&a, &b, |cx, cy| {
                let (px, py) = (cell_to_pixel(cx, w, a.width), cell_to_pixel(cy, h, a.height));
                let depth_m = f64::from(depth0.at(px.round() as usize, py.round() as usize));
                if depth_m <= 0.0 {
                    return None;
                }
                let point = k_from_0 * camera.unproject(f64::from(px), f64::from(py), depth_m);
                let uv = camera.project(&point)?;
                Some((pixel_to_cell(uv.x as f32, w, b.width), pixel_to_cell(uv.y as f32, h, b.height)))
            });
            let median = MatchStats::quantile(&stats.corresponding, 0.5);
            let others = MatchStats::quantile(&stats.others, 0.5);
            // Measured: median 0.985 / 0.977, others' median ≈ 0.005, wins 85 % / 71 % (flat
            // table and wall cells look alike everywhere, as they would to DINOv2).
            assert!(median > min_median, "frame {k}: median {median}");
            assert!(others < 0.2, "frame {k}: unrelated cells' median cosine {others}");
            assert!(stats.win_rate() > min_wins, "frame {k}: win rate {}", stats.win_rate());
        }
    }

    /// Timing of one 384×512 extraction; meaningful in release:
    /// `cargo test --release -p scout-slam --lib classical_timing -- --ignored --nocapture`.
    #[test]
    #[ignore = "timing, run by hand in release"]
    fn classical_timing() {
        let image = image_from(512, 384, texture);
        let mut extractor = ClassicalExtractor::with_defaults();
        extractor.extract(&image).unwrap();
        let runs = 20;
        let start = std::time::Instant::now();
        for _ in 0..runs {
            std::hint::black_box(extractor.extract(std::hint::black_box(&image)).unwrap());
        }
        println!("classical extract 384x512: {:.2} ms", start.elapsed().as_secs_f64() * 1e3 / f64::from(runs));
    }

    #[test]
    fn is_deterministic() {
        let image = image_from(100, 80, texture);
        let a = ClassicalExtractor::with_defaults().extract(&image).unwrap();
        let b = ClassicalExtractor::new(ClassicalConfig::default()).unwrap().extract(&image).unwrap();
        assert_eq!(a, b);
    }
}

/// Synthetic test images shared by the feature and uncertainty tests.
#[cfg(test)]
pub(crate) mod test_images {
    use crate::image::RgbImage;

    /// A hash of a lattice point to `[0, 1)`.
    fn lattice(ix: i64, iy: i64, seed: u64) -> f32 {
        let mut z =
            (ix as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ (iy as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f) ^ seed;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Smooth value noise in `[-1, 1]` with features of about `scale_px` pixels.
    pub(crate) fn value_noise(x: f32, y: f32, scale_px: f32, seed: u64) -> f32 {
        let (u, v) = (x / scale_px, y / scale_px);
        let (ix, iy) = (u.floor() as i64, v.floor() as i64);
        let smooth = |t: f32| t * t * (3.0 - 2.0 * t);
        let (tx, ty) = (smooth(u - u.floor()), smooth(v - v.floor()));
        let l = |dx: i64, dy: i64| lattice(ix + dx, iy + dy, seed);
        let top = l(0, 0) * (1.0 - tx) + l(1, 0) * tx;
        let bottom = l(0, 1) * (1.0 - tx) + l(1, 1) * tx;
        2.0 * (top * (1.0 - ty) + bottom * ty) - 1.0
    }

    /// A colourful, non-periodic multi-scale texture as a function of continuous image
    /// coordinates (so shifted copies are exact); `seed` picks the pattern.
    pub(crate) fn textured(x: f32, y: f32, seed: u64) -> [u8; 3] {
        let l = 0.5
            + 0.22 * value_noise(x, y, 31.0, seed)
            + 0.14 * value_noise(x, y, 11.0, seed + 1)
            + 0.07 * value_noise(x, y, 4.5, seed + 2);
        let r = l + 0.12 * value_noise(x, y, 70.0, seed + 3);
        let g = l + 0.10 * value_noise(x, y, 55.0, seed + 4);
        let b = l + 0.12 * value_noise(x, y, 80.0, seed + 5);
        let q = |c: f32| (c.clamp(0.0, 1.0) * 255.0).round() as u8;
        [q(r), q(g), q(b)]
    }

    /// [`textured`] with the default pattern.
    pub(crate) fn texture(x: f32, y: f32) -> [u8; 3] {
        textured(x, y, 17)
    }

    /// A `width × height` image of `f(x, y)`.
    pub(crate) fn image_from(width: u32, height: u32, f: impl Fn(f32, f32) -> [u8; 3]) -> RgbImage {
        let mut data = Vec::with_capacity((width * height * 3) as usize);
        for y in 0..height {
            for x in 0..width {
                data.extend_from_slice(&f(x as f32, y as f32));
            }
        }
        RgbImage { width, height, data }
    }
}
