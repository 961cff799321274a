//! The mapper's Adam: the update rule of [`crate::gpu::reference::adam_step`], with the moments
//! kept per Gaussian by the mapper instead of inside the rasteriser.
//!
//! Why not [`crate::gpu::Rasterizer::adam_step`]: its moments are indexed by position and
//! restart from zero whenever the number of Gaussians changes, and silently stay misaligned when
//! pruning and densification happen to leave the count unchanged. Here the moments travel with
//! their Gaussian through pruning (dropped), cloning and splitting (the new ones start from
//! zero, as 3DGS does) and deformation. Two further differences, both deliberate:
//!
//! - each Gaussian has its own step count for the bias correction, so a Gaussian born late gets
//!   the same well-scaled first steps as one born at the start (PyTorch's per-tensor step gives
//!   a newly concatenated Gaussian a first step of ~3× the learning rate);
//! - the step is sparse: a Gaussian with an all-zero gradient (not seen by this iteration's
//!   keyframe) is left alone — no moment decay, no momentum drift from a view it is not in.
//!
//! For dense gradients and Gaussians born together this is exactly the reference update (tested).
//! The cost is `O(14 N)` on the CPU, no more than the upload the forward pass does anyway.

use crate::gpu::{AdamConfig, GAUSSIAN_PARAMS, Gaussian};

/// First and second moments and the step count of one Gaussian.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(crate) struct Moments {
    pub(crate) m: [f32; GAUSSIAN_PARAMS],
    pub(crate) v: [f32; GAUSSIAN_PARAMS],
    pub(crate) step: u32,
}

/// Adam state of every Gaussian, index-aligned with the mapper's Gaussian list.
#[derive(Debug, Clone, PartialEq, Default)]
pub(crate) struct GaussianAdam {
    pub(crate) moments: Vec<Moments>,
}

impl GaussianAdam {
    /// Appends fresh moments for `count` new Gaussians.
    pub(crate) fn push_new(&mut self, count: usize) {
        self.moments.extend(std::iter::repeat_n(Moments::default(), count));
    }

    /// One step on every Gaussian with a non-zero gradient; non-finite gradient entries count as
    /// zero (as in the reference). `grads` and `gaussians` have the moments' length.
    pub(crate) fn step(&mut self, gaussians: &mut [Gaussian], grads: &[Gaussian], config: &AdamConfig) {
        let lr = config.per_param_lr();
        let (b1, b2) = (f64::from(config.beta1), f64::from(config.beta2));
        for ((g, grad), state) in gaussians.iter_mut().zip(grads).zip(&mut self.moments) {
            let grad = grad.to_array().map(|v| if v.is_finite() { f64::from(v) } else { 0.0 });
            if grad.iter().all(|v| *v == 0.0) {
                continue;
            }
            state.step += 1;
            let t = state.step.min(i32::MAX as u32) as i32;
            let correction1 = 1.0 - b1.powi(t);
            let correction2 = 1.0 - b2.powi(t);
            let mut params = g.to_array();
            for k in 0..GAUSSIAN_PARAMS {
                let m = b1 * f64::from(state.m[k]) + (1.0 - b1) * grad[k];
                let v = b2 * f64::from(state.v[k]) + (1.0 - b2) * grad[k] * grad[k];
                state.m[k] = m as f32;
                state.v[k] = v as f32;
                let step = f64::from(lr[k]) * (m / correction1) / ((v / correction2).sqrt() + f64::from(config.eps));
                params[k] = (f64::from(params[k]) - step) as f32;
            }
            *g = Gaussian::from_array(&params);
        }
    }
}

/// Adam on one keyframe's exposure `(a, b)`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(crate) struct ExposureAdam {
    pub(crate) m: [f64; 2],
    pub(crate) v: [f64; 2],
    pub(crate) step: u32,
}

impl ExposureAdam {
    /// One step of `params` with gradient `grad` at learning rate `lr` (β 0.9 / 0.999, ε 1e-15
    /// as PyTorch's default in 3DGS code paths).
    pub(crate) fn step(&mut self, params: &mut [f32; 2], grad: [f32; 2], lr: f32) {
        if grad.iter().any(|g| !g.is_finite()) {
            return;
        }
        let (b1, b2) = (0.9f64, 0.999f64);
        self.step += 1;
        let t = self.step.min(i32::MAX as u32) as i32;
        let (c1, c2) = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
        for k in 0..2 {
            let g = f64::from(grad[k]);
            self.m[k] = b1 * self.m[k] + (1.0 - b1) * g;
            self.v[k] = b2 * self.v[k] + (1.0 - b2) * g * g;
            let step = f64::from(lr) * (self.m[k] / c1) / ((self.v[k] / c2).sqrt() + 1e-15);
            params[k] = (f64::from(params[k]) - step) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::reference::{AdamState, adam_step};
    use crate::gpu::{flatten, unflatten};
    use crate::rng::SplitMix64;

    fn random_gaussians(rng: &mut SplitMix64, n: usize) -> Vec<Gaussian> {
        (0..n).map(|_| Gaussian::from_array(&std::array::from_fn(|_| rng.normal() as f32))).collect()
    }

    #[test]
    fn dense_steps_match_the_reference() {
        let mut rng = SplitMix64::new(12);
        let mut gaussians = random_gaussians(&mut rng, 7);
        let mut params = flatten(&gaussians);
        let mut state = AdamState::new(params.len());
        let mut adam = GaussianAdam::default();
        adam.push_new(7);
        let config = AdamConfig::default();
        for _ in 0..4 {
            let grads = random_gaussians(&mut rng, 7);
            adam.step(&mut gaussians, &grads, &config);
            adam_step(&mut params, &flatten(&grads), &mut state, &config);
        }
        for (a, b) in
            flatten(&gaussians).iter().zip(&unflatten(&params).iter().flat_map(|g| g.to_array()).collect::<Vec<_>>())
        {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
    }

    #[test]
    fn invisible_gaussians_are_left_alone() {
        let mut rng = SplitMix64::new(13);
        let mut gaussians = random_gaussians(&mut rng, 3);
        let before = gaussians.clone();
        let mut adam = GaussianAdam::default();
        adam.push_new(3);
        let mut grads = random_gaussians(&mut rng, 3);
        grads[1] = Gaussian::default();
        adam.step(&mut gaussians, &grads, &AdamConfig::default());
        assert_eq!(gaussians[1], before[1]);
        assert_ne!(gaussians[0], before[0]);
        assert_eq!(adam.moments[1].step, 0);
        assert_eq!(adam.moments[0].step, 1);
    }

    #[test]
    fn exposure_descends() {
        // Minimise (a − 0.3)² + (b + 0.1)².
        let mut p = [0.0f32; 2];
        let mut adam = ExposureAdam::default();
        for _ in 0..400 {
            let grad = [2.0 * (p[0] - 0.3), 2.0 * (p[1] + 0.1)];
            adam.step(&mut p, grad, 0.01);
        }
        assert!((p[0] - 0.3).abs() < 0.02 && (p[1] + 0.1).abs() < 0.02, "{p:?}");
    }
}
