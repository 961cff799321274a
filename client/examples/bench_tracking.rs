//! Tracking benchmark: ms per frame in the engine, and frames per second through gRPC against
//! the engine directly, in the same process on the same frames.
//!
//! `cargo run --release -p scout-client --example bench_tracking -- [FRAMES] [SESSIONS]`
//!
//! Frames are generated and encoded before any timing starts, so only tracking and transport
//! are measured. The baseline is the engine called directly (`run_offline`); the gRPC figures
//! are given as ratios to it.

use std::sync::Arc;
use std::time::Instant;

use scout_client::offline::run_offline;
use scout_client::source::{FrameSource, MemorySource, SynthSource};
use scout_client::stream::{StreamOptions, create_session, stream_session};
use scout_slam::eval::{Alignment, DEFAULT_MAX_DT_S, absolute_trajectory_error};
use scout_slam::pipeline::PipelineConfig;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let frames: usize = args.next().map(|a| a.parse()).transpose()?.unwrap_or(300);
    let sessions: usize = args.next().map(|a| a.parse()).transpose()?.unwrap_or(2);
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    println!("machine: {} logical cores", std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    for preset in ["static_xyz", "dynamic_walk"] {
        let source: Arc<dyn FrameSource> =
            Arc::new(MemorySource::capture(&SynthSource::preset(preset, Some(frames))?)?);
        let camera = source.camera();
        let gt = source.ground_truth().unwrap_or_default();

        let direct = run_offline(source.as_ref(), PipelineConfig::default(), &|_| {})?;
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
            let server = scout_server::start(scout_server::Config::in_process()).await?;
            let client = scout_client::connect::connect(&format!("http://{}", server.addr), None).await?;
            let mut timed = Vec::new();
            for count in [1, sessions] {
                let started = Instant::now();
                let mut tasks = Vec::new();
                for index in 0..count {
                    let (mut client, source) = (client.clone(), Arc::clone(&source));
                    tasks.push(tokio::spawn(async move {
                        let id = create_session(&mut client, source.as_ref(), &format!("bench {index}")).await?;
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
            "{preset}: gRPC 1 session {:.1} frames/s ({:.2}x engine direct); {sessions} sessions {:.1} frames/s total ({:.2}x)",
            one_fps,
            one_fps / direct_fps,
            many_fps,
            many_fps / direct_fps
        );
    }
    Ok(())
}
