//! Long-run memory check: tracks a long generated sequence with the bundle-adjustment tracker,
//! rendering each frame on demand, and prints the peak resident memory and the graph's size
//! every `STEP` frames, so a flat curve after warm-up shows memory is bounded.
//!
//! `cargo run --release -p scout-bench --bin long_run_memory -- [--frames N] [--preset NAME]`

use std::time::Instant;

use clap::Parser;

use scout_slam::eval::{Alignment, DEFAULT_MAX_DT_S, absolute_trajectory_error};
use scout_slam::io::TrajectoryEntry;
use scout_slam::pipeline::{InputFrame, Pipeline, PipelineConfig, TrackerKind};
use scout_synth::{SynthConfig, Synthesizer};

const STEP: usize = 250;

fn rss_mb(field: &str) -> f64 {
    scout_bench::status_mib(field).unwrap_or(0.0)
}

/// Peak memory of a long bundle-adjustment session.
#[derive(Parser)]
struct Args {
    /// Frames to track.
    #[arg(long, default_value_t = 3000)]
    frames: usize,
    /// The synthetic preset.
    #[arg(long, default_value = "static_xyz")]
    preset: String,
}

fn main() {
    let Args { frames, preset } = Args::parse();
    let mut config = SynthConfig::preset(&preset).expect("known preset");
    config.frames = frames;
    let synth = Synthesizer::new(config).expect("valid scene");
    let pipeline_config = PipelineConfig { tracker: TrackerKind::Bundle, ..PipelineConfig::default() };
    let mut pipeline = Pipeline::new(synth.camera(), pipeline_config).expect("valid camera");
    let mut truth = Vec::with_capacity(frames);
    let started = Instant::now();
    println!("frames | keyframes | RSS now (MB) | peak RSS (MB) | elapsed (s)");
    for i in 0..frames {
        let f = synth.frame(i);
        truth.push(TrajectoryEntry { timestamp_s: f.timestamp_s, world_from_camera: f.world_from_camera });
        pipeline
            .process(InputFrame {
                sequence: i as u64,
                timestamp_s: f.timestamp_s,
                color: f.color,
                depth: Some(f.depth),
            })
            .expect("frame tracks");
        if (i + 1) % STEP == 0 || i + 1 == frames {
            println!(
                "{} | {} | {:.0} | {:.0} | {:.0}",
                i + 1,
                pipeline.keyframe_count(),
                rss_mb("VmRSS:"),
                rss_mb("VmHWM:"),
                started.elapsed().as_secs_f64()
            );
        }
    }
    pipeline.finish().expect("final optimisation");
    let estimate: Vec<TrajectoryEntry> = pipeline.trajectory().iter().map(TrajectoryEntry::from).collect();
    let ate = absolute_trajectory_error(&truth, &estimate, Alignment::Se3, DEFAULT_MAX_DT_S).expect("ATE");
    println!("final: ATE {:.4} m over {} frames, peak RSS {:.0} MB", ate.rmse_m, ate.matched, rss_mb("VmHWM:"));
}
