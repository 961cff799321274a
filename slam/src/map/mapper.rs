//! The synchronous [`Mapper`]: keyframes in, Gaussians optimised, renders out.
//!
//! Each call runs to completion on the caller's thread (the session wires it to its own mapping
//! thread). One iteration: draw a keyframe (half from the window of the last 10, half from the
//! history), run MUNet on its patch features, render the Gaussians at its pose, take the loss of
//! [`super::loss`] weighted by `1/u'²`, backward through the rasteriser, one Adam step on the
//! Gaussians and the keyframe's exposure, one MUNet step from the residuals
//! ([`super::uncertainty`]), and — on schedule — densify and prune ([`super::densify`]).

use std::time::Instant;

use nalgebra::{Isometry3, Point3, Quaternion};

use super::config::MapperConfig;
use super::densify::{DensifyOutcome, densify_and_prune, rotation_of};
use super::free_space::{DepthView, mark_seen_through, sees_through};
use super::init::{InitSettings, InitSource, gaussians_from_depth, mean_in_camera};
use super::keyframe::{KeyframeData, MapKeyframe, to_rgb8};
use super::loss::{
    Exposure, LossWeights, RenderLossInputs, isotropic_loss, normalize_weights, pixel_weights, render_loss,
};
use super::store::GaussianStore;
use super::uncertainty::{MunetTrainer, RenderEvidence, patch_residuals, upsample_u};
use crate::EngineError;
use crate::geom::PinholeCamera;
use crate::gpu::reference::{Splat, project_splat};
use crate::gpu::{Gaussian, Rasterizer, RenderOutput};
use crate::image::{DepthImage, ImageF32, RgbImage};
use crate::rng::SplitMix64;
use crate::uncertainty::mlp::Mlp;

/// Below this accumulated opacity a rendered pixel has no depth (0 in [`RenderedView::depth_m`]).
pub const RENDER_DEPTH_MIN_ALPHA: f32 = 0.5;

/// Keyframes, the newest, whose pixels a tracked frame's free space marks: enough for the ones
/// it overlaps, and a bounded cost per frame however long the session.
const FREE_SPACE_VIEW_KEYFRAMES: usize = 32;

/// A render of the map.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderedView {
    /// Colour, clamped to 8 bits.
    pub color: RgbImage,
    /// Depth of the visible surface `Σ z α T / α` in metres where the accumulated opacity is at
    /// least [`RENDER_DEPTH_MIN_ALPHA`], else 0.
    pub depth_m: DepthImage,
    /// Accumulated opacity.
    pub alpha: ImageF32,
    /// MUNet's `u_map` upsampled to the render's size: only for a keyframe's render with patch
    /// features ([`Mapper::render_keyframe`]); a novel view has no features to run MUNet on.
    pub u_map: Option<ImageF32>,
}

/// Timings and counts of the mapper so far.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MapperStats {
    /// Mapping iterations run.
    pub iterations: u64,
    /// Keyframes added.
    pub keyframes: usize,
    /// Sum of the rasteriser forward passes of the iterations, MUNet's forward pass beside
    /// them included (wall time), ms.
    pub forward_ms_total: f64,
    /// Sum of the rasteriser backward passes of the iterations, MUNet's training step beside
    /// them included (wall time), ms.
    pub backward_ms_total: f64,
    /// Sum of the rest of the CPU side of the iterations (loss weights, render loss, Adam), ms.
    pub loss_ms_total: f64,
    /// Sum of MUNet's training steps (residual maps, `L_uncer`, `L_reg`, backward, AdamW) on
    /// their own thread: part of [`Self::backward_ms_total`]'s wall time, not added to it, ms.
    pub munet_ms_total: f64,
    /// Sum of the densification steps (screen radii, prune, clone, split), ms.
    pub densify_ms_total: f64,
    /// Sum of the wall time of [`Mapper::add_keyframe`] calls, ms.
    pub keyframe_ms_total: f64,
    /// Wall time of the last [`Mapper::add_keyframe`], ms.
    pub last_keyframe_ms: f64,
    /// Wall time of [`Mapper::refine`] calls, ms.
    pub refine_ms_total: f64,
    /// Gaussians now.
    pub gaussians: usize,
    /// Most Gaussians held at any time.
    pub peak_gaussians: usize,
    /// Gaussians created from keyframe depth.
    pub initialised: u64,
    /// Densification totals.
    pub densified: DensifyOutcomeTotals,
    /// Render loss of the last iteration (all terms).
    pub last_loss: f64,
    /// Its weighted colour term.
    pub last_color_loss: f64,
    /// Its weighted depth term.
    pub last_depth_loss: f64,
    /// `L_uncer` of the last MUNet step.
    pub last_uncer_loss: f64,
    /// MUNet training steps taken.
    pub munet_steps: u64,
}

/// Running totals of [`DensifyOutcome`]s.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DensifyOutcomeTotals {
    /// Densification steps run.
    pub steps: u64,
    /// Gaussians cloned.
    pub cloned: u64,
    /// Gaussians split.
    pub split: u64,
    /// Gaussians pruned.
    pub pruned: u64,
}

impl MapperStats {
    fn per_iteration(&self, total: f64) -> f64 {
        if self.iterations == 0 { 0.0 } else { total / self.iterations as f64 }
    }

    /// Mean rasteriser forward time per iteration (MUNet's forward pass beside it), ms.
    pub fn forward_ms_per_iteration(&self) -> f64 {
        self.per_iteration(self.forward_ms_total)
    }

    /// Mean rasteriser backward time per iteration (MUNet's training step beside it), ms.
    pub fn backward_ms_per_iteration(&self) -> f64 {
        self.per_iteration(self.backward_ms_total)
    }

    /// Mean wall time of one iteration including MUNet and densification, ms.
    pub fn total_ms_per_iteration(&self) -> f64 {
        self.per_iteration(self.forward_ms_total + self.backward_ms_total + self.loss_ms_total + self.densify_ms_total)
    }

    /// Mean wall time of [`Mapper::add_keyframe`], ms.
    pub fn ms_per_keyframe(&self) -> f64 {
        if self.keyframes == 0 { 0.0 } else { self.keyframe_ms_total / self.keyframes as f64 }
    }
}

/// What one [`Mapper::add_keyframe`] did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct KeyframeReport {
    /// Gaussians created from the keyframe's depth.
    pub new_gaussians: usize,
    /// Iterations run (0 during the warm-up, the initial optimisation when it completes).
    pub iterations: usize,
    /// Wall time, ms.
    pub elapsed_ms: f64,
}

/// Mapping iterations still to run: a keyframe's ([`Mapper::begin_keyframe`]) or the final
/// refinement's ([`Mapper::begin_refine`]). The mapping thread runs them a few at a time
/// ([`Mapper::run_iterations`]) so renders and other sessions' work interleave, then
/// [`Mapper::complete`]s the job.
#[derive(Debug)]
pub struct IterationJob {
    kind: JobKind,
    total: usize,
    done: usize,
    start: Instant,
}

#[derive(Debug, Clone, Copy)]
enum JobKind {
    Keyframe { slot: usize, new_gaussians: usize },
    Refine { active: bool },
}

impl IterationJob {
    /// Iterations not run yet.
    pub fn remaining(&self) -> usize {
        self.total - self.done
    }
}

/// The map of one session: Gaussians, keyframes, MUNet, and the rasteriser they are rendered with.
#[derive(Debug)]
pub struct Mapper {
    pub(super) camera: PinholeCamera,
    pub(super) map_camera: PinholeCamera,
    pub(super) config: MapperConfig,
    pub(super) rasterizer: Rasterizer,
    pub(super) store: GaussianStore,
    pub(super) keyframes: Vec<MapKeyframe>,
    pub(super) munet: MunetTrainer,
    pub(super) rng: SplitMix64,
    pub(super) iteration: u64,
    pub(super) version: u64,
    pub(super) initialised: bool,
    pub(super) stats: MapperStats,
    pub(super) cap_warned: bool,
}

fn ms_since(start: Instant) -> f64 {
    start.elapsed().as_secs_f64() * 1e3
}

impl Mapper {
    /// A mapper for keyframes from `camera` (the processing camera; the mapper renders at
    /// `camera.scaled(config.mapping_scale)`), validating both.
    pub fn new(camera: PinholeCamera, config: MapperConfig, rasterizer: Rasterizer) -> Result<Self, EngineError> {
        camera.validate()?;
        config.validate()?;
        let map_camera = PinholeCamera { distortion: None, ..camera.scaled(config.mapping_scale) };
        let munet = MunetTrainer::new(&config.munet)?;
        let rng = SplitMix64::new(config.seed);
        tracing::info!(
            backend = %rasterizer.backend_name(),
            width = map_camera.width,
            height = map_camera.height,
            "mapper created"
        );
        Ok(Self {
            camera,
            map_camera,
            config,
            rasterizer,
            store: GaussianStore::default(),
            keyframes: Vec::new(),
            munet,
            rng,
            iteration: 0,
            version: 0,
            initialised: false,
            stats: MapperStats::default(),
            cap_warned: false,
        })
    }

    /// The processing camera keyframes come at.
    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }

    /// The camera the mapper optimises at (processing camera × `mapping_scale`).
    pub fn mapping_camera(&self) -> &PinholeCamera {
        &self.map_camera
    }

    /// The settings.
    pub fn config(&self) -> &MapperConfig {
        &self.config
    }

    /// The rasteriser's backend ("cpu" or the adapter).
    pub fn backend_name(&self) -> String {
        self.rasterizer.backend_name()
    }

    /// The Gaussians.
    pub fn gaussians(&self) -> &[Gaussian] {
        &self.store.gaussians
    }

    /// Number of Gaussians.
    pub fn gaussian_count(&self) -> usize {
        self.store.len()
    }

    /// Incremented by every call that changes the map (keyframe, poses, refinement, load).
    pub fn version(&self) -> u64 {
        self.version
    }

    /// Timings and counts.
    pub fn stats(&self) -> MapperStats {
        MapperStats { gaussians: self.store.len(), munet_steps: self.munet.steps(), ..self.stats }
    }

    /// MUNet as trained so far (the tracker snapshots it as the TUA's frozen base).
    pub fn munet(&self) -> &Mlp {
        &self.munet.mlp
    }

    /// Number of keyframes.
    pub fn keyframe_count(&self) -> usize {
        self.keyframes.len()
    }

    /// Indices of the keyframes, in insertion order.
    pub fn keyframe_indices(&self) -> Vec<u32> {
        self.keyframes.iter().map(|k| k.index).collect()
    }

    /// The mapper's pose of keyframe `index`.
    pub fn keyframe_pose(&self, index: u32) -> Option<Isometry3<f64>> {
        self.keyframes.iter().find(|k| k.index == index).map(|k| k.camera_from_world)
    }

    /// The trained exposure of keyframe `index`.
    pub fn keyframe_exposure(&self, index: u32) -> Option<Exposure> {
        self.keyframes.iter().find(|k| k.index == index).map(|k| k.exposure)
    }

    fn slot_of(&self, index: u32) -> Result<usize, EngineError> {
        self.keyframes
            .iter()
            .position(|k| k.index == index)
            .ok_or_else(|| EngineError::InvalidInput(format!("the mapper has no keyframe {index}")))
    }

    /// Adds a keyframe: new Gaussians from its depth (anchored to it), then its iterations
    /// (none while the warm-up collects keyframes; the initial optimisation once it has them).
    /// The same as [`Self::begin_keyframe`], [`Self::run_iterations`] to the end and
    /// [`Self::complete`], which let a caller run the iterations in chunks.
    pub fn add_keyframe(&mut self, data: KeyframeData) -> Result<KeyframeReport, EngineError> {
        let mut job = self.begin_keyframe(data)?;
        self.run_iterations(&mut job, usize::MAX)?;
        let report = self.complete(job);
        Ok(report.unwrap_or_default())
    }

    /// The first step of [`Self::add_keyframe`]: validates and inserts the keyframe and
    /// initialises its Gaussians; returns the job of its iterations (none during the warm-up).
    pub fn begin_keyframe(&mut self, data: KeyframeData) -> Result<IterationJob, EngineError> {
        let start = Instant::now();
        if self.keyframes.iter().any(|k| k.index == data.index) {
            return Err(EngineError::InvalidInput(format!("keyframe {} was already added", data.index)));
        }
        if self.keyframes.len() >= u32::MAX as usize {
            return Err(EngineError::InvalidInput("too many keyframes".into()));
        }
        let views = data
            .free_space_views
            .iter()
            .map(|v| Ok((v.camera_from_world, v.depth_at(&self.camera, &self.map_camera)?)))
            .collect::<Result<Vec<_>, EngineError>>()?;
        let keyframe = MapKeyframe::from_data(data, &self.camera, &self.map_camera)?;
        self.keyframes.push(keyframe);
        let slot = self.keyframes.len() - 1;
        self.mark_free_space(slot, 0..slot);
        self.apply_free_space_views(&views);
        let warming_up = !self.initialised;
        let new_gaussians = self.initialise_from(slot, warming_up)?;
        let iterations = if self.initialised {
            self.config.iterations_per_keyframe
        } else if self.keyframes.len() >= self.config.warmup_keyframes {
            self.initialised = true;
            self.config.init_iterations
        } else {
            0
        };
        Ok(IterationJob { kind: JobKind::Keyframe { slot, new_gaussians }, total: iterations, done: 0, start })
    }

    /// The first step of [`Self::refine`]: the job of `iterations` final-refinement iterations
    /// (empty without keyframes).
    pub fn begin_refine(&mut self, iterations: usize) -> IterationJob {
        let start = Instant::now();
        if self.keyframes.is_empty() || iterations == 0 {
            return IterationJob { kind: JobKind::Refine { active: false }, total: 0, done: 0, start };
        }
        self.initialised = true;
        IterationJob { kind: JobKind::Refine { active: true }, total: iterations, done: 0, start }
    }

    /// Runs up to `max` of `job`'s remaining iterations; returns how many ran.
    pub fn run_iterations(&mut self, job: &mut IterationJob, max: usize) -> Result<usize, EngineError> {
        let count = job.remaining().min(max);
        for _ in 0..count {
            let slot = match job.kind {
                JobKind::Keyframe { .. } => self.draw_keyframe(),
                JobKind::Refine { .. } => (self.rng.next_u64() % self.keyframes.len() as u64) as usize,
            };
            self.iterate(slot)?;
            job.done += 1;
        }
        Ok(count)
    }

    /// Completes `job` (whether or not every iteration ran): bumps the map version and records
    /// the timings; a keyframe's job returns its report.
    pub fn complete(&mut self, job: IterationJob) -> Option<KeyframeReport> {
        let elapsed_ms = ms_since(job.start);
        match job.kind {
            JobKind::Keyframe { slot, new_gaussians } => {
                self.version += 1;
                self.stats.keyframes += 1;
                self.stats.keyframe_ms_total += elapsed_ms;
                self.stats.last_keyframe_ms = elapsed_ms;
                let iterations = job.done;
                tracing::debug!(
                    keyframe = self.keyframes[slot].index,
                    new_gaussians,
                    iterations,
                    gaussians = self.store.len(),
                    elapsed_ms,
                    "mapper keyframe"
                );
                Some(KeyframeReport { new_gaussians, iterations, elapsed_ms })
            }
            JobKind::Refine { active } => {
                if active {
                    self.version += 1;
                    self.stats.refine_ms_total += elapsed_ms;
                }
                None
            }
        }
    }

    /// New Gaussians from keyframe `slot`'s depth, or from the rendered depth without one.
    fn initialise_from(&mut self, slot: usize, warming_up: bool) -> Result<usize, EngineError> {
        let room = self.config.max_gaussians.saturating_sub(self.store.len());
        if room == 0 {
            self.warn_cap();
            return Ok(0);
        }
        let kf = &self.keyframes[slot];
        let depth = match &kf.depth {
            // No Gaussians on what another keyframe saw through: it moved.
            Some(d) => d.iter().zip(&kf.moved).map(|(d, moved)| if *moved { 0.0 } else { *d }).collect(),
            None => match self.pseudo_depth(slot)? {
                Some(d) => d,
                None => return Ok(0),
            },
        };
        let kf = &self.keyframes[slot];
        let world_from_camera = kf.camera_from_world.inverse();
        let source = InitSource {
            camera: &self.map_camera,
            world_from_camera: &world_from_camera,
            color: &kf.color,
            depth: &depth,
        };
        let fraction =
            if warming_up { self.config.init_pixel_fraction_warmup } else { self.config.init_pixel_fraction };
        let settings = InitSettings {
            fraction,
            opacity: self.config.init_opacity,
            scale_factor: self.config.init_scale_factor,
            max_depth_m: self.config.max_depth_m,
            max_count: room,
        };
        let new = gaussians_from_depth(&source, &settings, &mut self.rng);
        if new.len() == room {
            self.warn_cap();
        }
        self.store.extend(&new, slot as u32, self.iteration);
        self.stats.initialised += new.len() as u64;
        self.stats.peak_gaussians = self.stats.peak_gaussians.max(self.store.len());
        Ok(new.len())
    }

    fn warn_cap(&mut self) {
        if !self.cap_warned {
            tracing::warn!(cap = self.config.max_gaussians, "mapper reached its Gaussian cap; the map stops growing");
            self.cap_warned = true;
        }
    }

    /// A depth map for a keyframe without a prior: the rendered surface where the map is opaque,
    /// the median rendered depth elsewhere; `None` when the map shows nothing there.
    fn pseudo_depth(&mut self, slot: usize) -> Result<Option<Vec<f32>>, EngineError> {
        let pose = self.keyframes[slot].camera_from_world;
        let render = self.rasterizer.forward(&self.store.gaussians, &self.map_camera, &pose)?;
        let surface: Vec<f32> = render
            .depth
            .iter()
            .zip(&render.alpha)
            .map(|(d, a)| if *a >= RENDER_DEPTH_MIN_ALPHA { d / a } else { 0.0 })
            .collect();
        let mut seen: Vec<f32> = surface.iter().copied().filter(|d| *d > 0.0).collect();
        if seen.is_empty() {
            return Ok(None);
        }
        let mid = seen.len() / 2;
        let (_, median, _) = seen.select_nth_unstable_by(mid, f32::total_cmp);
        let median = *median;
        Ok(Some(surface.into_iter().map(|d| if d > 0.0 { d } else { median }).collect()))
    }

    /// The keyframe slot of the next iteration: with probability `window_probability` (or when
    /// there is no history) uniform over the last `window_size` keyframes, else uniform over
    /// the older ones.
    fn draw_keyframe(&mut self) -> usize {
        let n = self.keyframes.len();
        let window = self.config.window_size.min(n);
        let history = n - window;
        let pick = |rng: &mut SplitMix64, count: usize| (rng.next_u64() % count as u64) as usize;
        if history == 0 || self.rng.next_f64() < self.config.window_probability {
            history + pick(&mut self.rng, window)
        } else {
            pick(&mut self.rng, history)
        }
    }

    /// One mapping iteration on keyframe `slot`.
    ///
    /// MUNet's forward pass runs beside the rasteriser's forward pass and its training step
    /// beside the backward pass, on a thread of their own: each pair is independent (MUNet's
    /// weights change only in its training step, which reads the render but no gradient), so
    /// the result is that of running them one after the other.
    fn iterate(&mut self, slot: usize) -> Result<(), EngineError> {
        let t_start = Instant::now();
        let (w, h) = (self.map_camera.width as usize, self.map_camera.height as usize);
        let train_munet = self.iteration.is_multiple_of(self.config.munet_every as u64);
        let kf = &self.keyframes[slot];
        let reuse = self.config.munet_weights_on_training && !train_munet && kf.last_u.is_some();
        let munet_input = kf.features.as_ref().filter(|_| train_munet || (self.config.use_uncertainty && !reuse));
        let pose = kf.camera_from_world;
        let t_forward = Instant::now();
        let (mlp, rasterizer, gaussians, map_camera) =
            (&self.munet.mlp, &mut self.rasterizer, &self.store.gaussians, &self.map_camera);
        let (forward, render) =
            crate::parallel::beside(munet_input.map(|f| move || mlp.forward_cached(&f.data)), || {
                rasterizer.forward(gaussians, map_camera, &pose)
            });
        let (forward, render) = (forward.transpose()?, render?);
        let forward_ms = ms_since(t_forward);
        if let (Some(fwd), true) = (&forward, self.config.munet_weights_on_training) {
            self.keyframes[slot].last_u = Some(fwd.u.clone());
        }
        let kf = &self.keyframes[slot];
        let cell_u = forward.as_ref().map(|f| &f.u).or(kf.last_u.as_ref().filter(|_| reuse));
        let uncertainty_ready = self.munet.steps() >= self.config.munet.warmup_steps;
        let mut weights = match (cell_u, &kf.features) {
            (Some(cell_u), Some(features)) if self.config.use_uncertainty && uncertainty_ready => {
                let u = upsample_u(cell_u, features, w, h)?;
                let loss = &self.config.munet.loss;
                pixel_weights(&u, loss.u_floor, loss.u_offset, self.config.min_pixel_weight)
            }
            _ => vec![1.0; w * h],
        };
        for (weight, _) in weights.iter_mut().zip(&kf.moved).filter(|(_, moved)| **moved) {
            *weight = 0.0;
        }
        // Uniform weights are already at mean 1, so this changes them only where pixels moved.
        if self.config.normalize_pixel_weights {
            normalize_weights(&mut weights);
        }
        let inputs = RenderLossInputs {
            render: &render,
            observed: &kf.color,
            depth: kf.depth.as_deref(),
            weights: &weights,
            exposure: kf.exposure,
        };
        let loss = render_loss(&inputs, LossWeights { rgb: self.config.rgb_weight, dssim: self.config.dssim_weight });
        let exposure_used = kf.exposure;
        let training = forward.as_ref().filter(|_| train_munet).map(|fwd| MunetStep {
            keyframe: kf,
            forward: fwd,
            render: &render,
            exposed: exposed(&render, exposure_used),
        });
        let t_backward = Instant::now();
        let (munet, rng, config, rasterizer) = (&mut self.munet, &mut self.rng, &self.config, &mut self.rasterizer);
        let (trained, grads) = crate::parallel::beside(
            training.map(|t| {
                move || {
                    let t_munet = Instant::now();
                    let step = t.run(munet, config, rng);
                    (step, ms_since(t_munet))
                }
            }),
            || rasterizer.backward(&loss.cotangents),
        );
        let backward_ms = ms_since(t_backward);
        let munet_ms = trained.as_ref().map_or(0.0, |(_, ms)| *ms);
        if let Some(uncer) = trained.map(|(step, _)| step).transpose()?.flatten() {
            self.stats.last_uncer_loss = uncer;
        }
        let mut grads = grads?;
        let visible: Vec<bool> =
            grads.gaussians.iter().map(|g| g.to_array().iter().any(|v| *v != 0.0 && v.is_finite())).collect();
        let iso = isotropic_loss(&self.store.gaussians, &visible, self.config.iso_weight, &mut grads.gaussians);
        self.store.record_gradients(&grads.mean2d, &visible, self.map_camera.width, self.map_camera.height);
        self.store.adam.step(&mut self.store.gaussians, &grads.gaussians, &self.config.adam);
        let kf = &mut self.keyframes[slot];
        let mut exposure = [kf.exposure.a, kf.exposure.b];
        kf.exposure_adam.step(&mut exposure, loss.exposure_grad, self.config.exposure_lr);
        kf.exposure = Exposure { a: exposure[0], b: exposure[1] };
        let loss_ms = ms_since(t_start) - forward_ms - backward_ms;
        self.iteration += 1;
        let d = &self.config.densify;
        let mut densify_ms = 0.0;
        if self.iteration % d.interval == d.offset % d.interval {
            let t_densify = Instant::now();
            self.densify();
            densify_ms = ms_since(t_densify);
        }
        let s = &mut self.stats;
        s.iterations += 1;
        s.forward_ms_total += forward_ms;
        s.backward_ms_total += backward_ms;
        s.loss_ms_total += loss_ms;
        s.munet_ms_total += munet_ms;
        s.densify_ms_total += densify_ms;
        s.last_loss = loss.value + iso;
        s.last_color_loss = loss.color;
        s.last_depth_loss = loss.depth;
        Ok(())
    }

    /// Marks, both ways, the pixels of keyframe `slot` that one of the keyframes `others` sees
    /// through and theirs that `slot` sees through ([`super::free_space`]); nothing without
    /// [`MapperConfig::free_space_margin`] or depth.
    pub(super) fn mark_free_space(&mut self, slot: usize, others: std::ops::Range<usize>) {
        let Some(margin) = self.config.free_space_margin else { return };
        let camera = self.map_camera;
        let mut newly_in_slot = 0;
        let mut newly_in_others = 0;
        for other in others.filter(|o| *o != slot) {
            let (low, high) = (slot.min(other), slot.max(other));
            let (head, tail) = self.keyframes.split_at_mut(high);
            let (a, b) = (&mut head[low], &mut tail[0]);
            let (this, that) = if slot < other { (a, b) } else { (b, a) };
            let (Some(this_depth), Some(that_depth)) = (&this.depth, &that.depth) else { continue };
            let this_view = DepthView { camera_from_world: &this.camera_from_world, depth_m: this_depth };
            let that_view = DepthView { camera_from_world: &that.camera_from_world, depth_m: that_depth };
            newly_in_slot += mark_seen_through(&camera, this_view, that_view, margin, &mut this.moved);
            newly_in_others += mark_seen_through(&camera, that_view, this_view, margin, &mut that.moved);
        }
        let kf = &self.keyframes[slot];
        let marked = kf.moved.iter().filter(|m| **m).count();
        tracing::debug!(
            keyframe = kf.index,
            newly_in_slot,
            newly_in_others,
            moved_fraction = marked as f64 / kf.moved.len().max(1) as f64,
            "mapper free-space marks"
        );
    }

    /// Frames tracked between keyframes as free-space evidence ([`super::free_space`]): marks
    /// the pixels of the newest [`FREE_SPACE_VIEW_KEYFRAMES`] keyframes that a view sees through
    /// and removes the Gaussians whose centres one sees through. Nothing without
    /// [`MapperConfig::free_space_margin`].
    fn apply_free_space_views(&mut self, views: &[(Isometry3<f64>, Vec<f32>)]) {
        let Some(margin) = self.config.free_space_margin else { return };
        if views.is_empty() {
            return;
        }
        let camera = self.map_camera;
        let first = self.keyframes.len().saturating_sub(FREE_SPACE_VIEW_KEYFRAMES);
        let mut marked = 0;
        let mut keep = vec![true; self.store.len()];
        for (camera_from_world, depth_m) in views {
            let view = DepthView { camera_from_world, depth_m };
            for kf in &mut self.keyframes[first..] {
                let Some(depth) = &kf.depth else { continue };
                let source = DepthView { camera_from_world: &kf.camera_from_world, depth_m: depth };
                marked += mark_seen_through(&camera, source, view, margin, &mut kf.moved);
            }
            for (keep, g) in keep.iter_mut().zip(&self.store.gaussians) {
                if *keep && sees_through(&camera, view, &mean_in_camera(g, camera_from_world), margin) {
                    *keep = false;
                }
            }
        }
        let carved = keep.iter().filter(|k| !**k).count();
        if carved > 0 {
            self.store.retain(&keep);
        }
        tracing::debug!(views = views.len(), marked, carved, "mapper free space from tracked frames");
    }

    /// Prune and densify, with each Gaussian's largest screen radius over the window keyframes.
    fn densify(&mut self) {
        let n = self.keyframes.len();
        let window = &self.keyframes[n - self.config.window_size.min(n)..];
        let radii: Vec<f32> = self
            .store
            .gaussians
            .iter()
            .map(|g| {
                let splat = Splat::from_gaussian(g);
                window
                    .iter()
                    .filter_map(|k| project_splat(&splat, &self.map_camera, &k.camera_from_world))
                    .fold(0.0f32, |m, p| m.max(p.radius as f32))
            })
            .collect();
        let outcome: DensifyOutcome = densify_and_prune(
            &mut self.store,
            &radii,
            &self.config.densify,
            self.iteration,
            self.config.max_gaussians,
            &mut self.rng,
        );
        let t = &mut self.stats.densified;
        t.steps += 1;
        t.cloned += outcome.cloned as u64;
        t.split += outcome.split as u64;
        t.pruned += outcome.pruned as u64;
        self.stats.peak_gaussians = self.stats.peak_gaussians.max(self.store.len());
        debug_assert!(self.store.is_consistent());
        tracing::debug!(?outcome, gaussians = self.store.len(), "mapper densify");
    }

    /// Moves each named keyframe's Gaussians rigidly with its new pose (after bundle
    /// adjustment): `x ← world_from_camera_new · camera_from_world_old · x`, the same rotation
    /// applied to their quaternions. Unknown indices fail before anything moves. Returns the
    /// number of Gaussians moved.
    pub fn update_poses(&mut self, poses: &[(u32, Isometry3<f64>)]) -> Result<usize, EngineError> {
        let mut moves = Vec::with_capacity(poses.len());
        for (index, pose) in poses {
            let finite = pose.translation.vector.iter().chain(pose.rotation.coords.iter()).all(|v| v.is_finite());
            if !finite {
                return Err(EngineError::InvalidInput(format!("new pose of keyframe {index} is not finite")));
            }
            moves.push((self.slot_of(*index)?, *pose));
        }
        // The last pose given for a keyframe wins; every move is relative to the pose it had
        // before this call.
        let mut latest: Vec<Option<Isometry3<f64>>> = vec![None; self.keyframes.len()];
        for (slot, pose) in moves {
            latest[slot] = Some(pose);
        }
        let mut per_slot: Vec<Option<Isometry3<f64>>> = vec![None; self.keyframes.len()];
        for (slot, new) in latest.iter().enumerate() {
            if let Some(new) = new {
                per_slot[slot] = Some(new.inverse() * self.keyframes[slot].camera_from_world);
                self.keyframes[slot].camera_from_world = *new;
            }
        }
        let mut moved = 0;
        for (g, anchor) in self.store.gaussians.iter_mut().zip(&self.store.anchors) {
            let Some(delta) = per_slot.get(*anchor as usize).copied().flatten() else { continue };
            let p = delta * Point3::new(f64::from(g.mean[0]), f64::from(g.mean[1]), f64::from(g.mean[2]));
            g.mean = [p.x as f32, p.y as f32, p.z as f32];
            let norm = g.rotation.iter().map(|v| f64::from(*v).powi(2)).sum::<f64>().sqrt();
            let q: Quaternion<f64> = (delta.rotation * rotation_of(g)).into_inner() * norm;
            g.rotation = [q.w as f32, q.i as f32, q.j as f32, q.k as f32];
            moved += 1;
        }
        if !poses.is_empty() {
            self.version += 1;
        }
        Ok(moved)
    }

    /// The final refinement: `iterations` iterations on keyframes drawn uniformly from all of
    /// them (densification stays on schedule). Completes a warm-up that never filled. The same
    /// as [`Self::begin_refine`], [`Self::run_iterations`] to the end and [`Self::complete`].
    pub fn refine(&mut self, iterations: usize) -> Result<(), EngineError> {
        let mut job = self.begin_refine(iterations);
        self.run_iterations(&mut job, usize::MAX)?;
        self.complete(job);
        Ok(())
    }

    /// Renders the map seen by `camera` at `camera_from_world` (no exposure, no `u_map`).
    pub fn render(
        &mut self,
        camera: &PinholeCamera,
        camera_from_world: &Isometry3<f64>,
    ) -> Result<RenderedView, EngineError> {
        let render = self.rasterizer.forward(&self.store.gaussians, camera, camera_from_world)?;
        Ok(view_of(&render, Exposure::default(), None))
    }

    /// Renders keyframe `index` at the mapping camera and its pose, with its exposure and its
    /// `u_map` upsampled to the render.
    pub fn render_keyframe(&mut self, index: u32) -> Result<RenderedView, EngineError> {
        let slot = self.slot_of(index)?;
        let kf = &self.keyframes[slot];
        let pose = kf.camera_from_world;
        let exposure = kf.exposure;
        let u_map = match &kf.features {
            Some(f) => {
                let u = self.munet.mlp.forward(&f.data)?;
                let (w, h) = (self.map_camera.width, self.map_camera.height);
                Some(ImageF32 { width: w, height: h, data: upsample_u(&u, f, w as usize, h as usize)? })
            }
            None => None,
        };
        let render = self.rasterizer.forward(&self.store.gaussians, &self.map_camera, &pose)?;
        Ok(view_of(&render, exposure, u_map))
    }

    /// MUNet's `u_map` of keyframe `index` at its patch resolution; fails without features.
    pub fn u_map(&self, index: u32) -> Result<ImageF32, EngineError> {
        let kf = &self.keyframes[self.slot_of(index)?];
        let features = kf
            .features
            .as_ref()
            .ok_or_else(|| EngineError::InvalidInput(format!("keyframe {index} has no patch features")))?;
        self.munet.mlp.predict(features)
    }
}

/// One MUNet training step from the render of a keyframe, as [`Mapper::iterate`] hands it to
/// the thread beside the backward pass.
struct MunetStep<'a> {
    keyframe: &'a MapKeyframe,
    forward: &'a crate::uncertainty::mlp::MlpForward,
    render: &'a RenderOutput,
    /// The render after the keyframe's exposure.
    exposed: Vec<f32>,
}

impl MunetStep<'_> {
    /// Trains `munet` on the step; `L_uncer` when the trainer took a step.
    fn run(
        self,
        munet: &mut MunetTrainer,
        config: &MapperConfig,
        rng: &mut SplitMix64,
    ) -> Result<Option<f64>, EngineError> {
        let Some(features) = &self.keyframe.features else { return Ok(None) };
        let evidence = RenderEvidence {
            width: self.render.width as usize,
            height: self.render.height as usize,
            rendered: &self.exposed,
            observed: &self.keyframe.color,
            alpha: &self.render.alpha,
            depth: &self.render.depth,
            depth_prior: self.keyframe.depth.as_deref(),
        };
        let residuals = patch_residuals(&evidence, features.width, features.height, &config.munet)?;
        let step =
            munet.train(self.forward, features, &residuals, self.keyframe.confidence.as_deref(), &config.munet, rng)?;
        Ok(step.stepped.then_some(step.uncer))
    }
}

/// The render's colour after `exposure`.
fn exposed(render: &RenderOutput, exposure: Exposure) -> Vec<f32> {
    render.rgb.iter().map(|c| exposure.apply(*c)).collect()
}

fn view_of(render: &RenderOutput, exposure: Exposure, u_map: Option<ImageF32>) -> RenderedView {
    let (w, h) = (render.width, render.height);
    let rgb: Vec<f32> = render.rgb.iter().map(|c| exposure.apply(*c)).collect();
    let depth = render
        .depth
        .iter()
        .zip(&render.alpha)
        .map(|(d, a)| if *a >= RENDER_DEPTH_MIN_ALPHA { d / a } else { 0.0 })
        .collect();
    RenderedView {
        color: to_rgb8(&rgb, w, h),
        depth_m: DepthImage { width: w, height: h, data: depth },
        alpha: ImageF32 { width: w, height: h, data: render.alpha.clone() },
        u_map,
    }
}
