//! Uncertainty ablation on the dynamic synthetic sequences: the bundle-adjustment tracker (RGB-D)
//! with uniform BA weights (uncertainty off, the baseline) against uncertainty-weighted BA with
//! each confidence rule, in the same process on the same frames; ATE, ms per keyframe, and the
//! dynamic-mask quality of thresholded `u_track` (IoU, precision, recall against the generator's
//! exact masks, at patch resolution, over every keyframe's newest map and the maps of the
//! keyframe candidates that BA removed as redundant).
//!
//! `cargo run --release -p scout-slam --example bench_uncertainty -- [FRAMES] [PRESET...]`
//!
//! Diagnostics: `ERR_TRACE=1` prints every keyframe's mean `u_track` on static and dynamic cells
//! and the aligned position error every `ERR_STEP` (10) frames beside the people's coverage;
//! `ONLINE_TRACE=1` prints the live estimate's position error (against the truth, both relative
//! to the first frame, no alignment) with the inlier ratio and mean flow; `SEEDS=n` repeats each
//! uncertainty case over n MUNet initialisations; `MAPPED=1` runs the uncertainty cases through
//! the whole pipeline with the mapper on (`cpu` preset), MUNet coming from the mapper;
//! `MAX_INCONSISTENT`, `BOOT_LR`, `BOOT_STEPS`, `TRAIN_SOURCES`, `WARMUP_CALLS`, `WARMUP_STEPS`,
//! `TARGET_CONF` (0; 1: weight both ends of an edge in motion-only tracking; 2: in BA too) and
//! `OCCLUSION` (the occlusion test's threshold; 0 off), `SMOOTH` (passes of the `u_track`
//! smoothing), `OCC_MARGIN` and `FREE_MARGIN` (MFC's depth tests; 0 off) override the
//! uncertainty settings.
//! `U_DUMP=1` prints every scored map as text (`#` found, `+` false alarm, `-` missed).
//! `ORACLE=1` adds a case whose BA confidences come from the generator's exact masks instead of
//! the networks (the same tracker settings otherwise): what a perfect uncertainty would give.

use std::collections::HashMap;
use std::time::Instant;

use scout_slam::eval::{Alignment, DEFAULT_MAX_DT_S, absolute_trajectory_error};
use scout_slam::image::ImageF32;
use scout_slam::io::TrajectoryEntry;
use scout_slam::map::MapperConfig;
use scout_slam::pipeline::{InputFrame, MappingSettings, Pipeline, PipelineConfig, TrackerKind};
use scout_slam::synth::{SynthConfig, SynthFrame, Synthesizer};
use scout_slam::track::bundle::{BundleConfig, BundleTracker, PhotometricRefinement};
use scout_slam::track::uncertainty::TrackUncertaintyConfig;
use scout_slam::uncertainty::confidence::{ConfidenceConfig, ConfidenceRule};

/// `u_track` above this marks a cell dynamic: where the paper rule's confidence `1/u²` drops
/// below 1 (the code rule's is below 0.01 there).
const DYNAMIC_U: f32 = 1.0;

/// The oracle case (`ORACLE=1`) weights a grid cell as dynamic above this dynamic fraction.
const ORACLE_DYNAMIC_FRACTION: f32 = 0.3;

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

fn run(frames: &[SynthFrame], synth: &Synthesizer, config: BundleConfig, oracle: bool) -> Outcome {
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
        if std::env::var("ONLINE_TRACE").is_ok() {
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
        if let (Some(k), true) = (result.keyframe, std::env::var("ERR_TRACE").is_ok())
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
    if std::env::var("ERR_TRACE").is_ok() {
        // Per-frame position error after the alignment, beside how much of the view people cover.
        let config = synth.config();
        for (i, (estimate, truth)) in estimate
            .iter()
            .zip(&truth)
            .enumerate()
            .step_by(std::env::var("ERR_STEP").ok().and_then(|v| v.parse().ok()).unwrap_or(10))
        {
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
    if std::env::var("U_DEBUG").is_ok() {
        eprintln!(
            "static cells flagged: {} of {} far from people, {} of {} within two cells of them",
            ring[0].0, ring[0].1, ring[1].0, ring[1].1
        );
        eprintln!("far flagged cells by distance to the border (0, 1, 2, 3+ cells): {far_flagged_by_border:?}");
    }
    if std::env::var("U_DEBUG").is_ok() {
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
    let mask = score_mask(frames, synth, scored);
    Outcome { ate_m: ate.rmse_m, keyframe_ms: key_ms / key_n.max(1) as f64, keyframes: tracker.keyframe_count(), mask }
}

/// IoU, precision and recall of `u > DYNAMIC_U` against the cells more than half covered by
/// people, over `(frame index, u_track)` pairs; `None` without any map.
fn score_mask<'a>(
    frames: &[SynthFrame],
    synth: &Synthesizer,
    maps: impl Iterator<Item = (usize, &'a ImageF32)>,
) -> Option<(f64, f64, f64)> {
    let config = synth.config();
    let (mut tp, mut fp, mut fn_, mut any) = (0usize, 0usize, 0usize, false);
    for (frame_index, u) in maps {
        any = true;
        let fraction =
            dynamic_fraction(&frames[frame_index], config.width, config.height, u.width as usize, u.height as usize);
        if std::env::var("U_DUMP").is_ok() {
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
    config.mapping = Some(MappingSettings { config: Some(MapperConfig::cpu()), inbox: 16, wait_for_mapper: true });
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
    let mask = score_mask(frames, synth, maps.iter().map(|(frame_index, u)| (*frame_index, u)));
    Outcome { ate_m: ate.rmse_m, keyframe_ms: key_ms / key_n.max(1) as f64, keyframes: maps.len(), mask }
}

fn main() {
    let mut args = std::env::args().skip(1);
    let count: usize = args.next().and_then(|a| a.parse().ok()).unwrap_or(300);
    let mut presets: Vec<String> = args.collect();
    if presets.is_empty() {
        presets = ["dynamic_walk", "dynamic_crowd", "dynamic_static_cam", "dynamic_rpy"].map(String::from).to_vec();
    }
    println!(
        "machine: {} logical cores; {count} frames per sequence; u_track > {DYNAMIC_U} = dynamic",
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    println!(
        "| sequence | BA weights | ATE (m) | ratio to uniform | kf ms | keyframes | u_track IoU | precision | recall |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for preset in presets {
        let mut synth_config = SynthConfig::preset(&preset).expect("known preset");
        synth_config.frames = count;
        let synth = Synthesizer::new(synth_config).expect("valid scene");
        let frames: Vec<SynthFrame> = (0..count).map(|i| synth.frame(i)).collect();
        let env = |name: &str| std::env::var(name).ok().and_then(|v| v.parse::<f64>().ok());
        let with_rule = |rule, seed_offset: u64| {
            let mut u = TrackUncertaintyConfig {
                confidence: ConfidenceConfig { rule, ..ConfidenceConfig::default() },
                ..TrackUncertaintyConfig::default()
            };
            u.munet_seed = u.munet_seed.wrapping_add(seed_offset);
            if let (Some(lr), Some(b)) = (env("BOOT_LR"), u.bootstrap.as_mut()) {
                b.learning_rate = lr;
            }
            if let Some(steps) = env("BOOT_STEPS") {
                u.bootstrap_steps = steps as u32;
            }
            if let Some(limit) = env("MAX_INCONSISTENT") {
                u.max_inconsistent = (limit < 1.0).then_some(limit as f32);
            }
            if let Some(n) = env("WARMUP_CALLS") {
                u.warmup_calls = n as u32;
            }
            if let Some(n) = env("WARMUP_STEPS") {
                u.warmup_steps = n as u32;
            }
            if let Some(n) = env("TRAIN_SOURCES") {
                u.train_sources = n as usize;
            }
            if let Some(on) = env("TARGET_CONF") {
                u.target_confidence = on != 0.0;
                u.target_confidence_in_ba = on >= 2.0;
            }
            if let Some(m) = env("OCC_MARGIN") {
                u.tua.mfc.occlusion_margin = (m > 0.0).then_some(m as f32);
            }
            if let Some(passes) = env("SMOOTH") {
                u.smoothing_passes = passes as u32;
            }
            if let Some(m) = env("FREE_MARGIN") {
                u.tua.mfc.free_space_margin = (m > 0.0).then_some(m as f32);
            }
            if let Some(threshold) = env("OCCLUSION") {
                u.occluded_below = (threshold > 0.0).then_some(threshold as f32);
            }
            BundleConfig { uncertainty: Some(u), ..bundle_config() }
        };
        let baseline = run(&frames, &synth, BundleConfig { uncertainty: None, ..bundle_config() }, false);
        let oracle = std::env::var("ORACLE").is_ok();
        let mut cases = vec![
            ("uniform (off)", None),
            ("u_track, paper rule", Some(ConfidenceRule::Paper)),
            ("u_track, code rule", Some(ConfidenceRule::Code)),
        ];
        if oracle {
            cases.push(("ground-truth mask (oracle)", Some(ConfidenceRule::Code)));
        }
        let only = std::env::var("RULES").unwrap_or_default();
        let mapped = std::env::var("MAPPED").is_ok();
        for (name, rule) in cases {
            let is_oracle = name.contains("oracle");
            if rule.is_some() && !is_oracle && !name.contains(only.as_str()) {
                continue;
            }
            // `SEEDS=n` repeats each uncertainty case with n MUNet initialisations: how far the
            // outcome depends on the networks' starting point.
            let seeds = if rule.is_some() && !is_oracle { env("SEEDS").map_or(1, |n| n.max(1.0) as u64) } else { 1 };
            for seed in 0..seeds {
                let outcome = match rule {
                    None => Outcome { mask: None, ..baseline_copy(&baseline) },
                    Some(rule) if mapped && !is_oracle => run_mapped(&frames, &synth, with_rule(rule, seed)),
                    Some(rule) => run(&frames, &synth, with_rule(rule, seed), is_oracle),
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

/// The tracker's settings; `KEYFRAME_FLOW_PX` moves the keyframe threshold (3 px), a small
/// perturbation that shows how sensitive a sequence is to where its keyframes fall;
/// `MAX_KEYFRAME_GAP` the forced keyframe interval (9 frames); `KEEP_FORCED=1` keeps forced
/// keyframes that BA finds redundant (the behaviour before session 6); `REFINE=1` turns on the
/// photometric refinement of frame poses.
fn bundle_config() -> BundleConfig {
    let mut config = BundleConfig::default();
    if let Some(px) = std::env::var("KEYFRAME_FLOW_PX").ok().and_then(|v| v.parse::<f64>().ok()) {
        config.keyframe_flow_px = px;
    }
    if let Some(frames) = std::env::var("MAX_KEYFRAME_GAP").ok().and_then(|v| v.parse::<usize>().ok()) {
        config.max_frames_between_keyframes = frames.max(1);
    }
    if let Some(frames) = std::env::var("MAX_KEYFRAME_AGE").ok().and_then(|v| v.parse::<usize>().ok()) {
        config.max_keyframe_age = frames;
    }
    if std::env::var("KEEP_FORCED").is_ok() {
        config.redundant_forced = false;
    }
    if std::env::var("REFINE").is_ok() {
        config.photometric_refinement = Some(PhotometricRefinement::default());
    }
    config
}
