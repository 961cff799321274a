//! `scout demo`: a self-contained run on an embedded default — an in-process server on
//! 127.0.0.1, a generated dynamic sequence streamed through gRPC, and its ATE.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use scout_slam::eval::{Alignment, AteResult, DEFAULT_MAX_DT_S, absolute_trajectory_error};
use scout_slam::io::write_trajectory;

use crate::source::{FrameSource, SynthSource};
use crate::stream::{SessionOptions, StreamOptions, StreamReport, close_session, open_session, stream_session};

/// What to run.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// The generated scene preset.
    pub preset: String,
    /// Frames to generate (None: the preset's count).
    pub frames: Option<usize>,
    /// Where the trajectory and ground truth are written.
    pub out_dir: PathBuf,
    /// Hide the progress bar.
    pub quiet: bool,
}

/// The demo's results.
#[derive(Debug, Clone)]
pub struct DemoReport {
    /// The stream's report.
    pub stream: StreamReport,
    /// The pipeline the session ran, in the server's words.
    pub pipeline: String,
    /// ATE of the streamed trajectory against the exact ground truth (SE(3) alignment).
    pub ate: AteResult,
    /// The written trajectory file.
    pub trajectory_path: PathBuf,
    /// The written ground-truth file.
    pub groundtruth_path: PathBuf,
}

/// Runs the demo.
pub async fn run_demo(options: &DemoOptions) -> anyhow::Result<DemoReport> {
    let source: Arc<dyn FrameSource> = Arc::new(SynthSource::preset(&options.preset, options.frames)?);
    let server =
        scout_server::start(scout_server::Config::in_process()).await.context("cannot start the in-process server")?;
    let url = format!("http://{}", server.addr);
    tracing::info!(%url, preset = %options.preset, frames = source.len(), "demo: in-process server started");
    let result = async {
        let mut client = crate::connect::connect(&url, None).await?;
        let name = format!("demo {}", options.preset);
        let session = open_session(&mut client, source.as_ref(), &name, &SessionOptions::default()).await?;
        let session_id = session.id;
        let bar = crate::report::frame_progress(source.len(), "tracking", options.quiet);
        let progress = |done: usize| bar.set_position(done as u64);
        let mut report =
            stream_session(&client, &session_id, Arc::clone(&source), &StreamOptions::default(), &progress).await?;
        // Closing runs the final optimisation; its trajectory is the one to keep.
        report.trajectory = close_session(&client, &session_id).await?;
        bar.finish_and_clear();
        Ok::<_, anyhow::Error>((report, session.pipeline_description))
    }
    .await;
    server.shutdown().await.context("in-process server did not shut down cleanly")?;
    let (stream, pipeline) = result?;
    let ground_truth = source.ground_truth().context("generated scenes have ground truth")?;
    let ate = absolute_trajectory_error(&ground_truth, &stream.trajectory, Alignment::Se3, DEFAULT_MAX_DT_S)?;
    std::fs::create_dir_all(&options.out_dir)
        .with_context(|| format!("cannot create {}", options.out_dir.display()))?;
    let trajectory_path = options.out_dir.join("trajectory.txt");
    let groundtruth_path = options.out_dir.join("groundtruth.txt");
    write_trajectory(&trajectory_path, &stream.trajectory)?;
    write_trajectory(&groundtruth_path, &ground_truth)?;
    Ok(DemoReport { stream, pipeline, ate, trajectory_path, groundtruth_path })
}
