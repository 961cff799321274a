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
        ColorEncoding::Png => decode_with(bytes, ImageFormat::Png, "PNG colour", width, height)?,
        ColorEncoding::Jpeg => decode_with(bytes, ImageFormat::Jpeg, "JPEG colour", width, height)?,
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
            let image = decode_with(bytes, ImageFormat::Png, "PNG depth", width, height)?;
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

/// Decodes `bytes` as `format`, refusing a header larger than `width × height` before any pixel
/// buffer is made: a small file can claim a huge image (a PNG of zeros, or any JPEG header),
/// and the session's size is what a frame may cost.
fn decode_with(
    bytes: &[u8],
    format: ImageFormat,
    what: &str,
    width: u32,
    height: u32,
) -> Result<DynamicImage, CoreError> {
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(width);
    limits.max_image_height = Some(height);
    let mut reader = image::ImageReader::with_format(std::io::Cursor::new(bytes), format);
    reader.limits(limits);
    reader.decode().map_err(|e| match e {
        image::ImageError::Limits(_) => {
            match image::ImageReader::with_format(std::io::Cursor::new(bytes), format).into_dimensions() {
                Ok((got_w, got_h)) => size_error(what, got_w, got_h, width, height),
                Err(_) => CoreError::InvalidInput(format!("cannot decode {what}: {e}")),
            }
        }
        e => CoreError::InvalidInput(format!("cannot decode {what}: {e}")),
    })
}

fn check_size(what: &str, got_w: u32, got_h: u32, width: u32, height: u32) -> Result<(), CoreError> {
    if got_w != width || got_h != height {
        return Err(size_error(what, got_w, got_h, width, height));
    }
    Ok(())
}

fn size_error(what: &str, got_w: u32, got_h: u32, width: u32, height: u32) -> CoreError {
    CoreError::InvalidInput(format!("{what} image is {got_w}x{got_h}, the session expects {width}x{height}"))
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
    fn a_header_larger_than_the_session_is_refused_before_decoding() {
        // Found by fuzzing (fuzz/regressions/decode_image/): a few bytes of PNG or JPEG header
        // claiming a large image made the decoder allocate its whole buffer first.
        let gray = encode_png_gray8(64, 48, &[7; 64 * 48]).unwrap();
        let err = decode_color(&gray, ColorEncoding::Png, 8, 6).unwrap_err();
        assert!(err.to_string().contains("is 64x48, the session expects 8x6"), "{err}");
        let depth = encode_png_u16(64, 48, &[1000; 64 * 48]).unwrap();
        let err = decode_depth(&depth, DepthEncoding::Png16, 8, 6, 5000.0).unwrap_err();
        assert!(err.to_string().contains("is 64x48, the session expects 8x6"), "{err}");
        let mut jpeg = Vec::new();
        let mut encoder = image::codecs::jpeg::JpegEncoder::new(&mut jpeg);
        encoder.encode_image(&image::RgbImage::new(32, 16)).unwrap();
        let err = decode_color(&jpeg, ColorEncoding::Jpeg, 8, 6).unwrap_err();
        assert!(err.to_string().contains("is 32x16, the session expects 8x6"), "{err}");
        // Smaller than the session is refused by the size check as before.
        assert!(decode_color(&jpeg, ColorEncoding::Jpeg, 64, 64).unwrap_err().to_string().contains("expects 64x64"));
    }

    #[test]
    fn wrong_size_png_is_rejected() {
        let png = encode_png_rgb(&RgbImage { width: 2, height: 1, data: vec![0; 6] }).unwrap();
        let err = decode_color(&png, ColorEncoding::Png, 4, 4).unwrap_err();
        assert!(err.to_string().contains("expects 4x4"));
    }
}
