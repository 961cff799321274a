//! MUNet's training loss for the mapper: the NLL with SCOUT-SLAM's spatially-adaptive prior,
//! `L_uncer`, and NeRF On-the-go's variance regulariser `L_reg`.
//!
//! All maps are at MUNet's patch resolution (the residuals are brought there with
//! [`super::ssim::to_feature_grid`]). Per cell, with `u' = max(u, 0.1) + 1e-3` (the WildGS-SLAM
//! floor, so a tiny `u` cannot make `1/u'²` explode),
//!
//! ```text
//! ℓ = (L'_SSIM + μ_d · L_depth) / u'²  +  λ(w, R) · ln u'
//! λ(w, R) = λ0 + γ · w · exp(−α R),     R = L'_SSIM + 0.2 · L_depth
//! ```
//!
//! with `λ0 = 0.98`, `γ = 2`, `α = 0.6`, `μ_d = 0.2` and `w` the TUA's confidence of the cell
//! (detached: it carries no gradient). Confident static cells (`w ≈ 1`, small `R`) get
//! `λ ≈ 2.98`, which pins `u` low; where the render is poor (`R` large) the gate `exp(−αR)`
//! relaxes `λ` back to `λ0`. Setting `α = 0` gives the SCOUT code's ungated `λ = 0.98 + 2w`;
//! without a confidence map `λ = λ0`. `L_uncer` is the mean of `ℓ` over all cells, cells masked
//! out (e.g. render opacity < 0.9) contributing zero, as the code's masked mean does.
//!
//! `L_reg` (NeRF On-the-go eq. 2–3, WildGS-SLAM's recipe): over a set of sampled cells, each
//! cell's neighbours are its `k = 128` most feature-similar cells (itself included) with cosine
//! above 0.75; `L_reg` is the mean over cells of the variance of `u` over those neighbours. The
//! neighbour sets depend on features only, so the gradient with respect to `u` is exact. The
//! MUNet loss is `L_uncer + μ_reg · L_reg` with `μ_reg =` [`DEFAULT_REGULARISER_WEIGHT`].

use nalgebra::DMatrix;

use crate::EngineError;

/// Base of the adaptive prior, `λ0`.
pub const DEFAULT_LAMBDA0: f32 = 0.98;
/// Scale of the adaptive prior, `γ`.
pub const DEFAULT_GAMMA: f32 = 2.0;
/// Residual gate rate, `α`.
pub const DEFAULT_ALPHA: f32 = 0.6;
/// Weight of the depth residual in the gate's `R`.
pub const DEFAULT_GATE_DEPTH_WEIGHT: f32 = 0.2;
/// Weight `μ_d` of the depth residual in the NLL (WildGS-SLAM `uncer_depth_mult`).
pub const DEFAULT_DEPTH_WEIGHT: f32 = 0.2;
/// Floor of `u` before the offset (WildGS-SLAM).
pub const DEFAULT_U_FLOOR: f32 = 0.1;
/// Offset added to the floored `u`.
pub const DEFAULT_U_OFFSET: f32 = 1e-3;
/// `μ_reg` (WildGS-SLAM weight of `L_reg`).
pub const DEFAULT_REGULARISER_WEIGHT: f32 = 0.5;
/// Neighbours per cell in `L_reg`.
pub const DEFAULT_TOP_K: usize = 128;
/// Feature cosine a neighbour must exceed in `L_reg`.
pub const DEFAULT_SIMILARITY_THRESHOLD: f32 = 0.75;

/// The spatially-adaptive prior `λ(w, R) = λ0 + γ w exp(−α R)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdaptivePrior {
    /// `λ0`. Default [`DEFAULT_LAMBDA0`].
    pub lambda0: f32,
    /// `γ`. Default [`DEFAULT_GAMMA`].
    pub gamma: f32,
    /// `α`; 0 disables the residual gate. Default [`DEFAULT_ALPHA`].
    pub alpha: f32,
    /// Weight of the depth residual in `R`. Default [`DEFAULT_GATE_DEPTH_WEIGHT`].
    pub gate_depth_weight: f32,
}

impl Default for AdaptivePrior {
    fn default() -> Self {
        Self {
            lambda0: DEFAULT_LAMBDA0,
            gamma: DEFAULT_GAMMA,
            alpha: DEFAULT_ALPHA,
            gate_depth_weight: DEFAULT_GATE_DEPTH_WEIGHT,
        }
    }
}

impl AdaptivePrior {
    /// `λ` for confidence `w` and residuals `ssim`, `depth` of one cell.
    pub fn lambda(&self, w: f32, ssim: f32, depth: f32) -> f32 {
        let r = ssim + self.gate_depth_weight * depth;
        self.lambda0 + self.gamma * w * (-self.alpha * r).exp()
    }
}

/// Settings of [`uncertainty_loss`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UncerLossConfig {
    /// The prior. Default [`AdaptivePrior::default`].
    pub prior: AdaptivePrior,
    /// `μ_d`. Default [`DEFAULT_DEPTH_WEIGHT`].
    pub depth_weight: f32,
    /// Floor of `u`. Default [`DEFAULT_U_FLOOR`].
    pub u_floor: f32,
    /// Offset added after the floor. Default [`DEFAULT_U_OFFSET`].
    pub u_offset: f32,
}

impl Default for UncerLossConfig {
    fn default() -> Self {
        Self {
            prior: AdaptivePrior::default(),
            depth_weight: DEFAULT_DEPTH_WEIGHT,
            u_floor: DEFAULT_U_FLOOR,
            u_offset: DEFAULT_U_OFFSET,
        }
    }
}

/// The maps [`uncertainty_loss`] reads, all with one value per patch cell.
#[derive(Debug, Clone, Copy)]
pub struct UncerInputs<'a> {
    /// `L'_SSIM` per cell.
    pub ssim: &'a [f32],
    /// `L_depth = |D̂ − D̃|` per cell (clipped and masked by the caller); `None` without depth.
    pub depth: Option<&'a [f32]>,
    /// MUNet's `u` per cell.
    pub u: &'a [f32],
    /// The TUA's confidence `w` per cell; `None` gives `λ = λ0`.
    pub confidence: Option<&'a [f32]>,
    /// Cells that count; `None` counts all.
    pub valid: Option<&'a [bool]>,
}

/// A scalar loss and its gradient with respect to `u`.
#[derive(Debug, Clone, PartialEq)]
pub struct LossWithGradient {
    /// The loss.
    pub value: f64,
    /// `∂loss/∂u` per cell.
    pub grad_u: Vec<f32>,
}

fn check_len(len: usize, expected: usize, what: &str) -> Result<(), EngineError> {
    if len == expected {
        Ok(())
    } else {
        Err(EngineError::InvalidInput(format!("{what} has {len} cells, u has {expected}")))
    }
}

/// `L_uncer` (mean over cells) and `∂L_uncer/∂u`.
pub fn uncertainty_loss(inputs: &UncerInputs<'_>, config: &UncerLossConfig) -> Result<LossWithGradient, EngineError> {
    let n = inputs.u.len();
    if n == 0 {
        return Err(EngineError::InvalidInput("uncertainty loss of an empty map".into()));
    }
    check_len(inputs.ssim.len(), n, "SSIM residual")?;
    if let Some(d) = inputs.depth {
        check_len(d.len(), n, "depth residual")?;
    }
    if let Some(w) = inputs.confidence {
        check_len(w.len(), n, "confidence")?;
    }
    if let Some(v) = inputs.valid {
        check_len(v.len(), n, "valid mask")?;
    }
    let mut sum = 0.0f64;
    let mut grad = vec![0.0f32; n];
    for i in 0..n {
        if inputs.valid.is_some_and(|v| !v[i]) {
            continue;
        }
        let ssim = inputs.ssim[i];
        let depth = inputs.depth.map_or(0.0, |d| d[i]);
        let lambda = inputs.confidence.map_or(config.prior.lambda0, |w| config.prior.lambda(w[i], ssim, depth));
        let u = inputs.u[i];
        let floored = u >= config.u_floor;
        let u_eff = f64::from(u.max(config.u_floor) + config.u_offset);
        let residual = f64::from(ssim) + f64::from(config.depth_weight) * f64::from(depth);
        let lambda = f64::from(lambda);
        sum += residual / (u_eff * u_eff) + lambda * u_eff.ln();
        if floored {
            grad[i] = ((-2.0 * residual / (u_eff * u_eff * u_eff) + lambda / u_eff) / n as f64) as f32;
        }
    }
    Ok(LossWithGradient { value: sum / n as f64, grad_u: grad })
}

/// Settings of [`variance_regulariser`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegulariserConfig {
    /// Neighbours per cell (itself included). Default [`DEFAULT_TOP_K`].
    pub top_k: usize,
    /// Cosine a neighbour must exceed. Default [`DEFAULT_SIMILARITY_THRESHOLD`].
    pub similarity_threshold: f32,
}

impl Default for RegulariserConfig {
    fn default() -> Self {
        Self { top_k: DEFAULT_TOP_K, similarity_threshold: DEFAULT_SIMILARITY_THRESHOLD }
    }
}

/// Rows of the similarity matrix computed at once (bounds memory to `ROW_BLOCK × N` floats).
const ROW_BLOCK: usize = 256;

/// `L_reg` and `∂L_reg/∂u` over `u.len()` sampled cells whose features are `features`
/// (`N × channels`, row-major; normalised here). The cost is `O(N² · channels)`: the caller
/// samples cells (WildGS-SLAM: 1/16 of the pixels of the keyframe and its ±2 neighbours).
pub fn variance_regulariser(
    features: &[f32],
    channels: usize,
    u: &[f32],
    config: &RegulariserConfig,
) -> Result<LossWithGradient, EngineError> {
    let n = u.len();
    if n == 0 || channels == 0 || features.len() != n * channels {
        return Err(EngineError::InvalidInput(format!(
            "variance regulariser: {} feature values for {n} cells of {channels} channels",
            features.len()
        )));
    }
    let mut f = DMatrix::from_column_slice(channels, n, features);
    for mut column in f.column_iter_mut() {
        let norm = column.norm();
        if norm > 1e-12 {
            column /= norm;
        }
    }
    let k = config.top_k.clamp(1, n);
    let eps = f64::from(f32::EPSILON);
    let mut total = 0.0f64;
    let mut grad = vec![0.0f64; n];
    let mut candidates: Vec<(f32, usize)> = Vec::with_capacity(n);
    let mut neighbours: Vec<usize> = Vec::with_capacity(k);
    // `fᵀ · f` as a product of two plain matrices goes to the blocked GEMM; `tr_mul` would run
    // nalgebra's dot-product loop, many times slower at 384 channels.
    let f_t = f.transpose();
    for start in (0..n).step_by(ROW_BLOCK) {
        let rows = ROW_BLOCK.min(n - start);
        // similarity[j, r] = ⟨f_j, f_{start+r}⟩: column r holds one row of the full matrix.
        let similarity = &f_t * f.columns(start, rows);
        for r in 0..rows {
            candidates.clear();
            candidates.extend(similarity.column(r).iter().copied().zip(0..n));
            if k < n {
                candidates.select_nth_unstable_by(k - 1, |a, b| b.0.total_cmp(&a.0));
            }
            neighbours.clear();
            neighbours
                .extend(candidates[..k].iter().filter(|(s, _)| *s > config.similarity_threshold).map(|(_, j)| *j));
            let count = neighbours.len() as f64 + eps;
            let mean = neighbours.iter().map(|&j| f64::from(u[j])).sum::<f64>() / count;
            let variance = neighbours.iter().map(|&j| (f64::from(u[j]) - mean).powi(2)).sum::<f64>() / count;
            total += variance;
            for &j in &neighbours {
                grad[j] += (2.0 * (f64::from(u[j]) - mean) - 2.0 * mean * eps / count) / count / n as f64;
            }
        }
    }
    Ok(LossWithGradient { value: total / n as f64, grad_u: grad.iter().map(|g| *g as f32).collect() })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::uncertainty::mlp::tests::random_batch;

    /// Central differences of `f` at `u`, step `h`, per cell.
    fn numeric_gradient(u: &[f32], h: f32, f: impl Fn(&[f32]) -> f64) -> Vec<f64> {
        (0..u.len())
            .map(|k| {
                let mut plus = u.to_vec();
                plus[k] += h;
                let mut minus = u.to_vec();
                minus[k] -= h;
                (f(&plus) - f(&minus)) / (2.0 * f64::from(h))
            })
            .collect()
    }

    #[test]
    fn prior_bounds_and_gate() {
        let prior = AdaptivePrior::default();
        assert_eq!(prior.lambda(0.0, 1.0, 1.0), 0.98);
        assert!((prior.lambda(1.0, 0.0, 0.0) - 2.98).abs() < 1e-6);
        // R = 1 + 0.2·2.5 = 1.5: 0.98 + 2·0.5·e^{−0.9}.
        assert!((prior.lambda(0.5, 1.0, 2.5) - (0.98 + (-0.9f32).exp())).abs() < 1e-6);
        let ungated = AdaptivePrior { alpha: 0.0, ..prior };
        assert!((ungated.lambda(0.5, 4.0, 0.0) - 1.98).abs() < 1e-6);
    }

    #[test]
    fn uncertainty_loss_value_and_gradient() {
        // Cells with u well away from the 0.1 floor (and two below it, which get no gradient).
        let n = 10;
        let ssim: Vec<f32> = (0..n).map(|k| 0.1 * k as f32).collect();
        let depth: Vec<f32> = (0..n).map(|k| 0.05 * ((k * 3) % 7) as f32).collect();
        let w: Vec<f32> = (0..n).map(|k| 0.01 + 0.1 * k as f32).collect();
        let mut u: Vec<f32> = (0..n).map(|k| 0.3 + 0.15 * k as f32).collect();
        u[7] = 0.05;
        u[8] = 0.08;
        let valid: Vec<bool> = (0..n).map(|k| k != 4).collect();
        let config = UncerLossConfig::default();
        let eval = |u: &[f32]| {
            let inputs = UncerInputs { ssim: &ssim, depth: Some(&depth), u, confidence: Some(&w), valid: Some(&valid) };
            uncertainty_loss(&inputs, &config).unwrap()
        };
        let at = eval(&u);
        // Tolerance: f64 loss, u perturbed by 1e-3 in f32; 1e-4 absolute + 1e-3 relative.
        let numeric = numeric_gradient(&u, 1e-3, |u| eval(u).value);
        for (k, (num, a)) in numeric.iter().zip(&at.grad_u).enumerate() {
            let a = f64::from(*a);
            assert!((num - a).abs() < 1e-4 + 1e-3 * a.abs(), "cell {k}: analytic {a}, numeric {num}");
        }
        assert_eq!(at.grad_u[7], 0.0);
        assert_eq!(at.grad_u[4], 0.0);
        // Value by hand for one cell: S 0.5, D 1, w 1, u 0.5 → u' 0.501, R 0.7.
        let one = UncerInputs { ssim: &[0.5], depth: Some(&[1.0]), u: &[0.5], confidence: Some(&[1.0]), valid: None };
        let value = uncertainty_loss(&one, &config).unwrap().value;
        let lambda = 0.98 + 2.0 * (-0.6f64 * 0.7).exp();
        let expected = 0.7 / (0.501f64 * 0.501) + lambda * 0.501f64.ln();
        assert!((value - expected).abs() < 1e-5, "{value} vs {expected}");
        let bad = UncerInputs { ssim: &[0.5, 0.1], ..one };
        assert!(uncertainty_loss(&bad, &config).is_err());
    }

    #[test]
    fn higher_confidence_pulls_the_optimum_down() {
        // Minimise ℓ(u) for one cell by a fine scan: with w = 1 the optimum is lower than with w = 0.
        let config = UncerLossConfig::default();
        let best = |w: f32| {
            (1..2000)
                .map(|k| 0.1 + k as f32 * 0.001)
                .min_by(|a, b| {
                    let loss = |u: f32| {
                        let inputs =
                            UncerInputs { ssim: &[0.3], depth: None, u: &[u], confidence: Some(&[w]), valid: None };
                        uncertainty_loss(&inputs, &config).unwrap().value
                    };
                    loss(*a).total_cmp(&loss(*b))
                })
                .unwrap()
        };
        // Optimum u'² = 2 S / λ: λ 0.98 → 0.78, λ ≈ 0.98 + 2 e^{−0.18} → 0.44.
        assert!(best(1.0) < 0.7 * best(0.0), "{} vs {}", best(1.0), best(0.0));
    }

    #[test]
    fn regulariser_value_and_gradient() {
        // Two feature clusters (cosine within > 0.75, across < 0.75) of 5 and 4 cells, k = 4 so
        // the top-k cut matters in the larger cluster.
        let channels = 6;
        let mut features = Vec::new();
        let noise = random_batch(9, channels, 31);
        for c in 0..9 {
            let base: [f32; 6] = if c < 5 { [1.0, 0.0, 0.0, 0.0, 0.0, 0.0] } else { [0.0, 0.0, 0.0, 1.0, 0.0, 0.0] };
            features.extend(base.iter().zip(&noise[c * channels..(c + 1) * channels]).map(|(b, n)| b + 0.15 * n));
        }
        let u: Vec<f32> = (0..9).map(|k| 0.2 + 0.13 * ((k * 5) % 9) as f32).collect();
        let config = RegulariserConfig { top_k: 4, ..RegulariserConfig::default() };
        let at = variance_regulariser(&features, channels, &u, &config).unwrap();
        assert!(at.value > 0.0);
        let numeric =
            numeric_gradient(&u, 1e-3, |u| variance_regulariser(&features, channels, u, &config).unwrap().value);
        for (k, (num, a)) in numeric.iter().zip(&at.grad_u).enumerate() {
            let a = f64::from(*a);
            assert!((num - a).abs() < 1e-5 + 1e-3 * a.abs(), "cell {k}: analytic {a}, numeric {num}");
        }
        // Equal u inside each cluster: zero variance.
        let flat: Vec<f32> = (0..9).map(|k| if k < 5 { 0.4 } else { 1.3 }).collect();
        let none = variance_regulariser(&features, channels, &flat, &config).unwrap();
        assert!(none.value < 1e-10);
        assert!(variance_regulariser(&features[1..], channels, &u, &config).is_err());
    }

    #[test]
    fn regulariser_matches_a_direct_computation() {
        // Every cell similar to every other (one cluster), k ≥ N: L_reg is the population
        // variance of u (up to the ε in the count).
        let channels = 3;
        let features: Vec<f32> = (0..6).flat_map(|k| [1.0, 0.01 * k as f32, 0.0]).collect();
        let u = [0.1f32, 0.5, 0.9, 0.3, 0.7, 1.1];
        let mean = u.iter().map(|v| f64::from(*v)).sum::<f64>() / 6.0;
        let variance = u.iter().map(|v| (f64::from(*v) - mean).powi(2)).sum::<f64>() / 6.0;
        let value = variance_regulariser(&features, channels, &u, &RegulariserConfig::default()).unwrap().value;
        assert!((value - variance).abs() < 1e-6, "{value} vs {variance}");
    }
}
