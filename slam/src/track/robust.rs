//! Robust weighting: Tukey biweight and Student-t kernels, with a scale from a quantile of the
//! absolute residuals (the median gives the MAD scale).
//!
//! Residuals of direct alignment are heavy-tailed (occlusions, moving objects, specularities,
//! depth holes); the Student-t kernel down-weights them smoothly and, unlike Huber, lets the
//! influence of gross outliers fall back towards zero, so a garbage patch does not drag the pose.

/// Degrees of freedom of the Student-t kernel; 5 is the value Kerl et al. (DVO) found to fit
/// RGB-D photometric residuals.
pub const STUDENT_T_DOF: f64 = 5.0;

/// Factor that turns the median absolute deviation into a standard deviation for Gaussian data.
pub const MAD_TO_SIGMA: f64 = 1.4826;

/// Robust scale `1.4826 · median(|r|)` over the finite residuals (`NaN` marks a missing one),
/// floored at `min_scale` (noise-free data would otherwise give a zero scale and infinite
/// weights). `scratch` is reused to avoid an allocation per call.
pub fn mad_scale(residuals: &[f64], scratch: &mut Vec<f64>, min_scale: f64) -> f64 {
    scratch.clear();
    scratch.extend(residuals.iter().filter(|r| r.is_finite()).map(|r| r.abs()));
    if scratch.is_empty() {
        return min_scale;
    }
    let mid = scratch.len() / 2;
    let (_, median, _) = scratch.select_nth_unstable_by(mid, f64::total_cmp);
    (MAD_TO_SIGMA * *median).max(min_scale)
}

/// Robust scale from a quantile of `|r|`: `quantile(|r|, q) / Φ⁻¹((1 + q) / 2)` over the finite
/// residuals, floored at `min_scale`. With `q = 0.5` this is the MAD scale; a lower quantile
/// reads the scale off the best-fitting part of the residuals only, so a coherent outlier region
/// (a moving object covering up to `1 − q` of the points) cannot inflate it.
pub fn quantile_scale(residuals: &[f64], scratch: &mut Vec<f64>, q: f64, min_scale: f64) -> f64 {
    scratch.clear();
    scratch.extend(residuals.iter().filter(|r| r.is_finite()).map(|r| r.abs()));
    if scratch.is_empty() {
        return min_scale;
    }
    let k = ((scratch.len() as f64 * q) as usize).min(scratch.len() - 1);
    let (_, value, _) = scratch.select_nth_unstable_by(k, f64::total_cmp);
    (*value / half_normal_quantile(q)).max(min_scale)
}

/// `Φ⁻¹((1 + q) / 2)`: the `q` quantile of `|x|` for a standard normal `x`.
fn half_normal_quantile(q: f64) -> f64 {
    // Bisection on Φ, with erf from Abramowitz–Stegun 7.1.26 (error below 1.5e-7).
    let cdf = |x: f64| {
        let t = 1.0 / (1.0 + 0.327_591_1 * x / std::f64::consts::SQRT_2);
        let poly =
            t * (0.254_829_592 + t * (-0.284_496_736 + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
        1.0 - poly * (-(x * x) / 2.0).exp()
    };
    let (mut lo, mut hi) = (0.0, 10.0);
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if cdf(mid) < q { lo = mid } else { hi = mid }
    }
    0.5 * (lo + hi)
}

/// Tukey biweight IRLS weight of a residual already divided by its scale: `(1 − (r/c)²)²` inside
/// `c`, zero outside, so residuals beyond `c` scales have no influence at all.
#[inline]
pub fn tukey_weight(normalized: f64, c: f64) -> f64 {
    let u = normalized / c;
    if u.abs() >= 1.0 { 0.0 } else { (1.0 - u * u).powi(2) }
}

/// Student-t IRLS weight of a residual already divided by its scale.
#[inline]
pub fn student_t_weight(normalized: f64) -> f64 {
    (STUDENT_T_DOF + 1.0) / (STUDENT_T_DOF + normalized * normalized)
}

/// Student-t cost (negative log-likelihood up to a constant) of a normalised residual; its
/// derivative divided by the residual is [`student_t_weight`].
#[inline]
pub fn student_t_cost(normalized: f64) -> f64 {
    0.5 * (STUDENT_T_DOF + 1.0) * (normalized * normalized / STUDENT_T_DOF).ln_1p()
}

#[cfg(test)]
mod tests {
    use approx::assert_relative_eq;

    use super::*;

    #[test]
    fn mad_scale_is_robust_and_floored() {
        let mut scratch = Vec::new();
        let residuals = [0.1, -0.2, 0.15, -0.1, 100.0];
        assert_relative_eq!(mad_scale(&residuals, &mut scratch, 0.0), MAD_TO_SIGMA * 0.15);
        assert_eq!(mad_scale(&[0.0; 4], &mut scratch, 1e-3), 1e-3);
        assert_eq!(mad_scale(&[], &mut scratch, 1e-3), 1e-3);
        assert_relative_eq!(mad_scale(&[f64::NAN, 0.2, -0.2, f64::NAN], &mut scratch, 0.0), MAD_TO_SIGMA * 0.2);
    }

    #[test]
    fn weight_is_the_cost_derivative_over_the_residual() {
        for r in [0.0, 0.3, 1.0, 4.0, 30.0] {
            let h = 1e-6;
            let derivative = (student_t_cost(r + h) - student_t_cost(r - h)) / (2.0 * h);
            if r > 0.0 {
                assert_relative_eq!(derivative / r, student_t_weight(r), max_relative = 1e-5);
            }
        }
        assert!(student_t_weight(30.0) * 30.0 < student_t_weight(3.0) * 3.0, "influence redescends");
    }
}
