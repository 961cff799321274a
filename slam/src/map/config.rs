//! The mapper's settings and its two presets: [`MapperConfig::paper`] (docs/DESIGN.md §4.6, the
//! WildGS-SLAM / SCOUT-SLAM numbers) and [`MapperConfig::cpu`] (a reduced budget that maps a
//! 200-frame synthetic sequence in minutes on two CPU cores).

use crate::EngineError;
use crate::gpu::{AdamConfig, Rasterizer};
use crate::uncertainty::adamw::AdamWConfig;
use crate::uncertainty::loss::{RegulariserConfig, UncerLossConfig};

/// When and how Gaussians are cloned, split and pruned (3DGS's adaptive density control with
/// WildGS-SLAM's thresholds).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DensifyConfig {
    /// Densify and prune at every mapping iteration `i` with `i % interval == offset`.
    /// WildGS-SLAM: 1500.
    pub interval: u64,
    /// See [`Self::interval`]. WildGS-SLAM: 500.
    pub offset: u64,
    /// Mean norm of the screen-space mean gradient, in 3DGS's NDC units (pixel gradient ×
    /// image size / 2), above which a Gaussian is cloned or split. WildGS-SLAM: 0.0004.
    pub grad_threshold: f32,
    /// A Gaussian whose largest standard deviation exceeds this (metres) is split, a smaller one
    /// cloned (3DGS: `percent_dense · scene extent`).
    pub split_scale_m: f32,
    /// Gaussians less opaque than this are pruned (WildGS-SLAM / MonoGS: 0.7).
    pub min_opacity: f32,
    /// Gaussians whose screen radius in any window keyframe exceeds this are pruned (pixels at
    /// the mapping resolution; WildGS-SLAM: 20 at 384×512).
    pub max_screen_radius_px: f32,
    /// Gaussians whose largest standard deviation exceeds this are pruned (metres; WildGS-SLAM's
    /// "world scale" 0.6).
    pub max_world_scale_m: f32,
    /// Gaussians younger than this many iterations are not pruned for low opacity: new ones
    /// start at 0.5, below [`Self::min_opacity`], and need iterations to become opaque.
    pub min_age_iterations: u64,
}

/// How MUNet is trained online from the render residuals (docs/DESIGN.md §4.6, `L_uncer + μ_reg L_reg`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MunetTrainingConfig {
    /// AdamW on MUNet's weights (SCOUT-SLAM: lr 1e-4, weight decay 1e-4).
    pub optimizer: AdamWConfig,
    /// `L_uncer` with the adaptive prior.
    pub loss: UncerLossConfig,
    /// `μ_reg`, the weight of the variance regulariser (0 disables it).
    pub regulariser_weight: f32,
    /// Neighbour search of the regulariser.
    pub regulariser: RegulariserConfig,
    /// Cells of the keyframe sampled for the regulariser per step (its cost is quadratic).
    pub regulariser_cells: usize,
    /// Cells a step learns from: a random batch of this many of the keyframe's cells (`0`: all
    /// of them). `L_uncer` is then the mean over the batch, an unbiased estimate of the mean
    /// over the keyframe, and the back-propagation (MUNet's largest cost after its forward
    /// pass) shrinks with the batch. The regulariser samples from the batch.
    pub batch_cells: usize,
    /// Render cells with accumulated opacity below this are left out of `L_uncer` (WildGS-SLAM: 0.9).
    pub min_opacity: f32,
    /// Depth residuals are clipped to this (metres; WildGS-SLAM: 5).
    pub max_depth_residual_m: f32,
    /// Size of the median filter on the patch-resolution residual maps (odd; 1 disables it).
    pub median: usize,
    /// MUNet steps taken before its `u` weights the render loss (until then `u = 1`).
    pub warmup_steps: u64,
    /// Seed of MUNet's initial weights.
    pub seed: u64,
}

/// Everything the [`super::Mapper`] can be tuned by.
#[derive(Debug, Clone, PartialEq)]
pub struct MapperConfig {
    /// Mapping resolution as a fraction of the processing camera (1 = full size).
    pub mapping_scale: f64,
    /// Optimisation iterations after each new keyframe (docs/DESIGN.md: 450).
    pub iterations_per_keyframe: usize,
    /// Iterations of the initial optimisation once the warm-up keyframes are in (docs/DESIGN.md: 1050).
    pub init_iterations: usize,
    /// Keyframes collected before the first optimisation (WildGS-SLAM code 12, paper 15); they
    /// are initialised as they arrive and optimised together.
    pub warmup_keyframes: usize,
    /// Fraction of a warm-up keyframe's valid depth pixels that become Gaussians (docs/DESIGN.md: 1/16).
    pub init_pixel_fraction_warmup: f64,
    /// Fraction of a later keyframe's valid depth pixels that become Gaussians (docs/DESIGN.md: 1/32).
    pub init_pixel_fraction: f64,
    /// Opacity of new Gaussians (docs/DESIGN.md: 0.5).
    pub init_opacity: f32,
    /// A new Gaussian's standard deviation, as a multiple of its depth pixel's footprint times the
    /// sampling spacing `1/√fraction`.
    pub init_scale_factor: f32,
    /// Most recent keyframes forming the local window (docs/DESIGN.md: 10).
    pub window_size: usize,
    /// Probability that an iteration's keyframe is drawn from the window rather than from the
    /// history (docs/DESIGN.md: half and half).
    pub window_probability: f64,
    /// Default number of iterations of [`super::Mapper::refine`] at session close (WildGS-SLAM:
    /// 20,000).
    pub final_refine_iterations: usize,
    /// `μ_rgb`: weight of the colour term against the depth term (docs/DESIGN.md: 0.8 on TUM).
    pub rgb_weight: f32,
    /// Weight of D-SSIM inside `L_color = (1 − λ) L1 + λ D-SSIM` (docs/DESIGN.md: 0.2).
    pub dssim_weight: f32,
    /// `μ_iso`, weight of the isotropic regulariser on the scales (WildGS-SLAM: 10).
    pub iso_weight: f32,
    /// Weight the render loss by `1/u'²` from MUNet. `false` is the ablation: `u = 1` everywhere
    /// (MUNet is still trained, so `u_map` still reports).
    pub use_uncertainty: bool,
    /// Per-pixel weights `1/u'²` below this are set to zero (WildGS-SLAM: 0.1).
    pub min_pixel_weight: f32,
    /// The free-space test between keyframes ([`super::free_space`]): pixels of a keyframe whose
    /// surface another keyframe sees through by more than this fraction of its depth get no
    /// weight in the render loss and seed no Gaussians. `None` off (keyframes without depth are
    /// never tested).
    pub free_space_margin: Option<f32>,
    /// Rescale each render's weights to mean 1 (the paper uses `1/u'²` as is). On by default:
    /// without it the prior's pull of `u` towards its 0.1 floor on well-rendered pixels scales the
    /// loss up to 100×, which floods densification (measured: 28,579 Gaussians against 6,276
    /// with `u = 1` on the same static sequence).
    pub normalize_pixel_weights: bool,
    /// Depth prior values beyond this are not used (metres).
    pub max_depth_m: f32,
    /// Adam learning rates of the Gaussians.
    pub adam: AdamConfig,
    /// Adam learning rate of the per-keyframe exposure `(a, b)` (WildGS-SLAM: 0.01).
    pub exposure_lr: f32,
    /// Train MUNet every this many mapping iterations (1 = every iteration).
    pub munet_every: usize,
    /// Run MUNet only on the iterations that train it: between its training steps on a
    /// keyframe, the render loss weights that keyframe by the `u` of its last forward pass
    /// instead of a fresh one (`false`: a forward pass every iteration, the paper's loop).
    pub munet_weights_on_training: bool,
    /// MUNet's online training.
    pub munet: MunetTrainingConfig,
    /// Adaptive density control.
    pub densify: DensifyConfig,
    /// Upper bound on the number of Gaussians: initialisation and densification stop there, so a
    /// long session's memory stays bounded.
    pub max_gaussians: usize,
    /// Seed of the keyframe sampling and the initialisation's pixel sampling.
    pub seed: u64,
}

/// The Gaussians' learning rates of MonoGS / WildGS-SLAM (position 0.0016 without an extent
/// schedule, scale 0.001 on log-scales, rotation 0.001, opacity 0.05), with the colour rate
/// 0.0025 of SH DC coefficients converted to raw RGB (÷ 0.2821, the SH0 basis constant).
fn slam_adam() -> AdamConfig {
    AdamConfig {
        lr_mean: 1.6e-3,
        lr_log_scale: 1e-3,
        lr_rotation: 1e-3,
        lr_opacity: 5e-2,
        lr_color: 2.5e-3 / 0.282_094_8,
        ..AdamConfig::default()
    }
}

fn munet_training(
    learning_rate: f64,
    warmup_steps: u64,
    regulariser_cells: usize,
    batch_cells: usize,
) -> MunetTrainingConfig {
    MunetTrainingConfig {
        optimizer: AdamWConfig { learning_rate, weight_decay: 1e-4, ..AdamWConfig::default() },
        loss: UncerLossConfig::default(),
        regulariser_weight: crate::uncertainty::loss::DEFAULT_REGULARISER_WEIGHT,
        regulariser: RegulariserConfig::default(),
        regulariser_cells,
        batch_cells,
        min_opacity: 0.9,
        max_depth_residual_m: 5.0,
        median: crate::uncertainty::ssim::DEFAULT_MEDIAN,
        warmup_steps,
        seed: 0x5c07_3a9e_0000_0001,
    }
}

impl MapperConfig {
    /// docs/DESIGN.md §4.6 / WildGS-SLAM: full processing resolution, 450 iterations per keyframe,
    /// 1,050 at initialisation after 12 warm-up keyframes, 1/16 then 1/32 of the pixels,
    /// window 10 with half the iterations from history, densify/prune every 1,500 iterations at
    /// offset 500 (gradient 0.0004, opacity 0.7, radius 20 px), 20,000 final iterations,
    /// μ_rgb 0.8, MUNet AdamW lr 1e-4 / wd 1e-4, at most 2,000,000 Gaussians.
    pub fn paper() -> Self {
        Self {
            mapping_scale: 1.0,
            iterations_per_keyframe: 450,
            init_iterations: 1050,
            warmup_keyframes: 12,
            init_pixel_fraction_warmup: 1.0 / 16.0,
            init_pixel_fraction: 1.0 / 32.0,
            init_opacity: 0.5,
            init_scale_factor: 0.5,
            window_size: 10,
            window_probability: 0.5,
            final_refine_iterations: 20_000,
            rgb_weight: 0.8,
            dssim_weight: 0.2,
            iso_weight: 10.0,
            use_uncertainty: true,
            min_pixel_weight: 0.1,
            free_space_margin: Some(super::free_space::DEFAULT_FREE_SPACE_MARGIN),
            normalize_pixel_weights: true,
            max_depth_m: 10.0,
            adam: slam_adam(),
            exposure_lr: 0.01,
            munet_every: 1,
            munet_weights_on_training: false,
            munet: munet_training(1e-4, 100, 512, 0),
            densify: DensifyConfig {
                interval: 1500,
                offset: 500,
                grad_threshold: 4e-4,
                split_scale_m: 0.06,
                min_opacity: 0.7,
                max_screen_radius_px: 20.0,
                max_world_scale_m: 0.6,
                min_age_iterations: 300,
            },
            max_gaussians: 2_000_000,
            seed: 0x5c07_3a90_0000_0001,
        }
    }

    /// The reduced budget for the CPU paths and lavapipe: mapping at 1/4 of the processing
    /// size (80×60 for 320×240 input), 60 iterations per keyframe, 200 at initialisation after 3
    /// warm-up keyframes, 1/8 then 1/16 of the (fewer) pixels, densify/prune every 150 iterations
    /// at offset 100, screen radius 10 px (the mapping image is 4–6× smaller), 300 final
    /// iterations, a 10× MUNet learning rate (1e-3), MUNet steps every second iteration (about
    /// 1/16 of the paper's steps; static PSNR +0.2 to +0.7 dB on six sequences against every
    /// iteration, BENCHMARKS.md session 16) on a random batch of 512 of the keyframe's cells (a
    /// third of them at 640×480 input, all of them at 320×240), at most 30,000 Gaussians.
    /// MUNet still runs every iteration for the loss weights: running it only on its training
    /// steps ([`Self::munet_weights_on_training`]) saved 7 % per iteration and gained 0.26 dB
    /// on ten mapping sequences but lost 0.5 dB on `scout run`'s 200-frame walk (BENCHMARKS.md,
    /// session 18).
    pub fn cpu() -> Self {
        let paper = Self::paper();
        Self {
            mapping_scale: 0.25,
            iterations_per_keyframe: 60,
            init_iterations: 200,
            warmup_keyframes: 3,
            init_pixel_fraction_warmup: 1.0 / 8.0,
            init_pixel_fraction: 1.0 / 16.0,
            final_refine_iterations: 300,
            munet: munet_training(1e-3, 50, 256, 512),
            munet_every: 2,
            munet_weights_on_training: false,
            densify: DensifyConfig {
                interval: 150,
                offset: 100,
                max_screen_radius_px: 10.0,
                min_age_iterations: 100,
                ..paper.densify
            },
            max_gaussians: 30_000,
            ..paper
        }
    }

    /// [`Self::paper`] on a real GPU, [`Self::cpu`] on either CPU path or a CPU adapter
    /// (lavapipe reports device type `Cpu`); logs which it chose.
    pub fn for_backend(rasterizer: &Rasterizer) -> Self {
        let on_cpu = rasterizer.runs_on_cpu();
        let backend = rasterizer.backend_name();
        if on_cpu {
            tracing::info!(%backend, "mapper preset: cpu (reduced resolution and iterations)");
            Self::cpu()
        } else {
            tracing::info!(%backend, "mapper preset: paper");
            Self::paper()
        }
    }

    /// Fails on settings the mapper cannot run with (non-positive scale, empty window, a
    /// probability outside `[0, 1]`, non-finite weights).
    pub fn validate(&self) -> Result<(), EngineError> {
        let bad = |what: &str| Err(EngineError::InvalidInput(format!("mapper config: {what}")));
        if !(self.mapping_scale.is_finite() && self.mapping_scale > 0.0 && self.mapping_scale <= 1.0) {
            return bad("mapping_scale must be in (0, 1]");
        }
        let fractions = [self.init_pixel_fraction, self.init_pixel_fraction_warmup];
        if fractions.iter().any(|f| !(f.is_finite() && *f > 0.0 && *f <= 1.0)) {
            return bad("initialisation pixel fractions must be in (0, 1]");
        }
        if !(self.init_opacity > 0.0 && self.init_opacity < 1.0) {
            return bad("init_opacity must be in (0, 1)");
        }
        if self.free_space_margin.is_some_and(|m| !(m.is_finite() && m > 0.0)) {
            return bad("free_space_margin must be positive and finite");
        }
        if self.window_size == 0 {
            return bad("window_size must be at least 1");
        }
        if !(0.0..=1.0).contains(&self.window_probability) {
            return bad("window_probability must be in [0, 1]");
        }
        if !(0.0..=1.0).contains(&self.rgb_weight) || !(0.0..=1.0).contains(&self.dssim_weight) {
            return bad("rgb_weight and dssim_weight must be in [0, 1]");
        }
        let finite = [
            self.init_scale_factor,
            self.iso_weight,
            self.min_pixel_weight,
            self.max_depth_m,
            self.exposure_lr,
            self.munet.regulariser_weight,
            self.densify.grad_threshold,
            self.densify.split_scale_m,
            self.densify.min_opacity,
            self.densify.max_screen_radius_px,
            self.densify.max_world_scale_m,
        ];
        if finite.iter().any(|v| !v.is_finite() || *v < 0.0) || self.init_scale_factor <= 0.0 {
            return bad("weights, rates and thresholds must be finite and non-negative");
        }
        if self.munet_every == 0 || self.densify.interval == 0 || self.max_gaussians == 0 {
            return bad("munet_every, densify.interval and max_gaussians must be at least 1");
        }
        if self.munet.median.is_multiple_of(2) {
            return bad("munet.median must be odd");
        }
        self.munet.optimizer.validate()
    }
}

impl Default for MapperConfig {
    /// [`MapperConfig::paper`].
    fn default() -> Self {
        Self::paper()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_cpu_is_cheaper() {
        let paper = MapperConfig::paper();
        let cpu = MapperConfig::cpu();
        assert!(paper.validate().is_ok() && cpu.validate().is_ok());
        assert_eq!(paper.iterations_per_keyframe, 450);
        assert_eq!(paper.init_iterations, 1050);
        assert!(cpu.iterations_per_keyframe < paper.iterations_per_keyframe);
        assert!(cpu.mapping_scale < paper.mapping_scale);
        let bad = MapperConfig { window_probability: 1.5, ..MapperConfig::cpu() };
        assert!(bad.validate().is_err());
        let bad = MapperConfig { mapping_scale: 0.0, ..MapperConfig::cpu() };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn the_cpu_backends_get_the_cpu_preset() {
        assert_eq!(MapperConfig::for_backend(&Rasterizer::Cpu(Box::default())), MapperConfig::cpu());
        assert_eq!(MapperConfig::for_backend(&Rasterizer::fast_cpu()), MapperConfig::cpu());
    }
}
