//! Session checkpoints on disk, so a restarted server resumes its sessions.
//!
//! One directory per session under `checkpoints.dir`:
//!
//! ```text
//! <dir>/<session id>/
//!   manifest.toml        owner, the session's settings and resolved pipeline as they are
//!                        ([`Manifest`]), created time, last durable sequence, format version,
//!                        and the names of the state and keyframe files it was written with
//!   state-<n>.bin        the engine state (`Pipeline::checkpoint`): trajectory, tracker,
//!                        uncertainty networks
//!   keyframes/<k>.bin    immutable keyframe data the state needs, written once each
//!   map.bin              the mapper's own checkpoint, written by the mapping thread
//!   journal.bin          one record per frame tracked since the state was written
//!                        ([`journal`])
//!   owner.lock           with `checkpoints.shared`: locked by the server that owns the
//!                        session, naming it ([`ownership`])
//! ```
//!
//! Every file is written to a temporary name, synced and renamed, and the manifest is renamed
//! last, so a crash at any point leaves the previous checkpoint whole; files the new manifest
//! no longer names are removed after it lands. A frame is durable once its journal record is
//! written (before its update is sent); the journal is emptied when a checkpoint lands, and a
//! restart replays it on top of the checkpoint. Closing a session removes its directory, the
//! manifest first, so a half-removed directory is never resumed.

use std::collections::BTreeSet;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use scout_slam::EngineError;
use scout_slam::pipeline::{FrameResult, PipelineCheckpoint};

use crate::config::FsyncPolicy;

mod journal;
mod manifest;
mod ownership;

// The fuzz targets decode journals from bytes, as `read_journal` does once the file is read.
#[cfg(any(test, feature = "fuzzing"))]
pub(crate) use journal::{RECORD_BYTES as JOURNAL_RECORD_BYTES, decode_journal};
use journal::{encode_record, read_journal};
pub use manifest::{FORMAT_VERSION, Manifest};
pub use ownership::{Claim, SessionLock, is_session_id};

const MANIFEST: &str = "manifest.toml";
const JOURNAL: &str = "journal.bin";
const MAP: &str = "map.bin";
const KEYFRAMES: &str = "keyframes";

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

/// Where checkpoints live and how often they are taken.
#[derive(Debug, Clone)]
pub struct CheckpointStore {
    root: PathBuf,
    every_keyframes: usize,
    fsync: FsyncPolicy,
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
    /// A store under `root` (created if missing), checkpointing every `every_keyframes` keyframes
    /// and syncing journal records as `fsync` says.
    pub fn open(root: &Path, every_keyframes: usize, fsync: FsyncPolicy) -> Result<Self, EngineError> {
        std::fs::create_dir_all(root).map_err(|e| io(root, e))?;
        Ok(Self { root: root.to_path_buf(), every_keyframes: every_keyframes.max(1), fsync })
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
            fsync: self.fsync,
            failure: None,
            lock: None,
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
    parse_manifest(&text, &path)
}

/// A manifest from its text; `path` names the file in errors.
pub(crate) fn parse_manifest(text: &str, path: &Path) -> Result<Manifest, EngineError> {
    // The version first: another version's manifest has other fields, and says so plainly.
    let value: toml::Table = toml::from_str(text).map_err(|e| corrupt(path, e))?;
    let version = value.get("format_version").and_then(toml::Value::as_integer);
    if version != Some(i64::from(FORMAT_VERSION)) {
        let found = version.map_or_else(|| "no format version".to_string(), |v| format!("format version {v}"));
        return Err(corrupt(
            path,
            format!(
                "{found}, this build reads {FORMAT_VERSION}: a checkpoint of another server version; \
                 resume it with that version, or remove the directory"
            ),
        ));
    }
    toml::from_str(text).map_err(|e| corrupt(path, e))
}

/// Checks that a manifest read from `dir` belongs there: it names the directory's session and
/// a state file inside it.
pub(crate) fn check_manifest(dir: &Path, manifest: &Manifest) -> Result<(), EngineError> {
    if dir.file_name().and_then(|n| n.to_str()) != Some(manifest.id.as_str()) {
        return Err(corrupt(dir, format!("the manifest names session {:?}", manifest.id)));
    }
    if manifest.state.contains(['/', '\\']) || generation_of(&manifest.state) == 0 {
        return Err(corrupt(dir, format!("bad state file name {:?}", manifest.state)));
    }
    Ok(())
}

fn load(dir: &Path) -> Result<LoadedSession, EngineError> {
    let manifest = read_manifest(dir)?;
    check_manifest(dir, &manifest)?;
    let path = dir.join(&manifest.state);
    let state = std::fs::read(&path).map_err(|e| io(&path, e))?;
    let journal = read_journal(&dir.join(JOURNAL), manifest.last_sequence)?;
    Ok(LoadedSession { manifest, state, journal, dir: dir.to_path_buf() })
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
    fsync: FsyncPolicy,
    /// The latest failed write (journal, serialisation or checkpoint), until a checkpoint
    /// succeeds.
    failure: Option<String>,
    /// This server's ownership of the directory, in a shared checkpoint directory.
    lock: Option<SessionLock>,
}

impl SessionDisk {
    /// The latest durability failure since the last checkpoint that was written.
    pub fn failure(&self) -> Option<&str> {
        self.failure.as_deref()
    }

    /// Records a failed write (it shows in the session's status until a checkpoint succeeds).
    pub fn note_failure(&mut self, error: impl std::fmt::Display) {
        self.failure = Some(error.to_string());
    }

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

    /// Appends a frame's journal record before its update is sent: written to the OS (it
    /// survives a crash of the server), and with [`FsyncPolicy::Frame`] synced to the disk (it
    /// survives one of the machine).
    pub fn journal(&mut self, result: &FrameResult) -> Result<(), EngineError> {
        let path = self.dir.join(JOURNAL);
        if self.journal.is_none() {
            std::fs::create_dir_all(&self.dir).map_err(|e| io(&self.dir, e))?;
            self.journal = Some(OpenOptions::new().create(true).append(true).open(&path).map_err(|e| io(&path, e))?);
        }
        let Some(file) = &mut self.journal else { return Ok(()) };
        file.write_all(&encode_record(result)).map_err(|e| io(&path, e))?;
        if self.fsync == FsyncPolicy::Frame {
            file.sync_data().map_err(|e| io(&path, e))?;
        }
        Ok(())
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
        manifest.checkpointed_unix_ms = crate::clock::unix_ms();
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
        self.failure = None;
        Ok(WriteReport { bytes, seconds: started.elapsed().as_secs_f64() })
    }

    /// Keeps `lock` (this server's ownership of the directory) until [`Self::release`] or
    /// [`Self::remove`].
    pub fn hold(&mut self, lock: SessionLock) {
        self.lock = Some(lock);
    }

    /// Stops writing and releases the directory to another server (after the last checkpoint).
    pub fn release(&mut self) {
        self.journal = None;
        if let Some(lock) = self.lock.take() {
            lock.release();
        }
    }

    /// Removes the session's directory (it was closed and must not come back): the manifest
    /// first, so that no server resumes what is left if the rest cannot be removed, then the
    /// ownership, then the files.
    pub fn remove(&mut self) -> Result<(), EngineError> {
        self.journal = None;
        let manifest = self.dir.join(MANIFEST);
        match std::fs::remove_file(&manifest) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(io(&manifest, e)),
            _ => {}
        }
        // Released before the files go: on NFS a file still open cannot leave its directory.
        self.lock = None;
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

    #[test]
    fn a_manifest_of_another_version_is_refused_by_its_version() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(MANIFEST), "format_version = 2\ninput_kind = \"INPUT_KIND_RGBD\"\n").unwrap();
        let error = read_manifest(dir.path()).unwrap_err().to_string();
        assert!(error.contains("format version 2, this build reads 3"), "{error}");
    }

    #[test]
    fn generations_parse() {
        assert_eq!(generation_of("state-00000012.bin"), 12);
        assert_eq!(generation_of("../etc"), 0);
    }
}
