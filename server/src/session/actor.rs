//! The session actor: one task that owns the session's engine pipeline and handles its
//! commands strictly in order.
//!
//! The pipeline moves into each engine job on the scheduler and comes back with the job's
//! result, so nothing else can reach it. A job that panics loses it: the session then refuses
//! frames with FAILED_PRECONDITION and says why, and other sessions go on.

use std::sync::Arc;
use std::sync::atomic::Ordering;

use scout_slam::pipeline::{FrameResult, Pipeline, PipelineCheckpoint};
use tokio::sync::mpsc;

use super::{ActorContext, Command, OwnedEvent, RawFrame, SessionHandle, lock};
use crate::checkpoint::{SessionDisk, SessionLock};
use crate::clock::unix_ms;
use crate::error::ServerError;
use crate::scheduler::{Priority, SchedulerError};
use crate::spec::{SessionInfo, SessionSpec, SessionState};
use crate::wire;

pub(super) struct Actor {
    pub(super) handle: SessionHandle,
    /// The engine state; `None` only after an engine job panicked and took it down.
    pipeline: Option<Box<Pipeline>>,
    /// Why the pipeline is gone, when it is.
    engine_failure: Option<String>,
    pub(super) spec: Arc<SessionSpec>,
    pub(super) context: ActorContext,
    /// Whether a Track stream is attached.
    streaming: bool,
    /// A stream whose frame failed: its later queued frames are dropped, not tracked.
    failed_epoch: Option<u64>,
    /// The session's checkpoint writer and journal, when checkpoints are on.
    pub(super) disk: Option<Arc<std::sync::Mutex<SessionDisk>>>,
    /// A checkpoint serialised by the last frame's engine job, written after its update is sent.
    pending: Option<PipelineCheckpoint>,
    /// The final optimisation ran (FinishSession) and no frame was tracked since: closing
    /// skips it.
    finished: bool,
}

/// What a Track job hands back besides the pipeline.
struct Tracked {
    result: FrameResult,
    /// The frames from the first whose pose bundle adjustment moved, when it moved any (the
    /// mirror replaces its tail with them; otherwise it appends the new frame).
    refreshed: Option<(usize, Vec<FrameResult>)>,
    checkpoint: Option<PipelineCheckpoint>,
    /// A keyframe's colour as PNG for watchers (empty without watchers or for other frames).
    keyframe_color_png: Vec<u8>,
}

impl Actor {
    pub(super) fn new(
        handle: SessionHandle,
        pipeline: Pipeline,
        context: ActorContext,
        ownership: Option<SessionLock>,
    ) -> Self {
        let spec = Arc::clone(&lock(&handle.mirror).info.spec);
        let disk = context.checkpoints.as_ref().map(|store| {
            let mut disk = store.writer(&handle.id);
            if let Some(ownership) = ownership {
                disk.hold(ownership);
            }
            Arc::new(std::sync::Mutex::new(disk))
        });
        Self {
            handle,
            pipeline: Some(Box::new(pipeline)),
            engine_failure: None,
            spec,
            context,
            streaming: false,
            failed_epoch: None,
            disk,
            pending: None,
            finished: false,
        }
    }

    pub(super) async fn run(mut self, mut commands: mpsc::Receiver<Command>) {
        tracing::info!("session started");
        if self.disk.is_some() {
            // A new session is on disk before its first frame; a resumed one folds its journal in.
            self.checkpoint_now(false).await;
        }
        let mut close_reason = String::from("server shutdown");
        loop {
            let command = tokio::select! {
                command = commands.recv() => command,
                () = tokio::time::sleep(self.context.idle_timeout) => {
                    if self.streaming {
                        continue;
                    }
                    close_reason = "idle timeout".into();
                    tracing::info!(timeout_s = self.context.idle_timeout.as_secs(), "closing idle session");
                    self.remove_checkpoint().await;
                    break;
                }
            };
            match command {
                None => break,
                Some(Command::Attach { reply }) => {
                    let epoch = self.handle.stream_epoch.fetch_add(1, Ordering::SeqCst) + 1;
                    self.streaming = true;
                    let info = self.publish(|info| {
                        info.streaming = true;
                        info.last_activity_unix_ms = unix_ms();
                    });
                    let _ = reply.send((epoch, info));
                }
                Some(Command::Detach { epoch }) => {
                    if self.handle.stream_epoch.load(Ordering::SeqCst) == epoch {
                        self.streaming = false;
                        self.publish(|info| {
                            info.streaming = false;
                            info.last_activity_unix_ms = unix_ms();
                        });
                    }
                }
                Some(Command::Frame { frame, stream_epoch, reply }) => {
                    let result = self.track(frame, stream_epoch).await;
                    if result.is_ok() {
                        self.finished = false;
                    }
                    // The stream may be gone; the frame's effect stays durable either way.
                    let _ = reply.send(result);
                    // Written after the update went out: the frame is durable by its journal
                    // record already; the next frame waits for this write, other sessions don't.
                    if let Some(checkpoint) = self.pending.take() {
                        self.write_checkpoint(checkpoint, false).await;
                    }
                    self.publish_durability();
                }
                Some(Command::Suspend { reply }) => {
                    self.checkpoint_now(true).await;
                    self.release_checkpoint().await;
                    self.context.metrics.sessions_drained.inc();
                    tracing::info!("session drained: checkpointed and released for the next server");
                    let _ = reply.send(());
                    (self.context.on_exit)(&self.handle.id);
                    return;
                }
                Some(Command::Finish { reply }) => {
                    let outcome = self.final_optimisation().await;
                    self.finished = outcome.is_ok();
                    let _ = reply.send(outcome.map(|()| (self.handle.info(), self.handle.trajectory())));
                }
                Some(Command::Close { reason, reply }) => {
                    if !self.finished
                        && let Err(error) = self.final_optimisation().await
                    {
                        tracing::warn!(%error, "final optimisation failed; closing with the poses it had");
                    }
                    self.remove_checkpoint().await;
                    let info = self.close(&reason);
                    // Forgotten (and its memory reservation released) before the reply, so a
                    // client that creates a session right after CloseSession finds room.
                    (self.context.on_exit)(&self.handle.id);
                    let _ = reply.send((info, self.handle.trajectory()));
                    return;
                }
            }
        }
        self.close(&close_reason);
        (self.context.on_exit)(&self.handle.id);
    }

    /// Applies `change` to the published description; returns the new description.
    pub(super) fn publish(&self, change: impl FnOnce(&mut SessionInfo)) -> SessionInfo {
        let mut mirror = lock(&self.handle.mirror);
        change(&mut mirror.info);
        mirror.info.clone()
    }

    /// Runs `job` on the pipeline as an engine job of `priority` and takes the pipeline back.
    /// A job that panicked loses the pipeline; every later job then fails with the reason.
    pub(super) async fn with_pipeline<T: Send + 'static>(
        &mut self,
        priority: Priority,
        job: impl FnOnce(&mut Pipeline) -> T + Send + 'static,
    ) -> Result<T, ServerError> {
        let Some(mut pipeline) = self.pipeline.take() else {
            let why = self.engine_failure.clone().unwrap_or_default();
            return Err(ServerError::FailedPrecondition(format!(
                "this session's engine failed ({why}); close it and create a new one"
            )));
        };
        let outcome = self
            .context
            .scheduler
            .run(priority, &self.handle.id, move || {
                let result = job(&mut pipeline);
                (pipeline, result)
            })
            .await;
        match outcome {
            Ok((pipeline, result)) => {
                self.pipeline = Some(pipeline);
                Ok(result)
            }
            Err(error) => {
                let reason = error.to_string();
                self.engine_failure = Some(reason.clone());
                // A job refused at shutdown loses the pipeline too, but nothing failed.
                if matches!(error, SchedulerError::Panicked(_)) {
                    tracing::error!(%error, "an engine job failed; the session's engine state is lost");
                    let info = self.publish(|info| {
                        info.state = SessionState::Failed;
                        info.streaming = false;
                        info.failure = Some(reason.clone());
                    });
                    let event = wire::failed_event(&info, &reason, unix_ms());
                    let _ = self.context.events.send(OwnedEvent { owner: info.owner.clone(), event });
                    self.context.metrics.sessions_failed.inc();
                }
                Err(error.into())
            }
        }
    }

    /// Runs the engine's final optimisation (global BA) and publishes the refined trajectory,
    /// then the map's final refinement. On a failure the session keeps the poses it had.
    async fn final_optimisation(&mut self) -> Result<(), ServerError> {
        let (trajectory, iterations) = self
            .with_pipeline(Priority::Map, |pipeline| {
                pipeline.finish_tracking()?;
                // Global BA moved every pose: the whole trajectory is published below.
                pipeline.take_moved_from();
                Ok::<_, scout_slam::EngineError>((pipeline.trajectory(), pipeline.final_refine_iterations()))
            })
            .await??;
        lock(&self.handle.mirror).trajectory = trajectory;
        // The refinement's units are scheduler slots of their own, so it is awaited here, not
        // from inside a job (which would hold a slot while they wait for one).
        if let Some(map) = self.handle.map.clone() {
            tokio::task::spawn_blocking(move || map.refine(iterations))
                .await
                .map_err(|error| ServerError::Internal(format!("final map refinement did not run: {error}")))??;
        }
        Ok(())
    }

    fn close(&mut self, reason: &str) -> SessionInfo {
        let info = self.publish(|info| {
            info.state = SessionState::Closed;
            info.streaming = false;
        });
        tracing::info!(reason, frames = info.frames_tracked, "session closed");
        let event = wire::closed_event(&info, reason, unix_ms());
        let _ = self.context.events.send(OwnedEvent { owner: info.owner.clone(), event });
        info
    }

    async fn track(&mut self, raw: RawFrame, stream_epoch: u64) -> Result<scout_proto::v1::TrackUpdate, ServerError> {
        if self.failed_epoch == Some(stream_epoch) {
            return Err(ServerError::Aborted("an earlier frame of this stream failed".into()));
        }
        if self.handle.stream_epoch.load(Ordering::SeqCst) != stream_epoch {
            return Err(ServerError::Aborted("a newer Track stream took over this session".into()));
        }
        let result = self.track_frame(raw).await;
        if result.is_err() {
            self.failed_epoch = Some(stream_epoch);
            self.context.metrics.frames.with_label_values(&["rejected"]).inc();
        }
        result
    }

    async fn track_frame(&mut self, raw: RawFrame) -> Result<scout_proto::v1::TrackUpdate, ServerError> {
        let spec = Arc::clone(&self.spec);
        let disk = self.disk.clone();
        let metrics = self.context.metrics.clone();
        let received = raw.received;
        let span = tracing::debug_span!("frame", sequence = raw.frame.sequence);
        let watched = self.context.events.receiver_count() > 0;
        let tracked = self
            .with_pipeline(Priority::Track, move |pipeline| {
                let _entered = span.enter();
                let frame = wire::decode_frame(raw.frame, &spec.settings)?;
                #[cfg(feature = "fault-injection")]
                crate::fault::check_frame(&spec.settings.name, frame.sequence);
                // Watchers see a keyframe's colour; copying it is cheap next to tracking.
                let color = watched.then(|| frame.color.clone());
                let result = pipeline.process(frame).map_err(ServerError::from)?;
                let keyframe_color_png = match (&color, result.is_keyframe) {
                    (Some(color), true) => wire::keyframe_color_png(color),
                    _ => Vec::new(),
                };
                // Bundle adjustment may have moved earlier poses: those frames on are refreshed.
                let newest = pipeline.frames_tracked().saturating_sub(1) as usize;
                let refreshed = pipeline.take_moved_from().map(|first| {
                    let first = first.min(newest);
                    (first, pipeline.trajectory_from(first))
                });
                let checkpoint =
                    disk.and_then(|disk| super::durability::journal_and_serialise(&disk, pipeline, &result, &metrics));
                Ok::<_, ServerError>(Tracked { result, refreshed, checkpoint, keyframe_color_png })
            })
            .await??;
        let Tracked { result, refreshed, checkpoint, keyframe_color_png } = tracked;
        self.pending = checkpoint;
        let latency_ms = received.elapsed().as_secs_f64() * 1e3;
        let metrics = &self.context.metrics;
        metrics.frames.with_label_values(&["tracked"]).inc();
        metrics.frame_latency.with_label_values(&[self.spec.settings.input_kind.as_str()]).observe(latency_ms / 1e3);
        if let Some(stages) = &result.stages {
            metrics.observe_stages(stages);
        }
        let update = wire::track_update(&result, latency_ms, self.spec.settings.uncertainty_encoding);
        {
            let mut mirror = lock(&self.handle.mirror);
            let info = &mut mirror.info;
            info.frames_tracked += 1;
            if result.is_keyframe {
                info.keyframes += 1;
            }
            info.last_durable_sequence = Some(result.sequence);
            info.last_activity_unix_ms = unix_ms();
            info.tracking = Some(result.tracking);
            match refreshed {
                Some((first, tail)) => {
                    mirror.trajectory.truncate(first);
                    mirror.trajectory.extend(tail);
                }
                None => mirror.trajectory.push(result.trajectory_record()),
            }
        }
        if self.context.events.receiver_count() > 0 {
            let event = wire::frame_event(&self.handle.id, &update, keyframe_color_png, unix_ms());
            let _ = self.context.events.send(OwnedEvent { owner: self.handle.owner.clone(), event });
        }
        Ok(update)
    }
}
