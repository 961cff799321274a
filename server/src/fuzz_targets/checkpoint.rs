//! Checkpoint loading: `manifest` (a `manifest.toml` through the parser and checks a restore
//! runs, up to the session's spec), `journal` (journal records), `engine_state` (a pipeline
//! state and its keyframe blobs through [`Pipeline::resume`]) and `map_checkpoint` (a mapper
//! checkpoint through [`Mapper::read_checkpoint`]).
//!
//! The journal, the state, its keyframe blobs and the map end in FNV-1a checksums, which a
//! mutated input almost never matches: with the input's "reseal" flag set the target writes
//! the right checksum first, so the fuzzer reaches the decoder behind it (the check itself is
//! exercised with the flag clear).

use std::io::Cursor;
use std::path::Path;

use scout_slam::EngineError;
use scout_slam::geom::PinholeCamera;
use scout_slam::gpu::Rasterizer;
use scout_slam::io::codec::fnv1a;
use scout_slam::map::{Mapper, MapperConfig};
use scout_slam::pipeline::{Pipeline, PipelineConfig, TrackerKind};
use scout_slam::track::input::InputConfig;

use super::Outcome;
use super::draw::Draw;
use crate::checkpoint::{JOURNAL_RECORD_BYTES, check_manifest, decode_journal, parse_manifest};
use crate::config::Config;
use crate::manager::session_spec;
use crate::options::Device;

/// Flag bit: append or replace checksums so the decoder behind them runs.
pub(super) const RESEAL: u8 = 1;
/// Flag bit (journal): replay only records after a sequence.
pub(super) const AFTER: u8 = 2;
/// Flag bit (engine state): the session runs bundle adjustment (else odometry).
pub(super) const BUNDLE: u8 = 2;
/// Flag bit (engine state): the session is colour only.
pub(super) const MONOCULAR: u8 = 4;

/// Largest camera side of an engine state: resuming allocates the tracker's images.
const MAX_STATE_SIDE: u16 = 256;

/// `body` followed by its checksum, the way the engine's encoders end their output.
pub(super) fn sealed(body: &[u8]) -> Vec<u8> {
    let mut out = body.to_vec();
    out.extend_from_slice(&fnv1a(body).to_le_bytes());
    out
}

/// A manifest, parsed and checked as a restore does, then the session's spec resolved from it.
pub fn manifest(data: &[u8]) -> Outcome {
    let Ok(text) = std::str::from_utf8(data) else { return Outcome::Rejected };
    let Ok(manifest) = parse_manifest(text, Path::new("manifest.toml")) else { return Outcome::Rejected };
    let dir = Path::new("/checkpoints").join(&manifest.id);
    if check_manifest(&dir, &manifest).is_err() {
        return Outcome::Rejected;
    }
    let options = manifest.pipeline.to_options();
    match session_spec(&Config::default(), manifest.settings.clone(), &options, Device { gpu: false }) {
        Ok(mut spec) => {
            manifest.apply(&mut spec);
            Outcome::Accepted
        }
        Err(_) => Outcome::Rejected,
    }
}

/// Journal records; the flags say whether to reseal each and whether a sequence comes first
/// (u64, the checkpoint's last).
pub fn journal(data: &[u8]) -> Outcome {
    let mut draw = Draw::new(data);
    let flags = draw.u8();
    let after = (flags & AFTER != 0).then(|| u64::from(draw.u32()) | (u64::from(draw.u32()) << 32));
    let mut bytes = draw.rest().to_vec();
    if flags & RESEAL != 0 {
        for record in bytes.chunks_exact_mut(JOURNAL_RECORD_BYTES) {
            let (body, hash) = record.split_at_mut(JOURNAL_RECORD_BYTES - 8);
            hash.copy_from_slice(&fnv1a(body).to_le_bytes());
        }
    }
    let records = decode_journal(&bytes, after, Path::new("journal.bin"));
    let mut last = after;
    for r in &records {
        assert!(last.is_none_or(|last| r.sequence > last), "replayed sequences increase past the checkpoint");
        last = Some(r.sequence);
        let pose = r.world_from_camera.to_homogeneous();
        assert!(pose.iter().all(|v| v.is_finite()), "a replayed pose is finite");
    }
    if records.is_empty() { Outcome::Rejected } else { Outcome::Accepted }
}

/// The camera and engine configuration of an engine-state input (its header), shared with the
/// seeds so they resume under the configuration that wrote them.
pub(super) fn engine_setup(
    flags: u8,
    width: u16,
    height: u16,
    intrinsics: [f32; 4],
) -> Option<(PinholeCamera, PipelineConfig)> {
    let (width, height) = (u32::from(width % (MAX_STATE_SIDE + 1)), u32::from(height % (MAX_STATE_SIDE + 1)));
    let [fx, fy, cx, cy] = intrinsics.map(f64::from);
    let camera = PinholeCamera::new(fx, fy, cx, cy, width, height).ok()?;
    let mut config = PipelineConfig {
        tracker: if flags & BUNDLE != 0 { TrackerKind::Bundle } else { TrackerKind::Odometry },
        monocular: flags & MONOCULAR != 0,
        ..PipelineConfig::default()
    };
    // The processing size is a multiple of 8 at most the camera's, so resuming stays small.
    config.bundle.input = InputConfig { height: (height / 8 * 8).max(8), width: (width / 8 * 8).max(8), crop_px: 0 };
    Some((camera, config))
}

/// An engine state and its keyframe blobs: a header (flags u8, width and height u16, fx, fy,
/// cx, cy f32), the state (u32 length, bytes), then blobs (u32 keyframe index, u32 length,
/// bytes) until the input ends.
pub fn engine_state(data: &[u8]) -> Outcome {
    let mut draw = Draw::new(data);
    let flags = draw.u8();
    let (width, height) = (draw.u16(), draw.u16());
    let intrinsics = [draw.f32(), draw.f32(), draw.f32(), draw.f32()];
    let Some((camera, config)) = engine_setup(flags, width, height, intrinsics) else { return Outcome::Rejected };
    let seal = |body: &[u8]| if flags & RESEAL != 0 { sealed(body) } else { body.to_vec() };
    let len = draw.u32() as usize;
    let state = seal(draw.take(len));
    let mut blobs = std::collections::BTreeMap::new();
    while !draw.is_empty() {
        let k = draw.u32();
        let len = draw.u32() as usize;
        blobs.insert(k, seal(draw.take(len)));
    }
    let mut keyframe =
        |k: u32| blobs.get(&k).cloned().ok_or_else(|| EngineError::Dataset(format!("no keyframe blob {k}")));
    match Pipeline::resume(camera, config, &state, &mut keyframe, None) {
        Ok(pipeline) => {
            let trajectory = pipeline.trajectory();
            assert!(trajectory.windows(2).all(|w| w[0].sequence < w[1].sequence), "sequences increase");
            Outcome::Accepted
        }
        Err(_) => Outcome::Rejected,
    }
}

/// A mapper checkpoint (flags u8, then the file) under the CPU preset.
pub fn map_checkpoint(data: &[u8]) -> Outcome {
    let mut draw = Draw::new(data);
    let flags = draw.u8();
    let body = draw.rest();
    let bytes = if flags & RESEAL != 0 { sealed(body) } else { body.to_vec() };
    let rasterizer = Rasterizer::Cpu(Box::default());
    match Mapper::read_checkpoint(Cursor::new(bytes), MapperConfig::cpu(), rasterizer) {
        Ok(mapper) => {
            let finite = mapper.gaussians().iter().all(|g| g.to_array().iter().all(|v| v.is_finite()));
            assert!(finite, "a loaded Gaussian is finite");
            Outcome::Accepted
        }
        Err(_) => Outcome::Rejected,
    }
}
