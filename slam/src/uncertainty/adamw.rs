//! AdamW (Loshchilov & Hutter): Adam with bias correction and decoupled weight decay, over one
//! flat parameter vector, with PyTorch's `torch.optim.AdamW` update order:
//!
//! ```text
//! θ ← θ − lr·λ·θ                      (decoupled weight decay)
//! m ← β1 m + (1 − β1) g,   v ← β2 v + (1 − β2) g²
//! θ ← θ − lr · (m / (1 − β1ᵗ)) / (√(v / (1 − β2ᵗ)) + ε)
//! ```
//!
//! Moments are kept in `f64` so that tiny learning rates (the TUA's 4e-7) are not lost to
//! rounding in the optimiser state; the parameters themselves stay `f32`.

use crate::EngineError;

/// The TUA's learning rate in the SCOUT code and paper.
pub const TUA_LEARNING_RATE: f64 = 4e-7;
/// The TUA's weight decay in the SCOUT code (the paper says 0.05).
pub const TUA_WEIGHT_DECAY: f64 = 0.01;

/// AdamW hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamWConfig {
    /// Learning rate. Default [`TUA_LEARNING_RATE`].
    pub learning_rate: f64,
    /// Decoupled weight decay λ. Default [`TUA_WEIGHT_DECAY`].
    pub weight_decay: f64,
    /// First-moment decay β1. Default 0.9.
    pub beta1: f64,
    /// Second-moment decay β2. Default 0.999.
    pub beta2: f64,
    /// ε added to `√v̂`. Default 1e-8.
    pub epsilon: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            learning_rate: TUA_LEARNING_RATE,
            weight_decay: TUA_WEIGHT_DECAY,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
        }
    }
}

impl AdamWConfig {
    /// Fails unless every value is finite, the rates are non-negative and `β ∈ [0, 1)`.
    pub fn validate(&self) -> Result<(), EngineError> {
        let ok = [self.learning_rate, self.weight_decay, self.epsilon].iter().all(|v| v.is_finite() && *v >= 0.0)
            && (0.0..1.0).contains(&self.beta1)
            && (0.0..1.0).contains(&self.beta2);
        if ok { Ok(()) } else { Err(EngineError::InvalidInput(format!("invalid AdamW settings {self:?}"))) }
    }
}

/// AdamW state for a parameter vector of fixed length.
#[derive(Debug, Clone, PartialEq)]
pub struct AdamW {
    /// Hyper-parameters (may be changed between steps).
    pub config: AdamWConfig,
    m: Vec<f64>,
    v: Vec<f64>,
    steps: u64,
}

impl AdamW {
    /// Zero moments for `len` parameters.
    pub fn new(config: AdamWConfig, len: usize) -> Result<Self, EngineError> {
        config.validate()?;
        Ok(Self { config, m: vec![0.0; len], v: vec![0.0; len], steps: 0 })
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The first and second moments (for checkpoints).
    pub fn moments(&self) -> (&[f64], &[f64]) {
        (&self.m, &self.v)
    }

    /// Restores moments and step count saved from [`Self::moments`] and [`Self::steps`].
    pub fn restore(&mut self, m: Vec<f64>, v: Vec<f64>, steps: u64) -> Result<(), EngineError> {
        if m.len() != self.m.len() || v.len() != self.v.len() {
            return Err(EngineError::InvalidInput(format!(
                "AdamW moments of {} and {} values for {} parameters",
                m.len(),
                v.len(),
                self.m.len()
            )));
        }
        (self.m, self.v, self.steps) = (m, v, steps);
        Ok(())
    }

    /// One update of `params` with gradient `grads`. A non-finite gradient is refused before
    /// anything changes, so one bad batch cannot poison the state.
    pub fn step(&mut self, params: &mut [f32], grads: &[f32]) -> Result<(), EngineError> {
        if params.len() != self.m.len() || grads.len() != self.m.len() {
            return Err(EngineError::InvalidInput(format!(
                "AdamW for {} parameters got {} parameters and {} gradients",
                self.m.len(),
                params.len(),
                grads.len()
            )));
        }
        if let Some(k) = grads.iter().position(|g| !g.is_finite()) {
            return Err(EngineError::Numerical(format!("gradient {k} is {}", grads[k])));
        }
        let c = self.config;
        self.steps += 1;
        let t = self.steps as i32;
        let correction1 = 1.0 - c.beta1.powi(t);
        let correction2 = 1.0 - c.beta2.powi(t);
        for (((p, &g), m), v) in params.iter_mut().zip(grads).zip(&mut self.m).zip(&mut self.v) {
            let g = f64::from(g);
            let mut theta = f64::from(*p) * (1.0 - c.learning_rate * c.weight_decay);
            *m = c.beta1 * *m + (1.0 - c.beta1) * g;
            *v = c.beta2 * *v + (1.0 - c.beta2) * g * g;
            theta -= c.learning_rate * (*m / correction1) / ((*v / correction2).sqrt() + c.epsilon);
            *p = theta as f32;
        }
        Ok(())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn first_two_steps_match_hand_computation() {
        // lr 0.1, wd 0.5, β (0.9, 0.999), ε 1e-8; θ0 = 1, g1 = 2, g2 = −1.
        let config = AdamWConfig { learning_rate: 0.1, weight_decay: 0.5, ..AdamWConfig::default() };
        let mut opt = AdamW::new(config, 1).unwrap();
        let mut p = [1.0f32];
        opt.step(&mut p, &[2.0]).unwrap();
        // Step 1: decay 1·(1 − 0.05) = 0.95; m̂ = 2, v̂ = 4 → θ = 0.95 − 0.1·2/(2 + 1e-8).
        let expected1 = 0.95 - 0.1 * 2.0 / (2.0 + 1e-8);
        assert!((f64::from(p[0]) - expected1).abs() < 1e-6, "{} vs {expected1}", p[0]);
        opt.step(&mut p, &[-1.0]).unwrap();
        // Step 2: m = 0.9·0.2 + 0.1·(−1) = 0.08, m̂ = 0.08/0.19; v = 0.999·0.004 + 0.001 = 0.004996,
        // v̂ = 0.004996/0.001999.
        let theta = f64::from(p[0]);
        let decayed = expected1 * 0.95;
        let m_hat = 0.08 / (1.0 - 0.81);
        let v_hat = 0.004996 / (1.0 - 0.999f64.powi(2));
        let expected2 = decayed - 0.1 * m_hat / (v_hat.sqrt() + 1e-8);
        assert!((theta - expected2).abs() < 1e-6, "{theta} vs {expected2}");
        assert_eq!(opt.steps(), 2);
    }

    #[test]
    fn a_few_steps_reduce_a_toy_loss() {
        // L(θ) = Σ (θ_k − t_k)², gradient 2(θ − t).
        let target = [0.5f32, -1.5, 2.0];
        let loss = |p: &[f32]| p.iter().zip(&target).map(|(p, t)| (p - t).powi(2)).sum::<f32>();
        let mut p = [0.0f32; 3];
        let config = AdamWConfig { learning_rate: 0.05, weight_decay: 0.01, ..AdamWConfig::default() };
        let mut opt = AdamW::new(config, 3).unwrap();
        let initial = loss(&p);
        let mut previous = initial;
        for _ in 0..20 {
            let grads: Vec<f32> = p.iter().zip(&target).map(|(p, t)| 2.0 * (p - t)).collect();
            opt.step(&mut p, &grads).unwrap();
            let now = loss(&p);
            assert!(now < previous);
            previous = now;
        }
        assert!(previous < 0.5 * initial);
    }

    #[test]
    fn refuses_mismatched_or_non_finite_input() {
        let mut opt = AdamW::new(AdamWConfig::default(), 2).unwrap();
        let mut p = [1.0f32, 2.0];
        assert!(opt.step(&mut p, &[1.0]).is_err());
        assert!(opt.step(&mut p, &[1.0, f32::NAN]).is_err());
        assert_eq!(p, [1.0, 2.0]);
        assert_eq!(opt.steps(), 0);
        assert!(AdamW::new(AdamWConfig { beta1: 1.0, ..AdamWConfig::default() }, 1).is_err());
    }
}
