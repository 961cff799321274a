//! Decoding colour (PNG, JPEG, raw RGB8) and depth (16-bit PNG, raw little-endian u16) frames,
//! with size validation against the session's camera.

use image::{DynamicImage, ImageFormat};

use super::{DepthImage, RgbImage};
use crate::CoreError;

/// How a colour frame's bytes are encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColorEncoding {
    /// A PNG file (8-bit RGB, RGBA or gray).
    Png,
    /// A JPEG file.
    Jpeg,
    /// Raw interleaved RGB8, `width * height * 3` bytes.
    RawRgb8,
}

/// How a depth frame's bytes are encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DepthEncoding {
    /// A 16-bit grayscale PNG (TUM layout).
    Png16,
    /// Raw little-endian u16, `width * height * 2` bytes.
    RawU16,
}

/// Decodes a colour frame and checks it is `width × height`.
pub fn decode_color(bytes: &[u8], encoding: ColorEncoding, width: u32, height: u32) -> Result<RgbImage, CoreError> {
    let image = match encoding {
        ColorEncoding::RawRgb8 => {
            let expected = width as usize * height as usize * 3;
            if bytes.len() != expected {
                return Err(CoreError::InvalidInput(format!(
                    "raw RGB8 colour has {} bytes, expected {expected} for {width}x{height}",
                    bytes.len()
                )));
            }
            return Ok(RgbImage { width, height, data: bytes.to_vec() });
        }
        ColorEncoding::Png => decode_with(bytes, ImageFormat::Png, "PNG colour")?,
        ColorEncoding::Jpeg => decode_with(bytes, ImageFormat::Jpeg, "JPEG colour")?,
    };
    check_size("colour", image.width(), image.height(), width, height)?;
    let rgb = image.into_rgb8();
    Ok(RgbImage { width, height, data: rgb.into_raw() })
}

/// Decodes a depth frame into metres (`raw / depth_scale`; raw 0 stays 0 = missing) and checks
/// it is `width × height`.
pub fn decode_depth(
    bytes: &[u8],
    encoding: DepthEncoding,
    width: u32,
    height: u32,
    depth_scale: f64,
) -> Result<DepthImage, CoreError> {
    if !(depth_scale.is_finite() && depth_scale > 0.0) {
        return Err(CoreError::InvalidInput(format!("depth scale must be positive, got {depth_scale}")));
    }
    let raw: Vec<u16> = match encoding {
        DepthEncoding::RawU16 => {
            let expected = width as usize * height as usize * 2;
            if bytes.len() != expected {
                return Err(CoreError::InvalidInput(format!(
                    "raw u16 depth has {} bytes, expected {expected} for {width}x{height}",
                    bytes.len()
                )));
            }
            bytes.chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]])).collect()
        }
        DepthEncoding::Png16 => {
            let image = decode_with(bytes, ImageFormat::Png, "PNG depth")?;
            check_size("depth", image.width(), image.height(), width, height)?;
            match image {
                DynamicImage::ImageLuma16(gray) => gray.into_raw(),
                DynamicImage::ImageLuma8(gray) => gray.into_raw().into_iter().map(u16::from).collect(),
                other => {
                    return Err(CoreError::InvalidInput(format!(
                        "depth PNG must be single-channel 16-bit, got {:?}",
                        other.color()
                    )));
                }
            }
        }
    };
    let inv_scale = (1.0 / depth_scale) as f32;
    let data = raw.into_iter().map(|d| f32::from(d) * inv_scale).collect();
    Ok(DepthImage { width, height, data })
}

fn decode_with(bytes: &[u8], format: ImageFormat, what: &str) -> Result<DynamicImage, CoreError> {
    image::load_from_memory_with_format(bytes, format)
        .map_err(|e| CoreError::InvalidInput(format!("cannot decode {what}: {e}")))
}

fn check_size(what: &str, got_w: u32, got_h: u32, width: u32, height: u32) -> Result<(), CoreError> {
    if got_w != width || got_h != height {
        return Err(CoreError::InvalidInput(format!(
            "{what} image is {got_w}x{got_h}, the session expects {width}x{height}"
        )));
    }
    Ok(())
}

/// Encodes an RGB image as PNG bytes.
pub fn encode_png_rgb(image: &RgbImage) -> Result<Vec<u8>, CoreError> {
    let mut out = Vec::new();
    let buffer = image::RgbImage::from_raw(image.width, image.height, image.data.clone())
        .ok_or_else(|| CoreError::InvalidInput("RGB buffer size does not match its dimensions".into()))?;
    buffer
        .write_to(&mut std::io::Cursor::new(&mut out), ImageFormat::Png)
        .map_err(|e| CoreError::InvalidInput(format!("cannot encode PNG: {e}")))?;
    Ok(out)
}

/// Encodes raw 16-bit depth values as a grayscale 16-bit PNG.
pub fn encode_png_u16(width: u32, height: u32, raw: &[u16]) -> Result<Vec<u8>, CoreError> {
    let mut out = Vec::new();
    let buffer = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(width, height, raw.to_vec())
        .ok_or_else(|| CoreError::InvalidInput("depth buffer size does not match its dimensions".into()))?;
    buffer
        .write_to(&mut std::io::Cursor::new(&mut out), ImageFormat::Png)
        .map_err(|e| CoreError::InvalidInput(format!("cannot encode PNG: {e}")))?;
    Ok(out)
}

/// Encodes an 8-bit grayscale image as PNG.
pub fn encode_png_gray8(width: u32, height: u32, gray: &[u8]) -> Result<Vec<u8>, CoreError> {
    let mut out = Vec::new();
    let buffer = image::ImageBuffer::<image::Luma<u8>, Vec<u8>>::from_raw(width, height, gray.to_vec())
        .ok_or_else(|| CoreError::InvalidInput("gray buffer size does not match its dimensions".into()))?;
    buffer
        .write_to(&mut std::io::Cursor::new(&mut out), ImageFormat::Png)
        .map_err(|e| CoreError::InvalidInput(format!("cannot encode PNG: {e}")))?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raw_rgb_size_is_checked() {
        let err = decode_color(&[0; 10], ColorEncoding::RawRgb8, 2, 2).unwrap_err();
        assert!(err.to_string().contains("expected 12"));
    }

    #[test]
    fn png16_depth_round_trip_scales_to_metres() {
        let raw = [0u16, 5000, 10000, 65535];
        let png = encode_png_u16(2, 2, &raw).unwrap();
        let depth = decode_depth(&png, DepthEncoding::Png16, 2, 2, 5000.0).unwrap();
        let expected = [0.0, 1.0, 2.0, 65535.0 / 5000.0];
        for (got, want) in depth.data.iter().zip(expected) {
            assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        }
    }

    #[test]
    fn undecodable_bytes_are_invalid_input() {
        let err = decode_color(b"not a png", ColorEncoding::Png, 2, 2).unwrap_err();
        assert!(matches!(err, CoreError::InvalidInput(_)));
    }

    #[test]
    fn wrong_size_png_is_rejected() {
        let png = encode_png_rgb(&RgbImage { width: 2, height: 1, data: vec![0; 6] }).unwrap();
        let err = decode_color(&png, ColorEncoding::Png, 4, 4).unwrap_err();
        assert!(err.to_string().contains("expects 4x4"));
    }
}
