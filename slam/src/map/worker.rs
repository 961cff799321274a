//! The session's mapper on its own thread: the tracker hands it keyframes and pose updates by
//! message and never waits for its iterations; the final refinement and checkpoints of the map
//! are requests answered in order; renders and exports are answered between units of work,
//! never behind a whole keyframe.
//!
//! Every unit of work (a keyframe's initialisation, [`DEFAULT_UNIT_ITERATIONS`] mapping
//! iteration(s), one pose-update deformation) runs only while the thread holds a permit of its
//! [`crate::compute::ComputeGate`]: the server's gate is its compute scheduler (map class, below tracking and
//! renders), the default [`crate::compute::InlineGate`] grants at once. While it waits for a
//! permit the thread keeps serving renders. Renders and exports run without a permit of their
//! own: their requester (a render-class scheduler job) holds one while it waits for the answer.
//! For the same reason nobody may wait for an *ordered* message (the final refinement) from
//! inside a scheduler job: its units need permits of their own.
//!
//! The inbox is bounded ([`super::mailbox`]). Pose updates are superseded by the next one, so a
//! full inbox drops them; a keyframe either waits for room (offline runs, where every keyframe
//! should be mapped) or is left out of the map with a warning (live sessions, where the tracker
//! must not stall behind the mapper), as [`MapHandle::submit_keyframe`]'s caller chooses.

use std::sync::mpsc::{SyncSender, sync_channel};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;

use nalgebra::Isometry3;

use super::mailbox::{Lane, Mailbox, TrySendError, Wake};
use super::{IterationJob, KeyframeData, Mapper, MapperStats, RenderedView};
use crate::EngineError;
use crate::compute::{Grant, Permit, SharedGate, inline_gate};
use crate::geom::PinholeCamera;
use crate::uncertainty::mlp::Mlp;

/// What the worker publishes after every change, readable without waiting for it.
#[derive(Debug, Clone, Default)]
pub struct MapStatus {
    /// The map's version (bumped by every change).
    pub version: u64,
    /// Gaussians in the map.
    pub gaussians: usize,
    /// Keyframes in the map.
    pub keyframes: usize,
    /// Keyframes left out because the inbox was full.
    pub dropped_keyframes: u64,
    /// Timings and counts.
    pub stats: MapperStats,
    /// The rasteriser backend.
    pub backend: String,
    /// The last error the worker hit, if any (mapping goes on with the next message).
    pub last_error: Option<String>,
    /// MUNet as the mapper last trained it, for the tracker's adapter.
    pub munet: Option<Arc<Mlp>>,
}

type Reply<T> = SyncSender<Result<T, EngineError>>;

enum Command {
    Keyframe(Box<KeyframeData>),
    Poses(Vec<(u32, Isometry3<f64>)>),
    Render {
        camera: PinholeCamera,
        camera_from_world: Isometry3<f64>,
        reply: Reply<RenderedView>,
    },
    RenderKeyframe {
        index: u32,
        reply: Reply<RenderedView>,
    },
    ExportPly {
        reply: Reply<Vec<u8>>,
    },
    Refine {
        iterations: usize,
        reply: Reply<()>,
    },
    /// Saves the map (atomically) to the path; the reply, when asked for, says it is on disk.
    Checkpoint {
        path: std::path::PathBuf,
        reply: Option<Reply<()>>,
    },
    /// Ends the thread even while handles are still held elsewhere.
    Stop,
}

/// Mapping iterations per unit of work between two permits. Measured with the `cpu` preset on
/// the `f64` CPU reference at 80×60 (320×240 input; the fast CPU path is several times quicker): 15–86 ms per iteration (more with MUNet training
/// on patch features), so one iteration is already a scheduler quantum or more, and a render
/// answered between units waits at most about that long: 48 ms, against 3.3–5.2 s behind a
/// whole keyframe's 200 initial iterations. The cost of a permit (a few channel hand-offs, tens
/// of µs) is negligible even next to the `paper` preset's few-ms GPU iterations.
pub const DEFAULT_UNIT_ITERATIONS: usize = 1;

/// Requests (renders, exports) that may wait for the thread at once; more wait for room.
const URGENT_CAPACITY: usize = 8;

/// A cloneable handle to a session's mapping thread.
#[derive(Clone)]
pub struct MapHandle {
    mailbox: Arc<Mailbox<Command>>,
    status: Arc<Mutex<MapStatus>>,
}

/// Owns the mapping thread: dropping it closes the inbox and joins the thread.
pub struct MapWorker {
    handle: Option<MapHandle>,
    thread: Option<JoinHandle<()>>,
}

fn stopped() -> EngineError {
    EngineError::Numerical("the mapping thread has stopped".into())
}

impl MapWorker {
    /// Starts the thread with an inbox of `capacity` messages; every unit runs at once (the
    /// inline gate).
    pub fn spawn(mapper: Mapper, capacity: usize) -> Result<Self, EngineError> {
        Self::spawn_gated(mapper, capacity, inline_gate(), DEFAULT_UNIT_ITERATIONS)
    }

    /// Starts the thread with an inbox of `capacity` messages; each unit of work (at most
    /// `unit_iterations` iterations) waits for a permit of `gate`.
    pub fn spawn_gated(
        mapper: Mapper,
        capacity: usize,
        gate: SharedGate,
        unit_iterations: usize,
    ) -> Result<Self, EngineError> {
        let mailbox = Arc::new(Mailbox::new(capacity, URGENT_CAPACITY));
        let status = Arc::new(Mutex::new(MapStatus { backend: mapper.backend_name(), ..MapStatus::default() }));
        let mut runner = Runner {
            mapper,
            mailbox: Arc::clone(&mailbox),
            status: Arc::clone(&status),
            gate,
            unit_iterations: unit_iterations.max(1),
            munet_version: u64::MAX,
        };
        let span = tracing::Span::current();
        let thread = std::thread::Builder::new()
            .name("scout-mapper".into())
            .spawn(move || {
                let _entered = span.enter();
                // Closed even if the thread panics, so no requester waits forever.
                let _close = CloseOnExit(Arc::clone(&runner.mailbox));
                runner.run();
            })
            .map_err(|e| EngineError::Numerical(format!("cannot start the mapping thread: {e}")))?;
        Ok(Self { handle: Some(MapHandle { mailbox, status }), thread: Some(thread) })
    }

    /// A handle for requests from other threads.
    pub fn handle(&self) -> Option<MapHandle> {
        self.handle.clone()
    }
}

impl Drop for MapWorker {
    fn drop(&mut self) {
        if let Some(handle) = self.handle.take() {
            // Handles cloned to other owners keep the inbox open: stop explicitly.
            let _ = handle.mailbox.send(Command::Stop, Lane::Ordered);
        }
        if let Some(thread) = self.thread.take()
            && thread.join().is_err()
        {
            tracing::error!("the mapping thread panicked");
        }
    }
}

impl MapHandle {
    /// Queues a keyframe. With `wait`, blocks while the inbox is full; without, a full inbox
    /// leaves the keyframe out of the map (counted in [`MapStatus::dropped_keyframes`]) and
    /// returns `Ok(false)`.
    pub fn submit_keyframe(&self, data: KeyframeData, wait: bool) -> Result<bool, EngineError> {
        let command = Command::Keyframe(Box::new(data));
        if wait {
            return self.mailbox.send(command, Lane::Ordered).map(|()| true).map_err(|_| stopped());
        }
        match self.mailbox.try_send(command, Lane::Ordered) {
            Ok(()) => Ok(true),
            Err(TrySendError::Full(_)) => {
                let mut status = self.status.lock().unwrap_or_else(PoisonError::into_inner);
                status.dropped_keyframes += 1;
                tracing::warn!(dropped = status.dropped_keyframes, "mapper behind: keyframe left out of the map");
                Ok(false)
            }
            Err(TrySendError::Closed(_)) => Err(stopped()),
        }
    }

    /// Queues new keyframe poses (after bundle adjustment moved them); a full inbox drops them,
    /// since the next update carries newer ones.
    pub fn update_poses(&self, poses: Vec<(u32, Isometry3<f64>)>) {
        if poses.is_empty() {
            return;
        }
        if let Err(TrySendError::Closed(_)) = self.mailbox.try_send(Command::Poses(poses), Lane::Ordered) {
            tracing::warn!("pose update for a stopped mapping thread");
        }
    }

    fn request<T>(&self, lane: Lane, make: impl FnOnce(Reply<T>) -> Command) -> Result<T, EngineError> {
        let (reply, answer) = sync_channel(1);
        self.mailbox.send(make(reply), lane).map_err(|_| stopped())?;
        answer.recv().map_err(|_| stopped())?
    }

    /// Renders the map as it is now from any camera: waits at most for the unit of work in
    /// progress, not for keyframes still queued.
    pub fn render(
        &self,
        camera: PinholeCamera,
        camera_from_world: Isometry3<f64>,
    ) -> Result<RenderedView, EngineError> {
        self.request(Lane::Urgent, |reply| Command::Render { camera, camera_from_world, reply })
    }

    /// Renders keyframe `index` at its pose, with its exposure and `u_map`.
    pub fn render_keyframe(&self, index: u32) -> Result<RenderedView, EngineError> {
        self.request(Lane::Urgent, |reply| Command::RenderKeyframe { index, reply })
    }

    /// The map as a 3DGS PLY file.
    pub fn export_ply(&self) -> Result<Vec<u8>, EngineError> {
        self.request(Lane::Urgent, |reply| Command::ExportPly { reply })
    }

    /// Runs `iterations` of final refinement after everything queued before, and waits for
    /// them. Never call it from inside a job of the gate's host (see the module docs).
    pub fn refine(&self, iterations: usize) -> Result<(), EngineError> {
        self.request(Lane::Ordered, |reply| Command::Refine { iterations, reply })
    }

    /// Saves the map to `path` (temporary file, then rename) after the messages already queued,
    /// so it is written by the mapping thread between keyframes. With `wait`, waits for room in
    /// the inbox and for the file (never from inside a job of the gate's host: see the module
    /// docs); without, returns at once (`Ok(false)` when the full inbox skips this checkpoint; a
    /// failed write shows in [`MapStatus::last_error`]).
    pub fn checkpoint(&self, path: std::path::PathBuf, wait: bool) -> Result<bool, EngineError> {
        if wait {
            return self
                .request(Lane::Ordered, |reply| Command::Checkpoint { path, reply: Some(reply) })
                .map(|()| true);
        }
        match self.mailbox.try_send(Command::Checkpoint { path, reply: None }, Lane::Ordered) {
            Ok(()) => Ok(true),
            Err(TrySendError::Full(_)) => Ok(false),
            Err(TrySendError::Closed(_)) => Err(stopped()),
        }
    }

    /// The latest published status.
    pub fn status(&self) -> MapStatus {
        self.status.lock().unwrap_or_else(PoisonError::into_inner).clone()
    }
}

struct CloseOnExit(Arc<Mailbox<Command>>);

impl Drop for CloseOnExit {
    fn drop(&mut self) {
        self.0.close();
    }
}

/// The mapping thread's state.
struct Runner {
    mapper: Mapper,
    mailbox: Arc<Mailbox<Command>>,
    status: Arc<Mutex<MapStatus>>,
    gate: SharedGate,
    unit_iterations: usize,
    munet_version: u64,
}

impl Runner {
    fn run(&mut self) {
        loop {
            let outcome = match self.mailbox.recv() {
                Command::Keyframe(data) => {
                    let index = data.index;
                    self.map_keyframe(*data).map(|report| {
                        tracing::debug!(keyframe = index, ?report, "mapped keyframe");
                    })
                }
                Command::Poses(poses) => self.gated(|mapper| mapper.update_poses(&poses)).map(|_| ()),
                Command::Stop => return,
                Command::Checkpoint { path, reply } => {
                    // Host-side serialisation and a file write: no compute permit needed.
                    let result = self.mapper.save_checkpoint(&path);
                    let failed = result.as_ref().err().map(ToString::to_string);
                    if let Some(reply) = reply {
                        send(&reply, result);
                    }
                    failed.map_or(Ok(()), |message| Err(EngineError::Numerical(message)))
                }
                Command::Refine { iterations, reply } => {
                    let job = self.mapper.begin_refine(iterations);
                    let result = self.run_job(job).map(|_| ());
                    let failed = result.as_ref().err().map(ToString::to_string);
                    send(&reply, result);
                    failed.map_or(Ok(()), |message| Err(EngineError::Numerical(message)))
                }
                request => {
                    self.serve(request);
                    Ok(())
                }
            };
            self.publish(outcome);
        }
    }

    /// Inserts a keyframe (one unit), then runs its iterations unit by unit.
    fn map_keyframe(&mut self, data: KeyframeData) -> Result<super::KeyframeReport, EngineError> {
        let job = self.gated(|mapper| mapper.begin_keyframe(data))?;
        Ok(self.run_job(job)?.unwrap_or_default())
    }

    /// Runs `job` a unit at a time, serving requests in between, then completes it (also after
    /// a failed unit, so the map's version and timings stay truthful).
    fn run_job(&mut self, mut job: IterationJob) -> Result<Option<super::KeyframeReport>, EngineError> {
        let unit = self.unit_iterations;
        let mut outcome = Ok(());
        while job.remaining() > 0 {
            if let Err(error) = self.gated(|mapper| mapper.run_iterations(&mut job, unit)) {
                outcome = Err(error);
                break;
            }
        }
        let report = self.mapper.complete(job);
        outcome.map(|()| report)
    }

    /// Runs one unit of work under a permit, after serving the requests that are waiting.
    fn gated<T>(&mut self, unit: impl FnOnce(&mut Mapper) -> Result<T, EngineError>) -> Result<T, EngineError> {
        while let Some(request) = self.mailbox.try_recv_urgent() {
            self.serve(request);
        }
        let _permit = self.acquire()?;
        unit(&mut self.mapper)
    }

    /// Waits for the gate's permit, serving requests meanwhile.
    fn acquire(&mut self) -> Result<Permit, EngineError> {
        let mailbox = Arc::clone(&self.mailbox);
        self.gate.request(Grant::new(move |outcome| mailbox.grant(outcome)));
        loop {
            match self.mailbox.recv_urgent_or_grant() {
                Wake::Grant(Ok(permit)) => return Ok(permit),
                Wake::Grant(Err(closed)) => return Err(EngineError::Numerical(format!("mapping stopped: {closed}"))),
                Wake::Urgent(request) => self.serve(request),
            }
        }
    }

    /// Answers a render or export request (the requester holds the compute slot it runs in).
    fn serve(&mut self, request: Command) {
        match request {
            Command::Render { camera, camera_from_world, reply } => {
                send(&reply, self.mapper.render(&camera, &camera_from_world));
            }
            Command::RenderKeyframe { index, reply } => send(&reply, self.mapper.render_keyframe(index)),
            Command::ExportPly { reply } => {
                let mut bytes = Vec::new();
                let result =
                    self.mapper.export_ply(&mut bytes).map(|_| bytes).map_err(|e| EngineError::io("PLY export", e));
                send(&reply, result);
            }
            other => {
                // Only the urgent lane's commands are served here; anything else is a bug in
                // the caller, and dropping it is safer than running it out of order.
                tracing::error!(command = command_name(&other), "ordered command served as a request; ignored");
            }
        }
    }

    fn publish(&mut self, outcome: Result<(), EngineError>) {
        let mapper = &self.mapper;
        let mut shared = self.status.lock().unwrap_or_else(PoisonError::into_inner);
        if let Err(error) = outcome {
            tracing::warn!(%error, "mapping step failed; the map goes on with the next message");
            shared.last_error = Some(error.to_string());
        }
        shared.version = mapper.version();
        shared.gaussians = mapper.gaussian_count();
        shared.keyframes = mapper.keyframe_count();
        shared.stats = mapper.stats();
        if mapper.version() != self.munet_version {
            self.munet_version = mapper.version();
            shared.munet = Some(Arc::new(mapper.munet().clone()));
        }
    }
}

fn command_name(command: &Command) -> &'static str {
    match command {
        Command::Keyframe(_) => "keyframe",
        Command::Poses(_) => "poses",
        Command::Render { .. } => "render",
        Command::RenderKeyframe { .. } => "render_keyframe",
        Command::ExportPly { .. } => "export_ply",
        Command::Refine { .. } => "refine",
        Command::Checkpoint { .. } => "checkpoint",
        Command::Stop => "stop",
    }
}

fn send<T>(reply: &Reply<T>, result: Result<T, EngineError>) {
    // The requester may have given up (its RPC was cancelled); nothing to do then.
    let _ = reply.send(result);
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::gpu::{CpuRasterizer, Rasterizer};
    use crate::map::MapperConfig;
    use crate::synth::{SynthConfig, SynthFrame, Synthesizer};

    fn static_scene(width: u32, height: u32) -> Synthesizer {
        let mut synth_config = SynthConfig::preset("static_xyz").unwrap();
        synth_config.width = width;
        synth_config.height = height;
        Synthesizer::new(synth_config).unwrap()
    }

    fn tiny_config() -> MapperConfig {
        MapperConfig { warmup_keyframes: 1, init_iterations: 5, iterations_per_keyframe: 3, ..MapperConfig::cpu() }
    }

    fn cpu() -> Rasterizer {
        Rasterizer::Cpu(Box::new(CpuRasterizer::new()))
    }

    /// A generated frame as keyframe `index`, RGB-D, without features.
    fn keyframe(index: u32, frame: &SynthFrame) -> KeyframeData {
        KeyframeData {
            index,
            timestamp_s: frame.timestamp_s,
            camera_from_world: frame.world_from_camera.inverse(),
            color: frame.color.clone(),
            depth_m: Some(frame.depth.clone()),
            patch_features: None,
            tua_confidence: None,
            free_space_views: Vec::new(),
        }
    }

    #[test]
    fn keyframes_poses_renders_and_exports_go_through_the_thread() {
        let synth = static_scene(64, 48);
        let camera = synth.camera();
        let mapper = Mapper::new(camera, tiny_config(), cpu()).unwrap();
        let worker = MapWorker::spawn(mapper, 4).unwrap();
        let handle = worker.handle().unwrap();
        for (index, frame) in [0usize, 6].iter().map(|&i| synth.frame(i)).enumerate() {
            assert!(handle.submit_keyframe(keyframe(index as u32, &frame), true).unwrap());
        }
        handle.update_poses(vec![(0, synth.frame(0).world_from_camera.inverse())]);
        // A render overtakes queued keyframes (it is answered between units of work); an
        // ordered request first waits until both are mapped.
        handle.refine(0).unwrap();
        let view = handle.render(camera, synth.frame(3).world_from_camera.inverse()).unwrap();
        assert_eq!((view.color.width, view.color.height), (64, 48));
        assert!(view.alpha.data.iter().any(|a| *a > 0.5), "the map covers the view");
        let ply = handle.export_ply().unwrap();
        assert!(ply.starts_with(b"ply\n"));
        handle.refine(2).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.ckpt");
        assert!(handle.checkpoint(path.clone(), true).unwrap());
        let loaded = Mapper::load_checkpoint(&path, tiny_config(), cpu()).unwrap();
        assert_eq!(loaded.keyframe_count(), 2, "the mapping thread wrote the whole map");
        let status = handle.status();
        assert_eq!(status.keyframes, 2);
        assert!(status.gaussians > 0 && status.last_error.is_none());
        assert!(handle.render_keyframe(7).is_err(), "an unknown keyframe is an error, not a hang");
        drop(handle);
        drop(worker);
    }

    /// Render latency while a keyframe's 200 initial iterations run, with whole-keyframe units
    /// (the behaviour before units) against [`DEFAULT_UNIT_ITERATIONS`]; prints, asserts
    /// nothing about time. `cargo test -p scout-slam --lib render_wait -- --ignored --nocapture`.
    #[test]
    #[ignore = "a measurement, not a check"]
    fn render_wait_while_mapping() {
        let synth = static_scene(320, 240);
        let camera = synth.camera();
        for unit in [usize::MAX, DEFAULT_UNIT_ITERATIONS] {
            let config = MapperConfig { warmup_keyframes: 1, init_iterations: 200, ..MapperConfig::cpu() };
            let mapper = Mapper::new(camera, config, cpu()).unwrap();
            let worker = MapWorker::spawn_gated(mapper, 4, inline_gate(), unit).unwrap();
            let handle = worker.handle().unwrap();
            let frame = synth.frame(0);
            let data = keyframe(0, &frame);
            handle.submit_keyframe(data, true).unwrap();
            // Let the keyframe get into its iterations (a measurement: timing is the point).
            std::thread::sleep(std::time::Duration::from_millis(100));
            let started = std::time::Instant::now();
            handle.render(camera, frame.world_from_camera.inverse()).unwrap();
            let waited_ms = started.elapsed().as_secs_f64() * 1e3;
            handle.refine(0).unwrap();
            let status = handle.status();
            eprintln!(
                "unit {}: render answered after {waited_ms:.1} ms while mapping ({} iterations, {:.1} ms each)",
                if unit == usize::MAX { "whole keyframe".to_string() } else { unit.to_string() },
                status.stats.iterations,
                status.stats.total_ms_per_iteration()
            );
        }
    }
}
