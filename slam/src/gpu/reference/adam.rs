//! Adam (Kingma & Ba 2015) with bias correction, per parameter, over the packed parameter layout.

use crate::gpu::types::{AdamConfig, GAUSSIAN_PARAMS};

/// First and second moments of every parameter and the number of steps taken.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct AdamState {
    /// First moments, packed like the parameters.
    pub m: Vec<f32>,
    /// Second moments, packed like the parameters.
    pub v: Vec<f32>,
    /// Steps taken so far.
    pub step: u32,
}

impl AdamState {
    /// Zero moments for `len` packed parameters.
    pub fn new(len: usize) -> Self {
        Self { m: vec![0.0; len], v: vec![0.0; len], step: 0 }
    }
}

/// One Adam step on packed parameters ([`crate::gpu::Gaussian::to_array`] layout): `params` and
/// `grads` have the same length as `state.m`. A non-finite gradient counts as zero, so one bad
/// pixel cannot poison the moments for ever.
pub fn adam_step(params: &mut [f32], grads: &[f32], state: &mut AdamState, config: &AdamConfig) {
    state.step += 1;
    let lr = config.per_param_lr();
    let (b1, b2) = (f64::from(config.beta1), f64::from(config.beta2));
    let correction1 = 1.0 - b1.powi(state.step as i32);
    let correction2 = 1.0 - b2.powi(state.step as i32);
    for (k, (p, &g)) in params.iter_mut().zip(grads).enumerate() {
        let g = if g.is_finite() { f64::from(g) } else { 0.0 };
        let m = b1 * f64::from(state.m[k]) + (1.0 - b1) * g;
        let v = b2 * f64::from(state.v[k]) + (1.0 - b2) * g * g;
        state.m[k] = m as f32;
        state.v[k] = v as f32;
        let step =
            f64::from(lr[k % GAUSSIAN_PARAMS]) * (m / correction1) / ((v / correction2).sqrt() + f64::from(config.eps));
        *p = (f64::from(*p) - step) as f32;
    }
}
