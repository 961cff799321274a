//! The session's mapper on its own thread: the tracker hands it keyframes and pose updates by
//! message and never waits for its iterations; renders, exports and the final refinement are
//! requests answered in order between keyframes, and so are checkpoints of the map.
//!
//! The inbox is a bounded channel. Pose updates are superseded by the next one, so a full inbox
//! drops them; a keyframe either waits for room (offline runs, where every keyframe should be
//! mapped) or is left out of the map with a warning (live sessions, where the tracker must not
//! stall behind the mapper), as [`MapWorker::submit_keyframe`]'s caller chooses.

use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;

use nalgebra::Isometry3;

use super::{KeyframeData, Mapper, MapperStats, RenderedView};
use crate::EngineError;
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

/// A cloneable handle to a session's mapping thread.
#[derive(Clone)]
pub struct MapHandle {
    sender: SyncSender<Command>,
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
    /// Starts the thread with an inbox of `capacity` messages.
    pub fn spawn(mapper: Mapper, capacity: usize) -> Result<Self, EngineError> {
        let (sender, receiver) = sync_channel(capacity.max(1));
        let status = Arc::new(Mutex::new(MapStatus { backend: mapper.backend_name(), ..MapStatus::default() }));
        let shared = Arc::clone(&status);
        let span = tracing::Span::current();
        let thread = std::thread::Builder::new()
            .name("scout-mapper".into())
            .spawn(move || {
                let _entered = span.enter();
                run(mapper, &receiver, &shared);
            })
            .map_err(|e| EngineError::Numerical(format!("cannot start the mapping thread: {e}")))?;
        Ok(Self { handle: Some(MapHandle { sender, status }), thread: Some(thread) })
    }

    /// A handle for requests from other threads.
    pub fn handle(&self) -> Option<MapHandle> {
        self.handle.clone()
    }
}

impl Drop for MapWorker {
    fn drop(&mut self) {
        if let Some(handle) = self.handle.take() {
            // Handles cloned to other owners keep the channel open: stop explicitly.
            let _ = handle.sender.send(Command::Stop);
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
            return self.sender.send(command).map(|()| true).map_err(|_| stopped());
        }
        match self.sender.try_send(command) {
            Ok(()) => Ok(true),
            Err(TrySendError::Full(_)) => {
                let mut status = self.status.lock().unwrap_or_else(PoisonError::into_inner);
                status.dropped_keyframes += 1;
                tracing::warn!(dropped = status.dropped_keyframes, "mapper behind: keyframe left out of the map");
                Ok(false)
            }
            Err(TrySendError::Disconnected(_)) => Err(stopped()),
        }
    }

    /// Queues new keyframe poses (after bundle adjustment moved them); a full inbox drops them,
    /// since the next update carries newer ones.
    pub fn update_poses(&self, poses: Vec<(u32, Isometry3<f64>)>) {
        if poses.is_empty() {
            return;
        }
        if let Err(TrySendError::Disconnected(_)) = self.sender.try_send(Command::Poses(poses)) {
            tracing::warn!("pose update for a stopped mapping thread");
        }
    }

    fn request<T>(&self, make: impl FnOnce(Reply<T>) -> Command) -> Result<T, EngineError> {
        let (reply, answer) = sync_channel(1);
        self.sender.send(make(reply)).map_err(|_| stopped())?;
        answer.recv().map_err(|_| stopped())?
    }

    /// Renders the map from any camera (waits for the keyframe in progress).
    pub fn render(
        &self,
        camera: PinholeCamera,
        camera_from_world: Isometry3<f64>,
    ) -> Result<RenderedView, EngineError> {
        self.request(|reply| Command::Render { camera, camera_from_world, reply })
    }

    /// Renders keyframe `index` at its pose, with its exposure and `u_map`.
    pub fn render_keyframe(&self, index: u32) -> Result<RenderedView, EngineError> {
        self.request(|reply| Command::RenderKeyframe { index, reply })
    }

    /// The map as a 3DGS PLY file.
    pub fn export_ply(&self) -> Result<Vec<u8>, EngineError> {
        self.request(|reply| Command::ExportPly { reply })
    }

    /// Runs `iterations` of final refinement and waits for them.
    pub fn refine(&self, iterations: usize) -> Result<(), EngineError> {
        self.request(|reply| Command::Refine { iterations, reply })
    }

    /// Saves the map to `path` (temporary file, then rename) after the messages already queued,
    /// so it is written by the mapping thread between keyframes. With `wait`, waits for room in
    /// the inbox and for the file; without, returns at once (`Ok(false)` when the full inbox
    /// skips this checkpoint; a failed write shows in [`MapStatus::last_error`]).
    pub fn checkpoint(&self, path: std::path::PathBuf, wait: bool) -> Result<bool, EngineError> {
        if wait {
            return self.request(|reply| Command::Checkpoint { path, reply: Some(reply) }).map(|()| true);
        }
        match self.sender.try_send(Command::Checkpoint { path, reply: None }) {
            Ok(()) => Ok(true),
            Err(TrySendError::Full(_)) => Ok(false),
            Err(TrySendError::Disconnected(_)) => Err(stopped()),
        }
    }

    /// The latest published status.
    pub fn status(&self) -> MapStatus {
        self.status.lock().unwrap_or_else(PoisonError::into_inner).clone()
    }
}

fn run(mut mapper: Mapper, inbox: &Receiver<Command>, status: &Mutex<MapStatus>) {
    let mut munet_version = u64::MAX;
    while let Ok(command) = inbox.recv() {
        let outcome = match command {
            Command::Keyframe(data) => {
                let index = data.index;
                mapper.add_keyframe(*data).map(|report| {
                    tracing::debug!(keyframe = index, ?report, "mapped keyframe");
                })
            }
            Command::Poses(poses) => mapper.update_poses(&poses).map(|_| ()),
            Command::Render { camera, camera_from_world, reply } => {
                send(&reply, mapper.render(&camera, &camera_from_world));
                Ok(())
            }
            Command::RenderKeyframe { index, reply } => {
                send(&reply, mapper.render_keyframe(index));
                Ok(())
            }
            Command::ExportPly { reply } => {
                let mut bytes = Vec::new();
                let result = mapper.export_ply(&mut bytes).map(|_| bytes).map_err(|e| EngineError::io("PLY export", e));
                send(&reply, result);
                Ok(())
            }
            Command::Checkpoint { path, reply } => {
                let result = mapper.save_checkpoint(&path);
                let failed = result.as_ref().err().map(ToString::to_string);
                if let Some(reply) = reply {
                    send(&reply, result);
                }
                failed.map_or(Ok(()), |message| Err(EngineError::Numerical(message)))
            }
            Command::Stop => return,
            Command::Refine { iterations, reply } => {
                let result = mapper.refine(iterations);
                let failed = result.as_ref().err().map(ToString::to_string);
                send(&reply, result);
                failed.map_or(Ok(()), |message| Err(EngineError::Numerical(message)))
            }
        };
        let mut shared = status.lock().unwrap_or_else(PoisonError::into_inner);
        if let Err(error) = outcome {
            tracing::warn!(%error, "mapping step failed; the map goes on with the next message");
            shared.last_error = Some(error.to_string());
        }
        shared.version = mapper.version();
        shared.gaussians = mapper.gaussian_count();
        shared.keyframes = mapper.keyframe_count();
        shared.stats = mapper.stats();
        if mapper.version() != munet_version {
            munet_version = mapper.version();
            shared.munet = Some(Arc::new(mapper.munet().clone()));
        }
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
    use crate::synth::{SynthConfig, Synthesizer};

    #[test]
    fn keyframes_poses_renders_and_exports_go_through_the_thread() {
        let mut synth_config = SynthConfig::preset("static_xyz").unwrap();
        synth_config.width = 64;
        synth_config.height = 48;
        let synth = Synthesizer::new(synth_config).unwrap();
        let camera = synth.camera();
        let config =
            MapperConfig { warmup_keyframes: 1, init_iterations: 5, iterations_per_keyframe: 3, ..MapperConfig::cpu() };
        let mapper = Mapper::new(camera, config, Rasterizer::Cpu(Box::new(CpuRasterizer::new()))).unwrap();
        let worker = MapWorker::spawn(mapper, 4).unwrap();
        let handle = worker.handle().unwrap();
        for (index, frame) in [0usize, 6].iter().map(|&i| synth.frame(i)).enumerate() {
            let data = KeyframeData {
                index: index as u32,
                timestamp_s: frame.timestamp_s,
                camera_from_world: frame.world_from_camera.inverse(),
                color: frame.color.clone(),
                depth_m: Some(frame.depth.clone()),
                patch_features: None,
                tua_confidence: None,
            };
            assert!(handle.submit_keyframe(data, true).unwrap());
        }
        handle.update_poses(vec![(0, synth.frame(0).world_from_camera.inverse())]);
        let view = handle.render(camera, synth.frame(3).world_from_camera.inverse()).unwrap();
        assert_eq!((view.color.width, view.color.height), (64, 48));
        assert!(view.alpha.data.iter().any(|a| *a > 0.5), "the map covers the view");
        let ply = handle.export_ply().unwrap();
        assert!(ply.starts_with(b"ply\n"));
        handle.refine(2).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.ckpt");
        assert!(handle.checkpoint(path.clone(), true).unwrap());
        let config =
            MapperConfig { warmup_keyframes: 1, init_iterations: 5, iterations_per_keyframe: 3, ..MapperConfig::cpu() };
        let loaded = Mapper::load_checkpoint(&path, config, Rasterizer::Cpu(Box::new(CpuRasterizer::new()))).unwrap();
        assert_eq!(loaded.keyframe_count(), 2, "the mapping thread wrote the whole map");
        let status = handle.status();
        assert_eq!(status.keyframes, 2);
        assert!(status.gaussians > 0 && status.last_error.is_none());
        assert!(handle.render_keyframe(7).is_err(), "an unknown keyframe is an error, not a hang");
        drop(handle);
        drop(worker);
    }
}
