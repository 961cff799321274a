//! `manifest.toml`: who owns a checkpointed session, what it was created with and what it runs
//! (the domain types themselves, serialised), and which files hold its state.

use serde::{Deserialize, Serialize};

use crate::options::ResolvedPipeline;
use crate::spec::{SessionInfo, SessionSettings, SessionSpec};

/// The manifest format this build writes and reads (3: settings and pipeline as the domain
/// types serialise them).
pub const FORMAT_VERSION: u32 = 3;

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
    /// Unix ms at creation.
    pub created_unix_ms: i64,
    /// Unix ms when this checkpoint was written.
    pub checkpointed_unix_ms: i64,
    /// Last sequence in the state (later ones are in the journal).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub last_sequence: Option<u64>,
    /// Frames in the state.
    pub frames: u64,
    /// Camera and encodings the client fixed.
    pub settings: SessionSettings,
    /// What the session runs, every choice explicit, so a restart keeps it even when the
    /// server's configuration changed since (within what that server allows).
    pub pipeline: ResolvedPipeline,
    /// Mapping inbox size; absent when the session does not map.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mapping_inbox: Option<usize>,
    /// The state file.
    pub state: String,
    /// Keyframe blobs the state needs.
    pub keyframes: Vec<u32>,
}

impl Manifest {
    /// The manifest of `info`'s session (state file and keyframes are filled in by the writer).
    pub fn of(info: &SessionInfo) -> Self {
        let spec = &info.spec;
        Self {
            format_version: FORMAT_VERSION,
            id: info.id.clone(),
            owner: info.owner.clone(),
            created_unix_ms: info.created_unix_ms,
            checkpointed_unix_ms: 0,
            last_sequence: None,
            frames: 0,
            settings: spec.settings.clone(),
            pipeline: spec.resolved.clone(),
            mapping_inbox: spec.pipeline.mapping.as_ref().map(|m| m.inbox),
            state: String::new(),
            keyframes: Vec::new(),
        }
    }

    /// Restores what resolution under today's config does not give (the mapping inbox the
    /// session was created with) onto a spec rebuilt from this manifest.
    pub fn apply(&self, spec: &mut SessionSpec) {
        if let (Some(mapping), Some(inbox)) = (spec.pipeline.mapping.as_mut(), self.mapping_inbox) {
            mapping.inbox = inbox;
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::options::{Device, SessionOptions};
    use crate::spec::{InputKind, MapEncoding};
    use scout_slam::geom::{Distortion, PinholeCamera};

    #[test]
    fn a_manifest_survives_toml() {
        let mut camera = PinholeCamera::new(525.0, 526.0, 319.5, 239.5, 640, 480).unwrap();
        camera.distortion = Some(Distortion { k1: 0.1, k2: -0.02, p1: 0.001, p2: 0.0, k3: 0.0 });
        let options = SessionOptions { mapping: Some(true), ..Default::default() };
        let pipeline = ResolvedPipeline::resolve(&Config::default(), &options, false, Device { gpu: false }).unwrap();
        let manifest = Manifest {
            format_version: FORMAT_VERSION,
            id: "abc".into(),
            owner: "tenant".into(),
            created_unix_ms: 1,
            checkpointed_unix_ms: 2,
            last_sequence: Some(41),
            frames: 42,
            settings: SessionSettings {
                name: "desk".into(),
                camera,
                input_kind: InputKind::Rgbd,
                depth_scale: 5000.0,
                uncertainty_encoding: MapEncoding::F16,
            },
            pipeline: ResolvedPipeline { dinov2: false, ..pipeline },
            mapping_inbox: Some(16),
            state: "state-00000001.bin".into(),
            keyframes: vec![0, 3],
        };
        let text = toml::to_string_pretty(&manifest).unwrap();
        assert_eq!(toml::from_str::<Manifest>(&text).unwrap(), manifest);
        assert!(text.contains("input_kind = \"rgbd\""), "{text}");
    }
}
