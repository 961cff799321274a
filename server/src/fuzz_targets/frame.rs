//! `frame`: a `scout.v1.Frame` message as the Track stream receives it, prost-decoded and
//! converted by [`crate::wire::decode_frame`] for a session drawn from the input.
//!
//! Input: input kind (u8: even RGB-D, odd RGB), width and height (u16 each, modulo
//! [`super::image::MAX_SIDE`]` + 1`), depth scale (u16), then the encoded `Frame`.

use prost::Message;
use scout_proto::v1;
use scout_slam::geom::PinholeCamera;

use super::Outcome;
use super::draw::Draw;
use super::image::MAX_SIDE;
use crate::spec::{InputKind, MapEncoding, SessionSettings};
use crate::wire::decode_frame;

/// The session a frame is decoded for: the input's kind, size and depth scale.
fn settings(draw: &mut Draw<'_>) -> Option<SessionSettings> {
    let input_kind = if draw.u8().is_multiple_of(2) { InputKind::Rgbd } else { InputKind::Rgb };
    let width = u32::from(draw.u16() % (MAX_SIDE + 1));
    let height = u32::from(draw.u16() % (MAX_SIDE + 1));
    // CreateSession keeps the scale in [1, 100000]; a u16 from 1 covers the decoders' range.
    let depth_scale = f64::from(draw.u16().max(1));
    let (w, h) = (f64::from(width), f64::from(height));
    // Refused sizes never reach a session: CreateSession checks the camera first.
    let camera = PinholeCamera::new(w, w, w / 2.0, h / 2.0, width, height).ok()?;
    Some(SessionSettings {
        name: "fuzz".into(),
        camera,
        input_kind,
        depth_scale,
        uncertainty_encoding: MapEncoding::Png8,
    })
}

/// Decodes the input's frame for its session; a decoded frame has the session's size.
pub fn frame(data: &[u8]) -> Outcome {
    let mut draw = Draw::new(data);
    let Some(settings) = settings(&mut draw) else { return Outcome::Rejected };
    let Ok(message) = v1::Frame::decode(draw.rest()) else { return Outcome::Rejected };
    let decoded = decode_frame(message, &settings);
    if let Ok(frame) = &decoded {
        let (w, h) = (settings.camera.width, settings.camera.height);
        assert_eq!((frame.color.width, frame.color.height), (w, h));
        assert_eq!(frame.depth.is_some(), settings.input_kind == InputKind::Rgbd);
        if let Some(depth) = &frame.depth {
            assert_eq!((depth.width, depth.height), (w, h));
        }
    }
    decoded.into()
}
