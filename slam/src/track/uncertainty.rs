//! The tracker's side of the dual uncertainty (DESIGN §4.5): the MUNet snapshot, the tracking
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
use crate::uncertainty::tua::{TrackingAdapter, TuaConfig, TuaInputs, TuaReport};
use crate::uncertainty::upsample::Resample;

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
    /// Bootstrap steps per BA call.
    pub bootstrap_steps: u32,
    /// The newest keyframes whose outgoing edges train the networks at a BA call (bounds the
    /// cost of a call; older keyframes keep their last confidence).
    pub train_sources: usize,
    /// Seed of MUNet's initial weights.
    pub munet_seed: u64,
}

impl Default for TrackUncertaintyConfig {
    fn default() -> Self {
        Self {
            confidence: ConfidenceConfig { rule: ConfidenceRule::Code, ..ConfidenceConfig::default() },
            tua: TuaConfig::default(),
            bootstrap: Some(AdamWConfig { learning_rate: 1e-2, weight_decay: 1e-4, ..AdamWConfig::default() }),
            bootstrap_steps: 2,
            train_sources: 4,
            munet_seed: 0x5C07_0000_0000_0001,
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
        if let Some(optimizer) = &mut self.bootstrap {
            let edges = self.adapter.edge_errors(inputs)?;
            for step in 0..self.config.bootstrap_steps {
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
        let tua = self.adapter.train_step(&self.munet, inputs)?;
        Ok(TrainReport { tua, bootstrap_loss })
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

    /// `u_track` of a keyframe at patch resolution.
    pub fn u_track(&self, patch_features: &FeatureMap) -> Result<ImageF32, EngineError> {
        self.adapter.u_track(patch_features)
    }

    /// `u_track` at patch resolution and the BA confidence of every grid cell from it,
    /// upsampled to the grid.
    pub fn u_track_and_confidence(
        &self,
        patch_features: &FeatureMap,
        grid: &PinholeCamera,
    ) -> Result<(ImageF32, Vec<f32>), EngineError> {
        let u = self.adapter.u_track(patch_features)?;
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
    let mut gradient = vec![0.0f32; munet.parameter_count()];
    let (mut loss, mut valid) = (0.0, 0);
    for source in sources {
        let features = inputs.patch_features[source];
        let resample = Resample::new(features.width, features.height, gw, gh)?;
        let forward = munet.forward_cached(&features.data)?;
        let u_grid = resample.apply(&forward.u)?;
        let of_source: Vec<&MfcEdge> = edges.iter().filter(|e| e.source == source).collect();
        let nll = source_nll(&of_source, &u_grid)?;
        if nll.valid == 0 {
            continue;
        }
        loss += nll.value;
        valid += nll.valid;
        let grad_patch = resample.adjoint(&nll.grad_u)?;
        let grad = munet.backward(&forward, &grad_patch)?.flatten();
        gradient.iter_mut().zip(&grad).for_each(|(g, d)| *g += d);
    }
    Ok((loss, valid, gradient))
}

/// Whether a keyframe can take part in uncertainty training (it has both feature maps).
pub(super) fn has_features(keyframe: &KeyframeNode) -> bool {
    keyframe.features.is_some() && keyframe.patch_features.is_some()
}
