//! The tracker's side of the dual uncertainty (docs/DESIGN.md §4.5): the MUNet snapshot, the tracking
//! uncertainty adapter (TUA) trained at every local BA call, and the per-keyframe BA confidence
//! `w = confidence(u_track)` that multiplies the flow weights of the keyframe's outgoing edges.
//!
//! MUNet is normally trained by the mapper from render residuals and handed to the tracker
//! ([`TrackUncertainty::set_munet`]); the TUA then adapts it with one small AdamW step per BA
//! call (lr 4e-7). A tracker running without a mapper has no trained MUNet to adapt, so it
//! bootstraps one: MUNet itself takes AdamW steps on the same multi-view feature consistency
//! (MFC) likelihood (DROID-W trains its uncertainty from feature consistency alone the same
//! way). [`TrackUncertaintyConfig::bootstrap`] turns that off, and [`TrackUncertainty::set_munet`]
//! stops it for good.

use super::graph::KeyframeNode;
use crate::EngineError;
use crate::features::FeatureMap;
use crate::geom::PinholeCamera;
use crate::image::ImageF32;
use crate::io::codec::{Decoder, Encoder, invalid};
use crate::uncertainty::adamw::{AdamW, AdamWConfig};
use crate::uncertainty::confidence::{ConfidenceConfig, ConfidenceRule, confidence};
use crate::uncertainty::mfc::{MfcEdge, source_nll};
use crate::uncertainty::mlp::Mlp;
use crate::uncertainty::spatial::smooth;
use crate::uncertainty::tua::{TrackingAdapter, TuaConfig, TuaInputs, TuaReport};
use crate::uncertainty::upsample::Resample;

/// MFC above which a cell's features disagree across an edge (cosine below 0.5).
const INCONSISTENT_MFC: f32 = 0.5;

/// Settings of the tracker's uncertainty.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackUncertaintyConfig {
    /// How `u_track` becomes a BA weight. Default: the SCOUT code's rule. The paper's
    /// `clamp(1/u², ε, 1)` assumes MUNet's `u` on the scale the mapper's render losses give it;
    /// the MFC likelihood the tracker trains on puts the optimum at `u = √(2·MFC) ≤ √2`, where
    /// the paper's rule never weights a pixel below ½, while the code's rule (calibrated for this
    /// very likelihood) falls from 1 to 0.01 between `u ≈ 0.8` and `0.9`. BENCHMARKS.md has both.
    pub confidence: ConfidenceConfig,
    /// The adapter (rank 8, AdamW lr 4e-7, weight decay 0.01).
    pub tua: TuaConfig,
    /// MUNet's own optimiser while no mapper provides MUNet; `None` keeps the initial MUNet.
    pub bootstrap: Option<AdamWConfig>,
    /// Bootstrap steps per BA call. 6: 2 steps left MUNet undertrained (dynamic_walk 11.3 →
    /// 7.6 mm at 12, IoU 0.44 → 0.51; BENCHMARKS.md, session 6); with the motion consensus, 6
    /// track as well as 12 (dynamic_walk / crowd / static_cam 4.3 / 1.2 / 7.4 mm against 4.1 /
    /// 1.2 / 7.2, semi-real walk2 and mix3 3.3 / 3.8 cm against 3.2 / 3.9) for a quarter less
    /// CPU per frame (session 9). Each step costs about 2 ms per source.
    pub bootstrap_steps: u32,
    /// Bootstrap steps per BA call during the first [`Self::warmup_calls`] calls: a fresh
    /// MUNet knows nothing, and the first windows are where a static camera watching people
    /// needs it most. Off by default (`warmup_calls` 0): 20 calls of 8 steps took
    /// dynamic_static_cam from 20.7 to 18.0 mm but broke dynamic_crowd (8.7 → 137 mm), whose
    /// near-total occlusion the uncertainty-weighted tracker does not reliably survive (the
    /// default itself gives 8.7, 49.7 or 271 mm with three MUNet seeds; BENCHMARKS.md).
    pub warmup_steps: u32,
    /// BA calls that take [`Self::warmup_steps`].
    pub warmup_calls: u32,
    /// The newest keyframes whose outgoing edges train the networks at a BA call (bounds the
    /// cost of a call; older keyframes keep their last confidence).
    pub train_sources: usize,
    /// Seed of MUNet's initial weights.
    pub munet_seed: u64,
    /// Skip a training call when more than this fraction of the window's valid (edge, cell)
    /// pairs is inconsistent (MFC > 0.5): the networks learn from the current pose estimate,
    /// and a window where most of the view disagrees is one where that estimate is unreliable
    /// (a person filling the view); training on it teaches the networks to trust the mover.
    /// Off by default: at 0.4 it turned dynamic_crowd's 300 mm failure into 38 mm, but it also
    /// froze training on dynamic_walk (10.1 → 22.7 mm), and with the rescaling floor
    /// (`MIN_MEAN_CONFIDENCE` in the bundle tracker) the default seed gives 8.7 mm there.
    pub max_inconsistent: Option<f32>,
    /// Motion-only tracking weights a correspondence by the confidence at both of its ends,
    /// `c_i(p) · c_t(p_it)`, the current frame's sampled where the pixel lands (DROID-W's data
    /// term divides by `u_i u_j`, `u_j` warped): a static pixel of a keyframe that a person has
    /// since walked in front of lands on the person, and only the current frame's confidence
    /// can say so. Needs the current frame's features (one extraction per frame, reused when
    /// it becomes a keyframe). Off by default: with the occlusion test and both ends in BA too
    /// it brought dynamic_crowd's worst MUNet seed from 271 to 140 mm, and cost
    /// dynamic_static_cam 12–15 mm on two seeds in three (BENCHMARKS.md, session 5).
    pub target_confidence: bool,
    /// Bundle adjustment weights its edges at both ends too, the target keyframe's confidence
    /// sampled where the source pixel's flow lands.
    pub target_confidence_in_ba: bool,
    /// Occlusion test of motion-only tracking: when the mean confidence, taken at both ends, of
    /// the correspondences measured into the current frame falls below this (a person
    /// stepping in front of the lens), the frame keeps the constant-velocity prediction and
    /// cannot become a keyframe, for at most ten frames in a row; a longer occlusion is
    /// tracked on what stays visible. The test takes the least confident source edge, and an
    /// occlusion ends only when that edge is back above 2.5 times the threshold. `None` never
    /// coasts. Default 0.15: it keeps dynamic_crowd's tracker through the frames where a person
    /// fills 96 % of the view (without it 20.6 mm at 12 bootstrap steps, and 21 / 98 / 260 mm
    /// over three MUNet seeds at 2; with it 5.7 / 6.7 / 3.8 mm); at 0.2 it also coasted through
    /// frames of dynamic_walk on one seed (15.3 mm against 7.1; BENCHMARKS.md, session 6).
    /// Needs the current frame's features (about 9 ms per frame), like
    /// [`Self::target_confidence`].
    pub occluded_below: Option<f32>,
    /// Passes of the normalised `[1, 2, 1]` smoothing applied to the networks' `u` before it
    /// is reported and turned into BA confidence ([`crate::uncertainty::spatial`]); 0 keeps the
    /// raw per-cell output. Training sees the raw output. Default 2 (the 5×5 binomial): with
    /// the classical extractor, 300 frames, it lifts the dynamic-mask IoU from 0.58 / 0.54 /
    /// 0.57 to 0.71 / 0.71 / 0.68 on dynamic_walk / dynamic_crowd / dynamic_static_cam, and
    /// ATE from 6.2 / 4.1 / 7.4 to 5.9 / 3.9 / 7.3 mm (BENCHMARKS.md, session 7).
    pub smoothing_passes: u32,
}

impl Default for TrackUncertaintyConfig {
    fn default() -> Self {
        Self {
            confidence: ConfidenceConfig { rule: ConfidenceRule::Code, ..ConfidenceConfig::default() },
            tua: TuaConfig::default(),
            bootstrap: Some(AdamWConfig { learning_rate: 1e-2, weight_decay: 1e-4, ..AdamWConfig::default() }),
            bootstrap_steps: 6,
            warmup_steps: 2,
            warmup_calls: 0,
            train_sources: 4,
            munet_seed: 0x5C07_0000_0000_0001,
            max_inconsistent: None,
            target_confidence: false,
            target_confidence_in_ba: false,
            occluded_below: Some(0.15),
            smoothing_passes: 2,
        }
    }
}

/// MUNet, the adapter and MUNet's bootstrap optimiser.
pub struct TrackUncertainty {
    config: TrackUncertaintyConfig,
    munet: Mlp,
    adapter: TrackingAdapter,
    bootstrap: Option<AdamW>,
}

/// What one training call did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrainReport {
    /// The TUA's loss before its step.
    pub tua: TuaReport,
    /// MUNet's bootstrap loss before its first step, when it ran.
    pub bootstrap_loss: Option<f64>,
    /// The window failed the consistency gate ([`TrackUncertaintyConfig::max_inconsistent`]):
    /// nothing was trained.
    pub skipped: bool,
}

impl TrackUncertainty {
    /// A fresh MUNet (seeded) and adapter.
    pub fn new(config: TrackUncertaintyConfig) -> Result<Self, EngineError> {
        let munet = Mlp::munet(config.munet_seed);
        let adapter = TrackingAdapter::new(&munet, config.tua)?;
        let bootstrap = match config.bootstrap {
            Some(optimizer) => Some(AdamW::new(optimizer, munet.parameter_count())?),
            None => None,
        };
        Ok(Self { config, munet, adapter, bootstrap })
    }

    /// The settings.
    pub fn config(&self) -> &TrackUncertaintyConfig {
        &self.config
    }

    /// The MUNet the adapter adapts.
    pub fn munet(&self) -> &Mlp {
        &self.munet
    }

    /// Channels the networks take.
    pub fn channels(&self) -> usize {
        self.munet.inputs()
    }

    /// Replaces MUNet with the mapper's (trained from render residuals); bootstrapping stops.
    pub fn set_munet(&mut self, munet: &Mlp) -> Result<(), EngineError> {
        self.adapter.set_base(munet)?;
        self.munet = munet.clone();
        self.bootstrap = None;
        Ok(())
    }

    /// One training call over a BA window: the bootstrap steps on MUNet (if on), then one TUA
    /// step on a fresh MUNet snapshot.
    pub fn train(&mut self, inputs: &TuaInputs<'_>) -> Result<TrainReport, EngineError> {
        let mut bootstrap_loss = None;
        // MFC depends on the window's poses, depths and features, not on the networks: measured
        // once for the gate, the bootstrap steps and the adapter's step.
        let edges = self.adapter.edge_errors(inputs)?;
        if let Some(limit) = self.config.max_inconsistent
            && inconsistent_fraction(&edges) > f64::from(limit)
        {
            let tua = TuaReport { loss: 0.0, sources: 0, valid_cells: 0, steps: self.adapter.steps() };
            return Ok(TrainReport { tua, bootstrap_loss: None, skipped: true });
        }
        if let Some(optimizer) = &mut self.bootstrap {
            // Counted in optimiser steps, which checkpoints keep, so a resumed session goes on
            // where it was.
            let warming = optimizer.steps() < u64::from(self.config.warmup_calls) * u64::from(self.config.warmup_steps);
            let steps = if warming { self.config.warmup_steps } else { self.config.bootstrap_steps };
            for step in 0..steps {
                let (loss, valid, gradient) = munet_nll_gradient(&self.munet, &edges, inputs)?;
                if valid == 0 {
                    break;
                }
                if step == 0 {
                    bootstrap_loss = Some(loss);
                }
                let mut params = self.munet.parameters();
                optimizer.step(&mut params, &gradient)?;
                self.munet.set_parameters(&params)?;
            }
        }
        let tua = self.adapter.train_step_on(&self.munet, inputs, &edges)?;
        Ok(TrainReport { tua, bootstrap_loss, skipped: false })
    }

    /// Writes the networks' state for a checkpoint: MUNet, the adapter's frozen base and LoRA
    /// factors, the adapter's AdamW moments and MUNet's bootstrap optimiser (when it still runs).
    pub(crate) fn encode(&self, e: &mut Encoder) {
        fn optimizer(e: &mut Encoder, o: &AdamW) {
            let (m, v) = o.moments();
            e.f64s(m);
            e.f64s(v);
            e.u64(o.steps());
        }
        e.f32s(&self.munet.parameters());
        e.f32s(&self.adapter.base().parameters());
        e.f32s(&self.adapter.lora().parameters());
        optimizer(e, self.adapter.optimizer());
        e.bool(self.bootstrap.is_some());
        if let Some(o) = &self.bootstrap {
            optimizer(e, o);
        }
    }

    /// Restores what [`Self::encode`] wrote into networks of the same shape.
    pub(crate) fn decode(&mut self, d: &mut Decoder<'_>) -> Result<(), EngineError> {
        fn optimizer(d: &mut Decoder<'_>, o: &mut AdamW) -> Result<(), EngineError> {
            let (m, v) = (d.f64s()?, d.f64s()?);
            o.restore(m, v, d.u64()?).map_err(|e| invalid(format!("uncertainty optimiser: {e}")))
        }
        let count = self.munet.parameter_count();
        self.munet.set_parameters(&d.finite_f32s(count, "MUNet parameters")?)?;
        let mut base = self.munet.clone();
        base.set_parameters(&d.finite_f32s(count, "TUA base parameters")?)?;
        self.adapter.set_base(&base)?;
        let mut lora = self.adapter.lora().clone();
        lora.set_parameters(&d.finite_f32s(lora.parameter_count(), "LoRA parameters")?)?;
        self.adapter.set_lora(lora)?;
        optimizer(d, self.adapter.optimizer_mut())?;
        if d.bool()? {
            // A session saved while bootstrapping resumes bootstrapping (its config allows it).
            match &mut self.bootstrap {
                Some(o) => optimizer(d, o)?,
                None => return Err(invalid("saved with a bootstrap optimiser this configuration lacks")),
            }
        } else {
            // The mapper had handed MUNet over: bootstrapping had stopped for good.
            self.bootstrap = None;
        }
        Ok(())
    }

    /// `u_track` of a keyframe at patch resolution: the adapted network's output, smoothed
    /// ([`TrackUncertaintyConfig::smoothing_passes`]).
    pub fn u_track(&self, patch_features: &FeatureMap) -> Result<ImageF32, EngineError> {
        Ok(smooth(&self.adapter.u_track(patch_features)?, self.config.smoothing_passes))
    }

    /// `u_track` at patch resolution and the BA confidence of every grid cell from it,
    /// upsampled to the grid.
    pub fn u_track_and_confidence(
        &self,
        patch_features: &FeatureMap,
        grid: &PinholeCamera,
    ) -> Result<(ImageF32, Vec<f32>), EngineError> {
        let u = self.u_track(patch_features)?;
        let resample =
            Resample::new(patch_features.width, patch_features.height, grid.width as usize, grid.height as usize)?;
        let w = resample.apply(&u.data)?.iter().map(|&u| confidence(u, &self.config.confidence)).collect();
        Ok((u, w))
    }
}

/// The MFC likelihood summed over the window's sources and its gradient with respect to MUNet's
/// parameters (in [`Mlp::parameters`] order); also the number of valid (edge, cell) pairs.
fn munet_nll_gradient(
    munet: &Mlp,
    edges: &[MfcEdge],
    inputs: &TuaInputs<'_>,
) -> Result<(f64, usize, Vec<f32>), EngineError> {
    let (gw, gh) = (inputs.grid_camera.width as usize, inputs.grid_camera.height as usize);
    let mut sources: Vec<usize> = edges.iter().map(|e| e.source).collect();
    sources.sort_unstable();
    sources.dedup();
    // One source's gradient does not depend on another's: computed in parallel, summed in
    // source order (the same numbers as one thread).
    let per_source = crate::parallel::map_ordered(&sources, |&source| -> Result<_, EngineError> {
        let features = inputs.patch_features[source];
        let resample = Resample::new(features.width, features.height, gw, gh)?;
        let forward = munet.forward_features(features)?;
        let u_grid = resample.apply(&forward.u)?;
        let of_source: Vec<&MfcEdge> = edges.iter().filter(|e| e.source == source).collect();
        let nll = source_nll(&of_source, &u_grid)?;
        if nll.valid == 0 {
            return Ok(None);
        }
        let grad_patch = resample.adjoint(&nll.grad_u)?;
        let grad = munet.backward(&forward, &grad_patch)?.flatten();
        Ok(Some((nll.value, nll.valid, grad)))
    });
    let mut gradient = vec![0.0f32; munet.parameter_count()];
    let (mut loss, mut valid) = (0.0, 0);
    for part in per_source {
        let Some((value, cells, grad)) = part? else { continue };
        loss += value;
        valid += cells;
        gradient.iter_mut().zip(&grad).for_each(|(g, d)| *g += d);
    }
    Ok((loss, valid, gradient))
}

/// The fraction of valid (edge, cell) pairs whose MFC says the features disagree.
fn inconsistent_fraction(edges: &[MfcEdge]) -> f64 {
    let (mut bad, mut valid) = (0usize, 0usize);
    for edge in edges {
        for (&error, &ok) in edge.error.iter().zip(&edge.valid) {
            valid += usize::from(ok);
            bad += usize::from(ok && error > INCONSISTENT_MFC);
        }
    }
    bad as f64 / valid.max(1) as f64
}

/// Whether a keyframe can take part in uncertainty training (it has both feature maps).
pub(super) fn has_features(keyframe: &KeyframeNode) -> bool {
    keyframe.features.is_some() && keyframe.patch_features.is_some()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_inconsistent_fraction_counts_valid_pairs_only() {
        let edge = |error: Vec<f32>, valid: Vec<bool>| MfcEdge { source: 0, target: 1, error, valid };
        let edges = [
            edge(vec![0.9, 0.1, 1.0, 0.6], vec![true, true, false, true]),
            edge(vec![0.2, 0.5, 0.0, 0.0], vec![true, true, false, false]),
        ];
        // Valid: 0.9, 0.1, 0.6, 0.2, 0.5; above 0.5: 0.9 and 0.6 (0.5 itself is not).
        assert!((inconsistent_fraction(&edges) - 0.4).abs() < 1e-12);
        assert_eq!(inconsistent_fraction(&[]), 0.0);
    }
}
