//! MUNet inside the mapper: its prediction `u_map` for a keyframe, the per-pixel weights the
//! render loss takes from it, and its online training from the render residuals (docs/DESIGN.md §4.6).
//!
//! One training step, on the keyframe of the current iteration, after its render (on all of its
//! patch cells, or on a random batch of them: `MunetTrainingConfig::batch_cells`):
//!
//! 1. `L'_SSIM` between the render (after exposure, clamped to `[0, 1]`) and the observed colour,
//!    scaled by the render's opacity ([`modified_ssim`]), and the depth residual
//!    `min(|D̂ − D̃|, 5 m)` where the prior is valid, both brought to the patch grid by bilinear
//!    sampling and a 5×5 median ([`to_feature_grid`]); cells whose render opacity is below 0.9
//!    are left out (WildGS-SLAM).
//! 2. `L_uncer` with the spatially-adaptive prior `λ(w, R)`, `w` the TUA's confidence of the
//!    keyframe at patch resolution when the tracker supplied it, else `λ = λ0`
//!    ([`uncertainty_loss`]).
//! 3. `μ_reg · L_reg` over a random sample of the keyframe's cells ([`variance_regulariser`];
//!    WildGS-SLAM samples from the keyframe and its ±2 neighbours, this uses the keyframe alone
//!    so that one forward pass serves both terms).
//! 4. Backward through MUNet ([`Mlp::backward`]) and one AdamW step.
//!
//! The weights of the render loss use the `u` of the same forward pass, before this step's
//! update, and carry no gradient (detached).

use super::config::MunetTrainingConfig;
use crate::EngineError;
use crate::features::FeatureMap;
use crate::image::ImageF32;
use crate::rng::SplitMix64;
use crate::uncertainty::adamw::AdamW;
use crate::uncertainty::loss::{UncerInputs, uncertainty_loss, variance_regulariser};
use crate::uncertainty::mlp::{Mlp, MlpForward};
use crate::uncertainty::ssim::{SsimConfig, modified_ssim, to_feature_grid};
use crate::uncertainty::upsample::Resample;

/// The residual evidence of one render at patch resolution.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct PatchResiduals {
    /// `L'_SSIM` per cell.
    pub(crate) ssim: Vec<f32>,
    /// Clipped depth residual per cell; `None` without a depth prior.
    pub(crate) depth: Option<Vec<f32>>,
    /// Cells that count (render opacity high enough).
    pub(crate) valid: Vec<bool>,
}

/// One render's images at the mapping resolution, what the residuals are computed from.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RenderEvidence<'a> {
    pub(crate) width: usize,
    pub(crate) height: usize,
    /// The render after exposure, interleaved RGB.
    pub(crate) rendered: &'a [f32],
    /// The observed colour, interleaved RGB in `[0, 1]`.
    pub(crate) observed: &'a [f32],
    pub(crate) alpha: &'a [f32],
    /// Unnormalised rendered depth `Σ z α T`.
    pub(crate) depth: &'a [f32],
    /// Depth prior, 0 where invalid.
    pub(crate) depth_prior: Option<&'a [f32]>,
}

/// The residual maps of `evidence` on a `grid_width × grid_height` patch grid.
pub(crate) fn patch_residuals(
    evidence: &RenderEvidence<'_>,
    grid_width: usize,
    grid_height: usize,
    config: &MunetTrainingConfig,
) -> Result<PatchResiduals, EngineError> {
    let (w, h) = (evidence.width, evidence.height);
    let image = |data: Vec<f32>| ImageF32 { width: w as u32, height: h as u32, data };
    let clamped: Vec<f32> = evidence.rendered.iter().map(|v| v.clamp(0.0, 1.0)).collect();
    let ssim = modified_ssim(&clamped, evidence.observed, w, h, Some(evidence.alpha), &SsimConfig::default())?;
    let ssim = to_feature_grid(&ssim, grid_width, grid_height, config.median)?.data;
    let depth = match evidence.depth_prior {
        Some(prior) => {
            let residual: Vec<f32> = prior
                .iter()
                .zip(evidence.depth)
                .map(|(p, d)| if *p > 0.0 { (d - p).abs().min(config.max_depth_residual_m) } else { 0.0 })
                .collect();
            Some(to_feature_grid(&image(residual), grid_width, grid_height, config.median)?.data)
        }
        None => None,
    };
    let alpha = to_feature_grid(&image(evidence.alpha.to_vec()), grid_width, grid_height, 1)?;
    let valid = alpha.data.iter().map(|a| *a >= config.min_opacity).collect();
    Ok(PatchResiduals { ssim, depth, valid })
}

/// What one MUNet training step reports.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(crate) struct MunetStep {
    /// `L_uncer`.
    pub(crate) uncer: f64,
    /// `L_reg` (unweighted).
    pub(crate) reg: f64,
    /// Whether the optimiser stepped (false when no cell was valid or a gradient was not finite).
    pub(crate) stepped: bool,
}

/// MUNet with its optimiser.
#[derive(Debug, Clone)]
pub(crate) struct MunetTrainer {
    pub(crate) mlp: Mlp,
    pub(crate) optimizer: AdamW,
}

impl MunetTrainer {
    /// A freshly initialised MUNet (seeded) and its AdamW.
    pub(crate) fn new(config: &MunetTrainingConfig) -> Result<Self, EngineError> {
        let mlp = Mlp::munet(config.seed);
        let optimizer = AdamW::new(config.optimizer, mlp.parameter_count())?;
        Ok(Self { mlp, optimizer })
    }

    /// Steps taken so far.
    pub(crate) fn steps(&self) -> u64 {
        self.optimizer.steps()
    }

    /// One training step from the residuals of the keyframe whose features gave `forward`: on
    /// all of its cells, or on a random batch of `config.batch_cells` of them.
    pub(crate) fn train(
        &mut self,
        forward: &MlpForward,
        features: &FeatureMap,
        residuals: &PatchResiduals,
        confidence: Option<&[f32]>,
        config: &MunetTrainingConfig,
        rng: &mut SplitMix64,
    ) -> Result<MunetStep, EngineError> {
        let all = forward.len();
        let batch =
            (config.batch_cells > 0 && config.batch_cells < all).then(|| sample_cells(all, config.batch_cells, rng));
        // The batch's cells as inputs of their own; `cell_of` maps them back to the keyframe's.
        let selected = batch.as_ref().map(|batch| {
            let pick = |v: &[f32]| batch.iter().map(|&c| v[c]).collect::<Vec<f32>>();
            let residuals = PatchResiduals {
                ssim: pick(&residuals.ssim),
                depth: residuals.depth.as_deref().map(pick),
                valid: batch.iter().map(|&c| residuals.valid[c]).collect(),
            };
            (forward.select(batch), residuals, confidence.map(pick))
        });
        let (forward, residuals, confidence) = match &selected {
            Some((f, r, c)) => (f, r, c.as_deref()),
            None => (forward, residuals, confidence),
        };
        let cell_of = |c: usize| batch.as_ref().map_or(c, |b| b[c]);
        let cells = forward.len();
        if !residuals.valid.iter().any(|v| *v) {
            return Ok(MunetStep::default());
        }
        let inputs = UncerInputs {
            ssim: &residuals.ssim,
            depth: residuals.depth.as_deref(),
            u: &forward.u,
            confidence,
            valid: Some(&residuals.valid),
        };
        let uncer = uncertainty_loss(&inputs, &config.loss)?;
        let mut grad = uncer.grad_u;
        let mut reg = 0.0;
        if config.regulariser_weight > 0.0 && cells > 1 {
            let sample = sample_cells(cells, config.regulariser_cells, rng);
            let channels = features.channels;
            let mut sampled_features = Vec::with_capacity(sample.len() * channels);
            for &c in &sample {
                let cell = cell_of(c);
                sampled_features.extend_from_slice(&features.data[cell * channels..(cell + 1) * channels]);
            }
            let u: Vec<f32> = sample.iter().map(|&c| forward.u[c]).collect();
            let result = variance_regulariser(&sampled_features, channels, &u, &config.regulariser)?;
            reg = result.value;
            for (&c, g) in sample.iter().zip(&result.grad_u) {
                grad[c] += config.regulariser_weight * g;
            }
        }
        let grads = self.mlp.backward(forward, &grad)?.flatten();
        if grads.iter().any(|g| !g.is_finite()) {
            tracing::warn!("MUNet gradient not finite; step skipped");
            return Ok(MunetStep { uncer: uncer.value, reg, stepped: false });
        }
        let mut params = self.mlp.parameters();
        self.optimizer.step(&mut params, &grads)?;
        self.mlp.set_parameters(&params)?;
        Ok(MunetStep { uncer: uncer.value, reg, stepped: true })
    }
}

/// Up to `count` distinct cell indices out of `cells`, sorted (all of them when `count ≥ cells`).
fn sample_cells(cells: usize, count: usize, rng: &mut SplitMix64) -> Vec<usize> {
    let mut all: Vec<usize> = (0..cells).collect();
    if count >= cells {
        return all;
    }
    for k in 0..count {
        let j = k + (rng.next_u64() % (cells - k) as u64) as usize;
        all.swap(k, j);
    }
    all.truncate(count);
    all.sort_unstable();
    all
}

/// `u` at patch resolution brought to `width × height` pixels (bilinear, pixel centres aligned).
pub(crate) fn upsample_u(
    u: &[f32],
    features: &FeatureMap,
    width: usize,
    height: usize,
) -> Result<Vec<f32>, EngineError> {
    Resample::new(features.width, features.height, width, height)?.apply(u)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::uncertainty::loss::UncerLossConfig;
    use crate::uncertainty::mlp::MUNET_INPUT;

    /// A 12×8 patch map: left half one texture, right half another (unit features with noise).
    fn two_region_features() -> FeatureMap {
        let (w, h) = (12, 8);
        let mut rng = SplitMix64::new(41);
        let mut map = FeatureMap::zeros(w, h, MUNET_INPUT);
        for y in 0..h {
            for x in 0..w {
                let base = if x < w / 2 { 0 } else { 1 };
                let cell = map.cell_mut(x, y);
                for (k, v) in cell.iter_mut().enumerate() {
                    let signal = if k % 2 == base { 1.0 } else { 0.0 };
                    *v = signal + 0.2 * rng.normal() as f32;
                }
            }
        }
        map.normalize();
        map
    }

    #[test]
    fn munet_training_lowers_the_uncertainty_loss_and_flags_the_bad_region() {
        let features = two_region_features();
        let cells = features.width * features.height;
        // The render is poor on the right half (a distractor) and good on the left.
        let ssim: Vec<f32> = (0..cells).map(|c| if c % features.width >= 6 { 2.0 } else { 0.02 }).collect();
        let residuals = PatchResiduals { ssim, depth: None, valid: vec![true; cells] };
        let mut config = crate::map::MapperConfig::cpu().munet;
        config.optimizer.learning_rate = 1e-3;
        let mut trainer = MunetTrainer::new(&config).unwrap();
        let mut rng = SplitMix64::new(2);
        let loss_of = |mlp: &Mlp| {
            let u = mlp.forward(&features.data).unwrap();
            let inputs = UncerInputs { ssim: &residuals.ssim, depth: None, u: &u, confidence: None, valid: None };
            uncertainty_loss(&inputs, &UncerLossConfig::default()).unwrap().value
        };
        let before = loss_of(&trainer.mlp);
        for _ in 0..300 {
            let forward = trainer.mlp.forward_cached(&features.data).unwrap();
            let step = trainer.train(&forward, &features, &residuals, None, &config, &mut rng).unwrap();
            assert!(step.stepped);
        }
        let after = loss_of(&trainer.mlp);
        assert!(after < before - 0.1, "L_uncer {before} -> {after}");
        let u = trainer.mlp.forward(&features.data).unwrap();
        let mean = |right: bool| {
            let v: Vec<f32> = (0..cells).filter(|c| (c % features.width >= 6) == right).map(|c| u[c]).collect();
            v.iter().sum::<f32>() / v.len() as f32
        };
        // The optimum is u'² = 2 S / λ0: √(4/0.98) ≈ 2.0 on the right, the 0.1 floor on the left.
        assert!(mean(true) > 1.2 && mean(false) < 0.5, "u right {} left {}", mean(true), mean(false));
        assert_eq!(trainer.steps(), 300);
    }

    #[test]
    fn a_batch_step_is_the_step_on_those_cells_alone() {
        let features = two_region_features();
        let cells = features.width * features.height;
        let ssim: Vec<f32> = (0..cells).map(|c| 0.02 + (c % 7) as f32 * 0.3).collect();
        let depth: Vec<f32> = (0..cells).map(|c| (c % 5) as f32 * 0.1).collect();
        let confidence: Vec<f32> = (0..cells).map(|c| 0.2 + (c % 3) as f32 * 0.3).collect();
        let valid: Vec<bool> = (0..cells).map(|c| c % 11 != 0).collect();
        let residuals = PatchResiduals { ssim: ssim.clone(), depth: Some(depth.clone()), valid: valid.clone() };
        let mut config = crate::map::MapperConfig::cpu().munet;
        config.regulariser_weight = 0.0;
        config.batch_cells = 40;
        let mut batched = MunetTrainer::new(&config).unwrap();
        let mut alone = batched.clone();

        let mut rng = SplitMix64::new(8);
        let batch = sample_cells(cells, config.batch_cells, &mut rng.clone());
        let forward = batched.mlp.forward_cached(&features.data).unwrap();
        let step = batched.train(&forward, &features, &residuals, Some(&confidence), &config, &mut rng).unwrap();
        assert!(step.stepped);

        // The same cells as a map of their own, trained on whole.
        let mut sub = FeatureMap::zeros(batch.len(), 1, MUNET_INPUT);
        for (k, &c) in batch.iter().enumerate() {
            sub.cell_mut(k, 0).copy_from_slice(&features.data[c * MUNET_INPUT..(c + 1) * MUNET_INPUT]);
        }
        let pick = |v: &[f32]| batch.iter().map(|&c| v[c]).collect::<Vec<f32>>();
        let sub_residuals = PatchResiduals {
            ssim: pick(&ssim),
            depth: Some(pick(&depth)),
            valid: batch.iter().map(|&c| valid[c]).collect(),
        };
        let whole = MunetTrainingConfig { batch_cells: 0, ..config };
        let forward = alone.mlp.forward_cached(&sub.data).unwrap();
        let mut rng = SplitMix64::new(8);
        let step_alone =
            alone.train(&forward, &sub, &sub_residuals, Some(&pick(&confidence)), &whole, &mut rng).unwrap();
        assert!((step.uncer - step_alone.uncer).abs() < 1e-6 * step_alone.uncer.abs().max(1.0));
        for (a, b) in batched.mlp.parameters().iter().zip(alone.mlp.parameters()) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
        // And the batch is a real subset: a step on all cells moves the weights differently.
        let mut full = MunetTrainer::new(&config).unwrap();
        let forward = full.mlp.forward_cached(&features.data).unwrap();
        full.train(&forward, &features, &residuals, Some(&confidence), &whole, &mut SplitMix64::new(8)).unwrap();
        assert_ne!(full.mlp.parameters(), batched.mlp.parameters());
    }

    #[test]
    fn residual_maps_see_a_changed_region() {
        let (w, h) = (48, 32);
        let n = w * h;
        let observed: Vec<f32> = (0..3 * n).map(|k| 0.5 + 0.3 * ((k / 3 % w) as f32 * 0.7).sin()).collect();
        let mut rendered = observed.clone();
        // Replace the right third by a flat grey.
        for p in 0..n {
            if p % w >= 32 {
                rendered[3 * p..3 * p + 3].fill(0.2);
            }
        }
        let alpha = vec![1.0; n];
        let depth = vec![2.0; n];
        let prior: Vec<f32> = (0..n).map(|p| if p % w >= 32 { 1.0 } else { 2.0 }).collect();
        let evidence = RenderEvidence {
            width: w,
            height: h,
            rendered: &rendered,
            observed: &observed,
            alpha: &alpha,
            depth: &depth,
            depth_prior: Some(&prior),
        };
        let config = crate::map::MapperConfig::cpu().munet;
        let maps = patch_residuals(&evidence, 6, 4, &config).unwrap();
        let depth = maps.depth.unwrap();
        for y in 0..4 {
            assert!(
                maps.ssim[y * 6 + 5] > 10.0 * maps.ssim[y * 6].max(1e-3),
                "row {y}: {:?}",
                &maps.ssim[y * 6..y * 6 + 6]
            );
            assert!((depth[y * 6 + 5] - 1.0).abs() < 1e-5 && depth[y * 6].abs() < 1e-5);
        }
        assert!(maps.valid.iter().all(|v| *v));
    }
}
