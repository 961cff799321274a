//! Uncertainty ablation on the dynamic synthetic sequences: the bundle-adjustment tracker (RGB-D)
//! with uniform BA weights (uncertainty off, the baseline) against uncertainty-weighted BA with
//! each confidence rule, in the same process on the same frames; ATE, ms per keyframe, and the
//! dynamic-mask quality of thresholded `u_track` (IoU, precision, recall against the generator's
//! exact masks, at patch resolution, over every keyframe's newest map and the maps of the
//! keyframe candidates that BA removed as redundant).
//!
//! `cargo run --release -p scout-bench --bin bench_uncertainty -- [--frames N] [PRESET...]`
//!
//! Diagnostics and overrides are flags (`--help` lists them): `--err-trace` prints every
//! keyframe's mean `u_track` on static and dynamic cells and the aligned position error every
//! `--err-step` frames beside the people's coverage; `--online-trace` the live estimate's error;
//! `--seeds n` repeats each uncertainty case over n MUNet initialisations; `--mapped` runs the
//! uncertainty cases through the whole pipeline with the mapper on (`cpu` preset); `--oracle`
//! adds a case whose BA confidences come from the generator's exact masks (what a perfect
//! uncertainty would give; needs the engine's `research` feature, which this crate turns on).

use std::collections::HashMap;
use std::time::Instant;

use clap::Parser;

use scout_slam::eval::{Alignment, DEFAULT_MAX_DT_S, absolute_trajectory_error};
use scout_slam::image::ImageF32;
use scout_slam::io::TrajectoryEntry;
use scout_slam::map::MapperConfig;
use scout_slam::pipeline::{InputFrame, MappingSettings, Pipeline, PipelineConfig, TrackerKind};
use scout_slam::track::bundle::{BundleConfig, BundleTracker, PhotometricRefinement};
use scout_slam::track::uncertainty::TrackUncertaintyConfig;
use scout_slam::uncertainty::confidence::{ConfidenceConfig, ConfidenceRule};
use scout_synth::{SynthConfig, SynthFrame, Synthesizer};

/// `u_track` above this marks a cell dynamic: where the paper rule's confidence `1/u²` drops
/// below 1 (the code rule's is below 0.01 there).
const DYNAMIC_U: f32 = 1.0;

/// The oracle case (`--oracle`) weights a grid cell as dynamic above this dynamic fraction.
const ORACLE_DYNAMIC_FRACTION: f32 = 0.3;

/// Uncertainty ablation: uniform BA weights against uncertainty-weighted BA per confidence rule.
#[derive(Parser)]
struct Args {
    /// Frames of each sequence.
    #[arg(long, default_value_t = 300)]
    frames: usize,
    /// Synthetic presets.
    #[arg(default_values_t = ["dynamic_walk", "dynamic_crowd", "dynamic_static_cam", "dynamic_rpy"].map(String::from))]
    presets: Vec<String>,
    /// Add a case with confidences from the generator's exact masks.
    #[arg(long)]
    oracle: bool,
    /// Run only the uncertainty cases whose name contains this (for example `code`).
    #[arg(long, default_value = "")]
    rules: String,
    /// Run the uncertainty cases through the whole pipeline with the mapper on.
    #[arg(long)]
    mapped: bool,
    /// Repeat each uncertainty case over this many MUNet initialisations.
    #[arg(long, default_value_t = 1)]
    seeds: u64,
    /// Print per-keyframe `u_track` means and aligned errors.
    #[arg(long)]
    err_trace: bool,
    /// Frames between the aligned errors `--err-trace` prints.
    #[arg(long, default_value_t = 10)]
    err_step: usize,
    /// Print the live estimate's error, inlier ratio and flow.
    #[arg(long)]
    online_trace: bool,
    /// Print where false alarms sit and the `u_track` quantiles.
    #[arg(long)]
    u_debug: bool,
    /// Print every scored map as text (`#` found, `+` false alarm, `-` missed).
    #[arg(long)]
    u_dump: bool,
    /// The keyframe flow threshold, px (how sensitive a sequence is to where keyframes fall).
    #[arg(long)]
    keyframe_flow_px: Option<f64>,
    /// The forced keyframe interval, frames.
    #[arg(long)]
    max_keyframe_gap: Option<usize>,
    /// Force a keyframe when the newest is this many frames old (0 off).
    #[arg(long)]
    max_keyframe_age: Option<usize>,
    /// Keep forced keyframes that BA finds redundant.
    #[arg(long)]
    keep_forced: bool,
    /// Turn on the photometric refinement of frame poses.
    #[arg(long)]
    refine: bool,
    /// MUNet bootstrap learning rate.
    #[arg(long)]
    boot_lr: Option<f64>,
    /// MUNet bootstrap steps per BA call.
    #[arg(long)]
    boot_steps: Option<u32>,
    /// MFC's inconsistency limit (1 or more: off).
    #[arg(long)]
    max_inconsistent: Option<f32>,
    /// Training calls before the TUA starts.
    #[arg(long)]
    warmup_calls: Option<u32>,
    /// Steps of each warm-up call.
    #[arg(long)]
    warmup_steps: Option<u32>,
    /// Source keyframes per training call.
    #[arg(long)]
    train_sources: Option<usize>,
    /// 0: own confidence only; 1: weight both ends in motion-only tracking; 2: in BA too.
    #[arg(long)]
    target_conf: Option<u8>,
    /// MFC's occlusion margin (0 off).
    #[arg(long)]
    occ_margin: Option<f32>,
    /// MFC's free-space margin (0 off).
    #[arg(long)]
    free_margin: Option<f32>,
    /// Passes of the `u_track` smoothing.
    #[arg(long)]
    smooth: Option<u32>,
    /// The occlusion test's threshold (0 off).
    #[arg(long)]
    occlusion: Option<f32>,
}

struct Outcome {
    ate_m: f64,
    keyframe_ms: f64,
    keyframes: usize,
    mask: Option<(f64, f64, f64)>,
}

/// The fraction of dynamic pixels of each patch cell of a `cw × ch` grid over the whole image.
fn dynamic_fraction(frame: &SynthFrame, width: u32, height: u32, cw: usize, ch: usize) -> Vec<f32> {
    let mut count = vec![0usize; cw * ch];
    let mut dynamic = vec![0usize; cw * ch];
    for y in 0..height as usize {
        for x in 0..width as usize {
            let cell = (y * ch / height as usize) * cw + x * cw / width as usize;
            count[cell] += 1;
            dynamic[cell] += usize::from(frame.dynamic_mask[y * width as usize + x]);
        }
    }
    count.iter().zip(&dynamic).map(|(&n, &d)| d as f32 / n.max(1) as f32).collect()
}

/// BA confidences from the generator's exact masks: a grid cell more than
/// [`ORACLE_DYNAMIC_FRACTION`] dynamic gets the code rule's floor, every other cell 1.
fn oracle_confidences(
    frames: &[SynthFrame],
    synth: &Synthesizer,
    grid_width: usize,
    grid_height: usize,
) -> Vec<Vec<f32>> {
    let config = synth.config();
    frames
        .iter()
        .map(|frame| {
            dynamic_fraction(frame, config.width, config.height, grid_width, grid_height)
                .iter()
                .map(|&f| if f > ORACLE_DYNAMIC_FRACTION { 0.01 } else { 1.0 })
                .collect()
        })
        .collect()
}

fn run(args: &Args, frames: &[SynthFrame], synth: &Synthesizer, config: BundleConfig, oracle: bool) -> Outcome {
    let mut tracker = BundleTracker::new(&synth.camera(), config, false).expect("valid camera");
    if oracle {
        let grid = tracker.grid_camera();
        let masks = oracle_confidences(frames, synth, grid.width as usize, grid.height as usize);
        tracker.set_confidence_override(Some(Box::new(move |frame| masks.get(frame).cloned())));
    }
    let mut truth = Vec::new();
    let mut latest_u: HashMap<usize, (usize, ImageF32)> = HashMap::new();
    // The maps of removed keyframe candidates, with their frame index.
    let mut candidate_u: Vec<(usize, ImageF32)> = Vec::new();
    let (mut key_ms, mut key_n) = (0.0, 0usize);
    let mut online_first = None;
    for (i, frame) in frames.iter().enumerate() {
        let t = Instant::now();
        let result = tracker.track(frame.timestamp_s, &frame.color, Some(&frame.depth)).expect("frame tracks");
        if result.keyframe.is_some() {
            key_ms += t.elapsed().as_secs_f64() * 1e3;
            key_n += 1;
        }
        truth.push(TrajectoryEntry { timestamp_s: frame.timestamp_s, world_from_camera: frame.world_from_camera });
        if let (None, Some(u)) = (result.keyframe, &result.u_track) {
            candidate_u.push((i, u.clone()));
        }
        if args.online_trace {
            // The live estimate against the truth, both relative to the first frame (no alignment).
            let first_estimate = *online_first.get_or_insert(result.world_from_camera);
            let estimate = first_estimate.inverse() * result.world_from_camera;
            let actual = frames[0].world_from_camera.inverse() * frame.world_from_camera;
            let error_mm = (estimate.translation.vector - actual.translation.vector).norm() * 1e3;
            if i % 3 == 0 || result.keyframe.is_some() {
                eprintln!(
                    "online frame {i}: {error_mm:.1} mm inl {:.2} flow {:.1} it {}{}",
                    result.inlier_ratio,
                    result.mean_flow_px,
                    result.iterations,
                    if result.keyframe.is_some() { " (kf)" } else { "" }
                );
            }
        }
        // Keep each keyframe's newest u_track (it is refreshed while the keyframe trains).
        let newest = tracker.keyframe_count();
        for k in newest.saturating_sub(8)..newest {
            if let Some(u) = tracker.u_track(k) {
                let frame_index = latest_u.get(&k).map_or(i, |(f, _)| *f);
                latest_u.insert(k, (frame_index, u.clone()));
            }
        }
        if let (Some(k), true) = (result.keyframe, args.err_trace)
            && let Some(u) = tracker.u_track(k)
        {
            let config = synth.config();
            let fraction = dynamic_fraction(frame, config.width, config.height, u.width as usize, u.height as usize);
            let (mut s, mut d) = ((0.0f32, 0usize), (0.0f32, 0usize));
            for (&u, &f) in u.data.iter().zip(&fraction) {
                let slot = if f > 0.5 { &mut d } else { &mut s };
                slot.0 += u;
                slot.1 += 1;
            }
            eprintln!(
                "keyframe {k} at frame {i}: mean u static {:.2} ({} cells), dynamic {:.2} ({} cells)",
                s.0 / s.1.max(1) as f32,
                s.1,
                d.0 / d.1.max(1) as f32,
                d.1
            );
        }
        if let Some(k) = result.keyframe {
            if let Some(entry) = latest_u.get_mut(&k) {
                entry.0 = i;
            } else if let Some(u) = tracker.u_track(k) {
                latest_u.insert(k, (i, u.clone()));
            }
        }
    }
    tracker.finish().expect("final BA");
    let estimate: Vec<TrajectoryEntry> = tracker
        .trajectory()
        .into_iter()
        .map(|(timestamp_s, world_from_camera, _)| TrajectoryEntry { timestamp_s, world_from_camera })
        .collect();
    let ate = absolute_trajectory_error(&truth, &estimate, Alignment::Se3, DEFAULT_MAX_DT_S).expect("ATE");
    if args.err_trace {
        // Per-frame position error after the alignment, beside how much of the view people cover.
        let config = synth.config();
        for (i, (estimate, truth)) in estimate.iter().zip(&truth).enumerate().step_by(args.err_step.max(1)) {
            let position = ate.alignment.transform_point(&estimate.world_from_camera.translation.vector.into());
            let error_mm = (position.coords - truth.world_from_camera.translation.vector).norm() * 1e3;
            let dynamic = dynamic_fraction(&frames[i], config.width, config.height, 1, 1)[0];
            eprintln!("frame {i:3}: error {error_mm:6.1} mm, people cover {:3.0} %", dynamic * 100.0);
        }
    }
    let keyframe_frames: HashMap<usize, usize> =
        tracker.trajectory().iter().enumerate().filter_map(|(i, (_, _, k))| k.map(|k| (k, i))).collect();
    let (mut static_u, mut dynamic_u) = (Vec::new(), Vec::new());
    let mut ring = [(0usize, 0usize); 2];
    let mut far_flagged_by_border = [0usize; 4];
    for (k, (_, u)) in &latest_u {
        let Some(&frame_index) = keyframe_frames.get(k) else { continue };
        let config = synth.config();
        let fraction =
            dynamic_fraction(&frames[frame_index], config.width, config.height, u.width as usize, u.height as usize);
        for (&u, &f) in u.data.iter().zip(&fraction) {
            if f > 0.5 { dynamic_u.push(u) } else { static_u.push(u) }
        }
        // Where the false positives sit: static cells within two cells of a dynamic one
        // (the descriptor's support reaches that far) against the rest.
        let (w, h) = (u.width as usize, u.height as usize);
        for (i, (&u, &f)) in u.data.iter().zip(&fraction).enumerate() {
            if f > 0.5 {
                continue;
            }
            let (x, y) = (i % w, i / w);
            let near = (y.saturating_sub(2)..(y + 3).min(h))
                .any(|yy| (x.saturating_sub(2)..(x + 3).min(w)).any(|xx| fraction[yy * w + xx] > 0.5));
            let slot = &mut ring[usize::from(near)];
            slot.0 += usize::from(u > DYNAMIC_U);
            slot.1 += 1;
            if !near && u > DYNAMIC_U {
                let border = x.min(y).min(w - 1 - x).min(h - 1 - y);
                far_flagged_by_border[border.min(3)] += 1;
            }
        }
    }
    if args.u_debug {
        eprintln!(
            "static cells flagged: {} of {} far from people, {} of {} within two cells of them",
            ring[0].0, ring[0].1, ring[1].0, ring[1].1
        );
        eprintln!("far flagged cells by distance to the border (0, 1, 2, 3+ cells): {far_flagged_by_border:?}");
    }
    if args.u_debug {
        for v in [&mut static_u, &mut dynamic_u] {
            v.sort_by(f32::total_cmp);
        }
        let q = |v: &Vec<f32>, p: f64| v.get(((v.len() as f64 - 1.0) * p) as usize).copied().unwrap_or(f32::NAN);
        eprintln!(
            "static u q10/50/90 {:.2} {:.2} {:.2}; dynamic {:.2} {:.2} {:.2}",
            q(&static_u, 0.1),
            q(&static_u, 0.5),
            q(&static_u, 0.9),
            q(&dynamic_u, 0.1),
            q(&dynamic_u, 0.5),
            q(&dynamic_u, 0.9)
        );
        let best = (1..60)
            .map(|t| t as f32 * 0.05)
            .map(|t| {
                let tp = dynamic_u.iter().filter(|&&u| u > t).count();
                let fp = static_u.iter().filter(|&&u| u > t).count();
                let fn_ = dynamic_u.len() - tp;
                (tp as f64 / (tp + fp + fn_).max(1) as f64, t)
            })
            .fold((0.0, 0.0), |a, b| if b.0 > a.0 { b } else { a });
        eprintln!("best IoU {:.2} at u > {:.2}", best.0, best.1);
    }
    let scored = latest_u
        .iter()
        .filter_map(|(k, (_, u))| Some((*keyframe_frames.get(k)?, u)))
        .chain(candidate_u.iter().map(|(i, u)| (*i, u)));
    let mask = score_mask(frames, synth, scored, args.u_dump);
    Outcome { ate_m: ate.rmse_m, keyframe_ms: key_ms / key_n.max(1) as f64, keyframes: tracker.keyframe_count(), mask }
}

/// IoU, precision and recall of `u > DYNAMIC_U` against the cells more than half covered by
/// people, over `(frame index, u_track)` pairs; `None` without any map.
fn score_mask<'a>(
    frames: &[SynthFrame],
    synth: &Synthesizer,
    maps: impl Iterator<Item = (usize, &'a ImageF32)>,
    dump: bool,
) -> Option<(f64, f64, f64)> {
    let config = synth.config();
    let (mut tp, mut fp, mut fn_, mut any) = (0usize, 0usize, 0usize, false);
    for (frame_index, u) in maps {
        any = true;
        let fraction =
            dynamic_fraction(&frames[frame_index], config.width, config.height, u.width as usize, u.height as usize);
        if dump {
            // The map as text: '#' found, '+' false alarm, '-' missed, '.' static.
            eprintln!("frame {frame_index}:");
            for row in u.data.chunks(u.width as usize).zip(fraction.chunks(u.width as usize)) {
                let line: String = row
                    .0
                    .iter()
                    .zip(row.1)
                    .map(|(&u, &f)| match (u > DYNAMIC_U, f > 0.5) {
                        (true, true) => '#',
                        (true, false) => '+',
                        (false, true) => '-',
                        (false, false) => '.',
                    })
                    .collect();
                eprintln!("  {line}");
            }
        }
        for (&u, &f) in u.data.iter().zip(&fraction) {
            match (u > DYNAMIC_U, f > 0.5) {
                (true, true) => tp += 1,
                (true, false) => fp += 1,
                (false, true) => fn_ += 1,
                (false, false) => {}
            }
        }
    }
    any.then(|| {
        let iou = tp as f64 / (tp + fp + fn_).max(1) as f64;
        (iou, tp as f64 / (tp + fp).max(1) as f64, tp as f64 / (tp + fn_).max(1) as f64)
    })
}

/// The whole pipeline with mapping on: the mapper trains MUNet from render residuals and hands
/// it to the tracker, whose TUA adapts it (the design's path; the tracker-only runs bootstrap
/// MUNet from feature consistency instead). The mask is scored on the `u_track` each keyframe's
/// result carries, as a client receives it.
fn run_mapped(frames: &[SynthFrame], synth: &Synthesizer, bundle: BundleConfig) -> Outcome {
    let mut config = PipelineConfig { tracker: TrackerKind::Bundle, bundle, ..PipelineConfig::default() };
    config.mapping = Some(MappingSettings {
        config: Some(MapperConfig::cpu()),
        inbox: 16,
        wait_for_mapper: true,
        ..MappingSettings::default()
    });
    let mut pipeline = Pipeline::new(synth.camera(), config).expect("valid pipeline");
    let mut truth = Vec::new();
    let mut maps: Vec<(usize, ImageF32)> = Vec::new();
    let (mut key_ms, mut key_n) = (0.0, 0usize);
    for (i, frame) in frames.iter().enumerate() {
        let t = Instant::now();
        let input = InputFrame {
            sequence: i as u64,
            timestamp_s: frame.timestamp_s,
            color: frame.color.clone(),
            depth: Some(frame.depth.clone()),
        };
        let result = pipeline.process(input).expect("frame tracks");
        if result.is_keyframe {
            key_ms += t.elapsed().as_secs_f64() * 1e3;
            key_n += 1;
        }
        if let Some(u) = result.u_track {
            maps.push((i, u));
        }
        truth.push(TrajectoryEntry { timestamp_s: frame.timestamp_s, world_from_camera: frame.world_from_camera });
    }
    pipeline.finish_tracking().expect("final BA");
    let estimate: Vec<TrajectoryEntry> = pipeline.trajectory().iter().map(TrajectoryEntry::from).collect();
    let ate = absolute_trajectory_error(&truth, &estimate, Alignment::Se3, DEFAULT_MAX_DT_S).expect("ATE");
    let mask = score_mask(frames, synth, maps.iter().map(|(frame_index, u)| (*frame_index, u)), false);
    Outcome { ate_m: ate.rmse_m, keyframe_ms: key_ms / key_n.max(1) as f64, keyframes: maps.len(), mask }
}

fn main() {
    let args = Args::parse();
    let count = args.frames;
    println!(
        "machine: {} logical cores; {count} frames per sequence; u_track > {DYNAMIC_U} = dynamic",
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    println!(
        "| sequence | BA weights | ATE (m) | ratio to uniform | kf ms | keyframes | u_track IoU | precision | recall |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for preset in &args.presets {
        let mut synth_config = SynthConfig::preset(preset).expect("known preset");
        synth_config.frames = count;
        let synth = Synthesizer::new(synth_config).expect("valid scene");
        let frames: Vec<SynthFrame> = (0..count).map(|i| synth.frame(i)).collect();
        let with_rule = |rule, seed_offset: u64| {
            let mut u = TrackUncertaintyConfig {
                confidence: ConfidenceConfig { rule, ..ConfidenceConfig::default() },
                ..TrackUncertaintyConfig::default()
            };
            u.munet_seed = u.munet_seed.wrapping_add(seed_offset);
            if let (Some(lr), Some(b)) = (args.boot_lr, u.bootstrap.as_mut()) {
                b.learning_rate = lr;
            }
            if let Some(steps) = args.boot_steps {
                u.bootstrap_steps = steps;
            }
            if let Some(limit) = args.max_inconsistent {
                u.max_inconsistent = (limit < 1.0).then_some(limit);
            }
            if let Some(n) = args.warmup_calls {
                u.warmup_calls = n;
            }
            if let Some(n) = args.warmup_steps {
                u.warmup_steps = n;
            }
            if let Some(n) = args.train_sources {
                u.train_sources = n;
            }
            if let Some(on) = args.target_conf {
                u.target_confidence = on != 0;
                u.target_confidence_in_ba = on >= 2;
            }
            if let Some(m) = args.occ_margin {
                u.tua.mfc.occlusion_margin = (m > 0.0).then_some(m);
            }
            if let Some(passes) = args.smooth {
                u.smoothing_passes = passes;
            }
            if let Some(m) = args.free_margin {
                u.tua.mfc.free_space_margin = (m > 0.0).then_some(m);
            }
            if let Some(threshold) = args.occlusion {
                u.occluded_below = (threshold > 0.0).then_some(threshold);
            }
            BundleConfig { uncertainty: Some(u), ..bundle_config(&args) }
        };
        let baseline = run(&args, &frames, &synth, BundleConfig { uncertainty: None, ..bundle_config(&args) }, false);
        let mut cases = vec![
            ("uniform (off)", None),
            ("u_track, paper rule", Some(ConfidenceRule::Paper)),
            ("u_track, code rule", Some(ConfidenceRule::Code)),
        ];
        if args.oracle {
            cases.push(("ground-truth mask (oracle)", Some(ConfidenceRule::Code)));
        }
        for (name, rule) in cases {
            let is_oracle = name.contains("oracle");
            if rule.is_some() && !is_oracle && !name.contains(args.rules.as_str()) {
                continue;
            }
            // How far the outcome depends on the networks' starting point.
            let seeds = if rule.is_some() && !is_oracle { args.seeds.max(1) } else { 1 };
            for seed in 0..seeds {
                let outcome = match rule {
                    None => Outcome { mask: None, ..baseline_copy(&baseline) },
                    Some(rule) if args.mapped && !is_oracle => run_mapped(&frames, &synth, with_rule(rule, seed)),
                    Some(rule) => run(&args, &frames, &synth, with_rule(rule, seed), is_oracle),
                };
                let mask = outcome
                    .mask
                    .map_or("– | – | –".to_string(), |(iou, p, r)| format!("{iou:.2} | {p:.2} | {r:.2}"));
                let label = if seeds > 1 { format!("{name}, seed +{seed}") } else { name.to_string() };
                println!(
                    "| {preset} | {label} | {:.4} | {:.2} | {:.0} | {} | {mask} |",
                    outcome.ate_m,
                    outcome.ate_m / baseline.ate_m,
                    outcome.keyframe_ms,
                    outcome.keyframes
                );
            }
        }
    }
}

fn baseline_copy(o: &Outcome) -> Outcome {
    Outcome { ate_m: o.ate_m, keyframe_ms: o.keyframe_ms, keyframes: o.keyframes, mask: o.mask }
}

/// The tracker's settings with the flags' overrides.
fn bundle_config(args: &Args) -> BundleConfig {
    let mut config = BundleConfig::default();
    if let Some(px) = args.keyframe_flow_px {
        config.keyframe_flow_px = px;
    }
    if let Some(frames) = args.max_keyframe_gap {
        config.max_frames_between_keyframes = frames.max(1);
    }
    if let Some(frames) = args.max_keyframe_age {
        config.max_keyframe_age = frames;
    }
    if args.keep_forced {
        config.redundant_forced = false;
    }
    if args.refine {
        config.photometric_refinement = Some(PhotometricRefinement::default());
    }
    config
}
