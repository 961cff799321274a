//! The render loss of one mapping iteration and its per-pixel cotangents (docs/DESIGN.md §4.6):
//!
//! ```text
//! L = (1/N) Σ_p w_p [ μ_rgb ((1 − λ) L1_p + λ D-SSIM_p) + (1 − μ_rgb) v_p |D̂_p − D̃_p| ]  +  μ_iso L_iso
//! ```
//!
//! - `c'_p = e^a c_p + b` is the render after the keyframe's affine exposure `(a, b)`, and
//!   `L1_p = ⅓ Σ_channels |c'_p − I_p|` against the observed colour `I`;
//! - `D-SSIM_p = 1 − S̄_p`, the 3DGS SSIM at full mapping resolution with its analytic gradient
//!   ([`super::dssim`]), each window weighted by its centre pixel's `w_p`;
//! - `D̂` is the rasteriser's unnormalised depth `Σ z α T` (as in MonoGS: it also pulls the
//!   accumulated opacity to one where the prior says there is a surface) and `v_p` is 1 where the
//!   depth prior `D̃` is valid;
//! - `w_p = 1/u'_p²` from MUNet (`u' = max(u, 0.1) + 10⁻³`, zeroed below a minimum weight, by
//!   default rescaled to mean 1 over the image, [`normalize_weights`]), or 1 before MUNet has
//!   trained and in the ablation — the uncertainty is detached, it only weights;
//! - `L_iso = mean over visible Gaussians and axes of |s_k − mean(s)|` on the activated scales
//!   (MonoGS / WildGS-SLAM), which keeps splats from becoming needles.
//!
//! `N` is the pixel count, so the loss is a per-pixel mean and the densification threshold keeps
//! its 3DGS meaning. The cotangent of `|r|` at `r = 0` is taken as 0.

use super::dssim::weighted_dssim;
use crate::gpu::{Gaussian, PixelCotangents, RenderOutput};

/// A keyframe's affine exposure: the render is compared as `e^a · c + b` (per-keyframe scalars,
/// as MonoGS and WildGS-SLAM model auto-exposure).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Exposure {
    /// Log gain.
    pub a: f32,
    /// Offset, colour units.
    pub b: f32,
}

impl Exposure {
    /// Applies the exposure to a colour value.
    pub fn apply(&self, c: f32) -> f32 {
        self.a.exp() * c + self.b
    }
}

/// The weights of the loss's terms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct LossWeights {
    /// `μ_rgb`.
    pub(crate) rgb: f32,
    /// `λ`, the D-SSIM share of the colour term.
    pub(crate) dssim: f32,
}

/// What [`render_loss`] compares.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RenderLossInputs<'a> {
    pub(crate) render: &'a RenderOutput,
    /// Observed colour, interleaved RGB in `[0, 1]`, the render's size.
    pub(crate) observed: &'a [f32],
    /// Depth prior in metres, 0 where invalid; `None` without one.
    pub(crate) depth: Option<&'a [f32]>,
    /// Per-pixel weights `w_p`.
    pub(crate) weights: &'a [f32],
    pub(crate) exposure: Exposure,
}

/// The loss of one render, its parts, and its gradients.
#[derive(Debug, Clone)]
pub(crate) struct RenderLoss {
    /// Total render loss (without `L_iso`).
    pub(crate) value: f64,
    /// The weighted colour part.
    pub(crate) color: f64,
    /// The weighted depth part.
    pub(crate) depth: f64,
    /// dL/d render outputs.
    pub(crate) cotangents: PixelCotangents,
    /// dL/d `(a, b)` of the exposure.
    pub(crate) exposure_grad: [f32; 2],
}

/// The loss of one render and its cotangents; the caller checks that sizes agree.
pub(crate) fn render_loss(inputs: &RenderLossInputs<'_>, weights: LossWeights) -> RenderLoss {
    let r = inputs.render;
    let (w, h) = (r.width as usize, r.height as usize);
    let n = w * h;
    let inv_n = 1.0 / n as f32;
    let gain = inputs.exposure.a.exp();
    let exposed: Vec<f32> = r.rgb.iter().map(|c| gain * c + inputs.exposure.b).collect();
    let mut cot = PixelCotangents::zeros(r.width, r.height);
    // Gradient with respect to the exposed colour first; the exposure's chain rule comes last.
    let mut d_exposed = vec![0.0f32; 3 * n];
    let l1_share = weights.rgb * (1.0 - weights.dssim);
    let mut l1 = 0.0f64;
    for p in 0..n {
        let wp = inputs.weights[p] * inv_n;
        if wp == 0.0 {
            continue;
        }
        for c in 0..3 {
            let k = 3 * p + c;
            let diff = exposed[k] - inputs.observed[k];
            l1 += f64::from(wp * diff.abs() / 3.0);
            d_exposed[k] = l1_share * wp * sign(diff) / 3.0;
        }
    }
    let mut color = f64::from(l1_share) * l1;
    if weights.dssim > 0.0 && weights.rgb > 0.0 {
        let share = weights.rgb * weights.dssim;
        let ssim_weights: Vec<f32> = inputs.weights.iter().map(|v| v * inv_n * share).collect();
        color += weighted_dssim::<f32>(&exposed, inputs.observed, w, h, &ssim_weights, &mut d_exposed);
    }
    let mut depth_loss = 0.0f64;
    if let Some(prior) = inputs.depth {
        let share = 1.0 - weights.rgb;
        for p in 0..n {
            if prior[p] > 0.0 {
                let wp = share * inputs.weights[p] * inv_n;
                let diff = r.depth[p] - prior[p];
                depth_loss += f64::from(wp * diff.abs());
                cot.depth[p] = wp * sign(diff);
            }
        }
    }
    let (mut da, mut db) = (0.0f64, 0.0f64);
    for (k, g) in d_exposed.iter().enumerate() {
        cot.rgb[k] = gain * g;
        da += f64::from(g * gain * r.rgb[k]);
        db += f64::from(*g);
    }
    RenderLoss {
        value: color + depth_loss,
        color,
        depth: depth_loss,
        cotangents: cot,
        exposure_grad: [da as f32, db as f32],
    }
}

fn sign(v: f32) -> f32 {
    if v > 0.0 {
        1.0
    } else if v < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// Adds `weight · L_iso` over the `visible` Gaussians to `grads` (log-scale entries) and returns it.
pub(crate) fn isotropic_loss(gaussians: &[Gaussian], visible: &[bool], weight: f32, grads: &mut [Gaussian]) -> f64 {
    let count = visible.iter().filter(|v| **v).count();
    if count == 0 || weight == 0.0 {
        return 0.0;
    }
    let norm = f64::from(weight) / (3.0 * count as f64);
    let mut total = 0.0f64;
    for ((g, grad), _) in gaussians.iter().zip(grads.iter_mut()).zip(visible).filter(|(_, v)| **v) {
        let s = g.log_scale.map(|l| f64::from(l).exp());
        let mean = (s[0] + s[1] + s[2]) / 3.0;
        let signs = s.map(|v| f64::from(sign((v - mean) as f32)));
        let sign_mean = (signs[0] + signs[1] + signs[2]) / 3.0;
        for k in 0..3 {
            total += (s[k] - mean).abs();
            grad.log_scale[k] += (norm * s[k] * (signs[k] - sign_mean)) as f32;
        }
    }
    total * norm
}

/// Per-pixel weights `1/u'²` of a `u` map at the render's resolution, with `u' = max(u, floor)
/// + offset`; weights below `min_weight` become 0 (the pixel is treated as a distractor).
pub(crate) fn pixel_weights(u: &[f32], floor: f32, offset: f32, min_weight: f32) -> Vec<f32> {
    u.iter()
        .map(|&v| {
            let ue = v.max(floor) + offset;
            let w = 1.0 / (ue * ue);
            if w.is_finite() && w >= min_weight { w } else { 0.0 }
        })
        .collect()
}

/// Scales `weights` to mean 1 over the image (unchanged when all are zero): the absolute level
/// of `u`, which the prior pins near its floor on confident pixels, then changes neither the
/// effective learning rate nor the densification threshold — only the relative down-weighting of
/// uncertain pixels remains.
pub(crate) fn normalize_weights(weights: &mut [f32]) {
    let mean = weights.iter().map(|w| f64::from(*w)).sum::<f64>() / weights.len().max(1) as f64;
    if mean > 0.0 && mean.is_finite() {
        let scale = (1.0 / mean) as f32;
        weights.iter_mut().for_each(|w| *w *= scale);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn inputs_fixture(seed: u64, w: u32, h: u32) -> (RenderOutput, Vec<f32>, Vec<f32>, Vec<f32>) {
        let n = (w * h) as usize;
        let mut rng = SplitMix64::new(seed);
        let render = RenderOutput {
            width: w,
            height: h,
            rgb: (0..3 * n).map(|_| rng.uniform(0.1, 0.9) as f32).collect(),
            depth: (0..n).map(|_| rng.uniform(1.0, 3.0) as f32).collect(),
            alpha: vec![1.0; n],
        };
        let observed = (0..3 * n).map(|_| rng.uniform(0.1, 0.9) as f32).collect();
        let depth = (0..n).map(|i| if i % 5 == 0 { 0.0 } else { rng.uniform(1.0, 3.0) as f32 }).collect();
        let weights = (0..n).map(|_| rng.uniform(0.2, 2.0) as f32).collect();
        (render, observed, depth, weights)
    }

    #[test]
    fn loss_gradient_matches_central_differences() {
        let (render, observed, depth, weights) = inputs_fixture(4, 12, 9);
        let exposure = Exposure { a: 0.1, b: -0.02 };
        let lw = LossWeights { rgb: 0.8, dssim: 0.2 };
        let eval = |render: &RenderOutput, exposure: Exposure| {
            let inputs =
                RenderLossInputs { render, observed: &observed, depth: Some(&depth), weights: &weights, exposure };
            render_loss(&inputs, lw)
        };
        let at = eval(&render, exposure);
        let h = 1e-3f32;
        // Colour: the L1 kink makes differences unreliable where |c' − I| < h; skip those.
        for k in (0..render.rgb.len()).step_by(5) {
            if (exposure.apply(render.rgb[k]) - observed[k]).abs() < 4.0 * h {
                continue;
            }
            let (mut plus, mut minus) = (render.clone(), render.clone());
            plus.rgb[k] += h;
            minus.rgb[k] -= h;
            let taken = f64::from(plus.rgb[k] - minus.rgb[k]);
            let numeric = (eval(&plus, exposure).value - eval(&minus, exposure).value) / taken;
            let analytic = f64::from(at.cotangents.rgb[k]);
            assert!((numeric - analytic).abs() < 2e-5 + 1e-3 * analytic.abs(), "rgb {k}: {analytic} vs {numeric}");
        }
        for p in (0..render.depth.len()).step_by(3) {
            let (mut plus, mut minus) = (render.clone(), render.clone());
            plus.depth[p] += h;
            minus.depth[p] -= h;
            let taken = f64::from(plus.depth[p] - minus.depth[p]);
            let numeric = (eval(&plus, exposure).value - eval(&minus, exposure).value) / taken;
            let analytic = f64::from(at.cotangents.depth[p]);
            assert!((numeric - analytic).abs() < 2e-5, "depth {p}: {analytic} vs {numeric}");
        }
        for which in 0..2 {
            let mut plus = exposure;
            let mut minus = exposure;
            if which == 0 {
                plus.a += h;
                minus.a -= h;
            } else {
                plus.b += h;
                minus.b -= h;
            }
            let numeric = (eval(&render, plus).value - eval(&render, minus).value) / f64::from(2.0 * h);
            let analytic = f64::from(at.exposure_grad[which]);
            assert!(
                (numeric - analytic).abs() < 1e-3 * (1.0 + analytic.abs()),
                "exposure {which}: {analytic} vs {numeric}"
            );
        }
        assert!(at.value > 0.0 && at.color > 0.0 && at.depth > 0.0);
    }

    #[test]
    fn invalid_depth_and_zero_weights_give_no_cotangent() {
        let (render, observed, depth, mut weights) = inputs_fixture(6, 10, 10);
        weights[..50].fill(0.0);
        let inputs = RenderLossInputs {
            render: &render,
            observed: &observed,
            depth: Some(&depth),
            weights: &weights,
            exposure: Exposure::default(),
        };
        let loss = render_loss(&inputs, LossWeights { rgb: 0.8, dssim: 0.0 });
        for p in 0..100 {
            if p < 50 || depth[p] == 0.0 {
                assert_eq!(loss.cotangents.depth[p], 0.0);
            }
            if p < 50 {
                assert!(loss.cotangents.rgb[3 * p..3 * p + 3].iter().all(|v| *v == 0.0));
            }
        }
    }

    #[test]
    fn isotropic_gradient_matches_central_differences() {
        let mut rng = SplitMix64::new(8);
        let gaussians: Vec<Gaussian> = (0..6)
            .map(|_| Gaussian {
                log_scale: [
                    rng.uniform(-4.0, -2.0) as f32,
                    rng.uniform(-4.0, -2.0) as f32,
                    rng.uniform(-4.0, -2.0) as f32,
                ],
                ..Gaussian::default()
            })
            .collect();
        let visible = [true, true, false, true, true, true];
        let mut grads = vec![Gaussian::default(); 6];
        isotropic_loss(&gaussians, &visible, 10.0, &mut grads);
        let eval = |g: &[Gaussian]| isotropic_loss(g, &visible, 10.0, &mut vec![Gaussian::default(); 6]);
        for i in 0..6 {
            for k in 0..3 {
                let (mut plus, mut minus) = (gaussians.clone(), gaussians.clone());
                plus[i].log_scale[k] += 1e-3;
                minus[i].log_scale[k] -= 1e-3;
                let taken = f64::from(plus[i].log_scale[k] - minus[i].log_scale[k]);
                let numeric = (eval(&plus) - eval(&minus)) / taken;
                let analytic = f64::from(grads[i].log_scale[k]);
                assert!((numeric - analytic).abs() < 1e-5 + 1e-3 * analytic.abs(), "{i},{k}: {analytic} vs {numeric}");
            }
        }
        assert_eq!(grads[2].log_scale, [0.0; 3]);
    }

    #[test]
    fn pixel_weights_follow_inverse_square_with_floor_and_cut() {
        let w = pixel_weights(&[0.05, 0.5, 1.0, 10.0], 0.1, 1e-3, 0.1);
        assert!((w[0] - 1.0 / (0.101f32 * 0.101)).abs() < 1e-3);
        assert!((w[1] - 1.0 / (0.501f32 * 0.501)).abs() < 1e-4);
        assert!(w[2] < 1.0 && w[2] > 0.99);
        assert_eq!(w[3], 0.0);
        let mut w = vec![4.0, 0.0, 2.0, 2.0];
        normalize_weights(&mut w);
        assert_eq!(w, vec![2.0, 0.0, 1.0, 1.0]);
        let mut zero = vec![0.0; 3];
        normalize_weights(&mut zero);
        assert_eq!(zero, vec![0.0; 3]);
    }
}
