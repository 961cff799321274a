//! A small little-endian binary encoding for the engine's checkpoints: an [`Encoder`] that
//! appends to a byte vector and seals it with an FNV-1a (64-bit) trailer, and a bounds-checked
//! [`Decoder`] that verifies the trailer first, so a damaged or truncated file is refused before
//! any of it is interpreted.
//!
//! Every read checks the remaining length (a corrupt count cannot make it allocate more than the
//! file holds) and floats can be required finite; failures are [`EngineError::Dataset`] naming
//! what was being read.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use crate::EngineError;
use crate::features::FeatureMap;
use crate::geom::PinholeCamera;
use crate::image::ImageF32;

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;

/// FNV-1a (64-bit) of `bytes`.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(FNV_OFFSET, |hash, b| (hash ^ u64::from(*b)).wrapping_mul(FNV_PRIME))
}

fn corrupt(what: impl std::fmt::Display) -> EngineError {
    EngineError::Dataset(format!("checkpoint: {what}"))
}

/// Appends values to a byte vector; [`Self::finish`] adds the checksum.
#[derive(Debug, Default)]
pub struct Encoder {
    bytes: Vec<u8>,
}

impl Encoder {
    /// An encoder whose output starts with `magic` and `version`.
    pub fn new(magic: &[u8; 8], version: u32) -> Self {
        let mut e = Self { bytes: Vec::with_capacity(1 << 16) };
        e.bytes.extend_from_slice(magic);
        e.u32(version);
        e
    }

    /// One byte.
    pub fn u8(&mut self, v: u8) {
        self.bytes.push(v);
    }

    /// A boolean as one byte.
    pub fn bool(&mut self, v: bool) {
        self.u8(u8::from(v));
    }

    /// A `u32`.
    pub fn u32(&mut self, v: u32) {
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }

    /// A `u64`.
    pub fn u64(&mut self, v: u64) {
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }

    /// A `usize` as `u64`.
    pub fn size(&mut self, v: usize) {
        self.u64(v as u64);
    }

    /// An `f64`.
    pub fn f64(&mut self, v: f64) {
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }

    /// A length-prefixed byte string.
    pub fn bytes(&mut self, v: &[u8]) {
        self.size(v.len());
        self.bytes.extend_from_slice(v);
    }

    /// A length-prefixed UTF-8 string.
    pub fn str(&mut self, v: &str) {
        self.bytes(v.as_bytes());
    }

    /// A length-prefixed `f32` slice.
    pub fn f32s(&mut self, values: &[f32]) {
        self.size(values.len());
        self.bytes.reserve(4 * values.len());
        values.iter().for_each(|v| self.bytes.extend_from_slice(&v.to_le_bytes()));
    }

    /// A length-prefixed `f64` slice.
    pub fn f64s(&mut self, values: &[f64]) {
        self.size(values.len());
        values.iter().for_each(|v| self.f64(*v));
    }

    /// A length-prefixed slice of `[f32; 2]`.
    pub fn pairs(&mut self, values: &[[f32; 2]]) {
        self.size(values.len());
        self.bytes.reserve(8 * values.len());
        values.iter().flatten().for_each(|v| self.bytes.extend_from_slice(&v.to_le_bytes()));
    }

    /// A pose: translation (3 × f64), then the rotation quaternion w, x, y, z (4 × f64).
    pub fn pose(&mut self, pose: &Isometry3<f64>) {
        let t = pose.translation.vector;
        let q = pose.rotation.into_inner();
        [t.x, t.y, t.z, q.w, q.i, q.j, q.k].iter().for_each(|v| self.f64(*v));
    }

    /// An optional pose (flag byte, then the pose).
    pub fn opt_pose(&mut self, pose: Option<&Isometry3<f64>>) {
        self.bool(pose.is_some());
        if let Some(pose) = pose {
            self.pose(pose);
        }
    }

    /// Pinhole intrinsics and size (distortion is not part of the encoding).
    pub fn camera(&mut self, c: &PinholeCamera) {
        [c.fx, c.fy, c.cx, c.cy].iter().for_each(|v| self.f64(*v));
        self.u32(c.width);
        self.u32(c.height);
    }

    /// A single-channel image.
    pub fn image(&mut self, image: &ImageF32) {
        self.u32(image.width);
        self.u32(image.height);
        self.f32s(&image.data);
    }

    /// An optional image.
    pub fn opt_image(&mut self, image: Option<&ImageF32>) {
        self.bool(image.is_some());
        if let Some(image) = image {
            self.image(image);
        }
    }

    /// An optional `f32` slice.
    pub fn opt_f32s(&mut self, values: Option<&[f32]>) {
        self.bool(values.is_some());
        if let Some(values) = values {
            self.f32s(values);
        }
    }

    /// An optional feature map.
    pub fn opt_features(&mut self, features: Option<&FeatureMap>) {
        self.bool(features.is_some());
        if let Some(f) = features {
            self.size(f.width);
            self.size(f.height);
            self.size(f.channels);
            self.f32s(&f.data);
        }
    }

    /// The encoded bytes followed by their checksum.
    pub fn finish(mut self) -> Vec<u8> {
        let hash = fnv1a(&self.bytes);
        self.bytes.extend_from_slice(&hash.to_le_bytes());
        self.bytes
    }
}

/// Reads what an [`Encoder`] wrote, after checking magic, version and checksum.
#[derive(Debug)]
pub struct Decoder<'a> {
    rest: &'a [u8],
}

impl<'a> Decoder<'a> {
    /// Verifies the checksum, the magic and the version (which must equal `version`).
    pub fn new(bytes: &'a [u8], magic: &[u8; 8], version: u32, what: &str) -> Result<Self, EngineError> {
        if bytes.len() < 8 + 4 + 8 {
            return Err(corrupt(format!("{what}: {} bytes is too short", bytes.len())));
        }
        let (body, trailer) = bytes.split_at(bytes.len() - 8);
        let mut stored = [0u8; 8];
        stored.copy_from_slice(trailer);
        if u64::from_le_bytes(stored) != fnv1a(body) {
            return Err(corrupt(format!("{what}: checksum mismatch (the file is damaged or truncated)")));
        }
        if &body[..8] != magic {
            return Err(corrupt(format!("{what}: bad magic (not this kind of file)")));
        }
        let mut d = Self { rest: &body[8..] };
        let found = d.u32()?;
        if found != version {
            return Err(corrupt(format!("{what}: format version {found}, this build reads {version}")));
        }
        Ok(d)
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], EngineError> {
        if n > self.rest.len() {
            return Err(corrupt(format!("truncated: {n} bytes wanted, {} left", self.rest.len())));
        }
        let (head, tail) = self.rest.split_at(n);
        self.rest = tail;
        Ok(head)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], EngineError> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N)?);
        Ok(out)
    }

    /// True when everything was read.
    pub fn is_done(&self) -> bool {
        self.rest.is_empty()
    }

    /// One byte.
    pub fn u8(&mut self) -> Result<u8, EngineError> {
        Ok(self.array::<1>()?[0])
    }

    /// A boolean (any non-zero byte is true).
    pub fn bool(&mut self) -> Result<bool, EngineError> {
        Ok(self.u8()? != 0)
    }

    /// A `u32`.
    pub fn u32(&mut self) -> Result<u32, EngineError> {
        Ok(u32::from_le_bytes(self.array()?))
    }

    /// A `u64`.
    pub fn u64(&mut self) -> Result<u64, EngineError> {
        Ok(u64::from_le_bytes(self.array()?))
    }

    /// A `usize` written by [`Encoder::size`].
    pub fn size(&mut self) -> Result<usize, EngineError> {
        usize::try_from(self.u64()?).map_err(|_| corrupt("length does not fit in memory"))
    }

    /// A count (written by [`Encoder::size`]) of items of at least `item_bytes` bytes each,
    /// refused unless that many still fit in the input: a count read before its items must not
    /// size an allocation the file cannot fill.
    pub fn count(&mut self, item_bytes: usize) -> Result<usize, EngineError> {
        let n = self.size()?;
        if n.saturating_mul(item_bytes.max(1)) > self.rest.len() {
            return Err(corrupt(format!("a count of {n} is more than the file holds")));
        }
        Ok(n)
    }

    /// A finite `f64`.
    pub fn f64(&mut self) -> Result<f64, EngineError> {
        let v = f64::from_le_bytes(self.array()?);
        if v.is_finite() { Ok(v) } else { Err(corrupt("a number is not finite")) }
    }

    /// A length-prefixed byte string.
    pub fn bytes(&mut self) -> Result<&'a [u8], EngineError> {
        let n = self.count(1)?;
        self.take(n)
    }

    /// A length-prefixed UTF-8 string.
    pub fn str(&mut self) -> Result<String, EngineError> {
        String::from_utf8(self.bytes()?.to_vec()).map_err(|_| corrupt("a string is not UTF-8"))
    }

    /// A length-prefixed `f32` slice; non-finite values are allowed (NaN marks unused targets).
    pub fn f32s(&mut self) -> Result<Vec<f32>, EngineError> {
        let n = self.count(4)?;
        let raw = self.take(4 * n)?;
        Ok(raw.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
    }

    /// A length-prefixed `f32` slice of exactly `expected` finite values.
    pub fn finite_f32s(&mut self, expected: usize, what: &str) -> Result<Vec<f32>, EngineError> {
        let values = self.f32s()?;
        if values.len() != expected {
            return Err(corrupt(format!("{what}: {} values, expected {expected}", values.len())));
        }
        if values.iter().all(|v| v.is_finite()) { Ok(values) } else { Err(corrupt(format!("{what} not finite"))) }
    }

    /// A length-prefixed `f64` slice of finite values.
    pub fn f64s(&mut self) -> Result<Vec<f64>, EngineError> {
        let n = self.count(8)?;
        (0..n).map(|_| self.f64()).collect()
    }

    /// A length-prefixed slice of `[f32; 2]` (non-finite values allowed).
    pub fn pairs(&mut self) -> Result<Vec<[f32; 2]>, EngineError> {
        let n = self.count(8)?;
        let raw = self.take(8 * n)?;
        Ok(raw
            .chunks_exact(8)
            .map(|b| [f32::from_le_bytes([b[0], b[1], b[2], b[3]]), f32::from_le_bytes([b[4], b[5], b[6], b[7]])])
            .collect())
    }

    /// A pose written by [`Encoder::pose`].
    pub fn pose(&mut self) -> Result<Isometry3<f64>, EngineError> {
        let v: Vec<f64> = (0..7).map(|_| self.f64()).collect::<Result<_, _>>()?;
        let q = Quaternion::new(v[3], v[4], v[5], v[6]);
        if (q.norm() - 1.0).abs() > 1e-6 {
            return Err(corrupt("a rotation is not a unit quaternion"));
        }
        Ok(Isometry3::from_parts(Translation3::new(v[0], v[1], v[2]), UnitQuaternion::from_quaternion(q)))
    }

    /// An optional pose.
    pub fn opt_pose(&mut self) -> Result<Option<Isometry3<f64>>, EngineError> {
        if self.bool()? { self.pose().map(Some) } else { Ok(None) }
    }

    /// Pinhole intrinsics and size, validated.
    pub fn camera(&mut self) -> Result<PinholeCamera, EngineError> {
        let (fx, fy, cx, cy) = (self.f64()?, self.f64()?, self.f64()?, self.f64()?);
        let (w, h) = (self.u32()?, self.u32()?);
        PinholeCamera::new(fx, fy, cx, cy, w, h).map_err(|e| corrupt(format!("camera: {e}")))
    }

    /// A single-channel image with finite values.
    pub fn image(&mut self, what: &str) -> Result<ImageF32, EngineError> {
        let (width, height) = (self.u32()?, self.u32()?);
        let data = self.finite_f32s(width as usize * height as usize, what)?;
        Ok(ImageF32 { width, height, data })
    }

    /// An optional image.
    pub fn opt_image(&mut self, what: &str) -> Result<Option<ImageF32>, EngineError> {
        if self.bool()? { self.image(what).map(Some) } else { Ok(None) }
    }

    /// An optional `f32` slice of exactly `expected` finite values.
    pub fn opt_f32s(&mut self, expected: usize, what: &str) -> Result<Option<Vec<f32>>, EngineError> {
        if self.bool()? { self.finite_f32s(expected, what).map(Some) } else { Ok(None) }
    }

    /// An optional feature map with finite values.
    pub fn opt_features(&mut self) -> Result<Option<FeatureMap>, EngineError> {
        if !self.bool()? {
            return Ok(None);
        }
        let (width, height, channels) = (self.size()?, self.size()?, self.size()?);
        let cells = width.checked_mul(height).and_then(|c| c.checked_mul(channels));
        let cells = cells.ok_or_else(|| corrupt("feature map size overflows"))?;
        let data = self.finite_f32s(cells, "features")?;
        Ok(Some(FeatureMap::new(width, height, channels, data)))
    }
}

/// Fails with a format error: for callers that check what they decoded.
pub fn invalid(what: impl std::fmt::Display) -> EngineError {
    corrupt(what)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn values_round_trip_and_damage_is_refused() {
        let mut e = Encoder::new(b"SCOUTTST", 3);
        let pose = Isometry3::new(nalgebra::Vector3::new(1.0, -2.0, 0.5), nalgebra::Vector3::new(0.1, 0.2, -0.3));
        e.u64(42);
        e.str("owner");
        e.pose(&pose);
        e.pairs(&[[1.5, f32::NAN]]);
        e.opt_image(Some(&ImageF32 { width: 2, height: 1, data: vec![0.25, 0.5] }));
        let bytes = e.finish();

        let mut d = Decoder::new(&bytes, b"SCOUTTST", 3, "test").unwrap();
        assert_eq!(d.u64().unwrap(), 42);
        assert_eq!(d.str().unwrap(), "owner");
        assert!((d.pose().unwrap().translation.vector - pose.translation.vector).norm() < 1e-12);
        let pairs = d.pairs().unwrap();
        assert!(pairs[0][0] == 1.5 && pairs[0][1].is_nan());
        assert_eq!(d.opt_image("img").unwrap().unwrap().data, vec![0.25, 0.5]);
        assert!(d.is_done());

        let mut damaged = bytes.clone();
        damaged[20] ^= 1;
        assert!(Decoder::new(&damaged, b"SCOUTTST", 3, "test").is_err());
        assert!(Decoder::new(&bytes[..bytes.len() - 3], b"SCOUTTST", 3, "test").is_err());
        assert!(Decoder::new(&bytes, b"SCOUTTST", 4, "test").is_err());
        assert!(Decoder::new(&bytes, b"OTHERMAG", 3, "test").is_err());
        assert!(d.u8().is_err(), "reading past the end fails");
    }
}
