//! Conversions between proto messages and the shared types of `scout-core`.

use nalgebra::{Isometry3, Quaternion as NaQuaternion, Translation3, UnitQuaternion};
use scout_core::geom::{Distortion as EngineDistortion, PinholeCamera};
use scout_core::image::{ColorEncoding as EngineColor, DepthEncoding as EngineDepth};
use thiserror::Error;

use crate::v1;

/// A proto message that cannot become an engine value.
#[derive(Debug, Error, PartialEq)]
pub enum ConversionError {
    /// A required field was absent.
    #[error("missing field `{0}`")]
    MissingField(&'static str),
    /// A field had a value the engine cannot use.
    #[error("invalid field `{field}`: {reason}")]
    InvalidField {
        /// The field name.
        field: &'static str,
        /// What was wrong.
        reason: String,
    },
}

fn invalid(field: &'static str, reason: impl Into<String>) -> ConversionError {
    ConversionError::InvalidField { field, reason: reason.into() }
}

impl From<&Isometry3<f64>> for v1::Pose {
    fn from(pose: &Isometry3<f64>) -> Self {
        let t = pose.translation.vector;
        let q = pose.rotation.quaternion();
        v1::Pose {
            translation: Some(v1::Vector3 { x: t.x, y: t.y, z: t.z }),
            rotation: Some(v1::Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }),
        }
    }
}

impl TryFrom<&v1::Pose> for Isometry3<f64> {
    type Error = ConversionError;

    fn try_from(pose: &v1::Pose) -> Result<Self, Self::Error> {
        let t = pose.translation.as_ref().ok_or(ConversionError::MissingField("pose.translation"))?;
        let q = pose.rotation.as_ref().ok_or(ConversionError::MissingField("pose.rotation"))?;
        if ![t.x, t.y, t.z].iter().all(|v| v.is_finite()) {
            return Err(invalid("pose.translation", "must be finite"));
        }
        let raw = NaQuaternion::new(q.w, q.x, q.y, q.z);
        let norm = raw.norm();
        if !norm.is_finite() || norm < 1e-9 {
            return Err(invalid("pose.rotation", format!("quaternion norm is {norm}, must be finite and non-zero")));
        }
        Ok(Isometry3::from_parts(Translation3::new(t.x, t.y, t.z), UnitQuaternion::from_quaternion(raw)))
    }
}

/// Builds and validates an engine camera from proto intrinsics and an image size.
pub fn camera_from_proto(
    intrinsics: Option<&v1::CameraIntrinsics>,
    width: u32,
    height: u32,
) -> Result<PinholeCamera, ConversionError> {
    let k = intrinsics.ok_or(ConversionError::MissingField("intrinsics"))?;
    let camera = PinholeCamera {
        fx: k.fx,
        fy: k.fy,
        cx: k.cx,
        cy: k.cy,
        width,
        height,
        distortion: k
            .distortion
            .as_ref()
            .map(|d| EngineDistortion { k1: d.k1, k2: d.k2, p1: d.p1, p2: d.p2, k3: d.k3 })
            .filter(|d| !d.is_zero()),
    };
    camera.validate().map_err(|e| invalid("intrinsics", e.to_string()))?;
    Ok(camera)
}

/// Proto intrinsics of an engine camera.
pub fn camera_to_proto(camera: &PinholeCamera) -> v1::CameraIntrinsics {
    v1::CameraIntrinsics {
        fx: camera.fx,
        fy: camera.fy,
        cx: camera.cx,
        cy: camera.cy,
        distortion: camera.distortion.map(|d| v1::Distortion { k1: d.k1, k2: d.k2, p1: d.p1, p2: d.p2, k3: d.k3 }),
    }
}

/// The engine decoder for a proto colour encoding.
pub fn color_encoding(encoding: i32) -> Result<EngineColor, ConversionError> {
    match v1::ColorEncoding::try_from(encoding) {
        Ok(v1::ColorEncoding::Png) => Ok(EngineColor::Png),
        Ok(v1::ColorEncoding::Jpeg) => Ok(EngineColor::Jpeg),
        Ok(v1::ColorEncoding::RawRgb8) => Ok(EngineColor::RawRgb8),
        Ok(v1::ColorEncoding::Unspecified) => {
            Err(invalid("frame.color_encoding", "must be set (PNG, JPEG or RAW_RGB8)"))
        }
        Err(_) => Err(invalid("frame.color_encoding", format!("unknown value {encoding}"))),
    }
}

/// The engine decoder for a proto depth encoding.
pub fn depth_encoding(encoding: i32) -> Result<EngineDepth, ConversionError> {
    match v1::DepthEncoding::try_from(encoding) {
        Ok(v1::DepthEncoding::Png16) => Ok(EngineDepth::Png16),
        Ok(v1::DepthEncoding::RawU16) => Ok(EngineDepth::RawU16),
        Ok(v1::DepthEncoding::Unspecified) => Err(invalid("frame.depth_encoding", "must be set (PNG16 or RAW_U16)")),
        Err(_) => Err(invalid("frame.depth_encoding", format!("unknown value {encoding}"))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn pose_round_trip() {
        let pose = Isometry3::new(Vector3::new(1.0, -2.0, 0.5), Vector3::new(0.1, 0.2, -0.3));
        let back = Isometry3::try_from(&v1::Pose::from(&pose)).unwrap();
        assert!((back.to_homogeneous() - pose.to_homogeneous()).norm() < 1e-12);
    }

    #[test]
    fn zero_quaternion_is_rejected() {
        let pose = v1::Pose {
            translation: Some(v1::Vector3 { x: 0.0, y: 0.0, z: 0.0 }),
            rotation: Some(v1::Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 0.0 }),
        };
        assert!(Isometry3::try_from(&pose).is_err());
    }

    #[test]
    fn nan_intrinsics_are_rejected() {
        let k = v1::CameraIntrinsics { fx: f64::NAN, fy: 500.0, cx: 320.0, cy: 240.0, distortion: None };
        let err = camera_from_proto(Some(&k), 640, 480).unwrap_err();
        assert!(err.to_string().contains("fx"));
    }
}

/// IEEE 754 half-precision bits of `value` (round to nearest even; overflow to ±∞, NaN kept).
pub fn f32_to_f16_bits(value: f32) -> u16 {
    let bits = value.to_bits();
    let sign = ((bits >> 16) & 0x8000) as u16;
    let exponent = ((bits >> 23) & 0xff) as i32;
    let mantissa = bits & 0x007f_ffff;
    if exponent == 0xff {
        return sign | 0x7c00 | if mantissa != 0 { 0x0200 } else { 0 };
    }
    let half_exponent = exponent - 127 + 15;
    if half_exponent >= 0x1f {
        return sign | 0x7c00;
    }
    if half_exponent <= 0 {
        if half_exponent < -10 {
            return sign;
        }
        // Subnormal: shift the implicit bit in, then round to nearest even.
        let full = mantissa | 0x0080_0000;
        let shift = (14 - half_exponent) as u32;
        let rounded = (full + (1 << (shift - 1)) - 1 + ((full >> shift) & 1)) >> shift;
        return sign | rounded as u16;
    }
    let rounded = mantissa + 0x0fff + ((mantissa >> 13) & 1);
    if rounded & 0x0080_0000 != 0 {
        // The mantissa rounded up into the exponent.
        let half_exponent = half_exponent + 1;
        if half_exponent >= 0x1f {
            return sign | 0x7c00;
        }
        return sign | ((half_exponent as u16) << 10);
    }
    sign | ((half_exponent as u16) << 10) | (rounded >> 13) as u16
}

/// A per-pixel map (uncertainty) in the session's encoding: `F16` little-endian half floats, or
/// `PNG8` with value `clamp(u · 255 / 4)` (so 0–4 maps to 0–255).
pub fn pixel_map(
    map: &scout_core::image::ImageF32,
    encoding: v1::MapEncoding,
) -> Result<v1::PixelMap, ConversionError> {
    let data = match encoding {
        v1::MapEncoding::F16 => map.data.iter().flat_map(|&v| f32_to_f16_bits(v).to_le_bytes()).collect(),
        v1::MapEncoding::Png8 | v1::MapEncoding::Unspecified => {
            let gray: Vec<u8> = map.data.iter().map(|&u| (u * 255.0 / 4.0).round().clamp(0.0, 255.0) as u8).collect();
            scout_core::image::decode::encode_png_gray8(map.width, map.height, &gray)
                .map_err(|e| invalid("u_track", e.to_string()))?
        }
    };
    let encoding = if encoding == v1::MapEncoding::Unspecified { v1::MapEncoding::Png8 } else { encoding };
    Ok(v1::PixelMap { width: map.width, height: map.height, encoding: encoding as i32, data })
}

#[cfg(test)]
mod pixel_map_tests {
    use super::*;

    #[test]
    fn half_floats_round_trip_common_values() {
        assert_eq!(f32_to_f16_bits(0.0), 0);
        assert_eq!(f32_to_f16_bits(1.0), 0x3c00);
        assert_eq!(f32_to_f16_bits(-2.0), 0xc000);
        assert_eq!(f32_to_f16_bits(0.5), 0x3800);
        assert_eq!(f32_to_f16_bits(65504.0), 0x7bff);
        assert_eq!(f32_to_f16_bits(1e6), 0x7c00);
        assert_eq!(f32_to_f16_bits(f32::NAN) & 0x7c00, 0x7c00);
        // 1 + 2^-11 is halfway between two halves: ties go to even (1.0).
        assert_eq!(f32_to_f16_bits(1.0 + 2f32.powi(-11)), 0x3c00);
        assert_eq!(f32_to_f16_bits(2f32.powi(-24)), 0x0001);
    }

    #[test]
    fn maps_encode_in_both_encodings() {
        let map = scout_core::image::ImageF32 { width: 2, height: 1, data: vec![0.5, 4.0] };
        let f16 = pixel_map(&map, v1::MapEncoding::F16).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(f16.data, vec![0x00, 0x38, 0x00, 0x44]);
        let png = pixel_map(&map, v1::MapEncoding::Png8).unwrap_or_else(|e| panic!("{e}"));
        let decoded = image_png_gray(&png.data);
        assert_eq!(decoded, vec![32, 255]);
        assert_eq!((png.width, png.height, png.encoding), (2, 1, v1::MapEncoding::Png8 as i32));
    }

    fn image_png_gray(bytes: &[u8]) -> Vec<u8> {
        let rgb = scout_core::image::decode_color(bytes, scout_core::image::ColorEncoding::Png, 2, 1)
            .unwrap_or_else(|e| panic!("{e}"));
        rgb.data.chunks(3).map(|p| p[0]).collect()
    }
}
