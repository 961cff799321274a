//! Streaming a frame source through a server's Track RPC, resuming after disconnects.
//!
//! A stream that breaks (UNAVAILABLE: the server drains or is gone; a dropped connection) is
//! resumed: wait with backoff until GetSession answers again (through a proxy, the answering
//! server may be another one, which resumes the session from shared checkpoints on that first
//! contact), then open a new Track stream and send the frames after the session's last durable
//! one, so the trajectory has every frame exactly once.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use nalgebra::Isometry3;
use scout_proto::v1;
use scout_slam::io::TrajectoryEntry;
use scout_slam::pipeline::StageTimes;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;

use crate::connect::{ScoutClient, answered_by, for_session};
use crate::source::FrameSource;

/// How to stream.
#[derive(Debug, Clone)]
pub struct StreamOptions {
    /// Pace frames at their recorded timestamps instead of as fast as possible.
    pub realtime: bool,
    /// Tries in a row, after a broken stream, that may find the session unreachable or break
    /// again before any frame is tracked, before giving up (each waits longer: 0.1 s doubling up
    /// to 2 s; a stream that tracks a frame starts the count again).
    pub max_reconnects: u32,
    /// Frames in flight between the reader and the network.
    pub send_buffer: usize,
    /// Stop after sending this many frames in one stream (tests use it to cut a stream short).
    pub stop_after: Option<usize>,
    /// Send depth with each frame (off for monocular sessions, which ignore it).
    pub send_depth: bool,
}

impl Default for StreamOptions {
    fn default() -> Self {
        Self { realtime: false, max_reconnects: 10, send_buffer: 4, stop_after: None, send_depth: true }
    }
}

/// What kind of session to create.
#[derive(Debug, Clone, Default)]
pub struct SessionOptions {
    /// An RGB (monocular) session: depth is not used, the trajectory has arbitrary scale.
    pub monocular: bool,
    /// What the session runs; unset fields keep the server's defaults (SCOUT-SLAM).
    pub pipeline: scout_server::options::SessionOptions,
}

impl SessionOptions {
    /// An RGB-D session of `profile`, everything else the server's default.
    pub fn profile(profile: scout_server::config::Profile) -> Self {
        let pipeline = scout_server::options::SessionOptions { profile: Some(profile), ..Default::default() };
        Self { monocular: false, pipeline }
    }
}

/// What a finished stream produced.
#[derive(Debug, Clone)]
pub struct StreamReport {
    /// The session streamed into.
    pub session_id: String,
    /// The pose of every frame, from the server's trajectory.
    pub trajectory: Vec<TrajectoryEntry>,
    /// Updates received (frames tracked during this call).
    pub updates: usize,
    /// Keyframes among them.
    pub keyframes: usize,
    /// Reconnections that were needed.
    pub reconnects: u32,
    /// Wall time of the stream.
    pub elapsed: Duration,
    /// Mean server-side latency per frame, milliseconds.
    pub mean_latency_ms: f64,
    /// The BA tracker's mean time per frame by stage, over the updates that carried it;
    /// `None` from the fast profile.
    pub mean_stage_ms: Option<StageTimes>,
}

/// Creates an RGB-D session for `source` with the server's default tracker.
pub async fn create_session(client: &mut ScoutClient, source: &dyn FrameSource, name: &str) -> anyhow::Result<String> {
    create_session_with(client, source, name, &SessionOptions::default()).await
}

/// Creates a session for `source`; returns its id.
pub async fn create_session_with(
    client: &mut ScoutClient,
    source: &dyn FrameSource,
    name: &str,
    options: &SessionOptions,
) -> anyhow::Result<String> {
    Ok(open_session(client, source, name, options).await?.id)
}

/// Creates a session for `source`; returns the server's description of it (its id, and the
/// pipeline it runs with every default filled in).
pub async fn open_session(
    client: &mut ScoutClient,
    source: &dyn FrameSource,
    name: &str,
    options: &SessionOptions,
) -> anyhow::Result<v1::Session> {
    let response =
        client.create_session(session_request(source, name, options)).await.context("CreateSession failed")?;
    let (metadata, session, _) = response.into_parts();
    let pod = answered_by(&metadata);
    crate::connect::remember_route(&session.id, &metadata);
    tracing::info!(session = %session.id, pod = ?pod, pipeline = %session.pipeline_description, "session created");
    Ok(session)
}

/// The CreateSession request of a session for `source` named `name`.
pub fn session_request(source: &dyn FrameSource, name: &str, options: &SessionOptions) -> v1::CreateSessionRequest {
    let camera = source.camera();
    let (pipeline, tracker) = scout_server::wire::options_to_proto(&options.pipeline);
    v1::CreateSessionRequest {
        name: name.to_string(),
        intrinsics: Some(scout_proto::convert::camera_to_proto(&camera)),
        width: camera.width,
        height: camera.height,
        input_kind: if options.monocular { v1::InputKind::Rgb } else { v1::InputKind::Rgbd } as i32,
        depth_scale: source.depth_scale(),
        tracker,
        uncertainty_encoding: v1::MapEncoding::Png8 as i32,
        pipeline,
    }
}

/// Whether a failed call is worth retrying (the session itself is intact): the server drains,
/// another one owns the session for now, or the connection dropped.
fn is_retryable(status: &tonic::Status) -> bool {
    matches!(status.code(), Code::Unavailable | Code::Unknown | Code::Cancelled)
        && !status.message().contains("not found")
}

/// How long the retry after `failures` failed tries in a row waits: 0.1 s doubling, at most 2 s.
fn backoff(failures: u32) -> Duration {
    Duration::from_millis(100 << failures.min(5)).min(Duration::from_secs(2))
}

/// What the streams of one [`stream_session`] received.
#[derive(Default)]
struct Tally {
    /// Each tracked sequence and whether it became a keyframe.
    poses: BTreeMap<u64, bool>,
    /// Updates received, all streams.
    updates: usize,
    latency_sum_ms: f64,
    /// Stage times summed over the updates that carried them, and how many did.
    stage_sum_ms: Option<(StageTimes, usize)>,
}

/// Streams every frame of `source` into `session_id`; `progress` is called with the number of
/// frames tracked so far, at every update. Reconnects after a broken stream and continues after
/// the last durable sequence the server reports, so no frame is lost or sent twice.
pub async fn stream_session(
    client: &ScoutClient,
    session_id: &str,
    source: Arc<dyn FrameSource>,
    options: &StreamOptions,
    progress: &(dyn Fn(usize) + Sync),
) -> anyhow::Result<StreamReport> {
    let started = Instant::now();
    let mut tally = Tally::default();
    let mut reconnects = 0;
    let mut failures = 0;
    loop {
        let before = tally.updates;
        match stream_once(client.clone(), session_id, Arc::clone(&source), options, &mut tally, progress).await {
            Ok(StreamEnd::Complete | StreamEnd::Stopped) => break,
            Err(status) if is_retryable(&status) => {
                if tally.updates > before {
                    failures = 0;
                }
                reconnects += 1;
                tracing::warn!(code = ?status.code(), message = status.message(), reconnects, "stream broke; reconnecting");
                let (session, pod) =
                    wait_for_session(client, session_id, options.max_reconnects, &mut failures).await?;
                tracing::info!(
                    pod = ?pod,
                    last_durable_sequence = ?session.last_durable_sequence,
                    "the session answers again; continuing after its last durable frame"
                );
            }
            Err(status) => {
                let summary = format!("Track stream failed: {}: {}", status.code(), status.message());
                // The status stays the source, so callers can tell the codes apart.
                return Err(anyhow::Error::new(status).context(summary));
            }
        }
    }
    let trajectory = fetch_trajectory(client, session_id).await?;
    let updates = tally.updates;
    Ok(StreamReport {
        session_id: session_id.to_string(),
        keyframes: tally.poses.values().filter(|k| **k).count(),
        trajectory,
        updates,
        reconnects,
        elapsed: started.elapsed(),
        mean_latency_ms: if updates == 0 { 0.0 } else { tally.latency_sum_ms / updates as f64 },
        mean_stage_ms: tally.stage_sum_ms.map(|(sum, count)| sum.per(count)),
    })
}

/// Waits until session `session_id` answers GetSession again, with backoff, while the answer
/// is retryable (its server drains; another server still owns it; no connection): the call
/// through a proxy is also the first contact that makes another server resume the session.
/// `failures` counts the tries in a row that failed, at most `max_tries`; the session and the
/// pod that answered.
pub async fn wait_for_session(
    client: &ScoutClient,
    session_id: &str,
    max_tries: u32,
    failures: &mut u32,
) -> anyhow::Result<(v1::Session, Option<String>)> {
    loop {
        tokio::time::sleep(backoff(*failures)).await;
        let request = for_session(session_id, v1::GetSessionRequest { session_id: session_id.to_string() });
        let status = match client.clone().get_session(request).await {
            Ok(response) => {
                let pod = answered_by(response.metadata());
                crate::connect::remember_route(session_id, response.metadata());
                return Ok((response.into_inner(), pod));
            }
            Err(status) => status,
        };
        *failures += 1;
        if !is_retryable(&status) || *failures >= max_tries {
            let summary = format!("session {session_id} unreachable: {}: {}", status.code(), status.message());
            return Err(anyhow::Error::new(status).context(summary));
        }
        tracing::info!(code = ?status.code(), message = status.message(), tries = *failures, "session not reachable yet");
    }
}

enum StreamEnd {
    /// Every frame of the source is tracked.
    Complete,
    /// `stop_after` frames were sent and answered.
    Stopped,
}

/// One Track call: start, learn where the session stands, send the remaining frames; every
/// update goes into `tally` as it arrives.
async fn stream_once(
    mut client: ScoutClient,
    session_id: &str,
    source: Arc<dyn FrameSource>,
    options: &StreamOptions,
    tally: &mut Tally,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<StreamEnd, tonic::Status> {
    let (tx, rx) = mpsc::channel::<v1::TrackRequest>(options.send_buffer.max(1));
    let start = v1::TrackRequest {
        kind: Some(v1::track_request::Kind::Start(v1::TrackStart { session_id: session_id.to_string() })),
    };
    if tx.send(start).await.is_err() {
        return Err(tonic::Status::internal("request channel closed"));
    }
    let response = client.track(for_session(session_id, ReceiverStream::new(rx))).await?;
    crate::connect::remember_route(session_id, response.metadata());
    let mut inbound = response.into_inner();
    let ready = match inbound.message().await? {
        Some(v1::TrackResponse { kind: Some(v1::track_response::Kind::Ready(ready)) }) => ready,
        _ => return Err(tonic::Status::internal("server did not send TrackReady first")),
    };
    // Sequence numbers are frame indices, so the next frame to send follows the durable one
    // (TrackReady's, which counts every frame an older stream queued).
    let first = ready.last_durable_sequence.map_or(0, |s| s as usize + 1);
    let total = source.len();
    let last = options.stop_after.map_or(total, |n| (first + n).min(total));
    if first >= total {
        drop(tx);
        return Ok(StreamEnd::Complete);
    }
    let realtime = options.realtime;
    let send_depth = options.send_depth;
    let producer = tokio::task::spawn_blocking(move || -> anyhow::Result<()> {
        let clock = Instant::now();
        let t0 = source.frame(first)?.timestamp_s;
        for index in first..last {
            let mut frame = source.frame(index)?;
            if !send_depth {
                frame.depth = None;
            }
            if realtime {
                let due = Duration::from_secs_f64((frame.timestamp_s - t0).max(0.0));
                if let Some(wait) = due.checked_sub(clock.elapsed()) {
                    std::thread::sleep(wait);
                }
            }
            let request = v1::TrackRequest { kind: Some(v1::track_request::Kind::Frame(frame.to_proto(index as u64))) };
            if tx.blocking_send(request).is_err() {
                // The stream ended (error or server shutdown); the caller sees why from the responses.
                return Ok(());
            }
        }
        Ok(())
    });
    let expected = last - first;
    let mut received = 0;
    let outcome = loop {
        match inbound.message().await {
            Ok(Some(v1::TrackResponse { kind: Some(v1::track_response::Kind::Update(update)) })) => {
                tally.poses.insert(update.sequence, update.is_keyframe);
                tally.updates += 1;
                tally.latency_sum_ms += update.stats.as_ref().map_or(0.0, |s| s.latency_ms);
                if let Some(s) = update.stats.as_ref().and_then(|s| s.stages.as_ref()) {
                    let (sum, count) = tally.stage_sum_ms.get_or_insert_with(Default::default);
                    sum.accumulate(&scout_server::wire::stage_times_from_proto(s));
                    *count += 1;
                }
                progress(tally.poses.len());
                received += 1;
                if received == expected {
                    break Ok(if last == total { StreamEnd::Complete } else { StreamEnd::Stopped });
                }
            }
            Ok(Some(_)) => {}
            Ok(None) => {
                break Err(tonic::Status::unavailable("server ended the stream before all frames were tracked"));
            }
            Err(status) => break Err(status),
        }
    };
    // Dropping the response stream ends the call, so a producer still sending learns it.
    drop(inbound);
    match producer.await {
        Ok(Ok(())) => {}
        Ok(Err(error)) => return Err(tonic::Status::failed_precondition(format!("reading frames: {error:#}"))),
        Err(join) => return Err(tonic::Status::internal(format!("frame reader failed: {join}"))),
    }
    outcome
}

/// Closes a session; returns its trajectory after the server's final optimisation.
pub async fn close_session(client: &ScoutClient, session_id: &str) -> anyhow::Result<Vec<TrajectoryEntry>> {
    let closed = client
        .clone()
        .close_session(for_session(session_id, v1::CloseSessionRequest { session_id: session_id.to_string() }))
        .await
        .context("CloseSession failed")?
        .into_inner();
    trajectory_entries(&closed.trajectory.unwrap_or_default())
}

/// The poses of a proto trajectory.
pub fn trajectory_entries(trajectory: &v1::Trajectory) -> anyhow::Result<Vec<TrajectoryEntry>> {
    trajectory
        .points
        .iter()
        .map(|point| {
            let pose = point.world_from_camera.as_ref().context("trajectory point without a pose")?;
            Ok(TrajectoryEntry { timestamp_s: point.timestamp_s, world_from_camera: Isometry3::try_from(pose)? })
        })
        .collect()
}

/// The server's trajectory of a session.
pub async fn fetch_trajectory(client: &ScoutClient, session_id: &str) -> anyhow::Result<Vec<TrajectoryEntry>> {
    let trajectory = client
        .clone()
        .get_trajectory(for_session(
            session_id,
            v1::GetTrajectoryRequest { session_id: session_id.to_string(), keyframes_only: false },
        ))
        .await
        .context("GetTrajectory failed")?
        .into_inner();
    trajectory_entries(&trajectory)
}
