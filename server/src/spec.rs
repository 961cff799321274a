//! What a session is, in the server's own terms: what a client asked for, what the session
//! runs, and its progress. No proto types here: [`crate::wire`] converts at the edge, and
//! checkpoints keep these types as they are (serde).

use std::sync::Arc;

use scout_slam::geom::PinholeCamera;
use scout_slam::memory::MemoryEstimate;
use scout_slam::pipeline::{PipelineConfig, TrackingStatus};
use serde::{Deserialize, Serialize};

use crate::options::{ResolvedPipeline, SessionOptions};

/// Colour only, or colour and depth.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InputKind {
    /// Colour only (monocular).
    Rgb,
    /// Colour and depth.
    Rgbd,
}

impl InputKind {
    /// The kind as configs, checkpoints and metrics labels spell it.
    pub fn as_str(self) -> &'static str {
        match self {
            InputKind::Rgb => "rgb",
            InputKind::Rgbd => "rgbd",
        }
    }
}

/// How per-pixel maps (`u_track`, `u_map`) are encoded in updates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MapEncoding {
    /// Little-endian IEEE half floats, row-major.
    F16,
    /// 8-bit grayscale PNG.
    Png8,
}

/// A session's lifecycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SessionState {
    /// Tracking frames.
    Active,
    /// Closed: no further frames.
    Closed,
    /// The engine failed ([`SessionInfo::failure`] says why): no further frames; it can be read
    /// and closed.
    Failed,
}

/// What a client fixed when it created the session, besides the pipeline: its camera and how
/// frames and maps are encoded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionSettings {
    /// Free-form label.
    pub name: String,
    /// The camera of the incoming frames.
    pub camera: PinholeCamera,
    /// RGB or RGB-D.
    pub input_kind: InputKind,
    /// Raw depth units per metre.
    pub depth_scale: f64,
    /// Encoding of per-pixel maps in updates.
    pub uncertainty_encoding: MapEncoding,
}

/// A CreateSession request in domain terms.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionRequest {
    /// Camera and encodings.
    pub settings: SessionSettings,
    /// What the session asks to run; the server resolves it against its config.
    pub options: SessionOptions,
}

/// What a session was created with, every choice made.
#[derive(Debug, Clone)]
pub struct SessionSpec {
    /// Camera and encodings.
    pub settings: SessionSettings,
    /// What the session runs (shown in Session, kept in checkpoints).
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
    /// Creation parameters (shared: a description is copied on every read).
    pub spec: Arc<SessionSpec>,
    /// Lifecycle state.
    pub state: SessionState,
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
    /// Tracking state of the latest frame; `None` before the first.
    pub tracking: Option<TrackingStatus>,
    /// Why the engine failed, when [`SessionState::Failed`].
    pub failure: Option<String>,
    /// The latest failed checkpoint or journal write, until a checkpoint succeeds.
    pub checkpoint_error: Option<String>,
}
