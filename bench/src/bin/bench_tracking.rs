//! Tracking benchmark: ms per frame in the engine, and frames per second through gRPC against
//! the engine directly, in the same process on the same frames and the same pipeline.
//!
//! `cargo run --release -p scout-bench --bin bench_tracking -- [--frames N] [--sessions N]
//! [--profile scout|fast] [PRESET...]`
//!
//! Frames are generated and encoded before any timing starts, so only tracking and transport
//! are measured. The baseline is the engine called directly (`run_offline`) with the pipeline a
//! default server session of the profile runs (mapping off); the gRPC figures are given as
//! ratios to it, and the per-frame server overhead is the difference of the two per-frame times.

use std::sync::Arc;
use std::time::Instant;

use clap::Parser;
use scout_client::offline::run_offline;
use scout_client::source::{FrameSource, MemorySource, SynthSource};
use scout_client::stream::{SessionOptions, StreamOptions, create_session_with, stream_session};
use scout_server::config::Profile;
use scout_server::options::{Device, ResolvedPipeline};
use scout_slam::eval::{Alignment, DEFAULT_MAX_DT_S, absolute_trajectory_error};

/// Tracking through gRPC against the engine called directly, on the same frames.
#[derive(Parser)]
struct Args {
    /// Frames of each sequence.
    #[arg(long, default_value_t = 300)]
    frames: usize,
    /// Concurrent sessions of the second gRPC run.
    #[arg(long, default_value_t = 2)]
    sessions: usize,
    /// The pipeline: `scout` (SCOUT-SLAM, the default) or `fast` (the odometry, where the
    /// server's own cost shows most).
    #[arg(long, default_value = "scout")]
    profile: Profile,
    /// Synthetic presets.
    #[arg(default_values_t = ["static_xyz", "dynamic_walk"].map(String::from))]
    presets: Vec<String>,
}

fn main() -> anyhow::Result<()> {
    let Args { frames, sessions, profile, presets } = Args::parse();
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let server_config = scout_server::Config::in_process();
    let options =
        scout_server::options::SessionOptions { profile: Some(profile), mapping: Some(false), ..Default::default() };
    let resolved = ResolvedPipeline::resolve(&server_config, &options, false, Device { gpu: false })?;
    println!(
        "machine: {} logical cores; pipeline: {}",
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        resolved.describe()
    );
    let session_options = SessionOptions { monocular: false, pipeline: options };
    for preset in presets {
        let source: Arc<dyn FrameSource> =
            Arc::new(MemorySource::capture(&SynthSource::preset(&preset, Some(frames))?)?);
        let camera = source.camera();
        let gt = source.ground_truth().unwrap_or_default();

        let direct = run_offline(source.as_ref(), resolved.pipeline_config(&server_config), &|_| {})?;
        let direct_fps = frames as f64 / direct.elapsed.as_secs_f64();
        let ate = absolute_trajectory_error(&gt, &direct.trajectory, Alignment::Se3, DEFAULT_MAX_DT_S)?;
        println!(
            "{preset} {}x{} {frames} frames: engine {:.2} ms/frame tracking, {:.1} frames/s incl. decode, {} keyframes, ATE {:.4} m",
            camera.width,
            camera.height,
            direct.tracking_ms / frames as f64,
            direct_fps,
            direct.keyframes,
            ate.rmse_m
        );

        let (one_fps, many_fps) = runtime.block_on(async {
            let server = scout_server::start(server_config.clone()).await?;
            let client = scout_client::connect::connect(&format!("http://{}", server.addr), None).await?;
            let mut timed = Vec::new();
            for count in [1, sessions] {
                let started = Instant::now();
                let mut tasks = Vec::new();
                for index in 0..count {
                    let (mut client, source) = (client.clone(), Arc::clone(&source));
                    let options = session_options.clone();
                    tasks.push(tokio::spawn(async move {
                        let id = create_session_with(&mut client, source.as_ref(), &format!("bench {index}"), &options)
                            .await?;
                        stream_session(&client, &id, source, &StreamOptions::default(), &|_| {}).await
                    }));
                }
                for task in tasks {
                    task.await??;
                }
                timed.push((count * frames) as f64 / started.elapsed().as_secs_f64());
            }
            server.shutdown().await?;
            Ok::<_, anyhow::Error>((timed[0], timed[1]))
        })?;
        println!(
            "{preset}: gRPC 1 session {:.1} frames/s ({:.2}x engine direct, {:+.2} ms/frame server overhead); {sessions} sessions {:.1} frames/s total ({:.2}x)",
            one_fps,
            one_fps / direct_fps,
            1e3 / one_fps - 1e3 / direct_fps,
            many_fps,
            many_fps / direct_fps
        );
    }
    Ok(())
}
