//! Bilinear resampling of a scalar map between two resolutions, as a linear operator with its
//! adjoint, so gradients can flow back through a resize.
//!
//! MUNet and the TUA predict `u` at the feature extractor's patch resolution (27×36 for
//! 384×512 input); MFC and bundle adjustment live on the 1/8 grid (48×64). `u` reaches the grid
//! by bilinear upsampling with pixel centres aligned (PyTorch `interpolate(mode="bilinear",
//! align_corners=False)`, the convention [`crate::features::FeatureMap::resized`] uses): output
//! pixel `x` reads source coordinate `(x + 0.5)·w_src/w_dst − 0.5`, clamped to the source. Every
//! output is a convex combination of at most four inputs, so positive `u` stays positive, and the
//! gradient with respect to the source is the transpose of those weights applied to the
//! gradient at the output ([`Resample::adjoint`]).

use crate::EngineError;

/// One output sample: four source indices and their bilinear weights.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Taps {
    index: [u32; 4],
    weight: [f32; 4],
}

/// A bilinear resampling from `src_width × src_height` to `dst_width × dst_height`, with the
/// taps precomputed.
#[derive(Debug, Clone, PartialEq)]
pub struct Resample {
    /// Source width.
    pub src_width: usize,
    /// Source height.
    pub src_height: usize,
    /// Output width.
    pub dst_width: usize,
    /// Output height.
    pub dst_height: usize,
    taps: Vec<Taps>,
}

/// The two source indices and the weight of the second, per output coordinate along one axis.
fn axis_taps(src: usize, dst: usize) -> Vec<(usize, usize, f32)> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|x| {
            let s = ((x as f64 + 0.5) * scale - 0.5).clamp(0.0, (src - 1) as f64);
            let x0 = (s.floor() as usize).min(src - 1);
            let x1 = (x0 + 1).min(src - 1);
            (x0, x1, (s - x0 as f64) as f32)
        })
        .collect()
}

impl Resample {
    /// The resampling between the two sizes; fails on an empty size.
    pub fn new(src_width: usize, src_height: usize, dst_width: usize, dst_height: usize) -> Result<Self, EngineError> {
        if [src_width, src_height, dst_width, dst_height].contains(&0) {
            return Err(EngineError::InvalidInput(format!(
                "cannot resample {src_width}x{src_height} to {dst_width}x{dst_height}"
            )));
        }
        let xs = axis_taps(src_width, dst_width);
        let ys = axis_taps(src_height, dst_height);
        let mut taps = Vec::with_capacity(dst_width * dst_height);
        for &(y0, y1, ty) in &ys {
            for &(x0, x1, tx) in &xs {
                let at = |x: usize, y: usize| (y * src_width + x) as u32;
                taps.push(Taps {
                    index: [at(x0, y0), at(x1, y0), at(x0, y1), at(x1, y1)],
                    weight: [(1.0 - tx) * (1.0 - ty), tx * (1.0 - ty), (1.0 - tx) * ty, tx * ty],
                });
            }
        }
        Ok(Self { src_width, src_height, dst_width, dst_height, taps })
    }

    fn check(&self, len: usize, expected: usize, what: &str) -> Result<(), EngineError> {
        if len == expected {
            Ok(())
        } else {
            Err(EngineError::InvalidInput(format!("{what} has {len} values, expected {expected}")))
        }
    }

    /// The resampled map (`dst_width × dst_height`, row-major) of `src`.
    pub fn apply(&self, src: &[f32]) -> Result<Vec<f32>, EngineError> {
        self.check(src.len(), self.src_width * self.src_height, "source map")?;
        Ok(self.taps.iter().map(|t| (0..4).map(|k| t.weight[k] * src[t.index[k] as usize]).sum()).collect())
    }

    /// The adjoint: the gradient with respect to the source map, given the gradient `grad_dst`
    /// with respect to the output.
    pub fn adjoint(&self, grad_dst: &[f32]) -> Result<Vec<f32>, EngineError> {
        self.check(grad_dst.len(), self.dst_width * self.dst_height, "output gradient")?;
        let mut out = vec![0.0f32; self.src_width * self.src_height];
        for (t, &g) in self.taps.iter().zip(grad_dst) {
            for k in 0..4 {
                out[t.index[k] as usize] += t.weight[k] * g;
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::features::FeatureMap;

    #[test]
    fn matches_feature_map_resize_and_keeps_constants() {
        // The same convention as FeatureMap::resized (on one channel, before its normalisation).
        let (sw, sh, dw, dh) = (36, 27, 64, 48);
        let src: Vec<f32> = (0..sw * sh).map(|i| 1.0 + ((i * 37) % 11) as f32).collect();
        let resample = Resample::new(sw, sh, dw, dh).unwrap();
        let out = resample.apply(&src).unwrap();
        let map = FeatureMap::new(sw, sh, 1, src.clone());
        let mut sample = [0.0f32];
        for y in [0usize, 5, 47] {
            for x in [0usize, 13, 63] {
                let u = (((x as f32 + 0.5) * sw as f32 / dw as f32) - 0.5).clamp(0.0, (sw - 1) as f32);
                let v = (((y as f32 + 0.5) * sh as f32 / dh as f32) - 0.5).clamp(0.0, (sh - 1) as f32);
                map.sample(u, v, &mut sample).unwrap();
                assert!((out[y * dw + x] - sample[0]).abs() < 1e-4);
            }
        }
        let ones = resample.apply(&vec![1.0; sw * sh]).unwrap();
        assert!(ones.iter().all(|v| (v - 1.0).abs() < 1e-6));
        assert!(resample.apply(&[1.0]).is_err());
    }

    #[test]
    fn adjoint_is_the_transpose() {
        // ⟨R x, y⟩ = ⟨x, Rᵀ y⟩ for random x, y.
        let resample = Resample::new(5, 4, 9, 7).unwrap();
        let x: Vec<f32> = (0..20).map(|i| ((i * 7919) % 13) as f32 / 13.0 - 0.4).collect();
        let y: Vec<f32> = (0..63).map(|i| ((i * 104_729) % 17) as f32 / 17.0 - 0.6).collect();
        let rx = resample.apply(&x).unwrap();
        let rty = resample.adjoint(&y).unwrap();
        let lhs: f64 = rx.iter().zip(&y).map(|(a, b)| f64::from(*a) * f64::from(*b)).sum();
        let rhs: f64 = x.iter().zip(&rty).map(|(a, b)| f64::from(*a) * f64::from(*b)).sum();
        assert!((lhs - rhs).abs() < 1e-5);
    }
}
