//! MUNet and tracking-adapter micro-benchmark: one forward and backward pass over a keyframe's
//! classical feature map (what every bootstrap step and adapter step of the tracker's training
//! does per source keyframe), through the map's vectors (`W·x`, 384 channels, the baseline) and
//! through the extractor's shorter basis (`(W·basis)·c`, 178 coefficients), in the same process
//! on the same maps, as ms per pass and as a ratio to the baseline.
//!
//! `cargo run --release -p scout-bench --bin bench_munet -- [--maps N] [--iterations K]
//! [--frames N] [--preset NAME]`
//!
//! The maps are the classical features of `N` frames of the `dynamic_walk` sequence at the
//! tracker's processing size (512×384, 36×27 cells). The two paths alternate call by call, so a
//! machine whose speed drifts (a shared VM) slows both alike; the figures are medians over `K`
//! calls per map. The gradients of both paths are compared (largest relative difference
//! printed), so a fast wrong path cannot pass for a fast one.
//!
//! Then the whole default tracker (the BA tracker with dual uncertainty, as a default server
//! session runs it, mapping off) on `--frames` frames of `--preset` at 640×480, twice in the
//! same process: once as it is and once with an extractor that gives the same maps without
//! their basis (the baseline). The two trackers take the frames in turns, so both see the same
//! machine; printed are each one's tracking ms per frame, the ratio, and both ATEs (the same up
//! to rounding).

use std::time::Instant;

use clap::Parser;

use scout_server::options::{Device, ResolvedPipeline};
use scout_slam::EngineError;
use scout_slam::eval::{Alignment, DEFAULT_MAX_DT_S, absolute_trajectory_error};
use scout_slam::features::FeatureExtractor;
use scout_slam::features::FeatureMap;
use scout_slam::features::classical::ClassicalExtractor;
use scout_slam::image::RgbImage;
use scout_slam::io::TrajectoryEntry;
use scout_slam::track::bundle::BundleTracker;
use scout_slam::uncertainty::lora::{DEFAULT_RANK, Lora};
use scout_slam::uncertainty::mlp::Mlp;
use scout_synth::{SynthConfig, Synthesizer};

type BoxError = Box<dyn std::error::Error>;

/// Times MUNet's and the adapter's forward and backward passes, dense against compact.
#[derive(Parser)]
struct Args {
    /// Keyframe maps (frames of `dynamic_walk`, 10 apart).
    #[arg(long, default_value_t = 4)]
    maps: usize,
    /// Timed calls per map and path (after one warm-up call).
    #[arg(long, default_value_t = 20)]
    iterations: usize,
    /// Frames of the whole-tracker comparison (0: skip it).
    #[arg(long, default_value_t = 120)]
    frames: usize,
    /// Synthetic sequence of the whole-tracker comparison (at 640×480).
    #[arg(long, default_value = "dynamic_walk")]
    preset: String,
}

/// The classical extractor without the basis: what the networks saw before they used it.
struct WithoutBasis(ClassicalExtractor);

impl FeatureExtractor for WithoutBasis {
    fn name(&self) -> &str {
        "classical-without-basis"
    }

    fn channels(&self) -> usize {
        self.0.channels()
    }

    fn extract(&mut self, image: &RgbImage) -> Result<FeatureMap, EngineError> {
        let map = self.0.extract(image)?;
        Ok(FeatureMap::new(map.width, map.height, map.channels, map.data))
    }
}

/// The default tracker with the extractor as it is against [`WithoutBasis`], frames in turns.
fn compare_trackers(frames: usize, preset: &str) -> Result<(), BoxError> {
    let server_config = scout_server::Config::in_process();
    let options = scout_server::options::SessionOptions { mapping: Some(false), ..Default::default() };
    let resolved = ResolvedPipeline::resolve(&server_config, &options, false, Device { gpu: false })?;
    let mut config = resolved.pipeline_config(&server_config).bundle;
    if config.uncertainty.is_none() {
        return Err("the default pipeline has no uncertainty: nothing to compare".into());
    }
    if let Some(consistency) = config.consistency.as_mut() {
        // As the pipeline sets it without DINOv2.
        consistency.use_features = false;
    }
    let synth_config = SynthConfig::preset(preset).ok_or_else(|| format!("unknown preset {preset}"))?;
    let synth = Synthesizer::new(SynthConfig { frames, width: 640, height: 480, ..synth_config })?;
    let camera = synth.camera();
    let mut baseline = BundleTracker::new(&camera, config.clone(), false)?;
    baseline.set_feature_extractor(Box::new(WithoutBasis(ClassicalExtractor::with_defaults())))?;
    let mut compact = BundleTracker::new(&camera, config, false)?;
    let (mut baseline_s, mut compact_s) = (0.0f64, 0.0f64);
    let (mut baseline_poses, mut compact_poses) = (Vec::new(), Vec::new());
    let bar = indicatif::ProgressBar::new(frames as u64);
    for index in 0..frames {
        let frame = synth.frame(index);
        for (tracker, seconds, poses) in
            [(&mut baseline, &mut baseline_s, &mut baseline_poses), (&mut compact, &mut compact_s, &mut compact_poses)]
        {
            let start = Instant::now();
            let tracked = tracker.track(frame.timestamp_s, &frame.color, Some(&frame.depth))?;
            *seconds += start.elapsed().as_secs_f64();
            poses
                .push(TrajectoryEntry { timestamp_s: frame.timestamp_s, world_from_camera: tracked.world_from_camera });
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let ground_truth = synth.ground_truth();
    let ate = |poses: &[TrajectoryEntry]| -> Result<f64, BoxError> {
        let gt: Vec<TrajectoryEntry> = ground_truth
            .iter()
            .map(|&(timestamp_s, world_from_camera)| TrajectoryEntry { timestamp_s, world_from_camera })
            .collect();
        Ok(absolute_trajectory_error(&gt, poses, Alignment::Se3, DEFAULT_MAX_DT_S)?.rmse_m * 100.0)
    };
    let per_frame = |seconds: f64| 1e3 * seconds / frames as f64;
    println!();
    println!("whole default tracker, {preset} 640×480, {frames} frames in turns (tracking only, poses as tracked):");
    println!("| features | ms/frame | ratio | ATE (cm) |");
    println!("|---|---:|---:|---:|");
    println!("| without the basis (baseline) | {:.1} | 1.00 | {:.2} |", per_frame(baseline_s), ate(&baseline_poses)?);
    println!(
        "| with the basis | {:.1} | {:.2} | {:.2} |",
        per_frame(compact_s),
        compact_s / baseline_s,
        ate(&compact_poses)?
    );
    Ok(())
}

/// One timed pass: forward, then backward of `L = Σ g·u`; returns the flattened gradient.
type Pass<'a> = dyn Fn(&FeatureMap) -> Result<Vec<f32>, BoxError> + 'a;

/// Median ms of each path over `iterations` alternating calls per map, and the largest relative
/// gradient difference between them.
fn compare(maps: &[(FeatureMap, FeatureMap)], iterations: usize, pass: &Pass<'_>) -> Result<(f64, f64, f64), BoxError> {
    let (mut dense_ms, mut compact_ms) = (Vec::new(), Vec::new());
    let mut worst = 0.0f64;
    for (dense, compact) in maps {
        let (a, b) = (pass(dense)?, pass(compact)?);
        let scale = a.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-12);
        let diff = a.iter().zip(&b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
        worst = worst.max(f64::from(diff / scale));
        for _ in 0..iterations {
            let start = Instant::now();
            pass(dense)?;
            dense_ms.push(start.elapsed().as_secs_f64() * 1e3);
            let start = Instant::now();
            pass(compact)?;
            compact_ms.push(start.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok((median(&mut dense_ms), median(&mut compact_ms), worst))
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values.get(values.len() / 2).copied().unwrap_or(f64::NAN)
}

fn main() -> Result<(), BoxError> {
    let args = Args::parse();
    let preset = SynthConfig::preset("dynamic_walk").ok_or("the dynamic_walk preset is missing")?;
    let frames = 10 * args.maps.max(1);
    let synth = Synthesizer::new(SynthConfig { frames, width: 512, height: 384, ..preset })?;
    let mut extractor = ClassicalExtractor::with_defaults();
    let mut maps = Vec::new();
    for index in (0..frames).step_by(10) {
        let compact = extractor.extract(&synth.frame(index).color)?;
        if compact.compact().is_none() {
            return Err("the classical extractor gave no compact coefficients".into());
        }
        // The same vectors without the basis: the network takes `W·x`.
        let dense = FeatureMap::new(compact.width, compact.height, compact.channels, compact.data.clone());
        maps.push((dense, compact));
    }
    let cells = maps[0].0.width * maps[0].0.height;
    // ∂L/∂u of a linear test loss, the same for both paths.
    let du: Vec<f32> = (0..cells).map(|c| ((c * 7919) % 101) as f32 / 101.0 - 0.5).collect();

    let munet = Mlp::munet(1);
    let munet_pass = |map: &FeatureMap| -> Result<Vec<f32>, BoxError> {
        let forward = munet.forward_features(map)?;
        Ok(munet.backward(&forward, &du)?.flatten())
    };
    let mut lora = Lora::new(&munet, DEFAULT_RANK, 2)?;
    // Non-zero B, as after the adapter's first steps.
    let trained: Vec<f32> = lora
        .parameters()
        .iter()
        .enumerate()
        .map(|(k, &v)| if v == 0.0 { 1e-3 * ((k % 13) as f32 - 6.0) } else { v })
        .collect();
    lora.set_parameters(&trained)?;
    let lora_pass = |map: &FeatureMap| -> Result<Vec<f32>, BoxError> {
        let forward = lora.forward_features(&munet, map)?;
        Ok(lora.backward(&forward, &du)?)
    };
    let forward_pass = |map: &FeatureMap| -> Result<Vec<f32>, BoxError> { Ok(munet.forward_features(map)?.u) };

    println!("{} maps of {cells} cells (36×27), {} calls each per path, medians", maps.len(), args.iterations);
    println!("| pass | dense ms | compact ms | compact / dense | largest relative difference |");
    println!("|---|---:|---:|---:|---:|");
    let cases: [(&str, &Pass<'_>); 3] = [
        ("MUNet forward + backward", &munet_pass),
        ("adapter forward + backward", &lora_pass),
        ("MUNet forward", &forward_pass),
    ];
    for (name, pass) in cases {
        let (dense, compact, worst) = compare(&maps, args.iterations, pass)?;
        println!("| {name} | {dense:.2} | {compact:.2} | {:.2} | {worst:.1e} |", compact / dense);
    }
    if args.frames > 0 {
        compare_trackers(args.frames, &args.preset)?;
    }
    Ok(())
}
