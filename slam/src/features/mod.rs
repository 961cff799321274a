//! Per-keyframe feature maps: the [`FeatureExtractor`] interface and the [`FeatureMap`] it returns.
//!
//! Features feed two consumers (docs/DESIGN.md §4.2): the multi-view feature consistency (MFC) that trains
//! the tracking adapter, at the 1/8 bundle-adjustment grid, and MUNet, at the extractor's own patch
//! resolution. Every extractor returns L2-normalised vectors so a dot product is a cosine.

pub mod classical;
pub mod dinov2;

use std::sync::Arc;

use nalgebra::DMatrix;

use crate::EngineError;
use crate::image::RgbImage;

/// A feature map's vectors as coefficients in a fixed basis with orthonormal columns: cell `i`'s
/// vector is `basis · coefficients[:, i]`. An extractor whose descriptor is shorter than its
/// output (the classical one: 178 dimensions spread over 384 channels) attaches it, so that
/// MUNet's first layer can run on the short vectors, `(W·basis)·c`, for under half the work of
/// `W·x` and the same numbers up to rounding.
#[derive(Debug, Clone, PartialEq)]
pub struct CompactFeatures {
    /// `channels × k`, orthonormal columns; shared by every map of one extractor.
    pub basis: Arc<DMatrix<f32>>,
    /// `k × cells`: one column per cell, in the map's cell order.
    pub coefficients: DMatrix<f32>,
}

impl CompactFeatures {
    /// Fails unless the basis has `channels` rows and there is one coefficient column per cell.
    fn check(&self, channels: usize, cells: usize) -> Result<(), EngineError> {
        let (rows, k) = self.basis.shape();
        if rows != channels || self.coefficients.shape() != (k, cells) {
            return Err(EngineError::InvalidInput(format!(
                "compact features: a {rows}x{k} basis and {:?} coefficients for {cells} cells of {channels} channels",
                self.coefficients.shape()
            )));
        }
        Ok(())
    }

    /// The same cells, columns `cells` only, in that order.
    pub fn select(&self, cells: &[usize]) -> CompactFeatures {
        CompactFeatures { basis: Arc::clone(&self.basis), coefficients: self.coefficients.select_columns(cells) }
    }
}

/// A dense map of L2-normalised feature vectors, row-major, channels innermost (`HWC`).
///
/// It may also carry the same vectors in a shorter basis ([`CompactFeatures`]), which the
/// networks use when present. That is a cache of `data`: the methods that change `data` drop
/// it, and code that writes `data` directly must only do so on maps built without it.
#[derive(Debug, Clone)]
pub struct FeatureMap {
    /// Width of the map in cells.
    pub width: usize,
    /// Height of the map in cells.
    pub height: usize,
    /// Channels per cell (384 for DINOv2 ViT-S/14 and the classical extractor).
    pub channels: usize,
    /// `width * height * channels` values; each cell's vector has unit length, or is all zero
    /// where the extractor had nothing to describe.
    pub data: Vec<f32>,
    /// The same vectors in a shorter basis, when the extractor gave them.
    compact: Option<Arc<CompactFeatures>>,
}

/// Equal maps hold the same vectors; whether they also carry them in a shorter basis does not
/// matter (a map read back from a checkpoint has no basis).
impl PartialEq for FeatureMap {
    fn eq(&self, other: &Self) -> bool {
        (self.width, self.height, self.channels) == (other.width, other.height, other.channels)
            && self.data == other.data
    }
}

impl FeatureMap {
    /// A map of `width × height` cells of `channels` values each, from `data` in `HWC` order.
    pub fn new(width: usize, height: usize, channels: usize, data: Vec<f32>) -> Self {
        Self { width, height, channels, data, compact: None }
    }

    /// A map of zero vectors.
    pub fn zeros(width: usize, height: usize, channels: usize) -> Self {
        Self::new(width, height, channels, vec![0.0; width * height * channels])
    }

    /// Attaches the same vectors in a shorter basis; fails unless its shape fits the map. The
    /// caller guarantees that `basis · coefficients` is `data` (up to rounding).
    pub fn with_compact(mut self, compact: CompactFeatures) -> Result<Self, EngineError> {
        compact.check(self.channels, self.width * self.height)?;
        self.compact = Some(Arc::new(compact));
        Ok(self)
    }

    /// The vectors in a shorter basis, when the map carries them.
    pub fn compact(&self) -> Option<&Arc<CompactFeatures>> {
        self.compact.as_ref()
    }

    /// The feature vector of cell `(x, y)`.
    pub fn cell(&self, x: usize, y: usize) -> &[f32] {
        let start = (y * self.width + x) * self.channels;
        &self.data[start..start + self.channels]
    }

    /// Mutable access to the feature vector of cell `(x, y)`.
    pub fn cell_mut(&mut self, x: usize, y: usize) -> &mut [f32] {
        self.compact = None;
        let start = (y * self.width + x) * self.channels;
        &mut self.data[start..start + self.channels]
    }

    /// Scales every cell's vector to unit length; all-zero (or non-finite) cells become zero.
    pub fn normalize(&mut self) {
        self.compact = None;
        for cell in self.data.chunks_mut(self.channels.max(1)) {
            let norm = cell.iter().map(|v| v * v).sum::<f32>().sqrt();
            if norm.is_finite() && norm > 1e-12 {
                cell.iter_mut().for_each(|v| *v /= norm);
            } else {
                cell.iter_mut().for_each(|v| *v = 0.0);
            }
        }
    }

    /// Bilinear resize to `width × height` cells (pixel centres aligned, as `align_corners=False`),
    /// then re-normalisation: this is how patch features reach the 1/8 grid.
    pub fn resized(&self, width: usize, height: usize) -> FeatureMap {
        let mut out = FeatureMap::zeros(width, height, self.channels);
        if self.width == 0 || self.height == 0 {
            return out;
        }
        let sx = self.width as f32 / width as f32;
        let sy = self.height as f32 / height as f32;
        for y in 0..height {
            let fy = ((y as f32 + 0.5) * sy - 0.5).clamp(0.0, (self.height - 1) as f32);
            let y0 = fy.floor() as usize;
            let y1 = (y0 + 1).min(self.height - 1);
            let ty = fy - y0 as f32;
            for x in 0..width {
                let fx = ((x as f32 + 0.5) * sx - 0.5).clamp(0.0, (self.width - 1) as f32);
                let x0 = fx.floor() as usize;
                let x1 = (x0 + 1).min(self.width - 1);
                let tx = fx - x0 as f32;
                let weights = [(1.0 - tx) * (1.0 - ty), tx * (1.0 - ty), (1.0 - tx) * ty, tx * ty];
                let corners = [(x0, y0), (x1, y0), (x0, y1), (x1, y1)];
                let dst = out.cell_mut(x, y);
                for (w, (cx, cy)) in weights.iter().zip(corners) {
                    if *w == 0.0 {
                        continue;
                    }
                    let src = self.cell(cx, cy);
                    dst.iter_mut().zip(src).for_each(|(d, s)| *d += w * s);
                }
            }
        }
        out.normalize();
        out
    }

    /// Cosine between cell `(x, y)` of `self` and a vector of the same length (both unit length).
    pub fn cosine(&self, x: usize, y: usize, other: &[f32]) -> f32 {
        self.cell(x, y).iter().zip(other).map(|(a, b)| a * b).sum()
    }

    /// The bilinearly interpolated (not re-normalised) feature at continuous cell coordinates
    /// `(u, v)`, or `None` outside the map.
    pub fn sample(&self, u: f32, v: f32, out: &mut [f32]) -> Option<()> {
        if !(u >= 0.0 && v >= 0.0 && u <= (self.width - 1) as f32 && v <= (self.height - 1) as f32) {
            return None;
        }
        let x0 = (u.floor() as usize).min(self.width.saturating_sub(2));
        let y0 = (v.floor() as usize).min(self.height.saturating_sub(2));
        let x1 = (x0 + 1).min(self.width - 1);
        let y1 = (y0 + 1).min(self.height - 1);
        let tx = u - x0 as f32;
        let ty = v - y0 as f32;
        out.iter_mut().for_each(|o| *o = 0.0);
        let weights = [(1.0 - tx) * (1.0 - ty), tx * (1.0 - ty), (1.0 - tx) * ty, tx * ty];
        for (w, (cx, cy)) in weights.iter().zip([(x0, y0), (x1, y0), (x0, y1), (x1, y1)]) {
            if *w != 0.0 {
                out.iter_mut().zip(self.cell(cx, cy)).for_each(|(o, s)| *o += w * s);
            }
        }
        Some(())
    }
}

/// Turns a keyframe's colour image into a [`FeatureMap`].
///
/// Implementations: the classical descriptor (always available) and DINOv2 over ONNX Runtime
/// (when a model is configured). `extract` takes `&mut self` so an implementation may keep
/// scratch buffers or a runtime session.
pub trait FeatureExtractor: Send {
    /// A short name for logs and metrics (`"classical"`, `"dinov2-onnx"`).
    fn name(&self) -> &str;

    /// Channels of every map this extractor returns.
    fn channels(&self) -> usize;

    /// Extracts the L2-normalised feature map of `image` at the extractor's native resolution.
    fn extract(&mut self, image: &RgbImage) -> Result<FeatureMap, EngineError>;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resize_keeps_unit_length_and_constant_maps() {
        let mut map = FeatureMap::zeros(4, 3, 2);
        for y in 0..3 {
            for x in 0..4 {
                map.cell_mut(x, y).copy_from_slice(&[0.6, 0.8]);
            }
        }
        let small = map.resized(8, 6);
        for y in 0..6 {
            for x in 0..8 {
                let c = small.cell(x, y);
                assert!((c[0] - 0.6).abs() < 1e-6 && (c[1] - 0.8).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn compact_coefficients_are_checked_compared_by_value_and_dropped_on_change() {
        let basis = Arc::new(DMatrix::from_column_slice(3, 1, &[0.6, 0.8, 0.0]));
        let map = FeatureMap::new(2, 1, 3, vec![0.6, 0.8, 0.0, -0.6, -0.8, 0.0]);
        let compact =
            CompactFeatures { basis: Arc::clone(&basis), coefficients: DMatrix::from_row_slice(1, 2, &[1.0, -1.0]) };
        let with = map.clone().with_compact(compact).unwrap();
        assert!(with.compact().is_some());
        // Equality is about the vectors, not the cache.
        assert_eq!(with, map);
        let wrong = CompactFeatures { basis, coefficients: DMatrix::zeros(1, 3) };
        assert!(map.clone().with_compact(wrong).is_err());
        let mut changed = with.clone();
        changed.cell_mut(0, 0)[2] = 1.0;
        assert!(changed.compact().is_none());
        let mut normalized = with;
        normalized.normalize();
        assert!(normalized.compact().is_none());
    }

    #[test]
    fn normalize_zeroes_degenerate_cells() {
        let mut map = FeatureMap::new(2, 1, 2, vec![3.0, 4.0, 0.0, 0.0]);
        map.normalize();
        assert_eq!(map.data, vec![0.6, 0.8, 0.0, 0.0]);
    }

    #[test]
    fn sample_interpolates_between_cells() {
        let map = FeatureMap::new(2, 1, 1, vec![0.0, 1.0]);
        let mut out = [0.0];
        assert!(map.sample(0.25, 0.0, &mut out).is_some());
        assert!((out[0] - 0.25).abs() < 1e-6);
        assert!(map.sample(1.5, 0.0, &mut out).is_none());
    }
}
