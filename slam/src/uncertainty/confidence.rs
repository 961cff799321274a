//! Bundle-adjustment confidence `w` from the tracking uncertainty `u`: `w` multiplies the flow
//! weights (divides the flow covariance) of every edge leaving the keyframe.
//!
//! Two rules, selectable:
//! - [`ConfidenceRule::Paper`] (default): `w = clamp(1/u², ε, 1)` (SCOUT-SLAM, eq. 6), `ε`
//!   configurable, default 1e-3;
//! - [`ConfidenceRule::Code`]: the SCOUT code's sharper map,
//!   `w = clamp(0.5 / (clamp(45u − 35.5, min 0.1)² + 1e-6), 0.01, 1)`: `u ≤ 0.8` gives 1 and
//!   `u ≥ 1.1` gives 0.01, so only clearly uncertain cells lose weight.

use crate::image::ImageF32;

/// Default lower clamp `ε` of the paper's rule.
pub const DEFAULT_EPSILON: f32 = 1e-3;

/// Which map from `u` to `w` (configs spell it `paper` or `code`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ConfidenceRule {
    /// `clamp(1/u², ε, 1)`.
    #[default]
    Paper,
    /// `clamp(0.5 / (clamp(45u − 35.5, min 0.1)² + 1e-6), 0.01, 1)`.
    Code,
}

/// How confidence is computed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConfidenceConfig {
    /// The rule. Default [`ConfidenceRule::Paper`].
    pub rule: ConfidenceRule,
    /// `ε` of the paper's rule (ignored by the code's rule). Default [`DEFAULT_EPSILON`].
    pub epsilon: f32,
}

impl Default for ConfidenceConfig {
    fn default() -> Self {
        Self { rule: ConfidenceRule::Paper, epsilon: DEFAULT_EPSILON }
    }
}

/// The code rule's slope, offset, floor of the scaled uncertainty, numerator and lowest weight.
const CODE_SLOPE: f32 = 45.0;
const CODE_OFFSET: f32 = 35.5;
const CODE_MIN_SCALED: f32 = 0.1;
const CODE_NUMERATOR: f32 = 0.5;
const CODE_MIN_WEIGHT: f32 = 0.01;
/// The code's guard against division by zero (it cannot trigger after the 0.1 floor).
const CODE_GUARD: f32 = 1e-6;

/// The confidence of one cell. A non-finite or non-positive `u` (no estimate) gets the lowest
/// confidence of the rule rather than NaN.
pub fn confidence(u: f32, config: &ConfidenceConfig) -> f32 {
    match config.rule {
        ConfidenceRule::Paper => {
            let floor = config.epsilon.clamp(0.0, 1.0);
            if !(u > 0.0 && u.is_finite()) {
                return floor;
            }
            (1.0 / (u * u)).clamp(floor, 1.0)
        }
        ConfidenceRule::Code => {
            if !u.is_finite() {
                return CODE_MIN_WEIGHT;
            }
            let scaled = (CODE_SLOPE * u - CODE_OFFSET).max(CODE_MIN_SCALED);
            (CODE_NUMERATOR / (scaled * scaled + CODE_GUARD)).clamp(CODE_MIN_WEIGHT, 1.0)
        }
    }
}

/// [`confidence`] of every cell of an uncertainty map.
pub fn confidence_map(u: &ImageF32, config: &ConfidenceConfig) -> ImageF32 {
    ImageF32 { width: u.width, height: u.height, data: u.data.iter().map(|&u| confidence(u, config)).collect() }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_rule_is_inverse_square_clamped() {
        let config = ConfidenceConfig::default();
        assert_eq!(confidence(0.5, &config), 1.0);
        assert!((confidence(2.0, &config) - 0.25).abs() < 1e-7);
        assert_eq!(confidence(100.0, &config), 1e-3);
        assert_eq!(confidence(f32::NAN, &config), 1e-3);
        assert_eq!(confidence(0.0, &config), 1e-3);
        let loose = ConfidenceConfig { epsilon: 0.1, ..config };
        assert_eq!(confidence(10.0, &loose), 0.1);
    }

    #[test]
    fn code_rule_matches_its_formula() {
        let config = ConfidenceConfig { rule: ConfidenceRule::Code, ..ConfidenceConfig::default() };
        // u = 0.7: 45·0.7 − 35.5 = −4 → 0.1 → 0.5/(0.01 + 1e-6) ≈ 50 → 1.
        assert_eq!(confidence(0.7, &config), 1.0);
        // u = 0.81: 0.95 → 0.5/0.9025 ≈ 0.554.
        assert!((confidence(0.81, &config) - 0.5 / (0.95f32 * 0.95 + 1e-6)).abs() < 1e-4);
        assert_eq!(confidence(1.2, &config), 0.01);
        let map = confidence_map(&ImageF32 { width: 2, height: 1, data: vec![0.7, 1.2] }, &config);
        assert_eq!(map.data, vec![1.0, 0.01]);
    }
}
