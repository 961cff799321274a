//! Tracker benchmark: the bundle-adjustment tracker against the dense odometry (the baseline)
//! on the same generated sequences in the same process: ATE, ms per frame (non-keyframe and
//! keyframe), keyframes, graph memory and the process's peak resident memory.
//!
//! `cargo run --release -p scout-bench --bin bench_trackers -- [--frames N] [--cases RGB-D,mono] [PRESET...]`
//!
//! Frames are rendered before timing starts. Monocular runs use Sim(3) alignment.

use std::time::Instant;

use clap::Parser;

use scout_slam::eval::{Alignment, DEFAULT_MAX_DT_S, absolute_trajectory_error};
use scout_slam::io::TrajectoryEntry;
use scout_slam::pipeline::{InputFrame, Pipeline, PipelineConfig, TrackerKind};
use scout_synth::{SynthConfig, Synthesizer};

/// Peak resident set size of this process, from /proc (Linux); 0 elsewhere.
fn peak_rss_mb() -> f64 {
    scout_bench::peak_rss_mib().unwrap_or(0.0)
}

struct Outcome {
    ate_m: f64,
    frame_ms: f64,
    non_keyframe_ms: f64,
    keyframe_ms: f64,
    keyframes: usize,
}

fn run(frames: &[InputFrame], truth: &[TrajectoryEntry], synth: &Synthesizer, config: PipelineConfig) -> Outcome {
    let alignment = if config.monocular { Alignment::Sim3 } else { Alignment::Se3 };
    let mut pipeline = Pipeline::new(synth.camera(), config).expect("valid camera");
    let (mut key_ms, mut key_n, mut other_ms, mut other_n) = (0.0, 0usize, 0.0, 0usize);
    let started = Instant::now();
    for frame in frames {
        let t = Instant::now();
        let result = pipeline.process(frame.clone()).expect("frame tracks");
        let ms = t.elapsed().as_secs_f64() * 1e3;
        if result.is_keyframe {
            key_ms += ms;
            key_n += 1;
        } else {
            other_ms += ms;
            other_n += 1;
        }
    }
    pipeline.finish().expect("final optimisation");
    let elapsed_ms = started.elapsed().as_secs_f64() * 1e3;
    let estimate: Vec<TrajectoryEntry> = pipeline
        .trajectory()
        .iter()
        .map(|r| TrajectoryEntry { timestamp_s: r.timestamp_s, world_from_camera: r.world_from_camera })
        .collect();
    let ate = absolute_trajectory_error(truth, &estimate, alignment, DEFAULT_MAX_DT_S).expect("ATE");
    Outcome {
        ate_m: ate.rmse_m,
        frame_ms: elapsed_ms / frames.len() as f64,
        non_keyframe_ms: other_ms / other_n.max(1) as f64,
        keyframe_ms: key_ms / key_n.max(1) as f64,
        keyframes: pipeline.keyframe_count(),
    }
}

/// The bundle-adjustment tracker (RGB-D and monocular) against the dense odometry.
#[derive(Parser)]
struct Args {
    /// Frames of each sequence.
    #[arg(long, default_value_t = 300)]
    frames: usize,
    /// Run only the bundle cases whose name contains one of these (for example `RGB-D` or `mono`).
    #[arg(long, value_delimiter = ',')]
    cases: Vec<String>,
    /// Synthetic presets (`scout synth --help` lists them).
    #[arg(default_values_t = ["static_xyz", "static_halfsphere", "static_rpy", "dynamic_walk"].map(String::from))]
    presets: Vec<String>,
}

fn main() {
    let Args { frames, cases: cases_wanted, presets } = Args::parse();
    let cases_wanted = if cases_wanted.is_empty() { vec![String::new()] } else { cases_wanted };
    println!(
        "machine: {} logical cores; {frames} frames per sequence",
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    println!(
        "| sequence | tracker | ATE (m) | ratio to odometry | ms/frame | non-kf ms | kf ms | keyframes | peak RSS (MB) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for preset in presets {
        let mut synth_config = SynthConfig::preset(&preset).expect("known preset");
        synth_config.frames = frames;
        let synth = Synthesizer::new(synth_config).expect("valid scene");
        let mut inputs = Vec::with_capacity(frames);
        let mut truth = Vec::with_capacity(frames);
        for i in 0..frames {
            let f = synth.frame(i);
            truth.push(TrajectoryEntry { timestamp_s: f.timestamp_s, world_from_camera: f.world_from_camera });
            inputs.push(InputFrame {
                sequence: i as u64,
                timestamp_s: f.timestamp_s,
                color: f.color,
                depth: Some(f.depth),
            });
        }
        let baseline = run(&inputs, &truth, &synth, PipelineConfig::default());
        let cases = [
            ("odometry (RGB-D)", None),
            ("bundle (RGB-D)", Some(PipelineConfig { tracker: TrackerKind::Bundle, ..PipelineConfig::default() })),
            (
                "bundle (mono, Sim3)",
                Some(PipelineConfig { tracker: TrackerKind::Bundle, monocular: true, ..PipelineConfig::default() }),
            ),
        ];
        for (name, config) in cases {
            if config.is_some() && !cases_wanted.iter().any(|w| name.contains(w.as_str())) {
                continue;
            }
            let outcome = match config {
                None => Outcome { ..baseline_copy(&baseline) },
                Some(config) => run(&inputs, &truth, &synth, config),
            };
            println!(
                "| {preset} | {name} | {:.4} | {:.2} | {:.1} | {:.1} | {:.1} | {} | {:.0} |",
                outcome.ate_m,
                outcome.ate_m / baseline.ate_m,
                outcome.frame_ms,
                outcome.non_keyframe_ms,
                outcome.keyframe_ms,
                outcome.keyframes,
                peak_rss_mb()
            );
        }
    }
}

fn baseline_copy(o: &Outcome) -> Outcome {
    Outcome {
        ate_m: o.ate_m,
        frame_ms: o.frame_ms,
        non_keyframe_ms: o.non_keyframe_ms,
        keyframe_ms: o.keyframe_ms,
        keyframes: o.keyframes,
    }
}
