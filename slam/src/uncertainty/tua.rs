//! The tracking uncertainty adapter (TUA): a rank-8 LoRA over a frozen snapshot of MUNet,
//! trained by one AdamW step per local bundle-adjustment call on the MFC negative
//! log-likelihood of the BA window.
//!
//! One [`TrackingAdapter::train_step`]:
//! 1. takes a fresh snapshot of the mapper's current MUNet as the frozen base (the adapter's
//!    `A`, `B` and optimiser state persist across calls);
//! 2. computes the MFC map of every edge `(i, j)` with the BA's current poses and inverse depths
//!    ([`super::mfc::edge_mfc`]);
//! 3. for each distinct source keyframe, runs the adapted network on its patch features,
//!    upsamples `u` bilinearly to the BA grid ([`Resample`]), evaluates the source's NLL
//!    ([`super::mfc::source_nll`]), and backpropagates through the upsampling (its adjoint) and
//!    the network to `A` and `B`;
//! 4. sums the losses and gradients over the sources and takes one AdamW step (lr 4e-7, weight
//!    decay 0.01 by default).
//!
//! Global BA does not call it. [`TrackingAdapter::u_track`] gives `u_track` at patch resolution,
//! [`TrackingAdapter::u_track_grid`] the upsampled map the BA confidence is computed from. Until
//! the first step, `B = 0` and `u_track` equals the snapshot MUNet's `u`.
//!
//! The SCOUT code evaluates the adapter on features already resized to the grid (3,072 cells),
//! not at patch resolution; here `u` lives where MUNet's does (972 cells) and is upsampled, so
//! the tracker and the mapper see the same resolution of the same network.

use nalgebra::Isometry3;

use super::adamw::{AdamW, AdamWConfig};
use super::lora::{DEFAULT_RANK, Lora};
use super::mfc::{MfcConfig, MfcEdge, MfcFrame, edge_mfc, source_nll};
use super::mlp::Mlp;
use super::upsample::Resample;
use crate::EngineError;
use crate::features::FeatureMap;
use crate::geom::PinholeCamera;
use crate::image::ImageF32;

/// Default seed of the adapter's `A` initialisation.
pub const DEFAULT_SEED: u64 = 0x7ac0_5eed_0000_0008;

/// Settings of the TUA.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TuaConfig {
    /// LoRA rank. Default [`DEFAULT_RANK`].
    pub rank: usize,
    /// The optimiser. Default [`AdamWConfig::default`] (lr 4e-7, weight decay 0.01).
    pub optimizer: AdamWConfig,
    /// MFC settings. Default [`MfcConfig::default`].
    pub mfc: MfcConfig,
    /// Seed of `A`. Default [`DEFAULT_SEED`].
    pub seed: u64,
}

impl Default for TuaConfig {
    fn default() -> Self {
        Self { rank: DEFAULT_RANK, optimizer: AdamWConfig::default(), mfc: MfcConfig::default(), seed: DEFAULT_SEED }
    }
}

/// One BA window as the TUA sees it. Every per-keyframe slice has one entry per keyframe of the
/// window, in the numbering `edges` uses.
#[derive(Debug, Clone, Copy)]
pub struct TuaInputs<'a> {
    /// Intrinsics at the BA grid resolution (`width × height` is the grid).
    pub grid_camera: &'a PinholeCamera,
    /// Keyframe poses, camera from world (as in `BaProblem`).
    pub camera_from_world: &'a [Isometry3<f64>],
    /// Keyframe inverse depths on the grid (1/m, row-major).
    pub inverse_depth: &'a [Vec<f32>],
    /// Keyframe features at patch resolution (MUNet's input).
    pub patch_features: &'a [&'a FeatureMap],
    /// Keyframe features resized to the grid (MFC's input).
    pub grid_features: &'a [&'a FeatureMap],
    /// Edges `(source, target)` of the window.
    pub edges: &'a [(usize, usize)],
}

/// What one loss evaluation or training step saw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TuaReport {
    /// `Σ_i L_i` before the step.
    pub loss: f64,
    /// Distinct source keyframes.
    pub sources: usize,
    /// Valid (edge, cell) pairs over all edges.
    pub valid_cells: usize,
    /// AdamW steps taken so far (after this one).
    pub steps: u64,
}

/// The adapter: LoRA factors, their optimiser state and the current frozen base.
#[derive(Debug, Clone)]
pub struct TrackingAdapter {
    config: TuaConfig,
    base: Mlp,
    lora: Lora,
    optimizer: AdamW,
}

impl TrackingAdapter {
    /// A fresh adapter (`B = 0`) over a snapshot of `munet`.
    pub fn new(munet: &Mlp, config: TuaConfig) -> Result<Self, EngineError> {
        let lora = Lora::new(munet, config.rank, config.seed)?;
        let optimizer = AdamW::new(config.optimizer, lora.parameter_count())?;
        Ok(Self { config, base: munet.clone(), lora, optimizer })
    }

    /// The settings.
    pub fn config(&self) -> &TuaConfig {
        &self.config
    }

    /// The frozen base (the MUNet snapshot of the last step).
    pub fn base(&self) -> &Mlp {
        &self.base
    }

    /// The LoRA factors.
    pub fn lora(&self) -> &Lora {
        &self.lora
    }

    /// Replaces the LoRA factors (e.g. from a checkpoint); the optimiser state is kept.
    pub fn set_lora(&mut self, lora: Lora) -> Result<(), EngineError> {
        lora.check_compatible(&self.base)?;
        if lora.parameter_count() != self.lora.parameter_count() {
            return Err(EngineError::InvalidInput("LoRA of a different rank".into()));
        }
        self.lora = lora;
        Ok(())
    }

    /// The LoRA factors' optimiser (its moments go into checkpoints).
    pub fn optimizer(&self) -> &AdamW {
        &self.optimizer
    }

    /// Mutable access to the optimiser, to restore its state from a checkpoint.
    pub fn optimizer_mut(&mut self) -> &mut AdamW {
        &mut self.optimizer
    }

    /// Replaces the frozen base with a snapshot of `munet`.
    pub fn set_base(&mut self, munet: &Mlp) -> Result<(), EngineError> {
        self.lora.check_compatible(munet)?;
        self.base = munet.clone();
        Ok(())
    }

    /// AdamW steps taken.
    pub fn steps(&self) -> u64 {
        self.optimizer.steps()
    }

    /// Whether at least one step was taken (before that, callers use MUNet's own `u`).
    pub fn is_trained(&self) -> bool {
        self.steps() > 0
    }

    /// `u_track` at the patch resolution of `patch_features`.
    pub fn u_track(&self, patch_features: &FeatureMap) -> Result<ImageF32, EngineError> {
        self.check_features(patch_features, "patch features")?;
        let u = self.lora.forward_features(&self.base, patch_features)?.forward.u;
        Ok(ImageF32 { width: patch_features.width as u32, height: patch_features.height as u32, data: u })
    }

    /// `u_track` upsampled bilinearly to a `grid_width × grid_height` grid.
    pub fn u_track_grid(
        &self,
        patch_features: &FeatureMap,
        grid_width: usize,
        grid_height: usize,
    ) -> Result<ImageF32, EngineError> {
        let patch = self.u_track(patch_features)?;
        let resample = Resample::new(patch_features.width, patch_features.height, grid_width, grid_height)?;
        Ok(ImageF32 { width: grid_width as u32, height: grid_height as u32, data: resample.apply(&patch.data)? })
    }

    fn check_features(&self, features: &FeatureMap, what: &str) -> Result<(), EngineError> {
        if features.channels != self.base.inputs()
            || features.data.len() != features.width * features.height * features.channels
        {
            return Err(EngineError::InvalidInput(format!(
                "{what}: {} channels ({} values for {}x{}), the network takes {}",
                features.channels,
                features.data.len(),
                features.width,
                features.height,
                self.base.inputs()
            )));
        }
        Ok(())
    }

    /// The MFC map of every edge of the window.
    pub fn edge_errors(&self, inputs: &TuaInputs<'_>) -> Result<Vec<MfcEdge>, EngineError> {
        validate(inputs)?;
        let frame = |k: usize| MfcFrame {
            grid_features: inputs.grid_features[k],
            camera_from_world: &inputs.camera_from_world[k],
            inverse_depth: &inputs.inverse_depth[k],
        };
        // One edge's MFC does not depend on another's.
        crate::parallel::map_ordered(inputs.edges, |&(i, j)| {
            edge_mfc(inputs.grid_camera, (i, j), &frame(i), &frame(j), &self.config.mfc)
        })
        .into_iter()
        .collect()
    }

    /// The loss `Σ_i L_i` of the window under the current adapter and base, and its gradient
    /// with respect to the LoRA parameters (in [`Lora::parameters`] order).
    pub fn loss_and_gradient(&self, inputs: &TuaInputs<'_>) -> Result<(TuaReport, Vec<f32>), EngineError> {
        let edges = self.edge_errors(inputs)?;
        self.loss_and_gradient_on(inputs, &edges)
    }

    /// [`Self::loss_and_gradient`] with the window's MFC already measured
    /// ([`Self::edge_errors`] of the same inputs): MFC does not depend on the networks.
    pub fn loss_and_gradient_on(
        &self,
        inputs: &TuaInputs<'_>,
        edges: &[MfcEdge],
    ) -> Result<(TuaReport, Vec<f32>), EngineError> {
        let mut sources: Vec<usize> = edges.iter().map(|e| e.source).collect();
        sources.sort_unstable();
        sources.dedup();
        let (gw, gh) = (inputs.grid_camera.width as usize, inputs.grid_camera.height as usize);
        // Sources are independent: their gradients are computed in parallel and summed in
        // source order, the same numbers as one thread.
        let per_source = crate::parallel::map_ordered(&sources, |&source| -> Result<_, EngineError> {
            let features = inputs.patch_features[source];
            self.check_features(features, "patch features")?;
            let resample = Resample::new(features.width, features.height, gw, gh)?;
            let forward = self.lora.forward_features(&self.base, features)?;
            let u_grid = resample.apply(forward.u())?;
            let of_source: Vec<&MfcEdge> = edges.iter().filter(|e| e.source == source).collect();
            let nll = source_nll(&of_source, &u_grid)?;
            if nll.valid == 0 {
                return Ok((nll.value, 0, None));
            }
            let grad_patch = resample.adjoint(&nll.grad_u)?;
            Ok((nll.value, nll.valid, Some(self.lora.backward(&forward, &grad_patch)?)))
        });
        let mut loss = 0.0f64;
        let mut valid_cells = 0usize;
        let mut gradient = vec![0.0f32; self.lora.parameter_count()];
        for part in per_source {
            let (value, cells, grad) = part?;
            loss += value;
            valid_cells += cells;
            if let Some(grad) = grad {
                gradient.iter_mut().zip(&grad).for_each(|(g, d)| *g += d);
            }
        }
        let report = TuaReport { loss, sources: sources.len(), valid_cells, steps: self.steps() };
        Ok((report, gradient))
    }

    /// One training step on the window (see the module documentation); returns the loss before
    /// the step. Without any valid (edge, cell) pair nothing is updated (the base is still
    /// refreshed).
    pub fn train_step(&mut self, munet: &Mlp, inputs: &TuaInputs<'_>) -> Result<TuaReport, EngineError> {
        let edges = self.edge_errors(inputs)?;
        self.train_step_on(munet, inputs, &edges)
    }

    /// [`Self::train_step`] with the window's MFC already measured ([`Self::edge_errors`]).
    pub fn train_step_on(
        &mut self,
        munet: &Mlp,
        inputs: &TuaInputs<'_>,
        edges: &[MfcEdge],
    ) -> Result<TuaReport, EngineError> {
        self.set_base(munet)?;
        let (mut report, gradient) = self.loss_and_gradient_on(inputs, edges)?;
        if report.valid_cells > 0 {
            let mut params = self.lora.parameters();
            self.optimizer.step(&mut params, &gradient)?;
            self.lora.set_parameters(&params)?;
        }
        report.steps = self.steps();
        Ok(report)
    }
}

/// Checks the window's slices agree with each other and with the edges.
fn validate(inputs: &TuaInputs<'_>) -> Result<(), EngineError> {
    let keyframes = inputs.camera_from_world.len();
    let lengths = [inputs.inverse_depth.len(), inputs.patch_features.len(), inputs.grid_features.len()];
    if lengths.iter().any(|&l| l != keyframes) {
        return Err(EngineError::InvalidInput(format!(
            "TUA window: {keyframes} poses but {lengths:?} inverse-depth / patch / grid maps"
        )));
    }
    if let Some(&(i, j)) = inputs.edges.iter().find(|&&(i, j)| i >= keyframes || j >= keyframes || i == j) {
        return Err(EngineError::InvalidInput(format!(
            "TUA edge {i} -> {j} is not between two distinct of {keyframes} keyframes"
        )));
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;
    use crate::uncertainty::mfc::tests::{moving_object_pair, object_cell, pair_features};
    use crate::uncertainty::mlp::tests::random_batch;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn fresh_adapter_reproduces_munet() {
        let munet = Mlp::munet(1);
        let adapter = TrackingAdapter::new(&munet, TuaConfig::default()).unwrap();
        assert_eq!(adapter.lora().parameter_count(), 5128);
        assert!(!adapter.is_trained());
        let map = FeatureMap::new(6, 4, 384, random_batch(24, 384, 2));
        assert_eq!(adapter.u_track(&map).unwrap(), munet.predict(&map).unwrap());
        let grid = adapter.u_track_grid(&map, 12, 8).unwrap();
        assert_eq!((grid.width, grid.height), (12, 8));
        let bad = FeatureMap::new(2, 1, 3, vec![0.0; 6]);
        assert!(adapter.u_track(&bad).is_err());
    }

    /// A tiny two-keyframe window with random unit features (8 channels), 4×3 patches and an
    /// 8×6 grid, the second camera translated and rotated slightly.
    struct TinyWindow {
        camera: PinholeCamera,
        poses: Vec<Isometry3<f64>>,
        depth: Vec<Vec<f32>>,
        patch: Vec<FeatureMap>,
        grid: Vec<FeatureMap>,
    }

    fn tiny_window() -> TinyWindow {
        let camera = PinholeCamera::new(6.0, 6.0, 3.5, 2.5, 8, 6).unwrap();
        let poses = vec![
            Isometry3::identity(),
            Isometry3::from_parts(
                Translation3::new(0.05, -0.02, 0.01),
                UnitQuaternion::from_euler_angles(0.01, 0.02, 0.0),
            ),
        ];
        let mut rng = SplitMix64::new(77);
        let depth = (0..2).map(|_| (0..48).map(|_| rng.uniform(0.4, 0.6) as f32).collect()).collect();
        let patch: Vec<FeatureMap> = (0..2)
            .map(|k| {
                let mut map = FeatureMap::new(4, 3, 8, random_batch(12, 8, 100 + k));
                map.normalize();
                map
            })
            .collect();
        let grid = patch.iter().map(|p| p.resized(8, 6)).collect();
        TinyWindow { camera, poses, depth, patch, grid }
    }

    #[test]
    fn window_gradient_matches_central_differences() {
        // The whole chain: LoRA network → bilinear upsampling → MFC NLL, two edges. A small MLP
        // (8 → 6 → 5 → 1) and B set to random values so every factor has a gradient. f32
        // parameters, f64 loss, step 1e-3 (1e-2 lets a ReLU input cross zero); tolerance 5e-4
        // absolute + 2e-3 relative (measured worst error 1.7e-4).
        let munet = Mlp::new([8, 6, 5, 1], 3).unwrap();
        let config = TuaConfig { rank: 2, ..TuaConfig::default() };
        let mut adapter = TrackingAdapter::new(&munet, config).unwrap();
        let mut rng = SplitMix64::new(5);
        let mut lora = adapter.lora().clone();
        let params: Vec<f32> =
            lora.parameters().iter().map(|&v| if v == 0.0 { rng.uniform(-0.3, 0.3) as f32 } else { v }).collect();
        lora.set_parameters(&params).unwrap();
        adapter.set_lora(lora.clone()).unwrap();
        let w = tiny_window();
        let patch: Vec<&FeatureMap> = w.patch.iter().collect();
        let grid: Vec<&FeatureMap> = w.grid.iter().collect();
        let edges = [(0, 1), (1, 0)];
        let inputs = TuaInputs {
            grid_camera: &w.camera,
            camera_from_world: &w.poses,
            inverse_depth: &w.depth,
            patch_features: &patch,
            grid_features: &grid,
            edges: &edges,
        };
        let (report, analytic) = adapter.loss_and_gradient(&inputs).unwrap();
        assert_eq!(report.sources, 2);
        assert!(report.valid_cells > 40, "{}", report.valid_cells);
        let h = 1e-3f32;
        for k in 0..params.len() {
            let mut probe = lora.clone();
            let mut shifted = params.clone();
            shifted[k] = params[k] + h;
            probe.set_parameters(&shifted).unwrap();
            adapter.set_lora(probe.clone()).unwrap();
            let lp = adapter.loss_and_gradient(&inputs).unwrap().0.loss;
            shifted[k] = params[k] - h;
            probe.set_parameters(&shifted).unwrap();
            adapter.set_lora(probe).unwrap();
            let lm = adapter.loss_and_gradient(&inputs).unwrap().0.loss;
            let numeric = (lp - lm) / (2.0 * f64::from(h));
            let a = f64::from(analytic[k]);
            assert!((numeric - a).abs() < 5e-4 + 2e-3 * a.abs(), "parameter {k}: analytic {a}, numeric {numeric}");
        }
    }

    #[test]
    fn bad_windows_are_refused() {
        let munet = Mlp::new([8, 6, 5, 1], 3).unwrap();
        let mut adapter = TrackingAdapter::new(&munet, TuaConfig { rank: 2, ..TuaConfig::default() }).unwrap();
        let w = tiny_window();
        let patch: Vec<&FeatureMap> = w.patch.iter().collect();
        let grid: Vec<&FeatureMap> = w.grid.iter().collect();
        let base = TuaInputs {
            grid_camera: &w.camera,
            camera_from_world: &w.poses,
            inverse_depth: &w.depth,
            patch_features: &patch,
            grid_features: &grid,
            edges: &[(0, 0)],
        };
        assert!(adapter.train_step(&munet, &base).is_err());
        assert!(adapter.train_step(&munet, &TuaInputs { edges: &[(0, 2)], ..base }).is_err());
        assert!(
            adapter.train_step(&munet, &TuaInputs { patch_features: &patch[..1], edges: &[(0, 1)], ..base }).is_err()
        );
        let other = Mlp::new([9, 6, 5, 1], 3).unwrap();
        assert!(adapter.train_step(&other, &TuaInputs { edges: &[(0, 1)], ..base }).is_err());
        assert_eq!(adapter.steps(), 0);
        let report = adapter.train_step(&munet, &TuaInputs { edges: &[(0, 1)], ..base }).unwrap();
        assert_eq!(report.steps, 1);
    }

    /// Mean `u_track` of frame 0's patch cells on the object and clearly off it.
    fn object_and_static_u(
        adapter: &TrackingAdapter,
        patch: &FeatureMap,
        pair: &crate::uncertainty::mfc::tests::MovingObjectPair,
    ) -> (f32, f32) {
        let u = adapter.u_track(patch).unwrap();
        let (w, h) = (pair.camera.width as f32, pair.camera.height as f32);
        let (mut object, mut background) = (vec![], vec![]);
        for y in 0..patch.height {
            for x in 0..patch.width {
                let px = (x as f32 + 0.5) * w / patch.width as f32 - 0.5;
                let py = (y as f32 + 0.5) * h / patch.height as f32 - 0.5;
                match object_cell(pair, px, py, 10.0) {
                    Some(true) => object.push(u.at(x, y)),
                    Some(false) => background.push(u.at(x, y)),
                    None => {}
                }
            }
        }
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
        (mean(&object), mean(&background))
    }

    #[test]
    fn training_raises_u_on_the_moving_object_relative_to_the_background() {
        // The synthetic pair with the true poses and depth; a higher learning rate than the
        // tracker's 4e-7 so a few hundred steps show the trend the tracker accumulates slowly.
        let pair = moving_object_pair(256, 192);
        let (patch, grid, grid_camera) = pair_features(&pair);
        let cells = (grid_camera.width * grid_camera.height) as usize;
        let depth = vec![vec![(1.0 / pair.depth_m) as f32; cells]; 2];
        let poses = pair.camera_from_world.to_vec();
        let patch_refs: Vec<&FeatureMap> = patch.iter().collect();
        let grid_refs: Vec<&FeatureMap> = grid.iter().collect();
        let edges = [(0, 1), (1, 0)];
        let inputs = TuaInputs {
            grid_camera: &grid_camera,
            camera_from_world: &poses,
            inverse_depth: &depth,
            patch_features: &patch_refs,
            grid_features: &grid_refs,
            edges: &edges,
        };
        let munet = Mlp::munet(9);
        let optimizer = AdamWConfig { learning_rate: 2e-3, ..AdamWConfig::default() };
        let mut adapter = TrackingAdapter::new(&munet, TuaConfig { optimizer, ..TuaConfig::default() }).unwrap();
        let (object0, static0) = object_and_static_u(&adapter, &patch[0], &pair);
        let first = adapter.train_step(&munet, &inputs).unwrap();
        let mut last = first;
        for _ in 0..150 {
            last = adapter.train_step(&munet, &inputs).unwrap();
        }
        let (object1, static1) = object_and_static_u(&adapter, &patch[0], &pair);
        // Measured: before, object 0.75 / background 0.70; after 150 steps 0.92 / 0.25, loss
        // 0.30 → −1.05.
        assert!(last.loss < first.loss, "loss {} -> {}", first.loss, last.loss);
        assert!(object1 / static1 > 1.5 * (object0 / static0), "ratio {} -> {}", object0 / static0, object1 / static1);
        assert!(object1 > 2.0 * static1, "object {object1}, static {static1}");
    }

    /// Timing of one training step at the default size (384×512 input: 27×36 patches, 48×64
    /// grid) for 2 source keyframes with 4 edges each; meaningful in release:
    /// `cargo test --release -p scout-slam --lib tua_timing -- --ignored --nocapture`.
    #[test]
    #[ignore = "timing, run by hand in release"]
    fn tua_timing() {
        let mut rng = SplitMix64::new(3);
        let keyframes = 5;
        let patch: Vec<FeatureMap> = (0..keyframes)
            .map(|k| {
                let mut map = FeatureMap::new(36, 27, 384, random_batch(972, 384, 10 + k));
                map.normalize();
                map
            })
            .collect();
        let grid: Vec<FeatureMap> = patch.iter().map(|p| p.resized(64, 48)).collect();
        let camera = PinholeCamera::new(517.3 / 8.0 * 0.8, 516.5 / 8.0 * 0.8, 31.5, 23.5, 64, 48).unwrap();
        let poses: Vec<Isometry3<f64>> =
            (0..keyframes).map(|k| Isometry3::translation(0.01 * k as f64, 0.0, 0.0)).collect();
        let depth: Vec<Vec<f32>> =
            (0..keyframes).map(|_| (0..3072).map(|_| rng.uniform(0.3, 1.0) as f32).collect()).collect();
        let patch_refs: Vec<&FeatureMap> = patch.iter().collect();
        let grid_refs: Vec<&FeatureMap> = grid.iter().collect();
        let munet = Mlp::munet(1);
        let mut adapter = TrackingAdapter::new(&munet, TuaConfig::default()).unwrap();
        for (label, edges) in [
            ("2 sources x 4 edges", vec![(0, 1), (0, 2), (0, 3), (0, 4), (1, 0), (1, 2), (1, 3), (1, 4)]),
            ("2 sources x 1 edge", vec![(0, 1), (1, 0)]),
            (
                "5 sources x 4 edges",
                (0..5).flat_map(|i| (0..5).filter(move |&j| j != i).map(move |j| (i, j))).collect(),
            ),
        ] {
            let inputs = TuaInputs {
                grid_camera: &camera,
                camera_from_world: &poses,
                inverse_depth: &depth,
                patch_features: &patch_refs,
                grid_features: &grid_refs,
                edges: &edges,
            };
            adapter.train_step(&munet, &inputs).unwrap();
            let runs = 20;
            let start = std::time::Instant::now();
            for _ in 0..runs {
                std::hint::black_box(adapter.train_step(&munet, &inputs).unwrap());
            }
            let step_ms = start.elapsed().as_secs_f64() * 1e3 / f64::from(runs);
            let start = std::time::Instant::now();
            for _ in 0..runs {
                std::hint::black_box(adapter.edge_errors(&inputs).unwrap());
            }
            let mfc_ms = start.elapsed().as_secs_f64() * 1e3 / f64::from(runs);
            println!("TUA step, {label}: {step_ms:.2} ms (of which MFC maps {mfc_ms:.2} ms)");
        }
    }
}
