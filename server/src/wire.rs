//! The server's proto edge: every conversion between `scout.v1` messages and the server's
//! domain types ([`crate::spec`], [`crate::options`], engine results), in one place.
//!
//! Handlers in [`crate::api`] call these on the way in (requests become domain values, checked
//! once) and on the way out (descriptions, updates, trajectories, renders). The value-level
//! conversions that the client shares (poses, intrinsics, decoder enums, per-pixel maps) are
//! `scout_proto::convert`'s; this module builds on them.

use nalgebra::Isometry3;
use scout_proto::convert::{ConversionError, camera_from_proto, camera_to_proto, pixel_map};
use scout_proto::v1;
use scout_slam::geom::PinholeCamera;
use scout_slam::geom::camera::MAX_IMAGE_SIDE;
use scout_slam::image::resize::resize_crop_rgb;
use scout_slam::image::{ImageF32, RgbImage, decode_color, decode_depth};
use scout_slam::map::RenderedView;
use scout_slam::pipeline::{FrameResult, InputFrame, StageTimes, TrackingStatus};

use crate::config::{ConfidenceRule, MapperPresetChoice, Profile};
use crate::error::ServerError;
use crate::options::{BundleOverrides, OdometryOverrides, SessionOptions};
use crate::spec::{InputKind, MapEncoding, SessionInfo, SessionRequest, SessionSettings, SessionState};

/// Depth units per metre when a request leaves `depth_scale` at 0 (the TUM convention).
pub const DEFAULT_DEPTH_SCALE: f64 = 5000.0;

/// The range of `depth_scale` (raw units per metre): from metres to hundredths of a millimetre.
pub const DEPTH_SCALE_RANGE: (f64, f64) = (1.0, 100_000.0);

/// Longest session name, bytes: it is copied into every description and event.
pub const MAX_SESSION_NAME_BYTES: usize = 256;

/// Most entries in a Render request's `outputs`: each output once.
pub const MAX_RENDER_OUTPUTS: usize = 3;

/// INVALID_ARGUMENT unless `low <= value <= high`, naming `field` and the range.
fn check_range<T: PartialOrd + Copy + std::fmt::Display>(
    field: &str,
    value: T,
    low: T,
    high: T,
) -> Result<(), ServerError> {
    if (low..=high).contains(&value) {
        Ok(())
    } else {
        Err(ServerError::InvalidArgument(format!("{field} = {value} is outside its range [{low}, {high}]")))
    }
}

/// `width` and `height` of a camera, each in `[1, MAX_IMAGE_SIDE]`.
fn check_image_size(width: u32, height: u32) -> Result<(), ServerError> {
    check_range("width", width, 1, MAX_IMAGE_SIDE)?;
    check_range("height", height, 1, MAX_IMAGE_SIDE)
}

/// A CreateSession request as domain values, every field checked.
pub fn session_request(request: v1::CreateSessionRequest) -> Result<SessionRequest, ServerError> {
    check_range("name (bytes)", request.name.len(), 0, MAX_SESSION_NAME_BYTES)?;
    check_image_size(request.width, request.height)?;
    let camera = camera_from_proto(request.intrinsics.as_ref(), request.width, request.height)?;
    let Ok(Some(input_kind)) = decode_enum(request.input_kind, "input_kind", INPUT_KINDS) else {
        return Err(ServerError::InvalidArgument("input_kind must be RGB or RGBD".into()));
    };
    let depth_scale = if request.depth_scale == 0.0 { DEFAULT_DEPTH_SCALE } else { request.depth_scale };
    // NaN fails both comparisons, so it is refused too.
    check_range("depth_scale", depth_scale, DEPTH_SCALE_RANGE.0, DEPTH_SCALE_RANGE.1)?;
    let uncertainty_encoding =
        decode_enum(request.uncertainty_encoding, "uncertainty_encoding", MAP_ENCODINGS)?.unwrap_or(MapEncoding::Png8);
    let options = session_options(&request)?;
    let settings = SessionSettings { name: request.name, camera, input_kind, depth_scale, uncertainty_encoding };
    Ok(SessionRequest { settings, options })
}

/// A domain enum beside its proto spelling, one row per value. A proto enum's zero value
/// (`UNSPECIFIED`) means "not set" and has no row; one table is read both ways
/// ([`decode_enum`], [`encode_enum`]), so the two directions cannot disagree.
type EnumTable<D, P> = &'static [(D, P)];

const PROFILES: EnumTable<Profile, v1::PipelineProfile> =
    &[(Profile::Scout, v1::PipelineProfile::Scout), (Profile::Fast, v1::PipelineProfile::Fast)];
/// The older spelling of the profile (`TrackerOverrides.kind`), still accepted.
const TRACKER_KINDS: EnumTable<Profile, v1::TrackerKind> =
    &[(Profile::Scout, v1::TrackerKind::BundleAdjustment), (Profile::Fast, v1::TrackerKind::Odometry)];
const CONFIDENCE_RULES: EnumTable<ConfidenceRule, v1::ConfidenceRule> =
    &[(ConfidenceRule::Code, v1::ConfidenceRule::Code), (ConfidenceRule::Paper, v1::ConfidenceRule::Paper)];
const MAPPER_PRESETS: EnumTable<MapperPresetChoice, v1::MapperPreset> =
    &[(MapperPresetChoice::Paper, v1::MapperPreset::Paper), (MapperPresetChoice::Cpu, v1::MapperPreset::Cpu)];
const INPUT_KINDS: EnumTable<InputKind, v1::InputKind> =
    &[(InputKind::Rgbd, v1::InputKind::Rgbd), (InputKind::Rgb, v1::InputKind::Rgb)];
const MAP_ENCODINGS: EnumTable<MapEncoding, v1::MapEncoding> =
    &[(MapEncoding::Png8, v1::MapEncoding::Png8), (MapEncoding::F16, v1::MapEncoding::F16)];
const SESSION_STATES: EnumTable<SessionState, v1::SessionState> = &[
    (SessionState::Active, v1::SessionState::Active),
    (SessionState::Closed, v1::SessionState::Closed),
    (SessionState::Failed, v1::SessionState::Failed),
];
const TRACKING_STATES: EnumTable<TrackingStatus, v1::TrackingState> = &[
    (TrackingStatus::Ok, v1::TrackingState::Ok),
    (TrackingStatus::Lost, v1::TrackingState::Lost),
    (TrackingStatus::Relocalized, v1::TrackingState::Relocalized),
];

/// A proto enum field as `None` (its zero value) or the domain value of its row, or
/// INVALID_ARGUMENT naming `field` for a value this build does not know.
fn decode_enum<D: Copy, P: Copy + Into<i32>>(
    raw: i32,
    field: &str,
    table: EnumTable<D, P>,
) -> Result<Option<D>, ServerError> {
    if raw == 0 {
        return Ok(None);
    }
    match table.iter().find(|(_, proto)| (*proto).into() == raw) {
        Some((domain, _)) => Ok(Some(*domain)),
        None => Err(ServerError::InvalidArgument(format!("unknown {field} ({raw})"))),
    }
}

/// The proto spelling of `value`; every domain value has a row (tested).
fn proto_of<D: PartialEq, P: Copy>(value: D, table: EnumTable<D, P>) -> Option<P> {
    table.iter().find(|(domain, _)| *domain == value).map(|(_, proto)| *proto)
}

/// The proto value of `value` (`0`, the enum's `UNSPECIFIED`, for `None`).
fn encode_enum<D: PartialEq, P: Copy + Into<i32>>(value: Option<D>, table: EnumTable<D, P>) -> i32 {
    value.and_then(|v| proto_of(v, table)).map_or(0, Into::into)
}

/// The options of a CreateSession request (its `pipeline` and `tracker` fields).
pub fn session_options(request: &v1::CreateSessionRequest) -> Result<SessionOptions, ServerError> {
    let mut options = SessionOptions::default();
    if let Some(p) = &request.pipeline {
        options.profile = decode_enum(p.profile, "pipeline.profile", PROFILES)?;
        options.uncertainty = p.uncertainty;
        options.confidence = decode_enum(p.confidence, "pipeline.confidence", CONFIDENCE_RULES)?;
        options.mapping = p.mapping;
        options.mapping_preset = decode_enum(p.mapping_preset, "pipeline.mapping_preset", MAPPER_PRESETS)?;
        if let Some(t) = &p.tracker {
            options.tracker = BundleOverrides {
                keyframe_flow_px: t.keyframe_flow_px,
                max_frames_between_keyframes: t.max_frames_between_keyframes,
                window: t.window,
                motion_iterations: t.motion_iterations,
                pyramid_levels: t.pyramid_levels,
                max_depth_m: t.max_depth_m,
                photometric_refinement: t.photometric_refinement,
            };
        }
    }
    if let Some(t) = &request.tracker {
        options.odometry = OdometryOverrides {
            keyframe_flow_px: t.keyframe_flow_px,
            max_depth_m: t.max_depth_m,
            pyramid_levels: t.pyramid_levels,
            iterations_per_level: t.iterations_per_level,
        };
        let kind_profile = decode_enum(t.kind, "tracker.kind", TRACKER_KINDS)?;
        match (options.profile, kind_profile) {
            (Some(a), Some(b)) if a != b => {
                return Err(ServerError::InvalidArgument(format!(
                    "tracker.kind says the {} profile but pipeline.profile says {}",
                    b.as_str(),
                    a.as_str()
                )));
            }
            (None, Some(b)) => options.profile = Some(b),
            _ => {}
        }
    }
    Ok(options)
}

/// The request fields that carry `options` (the inverse of [`session_options`]).
pub fn options_to_proto(options: &SessionOptions) -> (Option<v1::PipelineOptions>, Option<v1::TrackerOverrides>) {
    let t = &options.tracker;
    let pipeline = v1::PipelineOptions {
        profile: encode_enum(options.profile, PROFILES),
        uncertainty: options.uncertainty,
        confidence: encode_enum(options.confidence, CONFIDENCE_RULES),
        mapping: options.mapping,
        mapping_preset: encode_enum(options.mapping_preset, MAPPER_PRESETS),
        tracker: Some(v1::BundleOverrides {
            keyframe_flow_px: t.keyframe_flow_px,
            max_frames_between_keyframes: t.max_frames_between_keyframes,
            window: t.window,
            motion_iterations: t.motion_iterations,
            pyramid_levels: t.pyramid_levels,
            max_depth_m: t.max_depth_m,
            photometric_refinement: t.photometric_refinement,
        }),
    };
    let o = &options.odometry;
    let tracker = (!o.is_empty()).then_some(v1::TrackerOverrides {
        keyframe_flow_px: o.keyframe_flow_px,
        max_depth_m: o.max_depth_m,
        pyramid_levels: o.pyramid_levels,
        iterations_per_level: o.iterations_per_level,
        kind: v1::TrackerKind::Unspecified as i32,
    });
    (Some(pipeline), tracker)
}

/// The proto description of a session.
pub fn session(info: &SessionInfo) -> v1::Session {
    let settings = &info.spec.settings;
    v1::Session {
        id: info.id.clone(),
        name: settings.name.clone(),
        intrinsics: Some(camera_to_proto(&settings.camera)),
        width: settings.camera.width,
        height: settings.camera.height,
        input_kind: encode_enum(Some(settings.input_kind), INPUT_KINDS),
        depth_scale: settings.depth_scale,
        state: encode_enum(Some(info.state), SESSION_STATES),
        frames_tracked: info.frames_tracked,
        keyframes: info.keyframes,
        last_durable_sequence: info.last_durable_sequence,
        created_unix_ms: info.created_unix_ms,
        last_activity_unix_ms: info.last_activity_unix_ms,
        streaming: info.streaming,
        uncertainty_encoding: encode_enum(Some(settings.uncertainty_encoding), MAP_ENCODINGS),
        reserved_memory_bytes: info.spec.memory.total_bytes(),
        pipeline: options_to_proto(&info.spec.resolved.to_options()).0,
        pipeline_description: info.spec.resolved.describe(),
        tracking: tracking_state(info.tracking),
        failure: info.failure.clone().unwrap_or_default(),
        checkpoint_error: info.checkpoint_error.clone().unwrap_or_default(),
    }
}

/// Decodes a proto frame for a session. The images' sizes, the timestamp and the sequence
/// order are the engine's to check ([`scout_slam::pipeline::Pipeline::process`]), once.
pub fn decode_frame(frame: v1::Frame, settings: &SessionSettings) -> Result<InputFrame, ServerError> {
    let (width, height) = (settings.camera.width, settings.camera.height);
    let color_encoding = scout_proto::convert::color_encoding(frame.color_encoding)?;
    let color = decode_color(&frame.color, color_encoding, width, height)?;
    let depth = match settings.input_kind {
        InputKind::Rgbd => {
            if frame.depth.is_empty() {
                return Err(ServerError::InvalidArgument(format!(
                    "frame {}: depth is required in an RGBD session",
                    frame.sequence
                )));
            }
            let depth_encoding = scout_proto::convert::depth_encoding(frame.depth_encoding)?;
            Some(decode_depth(&frame.depth, depth_encoding, width, height, settings.depth_scale)?)
        }
        InputKind::Rgb => None,
    };
    Ok(InputFrame { sequence: frame.sequence, timestamp_s: frame.timestamp_s, color, depth })
}

/// The proto spelling of a frame's tracking status (`UNSPECIFIED` before the first frame).
pub fn tracking_state(status: Option<TrackingStatus>) -> i32 {
    encode_enum(status, TRACKING_STATES)
}

/// The proto update of a tracked frame; a keyframe's `u_track` and `u_map` in `encoding`.
pub fn track_update(result: &FrameResult, latency_ms: f64, encoding: MapEncoding) -> v1::TrackUpdate {
    let encode = |map: Option<&ImageF32>, name: &str| {
        map.and_then(|u| match pixel_map(u, proto_of(encoding, MAP_ENCODINGS).unwrap_or(v1::MapEncoding::Png8)) {
            Ok(map) => Some(map),
            Err(error) => {
                tracing::warn!(%error, map = name, "an uncertainty map could not be encoded; sending the update without it");
                None
            }
        })
    };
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
            stages: result.stages.as_ref().map(stage_times_to_proto),
        }),
        u_track: encode(result.u_track.as_ref(), "u_track"),
        u_map: encode(result.u_map.as_ref(), "u_map"),
        tracking: tracking_state(Some(result.tracking)),
    }
}

/// The proto of the BA tracker's stage times.
pub fn stage_times_to_proto(s: &StageTimes) -> v1::StageTimes {
    v1::StageTimes {
        prepare_ms: s.prepare_ms,
        uncertainty_ms: s.uncertainty_ms,
        motion_ms: s.motion_ms,
        refinement_ms: s.refinement_ms,
        keyframe_ms: s.keyframe_ms,
    }
}

/// The stage times of a streamed update (what a client reads back).
pub fn stage_times_from_proto(s: &v1::StageTimes) -> StageTimes {
    StageTimes {
        prepare_ms: s.prepare_ms,
        uncertainty_ms: s.uncertainty_ms,
        motion_ms: s.motion_ms,
        refinement_ms: s.refinement_ms,
        keyframe_ms: s.keyframe_ms,
    }
}

/// The proto trajectory of a session's frames.
pub fn trajectory(session_id: &str, results: &[FrameResult], keyframes_only: bool) -> v1::Trajectory {
    let points = results
        .iter()
        .filter(|r| !keyframes_only || r.is_keyframe)
        .map(|r| v1::TrajectoryPoint {
            sequence: r.sequence,
            timestamp_s: r.timestamp_s,
            world_from_camera: Some(v1::Pose::from(&r.world_from_camera)),
            is_keyframe: r.is_keyframe,
        })
        .collect();
    v1::Trajectory { session_id: session_id.to_string(), points }
}

/// The event of a session's creation.
pub fn created_event(info: &SessionInfo, unix_ms: i64) -> v1::SessionEvent {
    v1::SessionEvent {
        session_id: info.id.clone(),
        unix_ms,
        kind: Some(v1::session_event::Kind::Created(v1::SessionCreated { session: Some(session(info)) })),
    }
}

/// The event of a session's end.
pub fn closed_event(info: &SessionInfo, reason: &str, unix_ms: i64) -> v1::SessionEvent {
    v1::SessionEvent {
        session_id: info.id.clone(),
        unix_ms,
        kind: Some(v1::session_event::Kind::Closed(v1::SessionClosed {
            session: Some(session(info)),
            reason: reason.to_string(),
        })),
    }
}

/// The event of a session whose engine failed.
pub fn failed_event(info: &SessionInfo, reason: &str, unix_ms: i64) -> v1::SessionEvent {
    v1::SessionEvent {
        session_id: info.id.clone(),
        unix_ms,
        kind: Some(v1::session_event::Kind::Failed(v1::SessionFailed {
            session: Some(session(info)),
            reason: reason.to_string(),
        })),
    }
}

/// The event of a tracked frame.
pub fn frame_event(
    session_id: &str,
    update: &v1::TrackUpdate,
    keyframe_color_png: Vec<u8>,
    unix_ms: i64,
) -> v1::SessionEvent {
    v1::SessionEvent {
        session_id: session_id.to_string(),
        unix_ms,
        kind: Some(v1::session_event::Kind::FrameTracked(v1::FrameTracked {
            update: Some(update.clone()),
            keyframe_color_png,
        })),
    }
}

/// Widest keyframe colour a frame event carries, pixels.
pub const KEYFRAME_COLOR_MAX_WIDTH: u32 = 320;

/// A keyframe's colour for watchers: at most [`KEYFRAME_COLOR_MAX_WIDTH`] wide, as PNG (empty
/// when it cannot be encoded, which only an empty image causes).
pub fn keyframe_color_png(color: &RgbImage) -> Vec<u8> {
    let small = if color.width > KEYFRAME_COLOR_MAX_WIDTH {
        let height = (u64::from(color.height) * u64::from(KEYFRAME_COLOR_MAX_WIDTH) / u64::from(color.width)).max(1);
        resize_crop_rgb(color, KEYFRAME_COLOR_MAX_WIDTH, height as u32, 0)
    } else {
        color.clone()
    };
    scout_slam::image::decode::encode_png_rgb(&small).unwrap_or_default()
}

/// A Render request, checked: the virtual camera, its pose, the outputs (RGB when none are
/// named) and their encoding.
pub struct RenderQuery {
    /// Whose view.
    pub target: RenderTarget,
    /// What to render.
    pub outputs: Vec<v1::RenderOutput>,
    /// How images are encoded.
    pub encoding: v1::ImageEncoding,
}

/// The view a Render request asks for.
#[derive(Debug, Clone, PartialEq)]
pub enum RenderTarget {
    /// A virtual camera at a pose.
    Novel {
        /// The camera.
        camera: PinholeCamera,
        /// Its pose.
        world_from_camera: Isometry3<f64>,
    },
    /// A keyframe's own view, at the map's resolution.
    Keyframe(u32),
}

/// Checks a Render request against the server's size limit.
pub fn render_query(request: &v1::RenderRequest, max_pixels: u64) -> Result<RenderQuery, ServerError> {
    let target = match request.keyframe {
        Some(index) => RenderTarget::Keyframe(index),
        None => {
            check_image_size(request.width, request.height)?;
            let pixels = u64::from(request.width) * u64::from(request.height);
            if pixels == 0 || pixels > max_pixels {
                return Err(ServerError::InvalidArgument(format!(
                    "render size {}x{} must be non-empty and at most {max_pixels} pixels (mapping.max_render_pixels)",
                    request.width, request.height
                )));
            }
            let camera = camera_from_proto(request.intrinsics.as_ref(), request.width, request.height)?;
            let pose = request.world_from_camera.as_ref().ok_or(ConversionError::MissingField("world_from_camera"))?;
            RenderTarget::Novel { camera, world_from_camera: Isometry3::<f64>::try_from(pose)? }
        }
    };
    check_range("outputs (entries)", request.outputs.len(), 0, MAX_RENDER_OUTPUTS)?;
    let mut outputs = Vec::new();
    for &raw in &request.outputs {
        match v1::RenderOutput::try_from(raw) {
            Ok(v1::RenderOutput::Unspecified) | Err(_) => {
                return Err(ServerError::InvalidArgument(format!("unknown render output {raw}")));
            }
            // Each output is encoded once however often it is named.
            Ok(output) if !outputs.contains(&output) => outputs.push(output),
            Ok(_) => {}
        }
    }
    if outputs.is_empty() {
        outputs.push(v1::RenderOutput::Rgb);
    }
    let encoding = match v1::ImageEncoding::try_from(request.encoding) {
        Ok(v1::ImageEncoding::Unspecified) => v1::ImageEncoding::Png,
        Ok(encoding) => encoding,
        Err(_) => return Err(ServerError::InvalidArgument(format!("unknown image encoding {}", request.encoding))),
    };
    Ok(RenderQuery { target, outputs, encoding })
}

/// Encodes the requested outputs of a render. A novel view has no features for MUNet, so its
/// `u_map` is not available and asking for it is an error that says so.
pub fn render_response(
    view: &RenderedView,
    map_version: u64,
    outputs: &[v1::RenderOutput],
    encoding: v1::ImageEncoding,
) -> Result<v1::RenderResponse, ServerError> {
    use scout_slam::image::decode::{encode_png_rgb, encode_png_u16};
    let (w, h) = (view.color.width, view.color.height);
    let mut response = v1::RenderResponse { map_version, width: w, height: h, ..Default::default() };
    let raw = encoding == v1::ImageEncoding::Raw;
    for output in outputs {
        match output {
            v1::RenderOutput::Rgb => {
                response.rgb = if raw { view.color.data.clone() } else { encode_png_rgb(&view.color)? };
            }
            v1::RenderOutput::Depth => {
                response.depth = if raw {
                    view.depth_m.data.iter().flat_map(|d| d.to_le_bytes()).collect()
                } else {
                    let mm: Vec<u16> =
                        view.depth_m.data.iter().map(|d| (d * 1000.0).round().clamp(0.0, 65535.0) as u16).collect();
                    encode_png_u16(w, h, &mm)?
                };
            }
            v1::RenderOutput::UMap => {
                let u = view.u_map.as_ref().ok_or_else(|| {
                    ServerError::FailedPrecondition(
                        "u_map exists only for keyframe views (MUNet needs the view's features); ask for RGB or depth"
                            .into(),
                    )
                })?;
                response.u_map = if raw {
                    u.data.iter().flat_map(|v| v.to_le_bytes()).collect()
                } else {
                    pixel_map(u, v1::MapEncoding::Png8)?.data
                };
            }
            v1::RenderOutput::Unspecified => {}
        }
    }
    Ok(response)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::options::{Device, ResolvedPipeline};

    #[test]
    fn options_survive_the_request_round_trip() {
        let config = Config::default();
        let cpu = Device { gpu: false };
        for profile in ["scout", "fast"] {
            let mut options = SessionOptions::default();
            options.set("pipeline.profile", profile).unwrap();
            options.set("mapping.enabled", "true").unwrap();
            let resolved = ResolvedPipeline::resolve(&config, &options, false, cpu).unwrap();
            let explicit = resolved.to_options();
            let (pipeline, tracker) = options_to_proto(&explicit);
            let request = v1::CreateSessionRequest { pipeline, tracker, ..Default::default() };
            let back = session_options(&request).unwrap();
            assert_eq!(back, explicit);
            assert_eq!(ResolvedPipeline::resolve(&config, &back, false, Device { gpu: true }).unwrap(), resolved);
        }
    }

    /// Each row round-trips; a table the server decodes covers every non-zero value the proto
    /// declares (one it only encodes may leave some out: the server never reports CLOSING).
    fn check_table<D: Copy + PartialEq + std::fmt::Debug, P: Copy + Into<i32> + TryFrom<i32>>(
        table: EnumTable<D, P>,
        decoded: bool,
    ) {
        for (domain, proto) in table {
            assert_eq!(decode_enum((*proto).into(), "f", table).unwrap(), Some(*domain));
            assert_eq!(encode_enum(Some(*domain), table), (*proto).into());
        }
        let declared = (1..64).filter(|raw| P::try_from(*raw).is_ok()).count();
        assert!(declared >= table.len());
        if decoded {
            assert_eq!(declared, table.len(), "one row per declared value");
        }
        assert_eq!(encode_enum(None::<D>, table), 0);
        assert!(decode_enum(64, "f", table).is_err());
    }

    #[test]
    fn every_enum_table_covers_its_proto() {
        check_table(PROFILES, true);
        check_table(TRACKER_KINDS, true);
        check_table(CONFIDENCE_RULES, true);
        check_table(MAPPER_PRESETS, true);
        check_table(INPUT_KINDS, true);
        check_table(MAP_ENCODINGS, true);
        check_table(SESSION_STATES, false);
        check_table(TRACKING_STATES, false);
    }

    #[test]
    fn a_track_update_carries_the_stage_times_the_tracker_measured() {
        let stages = scout_slam::pipeline::StageTimes {
            prepare_ms: 1.0,
            uncertainty_ms: 2.0,
            motion_ms: 3.0,
            refinement_ms: 4.0,
            keyframe_ms: 5.0,
        };
        let timed = FrameResult {
            stages: Some(stages),
            ..FrameResult::pose_only(3, 0.1, nalgebra::Isometry3::identity(), false, 0)
        };
        let update = track_update(&timed, 9.0, MapEncoding::Png8);
        let wire = update.stats.and_then(|s| s.stages).expect("stage times");
        assert_eq!(
            [wire.prepare_ms, wire.uncertainty_ms, wire.motion_ms, wire.refinement_ms, wire.keyframe_ms],
            [1.0, 2.0, 3.0, 4.0, 5.0]
        );
        assert_eq!(stage_times_from_proto(&wire), stages, "what the client reads back");
        let untimed = FrameResult::pose_only(4, 0.2, nalgebra::Isometry3::identity(), false, 0);
        assert_eq!(track_update(&untimed, 9.0, MapEncoding::Png8).stats.and_then(|s| s.stages), None);
    }

    #[test]
    fn a_keyframe_colour_is_a_small_png() {
        let color = RgbImage { width: 640, height: 480, data: vec![90; 640 * 480 * 3] };
        let png = keyframe_color_png(&color);
        let back = decode_color(&png, scout_slam::image::ColorEncoding::Png, 320, 240).unwrap();
        assert!(back.data.iter().all(|&v| v == 90));
        let small = RgbImage { width: 64, height: 48, data: vec![7; 64 * 48 * 3] };
        assert!(decode_color(&keyframe_color_png(&small), scout_slam::image::ColorEncoding::Png, 64, 48).is_ok());
    }

    #[test]
    fn a_request_becomes_checked_settings() {
        let camera = PinholeCamera::new(500.0, 500.0, 32.0, 24.0, 64, 48).unwrap();
        let request = v1::CreateSessionRequest {
            name: "desk".into(),
            intrinsics: Some(camera_to_proto(&camera)),
            width: 64,
            height: 48,
            input_kind: v1::InputKind::Rgbd as i32,
            ..Default::default()
        };
        let domain = session_request(request.clone()).unwrap();
        assert_eq!(domain.settings.camera, camera);
        assert_eq!(domain.settings.depth_scale, DEFAULT_DEPTH_SCALE);
        assert_eq!(domain.settings.uncertainty_encoding, MapEncoding::Png8);
        let bad = v1::CreateSessionRequest { depth_scale: -1.0, ..request.clone() };
        assert!(matches!(session_request(bad), Err(ServerError::InvalidArgument(_))));
        let refused = |request: v1::CreateSessionRequest| session_request(request).unwrap_err().to_string();
        let message = refused(v1::CreateSessionRequest { depth_scale: 1e9, ..request.clone() });
        assert!(message.contains("depth_scale") && message.contains("[1, 100000]"), "{message}");
        let message = refused(v1::CreateSessionRequest { depth_scale: f64::NAN, ..request.clone() });
        assert!(message.contains("depth_scale"), "{message}");
        let message = refused(v1::CreateSessionRequest { width: 100_000, ..request.clone() });
        assert!(message.contains("width = 100000") && message.contains("[1, 8192]"), "{message}");
        let message = refused(v1::CreateSessionRequest { height: 0, ..request.clone() });
        assert!(message.contains("height = 0") && message.contains("[1, 8192]"), "{message}");
        let message = refused(v1::CreateSessionRequest { name: "x".repeat(10_000), ..request.clone() });
        assert!(message.contains("name") && message.contains("[0, 256]"), "{message}");
        let no_kind = v1::CreateSessionRequest { input_kind: 0, ..request };
        assert!(matches!(session_request(no_kind), Err(ServerError::InvalidArgument(_))));
    }

    #[test]
    fn render_requests_have_ranges() {
        let camera = PinholeCamera::new(50.0, 50.0, 32.0, 24.0, 64, 48).unwrap();
        let request = v1::RenderRequest {
            session_id: "s".into(),
            world_from_camera: Some(v1::Pose::from(&Isometry3::identity())),
            intrinsics: Some(camera_to_proto(&camera)),
            width: 64,
            height: 48,
            outputs: vec![v1::RenderOutput::Rgb as i32, v1::RenderOutput::Rgb as i32],
            ..Default::default()
        };
        let query = render_query(&request, 4096 * 4096).unwrap();
        assert_eq!(query.outputs, vec![v1::RenderOutput::Rgb], "a repeated output is rendered once");
        let many = v1::RenderRequest { outputs: vec![v1::RenderOutput::Rgb as i32; 4], ..request.clone() };
        let message = render_query(&many, 4096 * 4096).err().unwrap().to_string();
        assert!(message.contains("outputs") && message.contains("[0, 3]"), "{message}");
        let wide = v1::RenderRequest { width: 9000, height: 1, ..request.clone() };
        let message = render_query(&wide, 4096 * 4096).err().unwrap().to_string();
        assert!(message.contains("width = 9000") && message.contains("[1, 8192]"), "{message}");
        let large = render_query(&request, 100).err().unwrap().to_string();
        assert!(large.contains("mapping.max_render_pixels"), "{large}");
    }
}
