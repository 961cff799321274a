//! Session checkpoints on disk, so a restarted server resumes its sessions (DESIGN §5).
//!
//! One directory per session under `checkpoints.dir`:
//!
//! ```text
//! <dir>/<session id>/
//!   manifest.toml        owner, spec (camera, input kind, depth scale, encoding, tracker
//!                        essentials), created time, last durable sequence, format version,
//!                        and the names of the state and keyframe files it was written with
//!   state-<n>.bin        the engine state (`Pipeline::checkpoint`): trajectory, tracker,
//!                        uncertainty networks
//!   keyframes/<k>.bin    immutable keyframe data the state needs, written once each
//!   map.bin              the mapper's own checkpoint, written by the mapping thread
//!   journal.bin          one record per frame tracked since the state was written
//! ```
//!
//! Every file is written to a temporary name, synced and renamed, and the manifest is renamed
//! last, so a crash at any point leaves the previous checkpoint whole; files the new manifest
//! no longer names are removed after it lands. A frame is durable once its journal record is
//! written (before its update is sent); the journal is emptied when a checkpoint lands, and a
//! restart replays it on top of the checkpoint. Closing a session removes its directory.

use std::collections::BTreeSet;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::Isometry3;
use scout_proto::v1;
use scout_slam::EngineError;
use scout_slam::io::codec::fnv1a;
use scout_slam::pipeline::{FrameResult, PipelineCheckpoint};
use serde::{Deserialize, Serialize};

use crate::config::{ConfidenceChoice, MapperPresetChoice, OdometrySection, Profile, TrackerConfig};
use crate::options::ResolvedPipeline;
use crate::session::{SessionInfo, SessionSpec};

/// The manifest format this build writes and reads.
pub const FORMAT_VERSION: u32 = 2;
const MANIFEST: &str = "manifest.toml";
const JOURNAL: &str = "journal.bin";
const MAP: &str = "map.bin";
const KEYFRAMES: &str = "keyframes";
/// Bytes of one journal record: sequence, timestamp, pose (7), keyframe flag, keyframe index, checksum.
const RECORD_BYTES: usize = 8 + 8 + 7 * 8 + 1 + 4 + 8;

fn io(path: &Path, error: std::io::Error) -> EngineError {
    EngineError::io(path, error)
}

fn corrupt(path: &Path, what: impl std::fmt::Display) -> EngineError {
    EngineError::Dataset(format!("{}: {what}", path.display()))
}

/// Writes `bytes` to `path` through a synced temporary file and a rename.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), EngineError> {
    let tmp = path.with_extension("tmp");
    let mut file = File::create(&tmp).map_err(|e| io(&tmp, e))?;
    file.write_all(bytes).map_err(|e| io(&tmp, e))?;
    file.sync_data().map_err(|e| io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| io(path, e))
}

/// The camera as the manifest records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraRecord {
    /// Focal lengths and principal point, pixels.
    pub fx: f64,
    /// Focal length y.
    pub fy: f64,
    /// Principal point x.
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
    /// Image size.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Brown–Conrady k1, k2, p1, p2, k3, when the camera has distortion.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distortion: Option<[f64; 5]>,
}

/// What a session runs, every choice explicit (its [`crate::options::ResolvedPipeline`]), so a
/// restart keeps it even when the server's configuration changed since (within what that
/// server allows).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineRecord {
    /// `scout` or `fast`.
    pub profile: Profile,
    /// Colour only.
    pub monocular: bool,
    /// Uncertainty-weighted BA's confidence rule; absent when off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub uncertainty: Option<ConfidenceChoice>,
    /// The mapper preset; absent when the session does not map.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mapping: Option<MapperPresetChoice>,
    /// Mapping inbox size; absent when the session does not map.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mapping_inbox: Option<usize>,
    /// The `scout` tracker's settings.
    pub tracker: TrackerConfig,
    /// The `fast` odometry's settings.
    pub odometry: OdometrySection,
}

/// `manifest.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// [`FORMAT_VERSION`] of the writer.
    pub format_version: u32,
    /// Session id (equals the directory name).
    pub id: String,
    /// Owning tenant.
    pub owner: String,
    /// Free-form label.
    pub name: String,
    /// Unix ms at creation.
    pub created_unix_ms: i64,
    /// Unix ms when this checkpoint was written.
    pub checkpointed_unix_ms: i64,
    /// Last sequence in the state (later ones are in the journal).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub last_sequence: Option<u64>,
    /// Frames in the state.
    pub frames: u64,
    /// `INPUT_KIND_RGB` or `INPUT_KIND_RGBD`.
    pub input_kind: String,
    /// Raw depth units per metre.
    pub depth_scale: f64,
    /// Encoding of per-pixel maps in updates (a `MapEncoding` name).
    pub uncertainty_encoding: String,
    /// The camera.
    pub camera: CameraRecord,
    /// Engine settings.
    pub pipeline: PipelineRecord,
    /// The state file.
    pub state: String,
    /// Keyframe blobs the state needs.
    pub keyframes: Vec<u32>,
}

impl Manifest {
    /// The manifest of `info`'s session (state file and keyframes are filled in by the writer).
    pub fn of(info: &SessionInfo) -> Self {
        let spec = &info.spec;
        let c = &spec.camera;
        let r = &spec.resolved;
        Self {
            format_version: FORMAT_VERSION,
            id: info.id.clone(),
            owner: info.owner.clone(),
            name: spec.name.clone(),
            created_unix_ms: info.created_unix_ms,
            checkpointed_unix_ms: 0,
            last_sequence: None,
            frames: 0,
            input_kind: spec.input_kind.as_str_name().to_string(),
            depth_scale: spec.depth_scale,
            uncertainty_encoding: spec.uncertainty_encoding.as_str_name().to_string(),
            camera: CameraRecord {
                fx: c.fx,
                fy: c.fy,
                cx: c.cx,
                cy: c.cy,
                width: c.width,
                height: c.height,
                distortion: c.distortion.map(|d| [d.k1, d.k2, d.p1, d.p2, d.k3]),
            },
            pipeline: PipelineRecord {
                profile: r.profile,
                monocular: r.monocular,
                uncertainty: r.uncertainty,
                mapping: r.mapping,
                mapping_inbox: spec.pipeline.mapping.as_ref().map(|m| m.inbox),
                tracker: r.tracker.clone(),
                odometry: r.odometry.clone(),
            },
            state: String::new(),
            keyframes: Vec::new(),
        }
    }

    /// The CreateSession request that gives this session's spec under the server's config;
    /// [`Self::apply`] then restores what came from the server config at creation.
    pub fn request(&self) -> Result<v1::CreateSessionRequest, EngineError> {
        let bad = |what: &str| EngineError::Dataset(format!("manifest: unknown {what}"));
        let input_kind = v1::InputKind::from_str_name(&self.input_kind).ok_or_else(|| bad("input_kind"))?;
        let encoding =
            v1::MapEncoding::from_str_name(&self.uncertainty_encoding).ok_or_else(|| bad("uncertainty_encoding"))?;
        let p = &self.pipeline;
        let resolved = ResolvedPipeline {
            profile: p.profile,
            monocular: p.monocular,
            uncertainty: p.uncertainty,
            mapping: p.mapping,
            tracker: p.tracker.clone(),
            odometry: p.odometry.clone(),
            dinov2: false,
        };
        let (pipeline, tracker) = resolved.to_options().to_request_fields();
        let c = &self.camera;
        Ok(v1::CreateSessionRequest {
            name: self.name.clone(),
            intrinsics: Some(v1::CameraIntrinsics {
                fx: c.fx,
                fy: c.fy,
                cx: c.cx,
                cy: c.cy,
                distortion: c.distortion.map(|[k1, k2, p1, p2, k3]| v1::Distortion { k1, k2, p1, p2, k3 }),
            }),
            width: c.width,
            height: c.height,
            input_kind: input_kind as i32,
            depth_scale: self.depth_scale,
            tracker,
            pipeline,
            uncertainty_encoding: encoding as i32,
        })
    }

    /// Restores what the request cannot carry (the mapping inbox) onto a spec built by
    /// [`Self::request`].
    pub fn apply(&self, spec: &mut SessionSpec) {
        if let (Some(mapping), Some(inbox)) = (spec.pipeline.mapping.as_mut(), self.pipeline.mapping_inbox) {
            mapping.inbox = inbox;
        }
    }
}

/// Where checkpoints live and how often they are taken.
#[derive(Debug, Clone)]
pub struct CheckpointStore {
    root: PathBuf,
    every_keyframes: usize,
}

/// A session read back from its directory, ready to become an actor.
pub struct LoadedSession {
    /// The manifest.
    pub manifest: Manifest,
    /// The engine state bytes.
    pub state: Vec<u8>,
    /// Frames of the journal after the state, in order.
    pub journal: Vec<FrameResult>,
    /// The session directory.
    pub dir: PathBuf,
}

impl LoadedSession {
    /// Keyframe blob `k` of this session.
    pub fn keyframe(&self, k: u32) -> Result<Vec<u8>, EngineError> {
        if !self.manifest.keyframes.contains(&k) {
            return Err(corrupt(&self.dir, format!("the state needs keyframe {k}, which the manifest does not list")));
        }
        let path = self.dir.join(KEYFRAMES).join(format!("{k}.bin"));
        std::fs::read(&path).map_err(|e| io(&path, e))
    }

    /// The map checkpoint, when the mapping thread wrote one.
    pub fn map(&self) -> Option<PathBuf> {
        Some(self.dir.join(MAP)).filter(|p| p.is_file())
    }
}

impl CheckpointStore {
    /// A store under `root` (created if missing), checkpointing every `every_keyframes` keyframes.
    pub fn open(root: &Path, every_keyframes: usize) -> Result<Self, EngineError> {
        std::fs::create_dir_all(root).map_err(|e| io(root, e))?;
        Ok(Self { root: root.to_path_buf(), every_keyframes: every_keyframes.max(1) })
    }

    /// The directory of session `id`.
    pub fn session_dir(&self, id: &str) -> PathBuf {
        self.root.join(id)
    }

    /// The writer of session `id`'s checkpoints, starting from what is already on disk.
    pub fn writer(&self, id: &str) -> SessionDisk {
        let dir = self.session_dir(id);
        let previous = read_manifest(&dir).ok();
        SessionDisk {
            generation: previous.as_ref().map_or(0, |m| generation_of(&m.state)),
            held: previous.as_ref().map(|m| m.keyframes.iter().copied().collect()).unwrap_or_default(),
            state_file: previous.map(|m| m.state),
            dir,
            journal: None,
            every_keyframes: self.every_keyframes,
            keyframes_since: 0,
        }
    }

    /// Every session directory's checkpoint, or why it could not be read.
    pub fn scan(&self) -> Vec<(PathBuf, Result<LoadedSession, EngineError>)> {
        let mut dirs: Vec<PathBuf> = match std::fs::read_dir(&self.root) {
            Ok(entries) => entries.filter_map(Result::ok).map(|e| e.path()).filter(|p| p.is_dir()).collect(),
            Err(error) => {
                tracing::error!(%error, root = %self.root.display(), "cannot list the checkpoint directory");
                Vec::new()
            }
        };
        dirs.sort();
        dirs.into_iter().map(|dir| (dir.clone(), load(&dir))).collect()
    }
}

fn generation_of(state: &str) -> u64 {
    state.strip_prefix("state-").and_then(|s| s.strip_suffix(".bin")).and_then(|n| n.parse().ok()).unwrap_or(0)
}

fn read_manifest(dir: &Path) -> Result<Manifest, EngineError> {
    let path = dir.join(MANIFEST);
    let text = std::fs::read_to_string(&path).map_err(|e| io(&path, e))?;
    let manifest: Manifest = toml::from_str(&text).map_err(|e| corrupt(&path, e))?;
    if manifest.format_version != FORMAT_VERSION {
        return Err(corrupt(
            &path,
            format!("format version {}, this build reads {FORMAT_VERSION}", manifest.format_version),
        ));
    }
    Ok(manifest)
}

fn load(dir: &Path) -> Result<LoadedSession, EngineError> {
    let manifest = read_manifest(dir)?;
    if dir.file_name().and_then(|n| n.to_str()) != Some(manifest.id.as_str()) {
        return Err(corrupt(dir, format!("the manifest names session {:?}", manifest.id)));
    }
    if manifest.state.contains(['/', '\\']) || generation_of(&manifest.state) == 0 {
        return Err(corrupt(dir, format!("bad state file name {:?}", manifest.state)));
    }
    let path = dir.join(&manifest.state);
    let state = std::fs::read(&path).map_err(|e| io(&path, e))?;
    let journal = read_journal(&dir.join(JOURNAL), manifest.last_sequence)?;
    Ok(LoadedSession { manifest, state, journal, dir: dir.to_path_buf() })
}

/// The journal's intact records after `after`; a torn last record (a crash mid-append) ends it.
fn read_journal(path: &Path, after: Option<u64>) -> Result<Vec<FrameResult>, EngineError> {
    let bytes = match std::fs::read(path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io(path, e)),
    };
    let mut out: Vec<FrameResult> = Vec::new();
    for record in bytes.chunks(RECORD_BYTES) {
        let Some(result) = decode_record(record) else {
            tracing::warn!(path = %path.display(), "journal ends in a damaged record; replaying the records before it");
            break;
        };
        let newer = out.last().map(|r| r.sequence).or(after).is_none_or(|last| result.sequence > last);
        if newer {
            out.push(result);
        }
    }
    Ok(out)
}

fn encode_record(r: &FrameResult) -> [u8; RECORD_BYTES] {
    let mut out = [0u8; RECORD_BYTES];
    let t = r.world_from_camera.translation.vector;
    let q = r.world_from_camera.rotation.into_inner();
    let mut at = 0;
    let mut put = |bytes: &[u8]| {
        out[at..at + bytes.len()].copy_from_slice(bytes);
        at += bytes.len();
    };
    put(&r.sequence.to_le_bytes());
    put(&r.timestamp_s.to_le_bytes());
    for v in [t.x, t.y, t.z, q.w, q.i, q.j, q.k] {
        put(&v.to_le_bytes());
    }
    put(&[u8::from(r.is_keyframe)]);
    put(&r.keyframe_index.to_le_bytes());
    let hash = fnv1a(&out[..RECORD_BYTES - 8]);
    out[RECORD_BYTES - 8..].copy_from_slice(&hash.to_le_bytes());
    out
}

fn decode_record(record: &[u8]) -> Option<FrameResult> {
    if record.len() != RECORD_BYTES {
        return None;
    }
    let (body, hash) = record.split_at(RECORD_BYTES - 8);
    if u64::from_le_bytes(hash.try_into().ok()?) != fnv1a(body) {
        return None;
    }
    let f64_at = |i: usize| body[i..i + 8].try_into().ok().map(f64::from_le_bytes);
    let sequence = u64::from_le_bytes(body[0..8].try_into().ok()?);
    let v: Vec<f64> = (0..8).map(|i| f64_at(8 + 8 * i)).collect::<Option<_>>()?;
    if v.iter().any(|x| !x.is_finite()) {
        return None;
    }
    let rotation = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(v[4], v[5], v[6], v[7]));
    let world_from_camera = Isometry3::from_parts(nalgebra::Translation3::new(v[1], v[2], v[3]), rotation);
    let keyframe_index = u32::from_le_bytes(body[73..77].try_into().ok()?);
    Some(FrameResult::pose_only(sequence, v[0], world_from_camera, body[72] != 0, keyframe_index))
}

/// What one checkpoint write did.
#[derive(Debug, Clone, Copy)]
pub struct WriteReport {
    /// Bytes written (state, new keyframe blobs, manifest).
    pub bytes: usize,
    /// Wall time of the write, seconds.
    pub seconds: f64,
}

/// One session's checkpoint writer and journal. Used by its actor strictly in order (a frame's
/// journal record, then maybe a checkpoint, then the next frame), so the journal can be emptied
/// once a checkpoint that covers it has landed.
pub struct SessionDisk {
    dir: PathBuf,
    journal: Option<File>,
    generation: u64,
    state_file: Option<String>,
    held: BTreeSet<u32>,
    every_keyframes: usize,
    keyframes_since: usize,
}

impl SessionDisk {
    /// The session directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Where the mapping thread writes the map.
    pub fn map_path(&self) -> PathBuf {
        self.dir.join(MAP)
    }

    /// Keyframe blobs already on disk.
    pub fn held(&self) -> &BTreeSet<u32> {
        &self.held
    }

    /// Counts a tracked frame; true when a checkpoint is due (every `every_keyframes` keyframes).
    pub fn due(&mut self, is_keyframe: bool) -> bool {
        if is_keyframe {
            self.keyframes_since += 1;
        }
        self.keyframes_since >= self.every_keyframes
    }

    /// Appends a frame's journal record (written to the OS before its update is sent: it
    /// survives a crash of the server, not of the machine).
    pub fn journal(&mut self, result: &FrameResult) -> Result<(), EngineError> {
        let path = self.dir.join(JOURNAL);
        if self.journal.is_none() {
            std::fs::create_dir_all(&self.dir).map_err(|e| io(&self.dir, e))?;
            self.journal = Some(OpenOptions::new().create(true).append(true).open(&path).map_err(|e| io(&path, e))?);
        }
        let Some(file) = &mut self.journal else { return Ok(()) };
        file.write_all(&encode_record(result)).map_err(|e| io(&path, e))
    }

    /// Writes a checkpoint: new keyframe blobs, the state, then the manifest; then removes what
    /// the previous checkpoint needed and this one does not, and empties the journal.
    pub fn write(
        &mut self,
        checkpoint: &PipelineCheckpoint,
        mut manifest: Manifest,
    ) -> Result<WriteReport, EngineError> {
        let started = Instant::now();
        let keyframes = self.dir.join(KEYFRAMES);
        std::fs::create_dir_all(&keyframes).map_err(|e| io(&keyframes, e))?;
        let mut bytes = 0;
        for (k, blob) in &checkpoint.new_keyframes {
            write_atomic(&keyframes.join(format!("{k}.bin")), blob)?;
            self.held.insert(*k);
            bytes += blob.len();
        }
        let generation = self.generation + 1;
        let state_file = format!("state-{generation:08}.bin");
        write_atomic(&self.dir.join(&state_file), &checkpoint.state)?;
        bytes += checkpoint.state.len();
        manifest.state = state_file.clone();
        manifest.keyframes = checkpoint.needed_keyframes.clone();
        manifest.last_sequence = checkpoint.last_sequence;
        manifest.checkpointed_unix_ms = crate::session::unix_ms();
        let text = toml::to_string_pretty(&manifest)
            .map_err(|e| EngineError::Dataset(format!("cannot write the manifest: {e}")))?;
        write_atomic(&self.dir.join(MANIFEST), text.as_bytes())?;
        bytes += text.len();
        // The new checkpoint is in place: what only the old one needed can go.
        self.generation = generation;
        if let Some(old) = self.state_file.replace(state_file) {
            let _ = std::fs::remove_file(self.dir.join(old));
        }
        let needed: BTreeSet<u32> = checkpoint.needed_keyframes.iter().copied().collect();
        for k in self.held.difference(&needed) {
            let _ = std::fs::remove_file(keyframes.join(format!("{k}.bin")));
        }
        self.held = needed;
        let journal = self.dir.join(JOURNAL);
        match &mut self.journal {
            Some(file) => file.set_len(0).map_err(|e| io(&journal, e))?,
            // Records a previous run left (replayed into the state just written).
            None => match std::fs::remove_file(&journal) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(io(&journal, e)),
                _ => {}
            },
        }
        self.keyframes_since = 0;
        Ok(WriteReport { bytes, seconds: started.elapsed().as_secs_f64() })
    }

    /// Removes the session's directory (it was closed and must not come back).
    pub fn remove(&mut self) -> Result<(), EngineError> {
        self.journal = None;
        match std::fs::remove_dir_all(&self.dir) {
            Ok(()) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(io(&self.dir, e)),
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn result(sequence: u64) -> FrameResult {
        let world_from_camera = Isometry3::new(
            nalgebra::Vector3::new(0.1 * sequence as f64, 0.0, 0.2),
            nalgebra::Vector3::new(0.0, 0.01, 0.0),
        );
        FrameResult::pose_only(
            sequence,
            sequence as f64 * 0.1,
            world_from_camera,
            sequence.is_multiple_of(3),
            (sequence / 3) as u32,
        )
    }

    #[test]
    fn journal_records_round_trip_and_a_torn_tail_is_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let store = CheckpointStore::open(dir.path(), 1).unwrap();
        let mut disk = store.writer("s1");
        for s in 0..5 {
            disk.journal(&result(s)).unwrap();
        }
        let path = disk.dir().join(JOURNAL);
        let mut bytes = std::fs::read(&path).unwrap();
        bytes.truncate(bytes.len() - 10);
        std::fs::write(&path, &bytes).unwrap();
        let back = read_journal(&path, Some(1)).unwrap();
        assert_eq!(back.iter().map(|r| r.sequence).collect::<Vec<_>>(), vec![2, 3]);
        let r = &back[0];
        assert!(
            (r.world_from_camera.translation.vector - result(2).world_from_camera.translation.vector).norm() < 1e-12
        );
        assert_eq!((r.is_keyframe, r.keyframe_index), (false, 0));
        assert!(back[1].is_keyframe);
    }

    #[test]
    fn generations_parse() {
        assert_eq!(generation_of("state-00000012.bin"), 12);
        assert_eq!(generation_of("../etc"), 0);
    }
}
