//! The seed corpus: small valid inputs for every target, made with the server's and the
//! engine's own encoders and writers (PNG, JPEG, prost, a checkpoint written by
//! [`CheckpointStore`] from a pipeline that tracked a few synthetic frames). `fuzz/`'s `seeds`
//! binary writes them to `fuzz/corpus/<target>/`.

use std::collections::BTreeSet;

use prost::Message;
use scout_proto::v1;
use scout_slam::EngineError;
use scout_slam::geom::PinholeCamera;
use scout_slam::gpu::Rasterizer;
use scout_slam::image::decode::{encode_png_gray8, encode_png_rgb, encode_png_u16};
use scout_slam::image::{ColorEncoding, DepthEncoding, RgbImage};
use scout_slam::map::{KeyframeData, Mapper, MapperConfig};
use scout_slam::pipeline::{FrameResult, InputFrame, Pipeline, PipelineCheckpoint};
use scout_synth::{SynthConfig, Synthesizer};

use super::checkpoint::{BUNDLE, RESEAL, engine_setup};
use super::draw::Header;
use super::image::{color_selector, depth_selector};
use crate::checkpoint::{CheckpointStore, FORMAT_VERSION, Manifest};
use crate::config::{Config, FsyncPolicy, Profile};
use crate::options::{Device, ResolvedPipeline, SessionOptions};
use crate::spec::{InputKind, MapEncoding, SessionSettings};
use crate::tenants::{QuotaOverrides, TenantEntry, TenantsFile, TokenHash};

/// One seed: its target, its file name and its bytes.
pub struct Seed {
    /// The target's name (its corpus directory).
    pub target: &'static str,
    /// The file name, saying what the seed is.
    pub name: String,
    /// The input.
    pub bytes: Vec<u8>,
}

fn seed(target: &'static str, name: &str, bytes: Vec<u8>) -> Seed {
    Seed { target, name: name.to_string(), bytes }
}

/// Why a seed could not be made.
#[derive(Debug, thiserror::Error)]
pub enum SeedError {
    /// The engine refused the synthetic session.
    #[error("engine: {0}")]
    Engine(#[from] EngineError),
    /// An image could not be encoded.
    #[error("image: {0}")]
    Core(#[from] scout_core::CoreError),
    /// The server refused it.
    #[error("server: {0}")]
    Server(#[from] crate::error::ServerError),
    /// Something else (an encoder, a temporary directory).
    #[error("{0}")]
    Other(String),
}

fn other(error: impl std::fmt::Display) -> SeedError {
    SeedError::Other(error.to_string())
}

/// A small image with some structure (a gradient and a block), `width × height`.
fn pattern(width: u32, height: u32) -> RgbImage {
    let mut data = Vec::with_capacity((width * height * 3) as usize);
    for y in 0..height {
        for x in 0..width {
            let block = u8::from((x / 2 + y / 2) % 2 == 0) * 90;
            data.extend_from_slice(&[(x * 255 / width) as u8, (y * 255 / height) as u8, block]);
        }
    }
    RgbImage { width, height, data }
}

fn jpeg(image: &RgbImage) -> Result<Vec<u8>, SeedError> {
    let mut out = Vec::new();
    let mut encoder = ::image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90);
    encoder.encode(&image.data, image.width, image.height, ::image::ExtendedColorType::Rgb8).map_err(other)?;
    Ok(out)
}

fn depth_raw(width: u32, height: u32) -> Vec<u16> {
    (0..width * height).map(|i| if i % 7 == 0 { 0 } else { 5000 + (i as u16) * 13 }).collect()
}

fn image_seeds() -> Result<Vec<Seed>, SeedError> {
    let header = |selector: u8, w: u16, h: u16| Header::default().u8(selector).u16(w).u16(h).u16(5000);
    let small = pattern(4, 4);
    let wide = pattern(8, 6);
    let gray: Vec<u8> = wide.data.chunks(3).map(|p| p[0]).collect();
    let raw_u16: Vec<u8> = depth_raw(8, 6).iter().flat_map(|d| d.to_le_bytes()).collect();
    let png = color_selector(ColorEncoding::Png);
    Ok(vec![
        seed("decode_image", "png_rgb_4x4", header(png, 4, 4).then(&encode_png_rgb(&small)?)),
        seed("decode_image", "png_gray_8x6", header(png, 8, 6).then(&encode_png_gray8(8, 6, &gray)?)),
        seed("decode_image", "jpeg_8x6", header(color_selector(ColorEncoding::Jpeg), 8, 6).then(&jpeg(&wide)?)),
        seed("decode_image", "raw_rgb_4x4", header(color_selector(ColorEncoding::RawRgb8), 4, 4).then(&small.data)),
        seed(
            "decode_image",
            "png16_depth_4x4",
            header(depth_selector(DepthEncoding::Png16), 4, 4).then(&encode_png_u16(4, 4, &depth_raw(4, 4))?),
        ),
        seed(
            "decode_image",
            "png8_depth_8x6",
            header(depth_selector(DepthEncoding::Png16), 8, 6).then(&encode_png_gray8(8, 6, &gray)?),
        ),
        seed("decode_image", "raw_u16_depth_8x6", header(depth_selector(DepthEncoding::RawU16), 8, 6).then(&raw_u16)),
    ])
}

fn frame_seeds() -> Result<Vec<Seed>, SeedError> {
    let small = pattern(4, 4);
    let rgbd = v1::Frame {
        sequence: 1,
        timestamp_s: 0.1,
        color: encode_png_rgb(&small)?,
        color_encoding: v1::ColorEncoding::Png as i32,
        depth: encode_png_u16(4, 4, &depth_raw(4, 4))?,
        depth_encoding: v1::DepthEncoding::Png16 as i32,
    };
    let wide = pattern(8, 6);
    let rgb = v1::Frame {
        sequence: 7,
        timestamp_s: 2.5,
        color: wide.data.clone(),
        color_encoding: v1::ColorEncoding::RawRgb8 as i32,
        ..Default::default()
    };
    let raw_depth = v1::Frame {
        depth: depth_raw(8, 6).iter().flat_map(|d| d.to_le_bytes()).collect(),
        depth_encoding: v1::DepthEncoding::RawU16 as i32,
        ..rgb.clone()
    };
    let header = |kind: u8, w: u16, h: u16| Header::default().u8(kind).u16(w).u16(h).u16(5000);
    Ok(vec![
        seed("frame", "rgbd_png_4x4", header(0, 4, 4).then(&rgbd.encode_to_vec())),
        seed("frame", "rgb_raw_8x6", header(1, 8, 6).then(&rgb.encode_to_vec())),
        seed("frame", "rgbd_raw_8x6", header(0, 8, 6).then(&raw_depth.encode_to_vec())),
    ])
}

fn request_seeds() -> Result<Vec<Seed>, SeedError> {
    let camera = PinholeCamera::new(500.0, 500.0, 319.5, 239.5, 640, 480).map_err(other)?;
    let intrinsics = Some(scout_proto::convert::camera_to_proto(&camera));
    let base = v1::CreateSessionRequest {
        name: "desk".into(),
        intrinsics,
        width: 640,
        height: 480,
        input_kind: v1::InputKind::Rgbd as i32,
        depth_scale: 5000.0,
        ..Default::default()
    };
    let scout = v1::CreateSessionRequest {
        input_kind: v1::InputKind::Rgb as i32,
        uncertainty_encoding: v1::MapEncoding::F16 as i32,
        pipeline: Some(v1::PipelineOptions {
            profile: v1::PipelineProfile::Scout as i32,
            uncertainty: Some(true),
            confidence: v1::ConfidenceRule::Paper as i32,
            mapping: Some(true),
            mapping_preset: v1::MapperPreset::Cpu as i32,
            tracker: Some(v1::BundleOverrides { window: Some(6), pyramid_levels: Some(3), ..Default::default() }),
        }),
        ..base.clone()
    };
    let fast = v1::CreateSessionRequest {
        tracker: Some(v1::TrackerOverrides {
            keyframe_flow_px: Some(12.0),
            pyramid_levels: Some(3),
            kind: v1::TrackerKind::Odometry as i32,
            ..Default::default()
        }),
        ..base.clone()
    };
    let render = v1::RenderRequest {
        session_id: "0b5e".into(),
        world_from_camera: Some(v1::Pose::from(&nalgebra::Isometry3::identity())),
        intrinsics: Some(scout_proto::convert::camera_to_proto(&camera)),
        width: 640,
        height: 480,
        outputs: vec![v1::RenderOutput::Rgb as i32, v1::RenderOutput::Depth as i32],
        encoding: v1::ImageEncoding::Png as i32,
        ..Default::default()
    };
    let keyframe = v1::RenderRequest {
        session_id: "0b5e".into(),
        keyframe: Some(2),
        outputs: vec![v1::RenderOutput::UMap as i32],
        encoding: v1::ImageEncoding::Raw as i32,
        ..Default::default()
    };
    let options = |kind: u8, text: &str| [&[kind][..], text.as_bytes()].concat();
    Ok(vec![
        seed("create_session", "rgbd_defaults", base.encode_to_vec()),
        seed("create_session", "rgb_scout_uncertainty_mapping", scout.encode_to_vec()),
        seed("create_session", "rgbd_fast_overrides", fast.encode_to_vec()),
        seed("render_request", "novel_view_rgb_depth", render.encode_to_vec()),
        seed("render_request", "keyframe_u_map_raw", keyframe.encode_to_vec()),
        seed("session_options", "rgbd_fast", options(0, "pipeline.profile=fast\nodometry.pyramid_levels=3\n")),
        seed(
            "session_options",
            "rgb_scout",
            options(
                1,
                "uncertainty.enabled=true\nuncertainty.confidence=paper\ntracker.window=8\n\
                 tracker.keyframe_flow_px=20.5\nmapping.enabled=on\nmapping.preset=cpu",
            ),
        ),
    ])
}

fn file_seeds() -> Result<Vec<Seed>, SeedError> {
    let mut tenants = TenantsFile::default();
    tenants.tenants.insert(
        "lab".into(),
        TenantEntry { tokens: vec![TokenHash::of("scout_lab-token").to_string()], quotas: QuotaOverrides::default() },
    );
    let quotas = QuotaOverrides { max_sessions: Some(4), max_fps: Some(15), ..QuotaOverrides::default() };
    tenants.tenants.insert(
        "robot-7".into(),
        TenantEntry {
            tokens: vec![TokenHash::of("scout_one").to_string(), TokenHash::of("scout_two").to_string()],
            quotas,
        },
    );
    let overrides = "listen = \"127.0.0.1:50052\"\n[mapping]\nenabled = \"on\"\n\0sessions.max_sessions=8\n\
                     pipeline.profile=fast\nauth.tokens.lab=secret\n";
    Ok(vec![
        seed("config_toml", "deploy_scout", include_str!("../../../deploy/scout.toml").as_bytes().to_vec()),
        seed("config_toml", "every_key", Config::default().to_toml().into_bytes()),
        seed("config_toml", "file_and_overrides", overrides.as_bytes().to_vec()),
        seed("tenants_toml", "two_tenants", tenants.to_toml().map_err(other)?.into_bytes()),
    ])
}

/// The synthetic camera at 64 × 48, its intrinsics as the engine-state header carries them.
fn synth(frames: usize) -> Result<(Synthesizer, [f32; 4]), SeedError> {
    let mut config = SynthConfig::preset("static_xyz").ok_or_else(|| other("no static_xyz preset"))?;
    config.frames = frames;
    config.width = 64;
    config.height = 48;
    let synth = Synthesizer::new(config).map_err(other)?;
    let c = synth.camera();
    Ok((synth, [c.fx as f32, c.fy as f32, c.cx as f32, c.cy as f32]))
}

fn input(synth: &Synthesizer, i: usize) -> InputFrame {
    let frame = synth.frame(i);
    InputFrame { sequence: i as u64, timestamp_s: frame.timestamp_s, color: frame.color, depth: Some(frame.depth) }
}

/// A pipeline's state after `frames` frames of the synthetic scene, under the engine-state
/// header `flags`; with the frames' results.
fn tracked(flags: u8, frames: usize) -> Result<(PipelineCheckpoint, Vec<FrameResult>, [f32; 4]), SeedError> {
    let (synth, intrinsics) = synth(frames)?;
    let (camera, config) = engine_setup(flags, 64, 48, intrinsics).ok_or_else(|| other("bad seed camera"))?;
    let mut pipeline = Pipeline::new(camera, config)?;
    let results = (0..frames).map(|i| pipeline.process(input(&synth, i))).collect::<Result<Vec<_>, _>>()?;
    Ok((pipeline.checkpoint(&BTreeSet::new())?, results, intrinsics))
}

/// The body of a checksummed blob (the targets reseal it).
fn body(sealed: &[u8]) -> &[u8] {
    &sealed[..sealed.len().saturating_sub(8)]
}

fn engine_seed(flags: u8, intrinsics: [f32; 4], checkpoint: &PipelineCheckpoint) -> Vec<u8> {
    let strip = |bytes: &[u8]| if flags & RESEAL != 0 { body(bytes).to_vec() } else { bytes.to_vec() };
    let [fx, fy, cx, cy] = intrinsics;
    let state = strip(&checkpoint.state);
    let mut out = Header::default().u8(flags).u16(64).u16(48).f32(fx).f32(fy).f32(cx).f32(cy);
    out = out.u32(state.len() as u32);
    let mut bytes = out.then(&state);
    for (k, blob) in &checkpoint.new_keyframes {
        let blob = strip(blob);
        bytes = Header { bytes }.u32(*k).u32(blob.len() as u32).then(&blob);
    }
    bytes
}

fn checkpoint_seeds() -> Result<Vec<Seed>, SeedError> {
    let mut seeds = Vec::new();
    // An odometry session's directory as the server writes it: state, keyframes, manifest,
    // then two journaled frames after the checkpoint.
    let (checkpoint, results, intrinsics) = tracked(RESEAL, 6)?;
    let dir = tempfile::tempdir().map_err(other)?;
    let store = CheckpointStore::open(dir.path(), 1, FsyncPolicy::Checkpoint)?;
    let id = "3f2a9c4e-8d1b-4c57-9e0a-6b7d2f1c8e45";
    let mut disk = store.writer(id);
    let (camera, _) = engine_setup(RESEAL, 64, 48, intrinsics).ok_or_else(|| other("bad seed camera"))?;
    let settings = SessionSettings {
        name: "synthetic".into(),
        camera,
        input_kind: InputKind::Rgbd,
        depth_scale: 5000.0,
        uncertainty_encoding: MapEncoding::Png8,
    };
    let options = SessionOptions { profile: Some(Profile::Fast), ..SessionOptions::default() };
    let pipeline = ResolvedPipeline::resolve(&Config::default(), &options, false, Device { gpu: false })?;
    let manifest = Manifest {
        format_version: FORMAT_VERSION,
        id: id.into(),
        owner: "lab".into(),
        created_unix_ms: 1_766_000_000_000,
        checkpointed_unix_ms: 0,
        last_sequence: None,
        frames: 4,
        settings,
        pipeline,
        mapping_inbox: None,
        state: String::new(),
        keyframes: Vec::new(),
    };
    let (first, after) = results.split_at(4);
    let (early, _, _) = tracked(RESEAL, 4)?;
    disk.write(&early, manifest)?;
    for result in after {
        disk.journal(result)?;
    }
    let read = |name: &str| std::fs::read(disk.dir().join(name)).map_err(other);
    seeds.push(seed("manifest", "odometry_session", read("manifest.toml")?));
    let journal = read("journal.bin")?;
    let last = first.last().map_or(0, |r| r.sequence);
    seeds.push(seed("journal", "two_records", Header::default().u8(0).then(&journal)));
    seeds.push(seed(
        "journal",
        "resealed_after_checkpoint",
        Header::default().u8(RESEAL | 2).u32(last as u32).u32(0).then(&journal),
    ));
    seeds.push(seed("engine_state", "odometry_resealed", engine_seed(RESEAL, intrinsics, &checkpoint)));
    seeds.push(seed("engine_state", "odometry_checksummed", engine_seed(0, intrinsics, &checkpoint)));
    let (bundle, _, intrinsics) = tracked(RESEAL | BUNDLE, 6)?;
    seeds.push(seed("engine_state", "bundle_resealed", engine_seed(RESEAL | BUNDLE, intrinsics, &bundle)));
    seeds.push(seed("map_checkpoint", "one_keyframe_resealed", map_checkpoint()?));
    Ok(seeds)
}

/// A CPU-preset mapper's checkpoint after one synthetic keyframe, resealable (flag, body).
fn map_checkpoint() -> Result<Vec<u8>, SeedError> {
    let (synth, _) = synth(1)?;
    let frame = synth.frame(0);
    let mut mapper = Mapper::new(synth.camera(), MapperConfig::cpu(), Rasterizer::Cpu(Box::default()))?;
    mapper.add_keyframe(KeyframeData {
        index: 0,
        timestamp_s: frame.timestamp_s,
        camera_from_world: frame.world_from_camera.inverse(),
        color: frame.color,
        depth_m: Some(frame.depth),
        patch_features: None,
        tua_confidence: None,
        free_space_views: Vec::new(),
    })?;
    let mut file = Vec::new();
    mapper.write_checkpoint(&mut file)?;
    Ok(Header::default().u8(RESEAL).then(body(&file)))
}

/// Every seed.
pub fn all() -> Result<Vec<Seed>, SeedError> {
    let mut seeds = image_seeds()?;
    seeds.extend(frame_seeds()?);
    seeds.extend(request_seeds()?);
    seeds.extend(file_seeds()?);
    seeds.extend(checkpoint_seeds()?);
    Ok(seeds)
}
