//! `decode_image`: the engine's colour and depth decoders (PNG, JPEG, raw) at a session size
//! and depth scale drawn from the input.
//!
//! Input: encoding (u8: PNG, JPEG or raw RGB8 colour; PNG16 or raw u16 depth), width and height
//! (u16 each, modulo [`MAX_SIDE`]` + 1`), depth scale (u16, raw units per metre), then the
//! encoded image.

use scout_slam::image::{ColorEncoding, DepthEncoding, decode_color, decode_depth};

use super::Outcome;
use super::draw::Draw;

/// Largest session side drawn: big enough for every decoder path, small enough that an image
/// the session legitimately expects stays a few MiB (the harness flags larger allocations).
pub(super) const MAX_SIDE: u16 = 1024;

/// The encodings by the input's first byte (modulo their count).
const ENCODINGS: [Encoding; 5] = [
    Encoding::Color(ColorEncoding::Png),
    Encoding::Color(ColorEncoding::Jpeg),
    Encoding::Color(ColorEncoding::RawRgb8),
    Encoding::Depth(DepthEncoding::Png16),
    Encoding::Depth(DepthEncoding::RawU16),
];

#[derive(Clone, Copy)]
enum Encoding {
    Color(ColorEncoding),
    Depth(DepthEncoding),
}

/// The header byte that selects `encoding`, for seeds.
#[cfg(feature = "fuzzing")]
pub(super) fn color_selector(encoding: ColorEncoding) -> u8 {
    match encoding {
        ColorEncoding::Png => 0,
        ColorEncoding::Jpeg => 1,
        ColorEncoding::RawRgb8 => 2,
    }
}

/// The header byte that selects `encoding`, for seeds.
#[cfg(feature = "fuzzing")]
pub(super) fn depth_selector(encoding: DepthEncoding) -> u8 {
    match encoding {
        DepthEncoding::Png16 => 3,
        DepthEncoding::RawU16 => 4,
    }
}

/// Decodes the input's image; a decoded image must have the size asked for.
pub fn decode_image(data: &[u8]) -> Outcome {
    let mut draw = Draw::new(data);
    let encoding = ENCODINGS[usize::from(draw.u8()) % ENCODINGS.len()];
    let width = u32::from(draw.u16() % (MAX_SIDE + 1));
    let height = u32::from(draw.u16() % (MAX_SIDE + 1));
    let depth_scale = f64::from(draw.u16());
    let bytes = draw.rest();
    let pixels = width as usize * height as usize;
    match encoding {
        Encoding::Color(encoding) => {
            let decoded = decode_color(bytes, encoding, width, height);
            if let Ok(image) = &decoded {
                assert_eq!((image.width, image.height, image.data.len()), (width, height, 3 * pixels));
            }
            decoded.into()
        }
        Encoding::Depth(encoding) => {
            let decoded = decode_depth(bytes, encoding, width, height, depth_scale);
            if let Ok(image) = &decoded {
                assert_eq!((image.width, image.height, image.data.len()), (width, height, pixels));
                assert!(image.data.iter().all(|d| d.is_finite() && *d >= 0.0), "depth is finite metres");
            }
            decoded.into()
        }
    }
}
