//! Mapping benchmark: maps synthetic sequences with ground-truth poses and sensor depth (no
//! tracker), with the uncertainty on and off, and scores the renders at the keyframe poses
//! against the static views (docs/DESIGN.md §6).
//!
//! `cargo run --release -p scout-bench --bin bench_mapping -- [--frames N] [--keyframe-every K]
//! [--sequences a,b] [--backend auto|reference|fast|gpu] [--width W --height H] [--uncertainty on,off]
//! [--munet-lr LR]` (`--help` explains each).
//!
//! The mapper runs with `MapperConfig::for_backend` (the `cpu` preset on either CPU path or
//! lavapipe).
//! Renders are scored at the mapping resolution against the noise-free static view downsampled
//! the same way: PSNR / SSIM on static pixels (no dynamic source pixel in the footprint), and
//! PSNR on the pixels where moving objects stood (at least half the footprint dynamic) — the "no
//! ghosts" measure. "input copy" is what rendering the input image itself would score there.

use std::time::Instant;

use clap::Parser;

use scout_slam::eval::render_quality::{psnr, ssim};
use scout_slam::features::FeatureExtractor;
use scout_slam::features::classical::ClassicalExtractor;
use scout_slam::gpu::{CpuRasterizer, GpuContext, GpuRasterizer, Rasterizer};
use scout_slam::image::resize::resize_f32;
use scout_slam::image::{ImageF32, RgbImage};
use scout_slam::map::{KeyframeData, Mapper, MapperConfig};
use scout_synth::{SynthConfig, SynthFrame, Synthesizer};

type BoxError = Box<dyn std::error::Error>;

/// Area resampling of an RGB image.
fn downsample(image: &RgbImage, width: u32, height: u32) -> RgbImage {
    let n = (image.width * image.height) as usize;
    let planes: Vec<ImageF32> = (0..3)
        .map(|c| {
            let data = (0..n).map(|p| f32::from(image.data[3 * p + c])).collect();
            resize_f32(&ImageF32 { width: image.width, height: image.height, data }, width, height)
        })
        .collect();
    let m = (width * height) as usize;
    let data = (0..m).flat_map(|p| planes.iter().map(move |pl| pl.data[p].round().clamp(0.0, 255.0) as u8)).collect();
    RgbImage { width, height, data }
}

/// Static and dynamic masks at `width × height` from a full-resolution dynamic mask (integer
/// downsampling factor): static where no source pixel is dynamic, dynamic where at least half are.
fn masks(frame: &SynthFrame, width: u32, height: u32) -> (Vec<bool>, Vec<bool>) {
    let (sw, sh) = (frame.color.width as usize, frame.color.height as usize);
    let (fx, fy) = (sw / width as usize, sh / height as usize);
    let mut stat = Vec::with_capacity((width * height) as usize);
    let mut dynm = Vec::with_capacity((width * height) as usize);
    for y in 0..height as usize {
        for x in 0..width as usize {
            let mut count = 0;
            for yy in y * fy..(y + 1) * fy {
                for xx in x * fx..(x + 1) * fx {
                    count += usize::from(frame.dynamic_mask[yy * sw + xx]);
                }
            }
            stat.push(count == 0);
            dynm.push(2 * count >= fx * fy);
        }
    }
    (stat, dynm)
}

#[derive(Debug, Default, Clone, Copy)]
struct Scores {
    psnr_static: f64,
    ssim_static: f64,
    psnr_dynamic: Option<f64>,
    copy_dynamic: Option<f64>,
    dynamic_keyframes: usize,
}

fn mean(values: &[f64]) -> Option<f64> {
    if values.is_empty() { None } else { Some(values.iter().sum::<f64>() / values.len() as f64) }
}

fn score(mapper: &mut Mapper, frames: &[SynthFrame]) -> Result<Scores, BoxError> {
    let (w, h) = (mapper.mapping_camera().width, mapper.mapping_camera().height);
    let (mut ps, mut ss, mut pd, mut cd) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for f in frames {
        let view = mapper.render_keyframe(f.index as u32)?;
        let reference = downsample(&f.static_color, w, h);
        let input = downsample(&f.color, w, h);
        let (stat, dynm) = masks(f, w, h);
        ps.push(psnr(&view.color, &reference, Some(&stat))?);
        ss.push(ssim(&view.color, &reference, Some(&stat))?);
        // Keyframes with a visible moving object (at least 20 mapping pixels of it).
        if dynm.iter().filter(|v| **v).count() >= 20 {
            pd.push(psnr(&view.color, &reference, Some(&dynm))?);
            cd.push(psnr(&input, &reference, Some(&dynm))?);
        }
    }
    Ok(Scores {
        psnr_static: mean(&ps).unwrap_or(f64::NAN),
        ssim_static: mean(&ss).unwrap_or(f64::NAN),
        psnr_dynamic: mean(&pd),
        copy_dynamic: mean(&cd),
        dynamic_keyframes: pd.len(),
    })
}

/// The rasteriser `backend` names, with its GPU context (kept to read device memory) if any.
fn rasterizer(backend: &str) -> Result<(Rasterizer, Option<GpuContext>), BoxError> {
    let rasterizer = match backend {
        "reference" => Rasterizer::Cpu(Box::new(CpuRasterizer::new())),
        "fast" => Rasterizer::fast_cpu(),
        "gpu" => Rasterizer::Gpu(Box::new(GpuRasterizer::new(GpuContext::new()?)?)),
        "auto" => Rasterizer::auto(),
        other => return Err(format!("unknown backend {other:?} (auto, reference, fast, gpu)").into()),
    };
    let context = match &rasterizer {
        Rasterizer::Gpu(g) => Some(g.context().clone()),
        _ => None,
    };
    Ok((rasterizer, context))
}

fn mib(bytes: u64) -> f64 {
    bytes as f64 / (1024.0 * 1024.0)
}

fn fmt(v: Option<f64>) -> String {
    v.map_or("–".into(), |v| format!("{v:.2}"))
}

/// Maps synthetic sequences at their true poses, uncertainty on and off, and scores the renders.
#[derive(Parser)]
struct Args {
    /// Frames of each sequence.
    #[arg(long, default_value_t = 200)]
    frames: usize,
    /// A keyframe every this many frames.
    #[arg(long, default_value_t = 8)]
    keyframe_every: usize,
    /// Synthetic presets, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = ["static_xyz", "dynamic_walk"].map(String::from))]
    sequences: Vec<String>,
    /// `auto` (a real GPU if there is one, else the fast CPU path), `reference` (the `f64` CPU
    /// reference), `fast` (the fast CPU path) or `gpu` (the default wgpu adapter, lavapipe
    /// included).
    #[arg(long, default_value = "auto")]
    backend: String,
    /// Input width in pixels (the intrinsics scale with it); the mapping resolution is the
    /// preset's fraction of it.
    #[arg(long, default_value_t = 320)]
    width: u32,
    /// Input height in pixels.
    #[arg(long, default_value_t = 240)]
    height: u32,
    /// Uncertainty settings to run, comma-separated: `on`, `off`.
    #[arg(long, value_delimiter = ',', default_values_t = ["on", "off"].map(String::from))]
    uncertainty: Vec<String>,
    /// Mapper preset: `auto` (`paper` on a real GPU, `cpu` on the CPU paths and lavapipe),
    /// `paper` (docs/DESIGN.md §4.6: full resolution, 450 iterations per keyframe) or `cpu`.
    #[arg(long, default_value = "auto")]
    preset: String,
    /// Final refinement iterations after the last keyframe (default: the preset's; the paper's
    /// 20,000 take long even on a GPU).
    #[arg(long)]
    refine: Option<usize>,
    /// MUNet trains every this many iterations (default: the preset's).
    #[arg(long)]
    munet_every: Option<usize>,
    /// Run MUNet only on its training iterations, reusing each keyframe's last `u` in between
    /// (`true` / `false`; default: the preset's).
    #[arg(long)]
    munet_weights_on_training: Option<bool>,
    /// MUNet's AdamW learning rate (default: the preset's).
    #[arg(long)]
    munet_lr: Option<f64>,
    /// Cells per MUNet training step, a random batch of the keyframe's (0: all; default: the
    /// preset's).
    #[arg(long)]
    munet_batch: Option<usize>,
    /// Optimisation iterations after each keyframe once the map is initialised (default: the
    /// preset's).
    #[arg(long)]
    iterations: Option<usize>,
    /// The free-space test between keyframes: its margin (a fraction of depth), or `off`
    /// (default: the preset's).
    #[arg(long)]
    free_space: Option<String>,
}

/// The median of `values`, or `None` when there are none.
fn median(values: &[f64]) -> Option<f64> {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(sorted[n / 2]),
        _ => Some(0.5 * (sorted[n / 2 - 1] + sorted[n / 2])),
    }
}

fn main() -> Result<(), BoxError> {
    let Args {
        frames,
        keyframe_every: every,
        sequences,
        backend,
        width,
        height,
        uncertainty: modes,
        preset,
        refine,
        munet_every,
        munet_weights_on_training,
        munet_lr,
        munet_batch,
        iterations,
        free_space,
    } = Args::parse();
    let free_space = match free_space.as_deref() {
        None => None,
        Some("off") => Some(None),
        Some(margin) => Some(Some(margin.parse::<f32>().map_err(|e| format!("--free-space {margin:?}: {e}"))?)),
    };
    if every == 0 {
        return Err("keyframe_every must be at least 1".into());
    }
    let mut rows = Vec::new();
    for name in &sequences {
        let config = SynthConfig::preset(name).ok_or_else(|| format!("unknown preset {name}"))?;
        let synth = Synthesizer::new(SynthConfig { frames, width, height, ..config })?;
        let mut extractor = ClassicalExtractor::with_defaults();
        let start = Instant::now();
        let keyframes: Vec<SynthFrame> = (0..frames).step_by(every).map(|i| synth.frame(i)).collect();
        let features = keyframes.iter().map(|f| extractor.extract(&f.color)).collect::<Result<Vec<_>, _>>()?;
        eprintln!(
            "{name}: {} keyframes rendered and described in {:.1} s",
            keyframes.len(),
            start.elapsed().as_secs_f64()
        );
        for mode in &modes {
            let uncertainty = match mode.as_str() {
                "on" => true,
                "off" => false,
                other => return Err(format!("unknown uncertainty setting {other:?} (on, off)").into()),
            };
            let (rasterizer, gpu) = rasterizer(&backend)?;
            let backend_name = rasterizer.backend_name();
            let base = match preset.as_str() {
                "auto" => MapperConfig::for_backend(&rasterizer),
                "paper" => MapperConfig::paper(),
                "cpu" => MapperConfig::cpu(),
                other => return Err(format!("unknown preset {other:?} (auto, paper, cpu)").into()),
            };
            let mut config = MapperConfig { use_uncertainty: uncertainty, ..base };
            if let Some(lr) = munet_lr {
                config.munet.optimizer.learning_rate = lr;
            }
            if let Some(every) = munet_every {
                config.munet_every = every;
            }
            if let Some(reuse) = munet_weights_on_training {
                config.munet_weights_on_training = reuse;
            }
            if let Some(cells) = munet_batch {
                config.munet.batch_cells = cells;
            }
            if let Some(iterations) = iterations {
                config.iterations_per_keyframe = iterations;
            }
            if let Some(margin) = free_space {
                config.free_space_margin = margin;
            }
            let refine = refine.unwrap_or(config.final_refine_iterations);
            let warmup = config.warmup_keyframes;
            let mut mapper = Mapper::new(synth.camera(), config, rasterizer)?;
            let start = Instant::now();
            let mut keyframe_ms = Vec::with_capacity(keyframes.len());
            for (f, feat) in keyframes.iter().zip(&features) {
                let added = Instant::now();
                mapper.add_keyframe(KeyframeData {
                    index: f.index as u32,
                    timestamp_s: f.timestamp_s,
                    camera_from_world: f.world_from_camera.inverse(),
                    color: f.color.clone(),
                    depth_m: Some(f.depth.clone()),
                    patch_features: Some(feat.clone()),
                    tua_confidence: None,
                    free_space_views: Vec::new(),
                })?;
                keyframe_ms.push(added.elapsed().as_secs_f64() * 1e3);
            }
            // A steady keyframe: one after the warm-up keyframes and the initial optimisation,
            // mapped with the preset's iterations per keyframe (the median resists a noisy machine).
            let steady_ms = median(keyframe_ms.get(warmup..).unwrap_or_default());
            let mapping_s = start.elapsed().as_secs_f64();
            mapper.refine(refine)?;
            let total_s = start.elapsed().as_secs_f64();
            let gpu_memory = gpu.as_ref().and_then(GpuContext::memory_bytes);
            let scores = score(&mut mapper, &keyframes)?;
            let stats = mapper.stats();
            let cam = *mapper.mapping_camera();
            eprintln!(
                "{name} uncertainty {}: {:.1} s mapping + {:.1} s refine, {} iterations (ms each: forward with \
                 MUNet's beside it {:.1}, backward with MUNet's training beside it {:.1} (training alone {:.1}), \
                 loss and Adam {:.1}, densify {:.1}), PSNR static {:.2}, dynamic {}",
                if uncertainty { "on" } else { "off" },
                mapping_s,
                total_s - mapping_s,
                stats.iterations,
                stats.forward_ms_per_iteration(),
                stats.backward_ms_per_iteration(),
                stats.munet_ms_total / stats.iterations.max(1) as f64,
                stats.loss_ms_total / stats.iterations.max(1) as f64,
                stats.densify_ms_total / stats.iterations.max(1) as f64,
                scores.psnr_static,
                fmt(scores.psnr_dynamic)
            );
            rows.push(format!(
                "| {name} | {} | {}x{} | {} | {:.2} | {:.3} | {} ({} kf) | {} | {:.1} | {:.1} | {:.1} | {:.0} | {} | {} | {:.0} | {} | {} | {backend_name} |",
                if uncertainty { "on" } else { "off" },
                cam.width,
                cam.height,
                keyframes.len(),
                scores.psnr_static,
                scores.ssim_static,
                fmt(scores.psnr_dynamic),
                scores.dynamic_keyframes,
                fmt(scores.copy_dynamic),
                stats.forward_ms_per_iteration(),
                stats.backward_ms_per_iteration(),
                stats.total_ms_per_iteration(),
                stats.ms_per_keyframe(),
                steady_ms.map_or("–".into(), |ms| format!("{ms:.0}")),
                stats.gaussians,
                total_s,
                scout_bench::peak_rss_mib().map_or("–".into(), |m| format!("{m:.0}")),
                gpu_memory.map_or("–".into(), |(_, reserved)| format!("{:.0}", mib(reserved))),
            ));
        }
    }
    println!(
        "| sequence | uncertainty | mapping res | keyframes | PSNR static (dB) | SSIM static | PSNR where objects stood (dB) | input copy there (dB) | fwd ms/it | bwd ms/it | total ms/it | ms/keyframe | steady keyframe ms (median) | Gaussians | total s | peak RSS MiB | GPU memory MiB | backend |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for row in rows {
        println!("{row}");
    }
    Ok(())
}
