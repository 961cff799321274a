//! The session actor: one task per session that owns its engine state.
//!
//! Frames arrive through a bounded inbox and are tracked strictly in order; each reply goes
//! back on a oneshot. The engine work itself runs on the compute scheduler. Descriptions and the
//! trajectory are mirrored into [`SessionShared`] so reads never wait behind a frame.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use nalgebra::Isometry3;
use scout_proto::v1;
use scout_slam::geom::PinholeCamera;
use scout_slam::image::{decode_color, decode_depth};
use scout_slam::map::RenderedView;
use scout_slam::map::worker::MapHandle;
use scout_slam::memory::MemoryEstimate;
use scout_slam::pipeline::{FrameResult, InputFrame, Pipeline, PipelineCheckpoint, PipelineConfig, TrackingStatus};
use tokio::sync::{broadcast, mpsc, oneshot};
use tracing::Instrument;

use crate::checkpoint::{CheckpointStore, Manifest, SessionDisk};
use crate::error::ServerError;
use crate::metrics::Metrics;
use crate::options::ResolvedPipeline;
use crate::scheduler::{Priority, Scheduler, SessionGate};

/// What a session was created with.
#[derive(Debug, Clone)]
pub struct SessionSpec {
    /// Free-form label.
    pub name: String,
    /// The camera of the incoming frames.
    pub camera: PinholeCamera,
    /// RGB or RGB-D.
    pub input_kind: v1::InputKind,
    /// Raw depth units per metre.
    pub depth_scale: f64,
    /// Encoding of per-pixel maps in updates.
    pub uncertainty_encoding: v1::MapEncoding,
    /// What the session runs, every choice made (shown in Session, kept in checkpoints).
    pub resolved: ResolvedPipeline,
    /// Engine configuration after overrides.
    pub pipeline: PipelineConfig,
    /// The session's estimated compute memory, reserved against the device budget.
    pub memory: MemoryEstimate,
}

/// A session's description and progress, readable without waiting for the actor.
#[derive(Debug, Clone)]
pub struct SessionInfo {
    /// Session id.
    pub id: String,
    /// Owning tenant.
    pub owner: String,
    /// Creation parameters.
    pub spec: SessionSpec,
    /// Lifecycle state.
    pub state: v1::SessionState,
    /// Frames tracked so far.
    pub frames_tracked: u64,
    /// Keyframes so far.
    pub keyframes: u64,
    /// Last sequence whose effect is durable.
    pub last_durable_sequence: Option<u64>,
    /// Unix ms at creation.
    pub created_unix_ms: i64,
    /// Unix ms of the last frame or request.
    pub last_activity_unix_ms: i64,
    /// Whether a Track stream is attached.
    pub streaming: bool,
    /// Tracking state of the latest frame.
    pub tracking: v1::TrackingState,
}

impl SessionInfo {
    /// The proto description.
    pub fn to_proto(&self) -> v1::Session {
        v1::Session {
            id: self.id.clone(),
            name: self.spec.name.clone(),
            intrinsics: Some(scout_proto::convert::camera_to_proto(&self.spec.camera)),
            width: self.spec.camera.width,
            height: self.spec.camera.height,
            input_kind: self.spec.input_kind as i32,
            depth_scale: self.spec.depth_scale,
            state: self.state as i32,
            frames_tracked: self.frames_tracked,
            keyframes: self.keyframes,
            last_durable_sequence: self.last_durable_sequence,
            created_unix_ms: self.created_unix_ms,
            last_activity_unix_ms: self.last_activity_unix_ms,
            streaming: self.streaming,
            uncertainty_encoding: self.spec.uncertainty_encoding as i32,
            reserved_memory_bytes: self.spec.memory.total_bytes(),
            pipeline: self.spec.resolved.to_options().to_request_fields().0,
            pipeline_description: self.spec.resolved.describe(),
            tracking: self.tracking as i32,
        }
    }
}

/// State shared between the actor and request handlers.
#[derive(Debug)]
pub struct SessionShared {
    /// Description and progress.
    pub info: SessionInfo,
    /// Every tracked frame's result, in order.
    pub trajectory: Vec<FrameResult>,
}

/// A frame as it arrived on a stream, not yet decoded.
#[derive(Debug)]
pub struct RawFrame {
    /// The proto frame.
    pub frame: v1::Frame,
    /// When it arrived at the server.
    pub received: Instant,
}

/// A session event with the tenant it belongs to (the owner never goes on the wire).
#[derive(Debug, Clone)]
pub struct OwnedEvent {
    /// The tenant owning the session.
    pub owner: String,
    /// The event.
    pub event: v1::SessionEvent,
}

/// Messages to the actor.
pub(crate) enum Command {
    Attach {
        reply: oneshot::Sender<(u64, SessionInfo)>,
    },
    Frame {
        frame: RawFrame,
        stream_epoch: u64,
        reply: oneshot::Sender<Result<v1::TrackUpdate, ServerError>>,
    },
    Close {
        reason: String,
        reply: oneshot::Sender<(SessionInfo, Vec<FrameResult>)>,
    },
    /// The final optimisation without closing (FinishSession).
    Finish {
        reply: oneshot::Sender<Result<(SessionInfo, Vec<FrameResult>), ServerError>>,
    },
    /// Checkpoint and stop, keeping the checkpoint (server shutdown with checkpoints on).
    Suspend {
        reply: oneshot::Sender<()>,
    },
}

/// Cloneable handle to a running session.
#[derive(Clone)]
pub struct SessionHandle {
    /// Session id.
    pub id: String,
    /// Owning tenant.
    pub owner: String,
    inbox: mpsc::Sender<Command>,
    shared: Arc<Mutex<SessionShared>>,
    stream_epoch: Arc<AtomicU64>,
    /// The session's mapping thread, when it maps: renders and exports go straight to it (never
    /// behind the tracker's lock).
    map: Option<MapHandle>,
    scheduler: Scheduler,
}

/// Everything an actor needs besides its own state.
#[derive(Clone)]
pub(crate) struct ActorContext {
    pub(crate) scheduler: Scheduler,
    pub(crate) metrics: Metrics,
    pub(crate) events: broadcast::Sender<OwnedEvent>,
    pub(crate) idle_timeout: Duration,
    pub(crate) frame_queue: usize,
    /// Called with the session id when the actor ends, so the manager forgets it.
    pub(crate) on_exit: Arc<dyn Fn(&str) + Send + Sync>,
    /// Where sessions checkpoint, when checkpoints are on.
    pub(crate) checkpoints: Option<CheckpointStore>,
}

pub(crate) fn unix_ms() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as i64).unwrap_or(0)
}

fn lock(shared: &Mutex<SessionShared>) -> MutexGuard<'_, SessionShared> {
    // Writers update plain fields under the lock and never panic mid-update.
    shared.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// The gate of a session's mapping thread: each unit of its work is a map-class scheduler slot
/// of the session.
pub(crate) fn map_gate(scheduler: &Scheduler, id: &str) -> scout_slam::compute::SharedGate {
    Arc::new(SessionGate::new(scheduler.clone(), id.to_string(), Priority::Map))
}

impl SessionHandle {
    /// Starts the actor of a new session.
    pub(crate) fn spawn(
        id: String,
        owner: String,
        spec: SessionSpec,
        context: ActorContext,
    ) -> Result<Self, ServerError> {
        let pipeline = Pipeline::with_gate(spec.camera, spec.pipeline.clone(), map_gate(&context.scheduler, &id))?;
        Ok(Self::start(id, owner, spec, pipeline, unix_ms(), context))
    }

    /// Starts the actor of a session over `pipeline`, new or resumed from a checkpoint (its
    /// progress and durable sequence are the pipeline's).
    pub(crate) fn start(
        id: String,
        owner: String,
        spec: SessionSpec,
        pipeline: Pipeline,
        created_unix_ms: i64,
        context: ActorContext,
    ) -> Self {
        let info = SessionInfo {
            id: id.clone(),
            owner: owner.clone(),
            spec,
            state: v1::SessionState::Active,
            frames_tracked: pipeline.frames_tracked(),
            keyframes: pipeline.keyframe_count() as u64,
            last_durable_sequence: pipeline.last_sequence(),
            created_unix_ms,
            last_activity_unix_ms: unix_ms(),
            streaming: false,
            tracking: v1::TrackingState::Unspecified,
        };
        let shared = Arc::new(Mutex::new(SessionShared { info, trajectory: pipeline.trajectory() }));
        let (inbox, commands) = mpsc::channel(context.frame_queue);
        let handle = Self {
            id: id.clone(),
            owner: owner.clone(),
            inbox,
            shared,
            stream_epoch: Arc::new(AtomicU64::new(0)),
            map: pipeline.map_handle(),
            scheduler: context.scheduler.clone(),
        };
        let disk = context.checkpoints.as_ref().map(|store| Arc::new(Mutex::new(store.writer(&id))));
        let actor = Actor {
            handle: handle.clone(),
            pipeline: Arc::new(Mutex::new(pipeline)),
            context,
            failed_epoch: None,
            disk,
            pending: None,
            finished: false,
        };
        // A root span: the session outlives the CreateSession request that started it.
        let span = tracing::info_span!(parent: None, "session", id = %id, tenant = %owner);
        tokio::spawn(actor.run(commands).instrument(span));
        handle
    }

    /// The mapping thread's handle, or FAILED_PRECONDITION when the session does not map.
    pub(crate) fn map(&self) -> Result<MapHandle, ServerError> {
        self.map.clone().ok_or_else(|| {
            ServerError::FailedPrecondition(
                "this session does not map: create it with pipeline.mapping = true (`scout stream --set mapping.enabled=true`), \
                 on a server that allows mapping (mapping.enabled = true or \"auto\")"
                    .into(),
            )
        })
    }

    /// Renders the session's map from `camera` at `camera_from_world`, as a render-class job.
    pub async fn render(
        &self,
        camera: PinholeCamera,
        camera_from_world: Isometry3<f64>,
    ) -> Result<(RenderedView, u64), ServerError> {
        let map = self.map()?;
        self.scheduler
            .run(Priority::Render, &self.id, move || {
                let view = map.render(camera, camera_from_world)?;
                Ok::<_, ServerError>((view, map.status().version))
            })
            .await?
    }

    /// The session's map as a 3DGS PLY file, as a render-class job.
    pub async fn export_ply(&self) -> Result<Vec<u8>, ServerError> {
        let map = self.map()?;
        self.scheduler.run(Priority::Render, &self.id, move || map.export_ply().map_err(ServerError::from)).await?
    }

    /// A snapshot of the description and progress.
    pub fn info(&self) -> SessionInfo {
        lock(&self.shared).info.clone()
    }

    /// A copy of the trajectory so far.
    pub fn trajectory(&self) -> Vec<FrameResult> {
        lock(&self.shared).trajectory.clone()
    }

    /// Attaches a new Track stream; any older stream of this session is superseded. Goes through
    /// the actor's inbox, so every frame an older stream queued before this call is tracked
    /// first and the returned description's `last_durable_sequence` is final for it.
    pub async fn attach_stream(&self) -> Result<(u64, SessionInfo), ServerError> {
        let (reply, result) = oneshot::channel();
        self.inbox.send(Command::Attach { reply }).await.map_err(|_| ServerError::SessionNotFound(self.id.clone()))?;
        result.await.map_err(|_| ServerError::SessionNotFound(self.id.clone()))
    }

    /// Detaches the stream `epoch` if it is still the current one.
    pub fn detach_stream(&self, epoch: u64) {
        if self.stream_epoch.load(Ordering::SeqCst) == epoch {
            let mut shared = lock(&self.shared);
            shared.info.streaming = false;
            shared.info.last_activity_unix_ms = unix_ms();
        }
    }

    /// Queues a frame, waiting while the inbox is full (backpressure).
    pub async fn send_frame(
        &self,
        frame: RawFrame,
        stream_epoch: u64,
    ) -> Result<oneshot::Receiver<Result<v1::TrackUpdate, ServerError>>, ServerError> {
        let (reply, result) = oneshot::channel();
        self.inbox
            .send(Command::Frame { frame, stream_epoch, reply })
            .await
            .map_err(|_| ServerError::Unavailable(format!("session {} is closed", self.id)))?;
        Ok(result)
    }

    /// Queues a frame or fails at once with RESOURCE_EXHAUSTED when the inbox is full.
    pub fn try_send_frame(
        &self,
        frame: RawFrame,
        stream_epoch: u64,
    ) -> Result<oneshot::Receiver<Result<v1::TrackUpdate, ServerError>>, ServerError> {
        let (reply, result) = oneshot::channel();
        match self.inbox.try_send(Command::Frame { frame, stream_epoch, reply }) {
            Ok(()) => Ok(result),
            Err(mpsc::error::TrySendError::Full(_)) => Err(ServerError::ResourceExhausted(format!(
                "session {} frame queue is full ({} frames): send slower, or set sessions.backpressure = \"block\"",
                self.id,
                self.inbox.max_capacity()
            ))),
            Err(mpsc::error::TrySendError::Closed(_)) => {
                Err(ServerError::Unavailable(format!("session {} is closed", self.id)))
            }
        }
    }

    /// Checkpoints the session after the frames already queued and stops its actor, keeping
    /// the checkpoint so the next server resumes it (shutdown with checkpoints on).
    pub async fn suspend(&self) -> Result<(), ServerError> {
        let (reply, result) = oneshot::channel();
        self.inbox.send(Command::Suspend { reply }).await.map_err(|_| ServerError::SessionNotFound(self.id.clone()))?;
        result.await.map_err(|_| ServerError::SessionNotFound(self.id.clone()))
    }

    /// Runs the final optimisation after the frames already queued and keeps the session open
    /// (FinishSession); returns its description and refined trajectory.
    pub async fn finish(&self) -> Result<(SessionInfo, Vec<FrameResult>), ServerError> {
        let (reply, result) = oneshot::channel();
        self.inbox.send(Command::Finish { reply }).await.map_err(|_| ServerError::SessionNotFound(self.id.clone()))?;
        result.await.map_err(|_| ServerError::SessionNotFound(self.id.clone()))?
    }

    /// Closes the session after the frames already queued and the final optimisation; returns
    /// its final description and trajectory.
    pub async fn close(&self, reason: &str) -> Result<(SessionInfo, Vec<FrameResult>), ServerError> {
        let (reply, result) = oneshot::channel();
        self.inbox
            .send(Command::Close { reason: reason.to_string(), reply })
            .await
            .map_err(|_| ServerError::SessionNotFound(self.id.clone()))?;
        result.await.map_err(|_| ServerError::SessionNotFound(self.id.clone()))
    }
}

struct Actor {
    handle: SessionHandle,
    pipeline: Arc<Mutex<Pipeline>>,
    context: ActorContext,
    /// A stream whose frame failed: its later queued frames are dropped, not tracked.
    failed_epoch: Option<u64>,
    /// The session's checkpoint writer and journal, when checkpoints are on.
    disk: Option<Arc<Mutex<SessionDisk>>>,
    /// A checkpoint serialised by the last frame's engine job, written after its update is sent.
    pending: Option<PipelineCheckpoint>,
    /// The final optimisation ran (FinishSession) and no frame was tracked since: closing
    /// skips it.
    finished: bool,
}

impl Actor {
    async fn run(mut self, mut commands: mpsc::Receiver<Command>) {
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
                    if self.handle.info().streaming {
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
                    let info = {
                        let mut shared = lock(&self.handle.shared);
                        shared.info.streaming = true;
                        shared.info.last_activity_unix_ms = unix_ms();
                        shared.info.clone()
                    };
                    let _ = reply.send((epoch, info));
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
                }
                Some(Command::Suspend { reply }) => {
                    self.checkpoint_now(true).await;
                    tracing::info!("session suspended; its checkpoint stays for the next server");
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
                    let info = self.finish(&reason);
                    // Forgotten (and its memory reservation released) before the reply, so a
                    // client that creates a session right after CloseSession finds room.
                    (self.context.on_exit)(&self.handle.id);
                    let _ = reply.send((info, self.handle.trajectory()));
                    return;
                }
            }
        }
        self.finish(&close_reason);
        (self.context.on_exit)(&self.handle.id);
    }

    /// Runs the engine's final optimisation (global BA) and publishes the refined trajectory,
    /// then the map's final refinement. On a failure the session keeps the poses it had.
    async fn final_optimisation(&mut self) -> Result<(), ServerError> {
        let pipeline = Arc::clone(&self.pipeline);
        let outcome = self
            .context
            .scheduler
            .run(Priority::Map, &self.handle.id, move || {
                let mut pipeline = pipeline.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
                pipeline.finish_tracking().map(|()| (pipeline.trajectory(), pipeline.final_refine_iterations()))
            })
            .await;
        let (trajectory, iterations) = outcome??;
        lock(&self.handle.shared).trajectory = trajectory;
        // The refinement's units are scheduler slots of their own, so it is awaited here, not
        // from inside a job (which would hold a slot while they wait for one).
        if let Some(map) = self.handle.map.clone() {
            tokio::task::spawn_blocking(move || map.refine(iterations))
                .await
                .map_err(|error| ServerError::Internal(format!("final map refinement did not run: {error}")))??;
        }
        Ok(())
    }

    /// Serialises the engine state now (an engine job) and writes it; with `wait_for_map`, also
    /// waits until the mapping thread has written the map.
    async fn checkpoint_now(&mut self, wait_for_map: bool) {
        let Some(disk) = self.disk.clone() else { return };
        let pipeline = Arc::clone(&self.pipeline);
        let started = Instant::now();
        let outcome = self
            .context
            .scheduler
            .run(Priority::Map, &self.handle.id, move || {
                let held = lock_disk(&disk).held().clone();
                let pipeline = pipeline.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
                pipeline.checkpoint(&held)
            })
            .await;
        match outcome {
            Ok(Ok(checkpoint)) => {
                self.context
                    .metrics
                    .checkpoint_seconds
                    .with_label_values(&["serialise"])
                    .observe(started.elapsed().as_secs_f64());
                self.write_checkpoint(checkpoint, wait_for_map).await;
            }
            Ok(Err(error)) => self.checkpoint_failed(&error.to_string()),
            Err(error) => self.checkpoint_failed(&error.to_string()),
        }
    }

    /// Writes a serialised checkpoint on the blocking pool and asks the mapping thread for the map.
    async fn write_checkpoint(&mut self, checkpoint: PipelineCheckpoint, wait_for_map: bool) {
        let Some(disk) = self.disk.clone() else { return };
        let manifest = Manifest::of(&self.handle.info());
        let map = self.handle.map.clone();
        let written = tokio::task::spawn_blocking(move || {
            let mut disk = lock_disk(&disk);
            let report = disk.write(&checkpoint, manifest)?;
            let map_path = disk.map_path();
            drop(disk);
            if let Some(map) = map {
                // Without waiting, a busy mapping thread may skip this one; the next one catches up.
                map.checkpoint(map_path, wait_for_map)?;
            }
            Ok::<_, scout_slam::EngineError>(report)
        })
        .await;
        match written {
            Ok(Ok(report)) => {
                let metrics = &self.context.metrics;
                metrics.checkpoint_seconds.with_label_values(&["write"]).observe(report.seconds);
                metrics.checkpoint_bytes.inc_by(report.bytes as u64);
                tracing::debug!(bytes = report.bytes, write_ms = report.seconds * 1e3, "checkpoint written");
            }
            Ok(Err(error)) => self.checkpoint_failed(&error.to_string()),
            Err(error) => self.checkpoint_failed(&error.to_string()),
        }
    }

    fn checkpoint_failed(&self, error: &str) {
        self.context.metrics.checkpoint_failures.inc();
        tracing::error!(%error, "checkpoint failed; the session goes on from its previous checkpoint");
    }

    /// Removes the session's checkpoint: a closed session must not come back after a restart.
    async fn remove_checkpoint(&mut self) {
        let Some(disk) = self.disk.take() else { return };
        match tokio::task::spawn_blocking(move || lock_disk(&disk).remove()).await {
            Ok(Ok(())) => {}
            Ok(Err(error)) => tracing::error!(%error, "cannot remove the closed session's checkpoint"),
            Err(error) => tracing::error!(%error, "cannot remove the closed session's checkpoint"),
        }
    }

    fn finish(&mut self, reason: &str) -> SessionInfo {
        let info = {
            let mut shared = lock(&self.handle.shared);
            shared.info.state = v1::SessionState::Closed;
            shared.info.streaming = false;
            shared.info.clone()
        };
        tracing::info!(reason, frames = info.frames_tracked, "session closed");
        let event = v1::SessionEvent {
            session_id: info.id.clone(),
            unix_ms: unix_ms(),
            kind: Some(v1::session_event::Kind::Closed(v1::SessionClosed {
                session: Some(info.to_proto()),
                reason: reason.to_string(),
            })),
        };
        let _ = self.context.events.send(OwnedEvent { owner: info.owner.clone(), event });
        info
    }

    async fn track(&mut self, raw: RawFrame, stream_epoch: u64) -> Result<v1::TrackUpdate, ServerError> {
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

    async fn track_frame(&mut self, raw: RawFrame) -> Result<v1::TrackUpdate, ServerError> {
        let spec = self.handle.info().spec;
        let encoding = spec.uncertainty_encoding;
        let pipeline = Arc::clone(&self.pipeline);
        let disk = self.disk.clone();
        let metrics = self.context.metrics.clone();
        let received = raw.received;
        let span = tracing::debug_span!("frame", sequence = raw.frame.sequence);
        let result = self
            .context
            .scheduler
            .run(Priority::Track, &self.handle.id, move || {
                let _entered = span.enter();
                let frame = decode_frame(raw.frame, &spec)?;
                let mut pipeline = pipeline.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
                let result = pipeline.process(frame).map_err(ServerError::from)?;
                // A keyframe may move earlier poses (bundle adjustment): refresh them all then.
                let refreshed = result.is_keyframe.then(|| pipeline.trajectory());
                let checkpoint = disk.and_then(|disk| journal_and_serialise(&disk, &pipeline, &result, &metrics));
                Ok::<_, ServerError>((result, refreshed, checkpoint))
            })
            .await??;
        let (result, refreshed, checkpoint) = result;
        self.pending = checkpoint;
        let latency_ms = received.elapsed().as_secs_f64() * 1e3;
        self.context.metrics.frames.with_label_values(&["tracked"]).inc();
        self.context.metrics.frame_latency.with_label_values(&["rgbd"]).observe(latency_ms / 1e3);
        let update = track_update(&result, latency_ms, encoding);
        {
            let mut shared = lock(&self.handle.shared);
            shared.info.frames_tracked += 1;
            if result.is_keyframe {
                shared.info.keyframes += 1;
            }
            shared.info.last_durable_sequence = Some(result.sequence);
            shared.info.last_activity_unix_ms = unix_ms();
            shared.info.tracking = tracking_state(result.tracking);
            match refreshed {
                Some(trajectory) => shared.trajectory = trajectory,
                None => shared.trajectory.push(result),
            }
        }
        if self.context.events.receiver_count() > 0 {
            let event = v1::SessionEvent {
                session_id: self.handle.id.clone(),
                unix_ms: unix_ms(),
                kind: Some(v1::session_event::Kind::FrameTracked(v1::FrameTracked { update: Some(update.clone()) })),
            };
            let _ = self.context.events.send(OwnedEvent { owner: self.handle.owner.clone(), event });
        }
        Ok(update)
    }
}

fn lock_disk(disk: &Mutex<SessionDisk>) -> MutexGuard<'_, SessionDisk> {
    // The writer's state is a few counters and file handles; a panic mid-write leaves it usable.
    disk.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// In the frame's engine job: the frame's journal record, then the checkpoint when one is due
/// (the first frame, and every `checkpoints.every_keyframes` keyframes). A disk failure is
/// logged and counted, never fails the frame (it is tracked; the session goes on in memory).
fn journal_and_serialise(
    disk: &Mutex<SessionDisk>,
    pipeline: &Pipeline,
    result: &FrameResult,
    metrics: &Metrics,
) -> Option<PipelineCheckpoint> {
    let mut disk = lock_disk(disk);
    if let Err(error) = disk.journal(result) {
        metrics.checkpoint_failures.inc();
        tracing::error!(%error, sequence = result.sequence, "journal append failed");
    }
    if !(disk.due(result.is_keyframe) || pipeline.frames_tracked() == 1) {
        return None;
    }
    let started = Instant::now();
    match pipeline.checkpoint(disk.held()) {
        Ok(checkpoint) => {
            metrics.checkpoint_seconds.with_label_values(&["serialise"]).observe(started.elapsed().as_secs_f64());
            Some(checkpoint)
        }
        Err(error) => {
            metrics.checkpoint_failures.inc();
            tracing::error!(%error, "checkpoint serialisation failed");
            None
        }
    }
}

/// Decodes and validates a proto frame against the session's camera.
fn decode_frame(frame: v1::Frame, spec: &SessionSpec) -> Result<InputFrame, ServerError> {
    if !frame.timestamp_s.is_finite() {
        return Err(ServerError::InvalidArgument(format!("frame {}: timestamp must be finite", frame.sequence)));
    }
    let (width, height) = (spec.camera.width, spec.camera.height);
    let color_encoding = scout_proto::convert::color_encoding(frame.color_encoding)?;
    let color = decode_color(&frame.color, color_encoding, width, height)?;
    let depth = match spec.input_kind {
        v1::InputKind::Rgbd => {
            if frame.depth.is_empty() {
                return Err(ServerError::InvalidArgument(format!(
                    "frame {}: depth is required in an RGBD session",
                    frame.sequence
                )));
            }
            let depth_encoding = scout_proto::convert::depth_encoding(frame.depth_encoding)?;
            Some(decode_depth(&frame.depth, depth_encoding, width, height, spec.depth_scale)?)
        }
        _ => None,
    };
    Ok(InputFrame { sequence: frame.sequence, timestamp_s: frame.timestamp_s, color, depth })
}

/// The proto spelling of a frame's tracking status.
pub fn tracking_state(status: TrackingStatus) -> v1::TrackingState {
    match status {
        TrackingStatus::Ok => v1::TrackingState::Ok,
        TrackingStatus::Lost => v1::TrackingState::Lost,
        TrackingStatus::Relocalized => v1::TrackingState::Relocalized,
    }
}

/// The proto update of a tracked frame; a keyframe's `u_track` and `u_map` in the session's
/// encoding.
pub fn track_update(result: &FrameResult, latency_ms: f64, encoding: v1::MapEncoding) -> v1::TrackUpdate {
    let encode = |map: Option<&scout_slam::image::ImageF32>, name: &str| {
        map.and_then(|u| match scout_proto::convert::pixel_map(u, encoding) {
            Ok(map) => Some(map),
            Err(error) => {
                tracing::warn!(%error, map = name, "an uncertainty map could not be encoded; sending the update without it");
                None
            }
        })
    };
    let u_track = encode(result.u_track.as_ref(), "u_track");
    let u_map = encode(result.u_map.as_ref(), "u_map");
    v1::TrackUpdate {
        sequence: result.sequence,
        timestamp_s: result.timestamp_s,
        world_from_camera: Some(v1::Pose::from(&result.world_from_camera)),
        is_keyframe: result.is_keyframe,
        keyframe_index: result.keyframe_index,
        last_durable_sequence: Some(result.sequence),
        stats: Some(v1::TrackStats {
            latency_ms,
            compute_ms: result.compute_ms,
            iterations: result.iterations,
            inlier_ratio: result.inlier_ratio,
            mean_flow_px: result.mean_flow_px,
        }),
        u_track,
        u_map,
        tracking: tracking_state(result.tracking) as i32,
    }
}
