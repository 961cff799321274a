//! Saving and restoring the whole mapper state, so a session can resume after a restart.
//!
//! Format, version 1 — little-endian throughout, no padding:
//!
//! ```text
//! magic    8 bytes  "SCOUTMAP"
//! version  u32      1
//! cameras  2 × (fx, fy, cx, cy: f64; width, height: u32)    processing, then mapping
//! counters iteration u64, version u64, sampling seed u64, initialised u8
//! MUNet    dims 4 × u32, parameter count u32, parameters f32 × count (Mlp::parameters order)
//! keyframes count u32, then per keyframe:
//!          index u32, timestamp f64,
//!          camera_from_world: translation 3 × f64, rotation quaternion w, x, y, z 4 × f64,
//!          exposure a, b f32; exposure Adam m 2 × f64, v 2 × f64, step u32,
//!          colour f32 × 3·w·h (mapping size, interleaved RGB),
//!          depth flag u8 (1: f32 × w·h follows),
//!          features flag u8 (1: width, height, channels u32, f32 × w·h·c follow),
//!          confidence flag u8 (1: f32 × feature cells follow)
//! Gaussians count u64, then per Gaussian:
//!          14 × f32 (Gaussian::to_array order), anchor keyframe slot u32, birth iteration u64,
//!          Adam m 14 × f32, v 14 × f32, step u32, gradient sum f32, gradient count u32
//! trailer  u64      FNV-1a (64-bit) of every byte before it
//! ```
//!
//! Not saved: the [`super::MapperConfig`] (the caller passes the session's, and loading checks
//! that it maps at the saved resolution), the statistics (they restart), and MUNet's AdamW
//! moments (the optimiser keeps them private; its training resumes from fresh moments). Saving
//! reseeds the mapper's sampling generator from its own stream and stores that seed, so the
//! saved and the live mapper continue identically. Loading checks sizes, counts against what
//! the file can hold, finiteness and the checksum, and fails with [`EngineError::Dataset`].

use std::io::{Read, Write};
use std::path::Path;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use super::MapperConfig;
use super::keyframe::MapKeyframe;
use super::loss::Exposure;
use super::mapper::{Mapper, MapperStats};
use super::optim::{ExposureAdam, Moments};
use super::store::GaussianStore;
use super::uncertainty::MunetTrainer;
use crate::EngineError;
use crate::features::FeatureMap;
use crate::geom::PinholeCamera;
use crate::gpu::{GAUSSIAN_PARAMS, Gaussian, Rasterizer};
use crate::rng::SplitMix64;
use crate::uncertainty::adamw::AdamW;
use crate::uncertainty::mlp::Mlp;

/// The file's first eight bytes.
pub const CHECKPOINT_MAGIC: [u8; 8] = *b"SCOUTMAP";
/// The format version this code writes and reads.
pub const CHECKPOINT_VERSION: u32 = 1;

/// Largest feature map side and channel count accepted on load (corruption guard).
const MAX_FEATURE_SIDE: u32 = 4096;
const MAX_FEATURE_CHANNELS: u32 = 4096;

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;

fn fnv(hash: &mut u64, bytes: &[u8]) {
    for b in bytes {
        *hash ^= u64::from(*b);
        *hash = hash.wrapping_mul(FNV_PRIME);
    }
}

fn corrupt(what: impl std::fmt::Display) -> EngineError {
    EngineError::Dataset(format!("checkpoint: {what}"))
}

/// A writer that hashes what passes through it.
struct Hashing<W> {
    inner: W,
    hash: u64,
}

impl<W: Write> Hashing<W> {
    fn bytes(&mut self, b: &[u8]) -> std::io::Result<()> {
        fnv(&mut self.hash, b);
        self.inner.write_all(b)
    }
    fn u8(&mut self, v: u8) -> std::io::Result<()> {
        self.bytes(&[v])
    }
    fn u32(&mut self, v: u32) -> std::io::Result<()> {
        self.bytes(&v.to_le_bytes())
    }
    fn u64(&mut self, v: u64) -> std::io::Result<()> {
        self.bytes(&v.to_le_bytes())
    }
    fn f32s(&mut self, values: &[f32]) -> std::io::Result<()> {
        // Whole slices at a time: a per-value write_all on a large map is slow.
        let mut buf = Vec::with_capacity(4 * values.len().min(1 << 16));
        for chunk in values.chunks(1 << 16) {
            buf.clear();
            chunk.iter().for_each(|v| buf.extend_from_slice(&v.to_le_bytes()));
            self.bytes(&buf)?;
        }
        Ok(())
    }
    fn f64s(&mut self, values: &[f64]) -> std::io::Result<()> {
        for v in values {
            self.bytes(&v.to_le_bytes())?;
        }
        Ok(())
    }
    fn camera(&mut self, c: &PinholeCamera) -> std::io::Result<()> {
        self.f64s(&[c.fx, c.fy, c.cx, c.cy])?;
        self.u32(c.width)?;
        self.u32(c.height)
    }
}

/// A reader that hashes what passes through it and converts short reads to format errors.
struct Reading<R> {
    inner: R,
    hash: u64,
}

impl<R: Read> Reading<R> {
    fn bytes<const N: usize>(&mut self) -> Result<[u8; N], EngineError> {
        let mut b = [0u8; N];
        self.inner.read_exact(&mut b).map_err(|e| corrupt(format!("truncated or unreadable ({e})")))?;
        fnv(&mut self.hash, &b);
        Ok(b)
    }
    fn u8(&mut self) -> Result<u8, EngineError> {
        Ok(self.bytes::<1>()?[0])
    }
    fn u32(&mut self) -> Result<u32, EngineError> {
        Ok(u32::from_le_bytes(self.bytes()?))
    }
    fn u64(&mut self) -> Result<u64, EngineError> {
        Ok(u64::from_le_bytes(self.bytes()?))
    }
    fn f64(&mut self) -> Result<f64, EngineError> {
        Ok(f64::from_le_bytes(self.bytes()?))
    }
    fn f32(&mut self) -> Result<f32, EngineError> {
        Ok(f32::from_le_bytes(self.bytes()?))
    }
    /// `count` f32 values, read in blocks (so a corrupt count fails at the end of the file
    /// instead of allocating it up front).
    fn f32s(&mut self, count: usize) -> Result<Vec<f32>, EngineError> {
        let mut out = Vec::with_capacity(count.min(1 << 20));
        let mut buf = vec![0u8; 4 * count.min(1 << 16)];
        let mut left = count;
        while left > 0 {
            let take = left.min(1 << 16);
            let block = &mut buf[..4 * take];
            self.inner.read_exact(block).map_err(|e| corrupt(format!("truncated or unreadable ({e})")))?;
            fnv(&mut self.hash, block);
            out.extend(block.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])));
            left -= take;
        }
        Ok(out)
    }
    fn finite_f32s(&mut self, count: usize, what: &str) -> Result<Vec<f32>, EngineError> {
        let values = self.f32s(count)?;
        if values.iter().all(|v| v.is_finite()) { Ok(values) } else { Err(corrupt(format!("{what} not finite"))) }
    }
    fn camera(&mut self) -> Result<PinholeCamera, EngineError> {
        let (fx, fy, cx, cy) = (self.f64()?, self.f64()?, self.f64()?, self.f64()?);
        let (w, h) = (self.u32()?, self.u32()?);
        PinholeCamera::new(fx, fy, cx, cy, w, h).map_err(|e| corrupt(format!("camera: {e}")))
    }
}

impl Mapper {
    /// Writes the mapper's state to `path` (through a temporary file renamed into place, so a
    /// crash never leaves a half-written checkpoint under the name).
    pub fn save_checkpoint(&mut self, path: &Path) -> Result<(), EngineError> {
        let tmp = path.with_extension("tmp");
        let file = std::fs::File::create(&tmp).map_err(|e| EngineError::io(&tmp, e))?;
        self.write_checkpoint(std::io::BufWriter::new(file)).map_err(|e| match e {
            EngineError::Io { cause, .. } => EngineError::io(&tmp, cause),
            other => other,
        })?;
        std::fs::rename(&tmp, path).map_err(|e| EngineError::io(path, e))
    }

    /// Writes the mapper's state to `out` in the format of the module documentation.
    pub fn write_checkpoint<W: Write>(&mut self, out: W) -> Result<(), EngineError> {
        let seed = self.rng.next_u64();
        self.rng = SplitMix64::new(seed);
        let mut w = Hashing { inner: out, hash: FNV_OFFSET };
        self.write_body(&mut w, seed).map_err(|e| EngineError::io("checkpoint stream", e))?;
        let hash = w.hash;
        w.inner.write_all(&hash.to_le_bytes()).map_err(|e| EngineError::io("checkpoint stream", e))?;
        w.inner.flush().map_err(|e| EngineError::io("checkpoint stream", e))
    }

    fn write_body<W: Write>(&self, w: &mut Hashing<W>, seed: u64) -> std::io::Result<()> {
        w.bytes(&CHECKPOINT_MAGIC)?;
        w.u32(CHECKPOINT_VERSION)?;
        w.camera(&self.camera)?;
        w.camera(&self.map_camera)?;
        w.u64(self.iteration)?;
        w.u64(self.version)?;
        w.u64(seed)?;
        w.u8(u8::from(self.initialised))?;
        let mlp = &self.munet.mlp;
        for d in mlp.dims() {
            w.u32(d as u32)?;
        }
        let params = mlp.parameters();
        w.u32(params.len() as u32)?;
        w.f32s(&params)?;
        w.u32(self.keyframes.len() as u32)?;
        for k in &self.keyframes {
            w.u32(k.index)?;
            w.f64s(&[k.timestamp_s])?;
            let t = k.camera_from_world.translation.vector;
            let q = k.camera_from_world.rotation.into_inner();
            w.f64s(&[t.x, t.y, t.z, q.w, q.i, q.j, q.k])?;
            w.f32s(&[k.exposure.a, k.exposure.b])?;
            let e = &k.exposure_adam;
            w.f64s(&[e.m[0], e.m[1], e.v[0], e.v[1]])?;
            w.u32(e.step)?;
            w.f32s(&k.color)?;
            match &k.depth {
                Some(d) => {
                    w.u8(1)?;
                    w.f32s(d)?;
                }
                None => w.u8(0)?,
            }
            match &k.features {
                Some(f) => {
                    w.u8(1)?;
                    w.u32(f.width as u32)?;
                    w.u32(f.height as u32)?;
                    w.u32(f.channels as u32)?;
                    w.f32s(&f.data)?;
                }
                None => w.u8(0)?,
            }
            match &k.confidence {
                Some(c) => {
                    w.u8(1)?;
                    w.f32s(c)?;
                }
                None => w.u8(0)?,
            }
        }
        let s = &self.store;
        w.u64(s.len() as u64)?;
        let mut record = Vec::with_capacity(2 * GAUSSIAN_PARAMS + GAUSSIAN_PARAMS + 2);
        for i in 0..s.len() {
            w.f32s(&s.gaussians[i].to_array())?;
            w.u32(s.anchors[i])?;
            w.u64(s.born[i])?;
            let m = &s.adam.moments[i];
            record.clear();
            record.extend_from_slice(&m.m);
            record.extend_from_slice(&m.v);
            w.f32s(&record)?;
            w.u32(m.step)?;
            w.f32s(&[s.grad_accum[i]])?;
            w.u32(s.grad_count[i])?;
        }
        Ok(())
    }

    /// Restores a mapper saved by [`Self::save_checkpoint`], with the session's `config` and a
    /// `rasterizer` to render with.
    pub fn load_checkpoint(path: &Path, config: MapperConfig, rasterizer: Rasterizer) -> Result<Self, EngineError> {
        let file = std::fs::File::open(path).map_err(|e| EngineError::io(path, e))?;
        Self::read_checkpoint(std::io::BufReader::new(file), config, rasterizer).map_err(|e| corrupt_with_path(e, path))
    }

    /// Restores a mapper from a checkpoint stream (see [`Self::load_checkpoint`]).
    pub fn read_checkpoint<R: Read>(
        input: R,
        config: MapperConfig,
        rasterizer: Rasterizer,
    ) -> Result<Self, EngineError> {
        config.validate()?;
        let mut r = Reading { inner: input, hash: FNV_OFFSET };
        if r.bytes::<8>()? != CHECKPOINT_MAGIC {
            return Err(corrupt("not a Scout mapper checkpoint (bad magic)"));
        }
        let version = r.u32()?;
        if version != CHECKPOINT_VERSION {
            return Err(corrupt(format!("format version {version}, this build reads {CHECKPOINT_VERSION}")));
        }
        let camera = r.camera()?;
        let map_camera = r.camera()?;
        let expected = camera.scaled(config.mapping_scale);
        if (expected.width, expected.height) != (map_camera.width, map_camera.height) {
            return Err(corrupt(format!(
                "mapped at {}x{}, the configuration maps at {}x{} (mapping_scale {})",
                map_camera.width, map_camera.height, expected.width, expected.height, config.mapping_scale
            )));
        }
        let iteration = r.u64()?;
        // The loaded map's version is one past the saved one's (found by fuzzing: u64::MAX
        // overflowed).
        let map_version = r.u64()?.checked_add(1).ok_or_else(|| corrupt("map version out of range"))?;
        let seed = r.u64()?;
        let initialised = r.u8()? != 0;
        let dims = [r.u32()?, r.u32()?, r.u32()?, r.u32()?];
        let mut mlp = Mlp::munet(config.munet.seed);
        if dims.map(|d| d as usize) != mlp.dims() {
            return Err(corrupt(format!("MUNet dims {dims:?}, expected {:?}", mlp.dims())));
        }
        let count = r.u32()? as usize;
        if count != mlp.parameter_count() {
            return Err(corrupt(format!("{count} MUNet parameters, expected {}", mlp.parameter_count())));
        }
        mlp.set_parameters(&r.finite_f32s(count, "MUNet parameters")?)?;
        let pixels = (map_camera.width * map_camera.height) as usize;
        let keyframe_count = r.u32()? as usize;
        let mut keyframes = Vec::with_capacity(keyframe_count.min(4096));
        for _ in 0..keyframe_count {
            keyframes.push(read_keyframe(&mut r, pixels, mlp.inputs())?);
        }
        let mut seen: Vec<u32> = keyframes.iter().map(|k: &MapKeyframe| k.index).collect();
        seen.sort_unstable();
        if seen.windows(2).any(|p| p[0] == p[1]) {
            return Err(corrupt("duplicate keyframe index"));
        }
        let gaussian_count = r.u64()?;
        let gaussian_count = usize::try_from(gaussian_count).map_err(|_| corrupt("Gaussian count too large"))?;
        let mut store = GaussianStore::default();
        for _ in 0..gaussian_count {
            // Finite, as everything else loaded: a NaN parameter renders NaN into every view
            // (found by fuzzing: fuzz/regressions/map_checkpoint/).
            let p = r.finite_f32s(GAUSSIAN_PARAMS, "Gaussian parameters")?;
            let mut params = [0.0f32; GAUSSIAN_PARAMS];
            params.copy_from_slice(&p);
            let anchor = r.u32()?;
            if anchor as usize >= keyframes.len() {
                return Err(corrupt(format!("Gaussian anchored to keyframe slot {anchor} of {}", keyframes.len())));
            }
            let born = r.u64()?;
            let mv = r.finite_f32s(2 * GAUSSIAN_PARAMS, "Gaussian Adam moments")?;
            let mut moments = Moments::default();
            moments.m.copy_from_slice(&mv[..GAUSSIAN_PARAMS]);
            moments.v.copy_from_slice(&mv[GAUSSIAN_PARAMS..]);
            moments.step = r.u32()?;
            let accum = r.f32()?;
            let grad_count = r.u32()?;
            store.extend(&[Gaussian::from_array(&params)], anchor, born);
            if let Some(m) = store.adam.moments.last_mut() {
                *m = moments;
            }
            if let (Some(a), Some(c)) = (store.grad_accum.last_mut(), store.grad_count.last_mut()) {
                *a = accum;
                *c = grad_count;
            }
        }
        let hash = r.hash;
        let mut trailer = [0u8; 8];
        r.inner.read_exact(&mut trailer).map_err(|e| corrupt(format!("missing checksum ({e})")))?;
        if u64::from_le_bytes(trailer) != hash {
            return Err(corrupt("checksum mismatch (the file is damaged)"));
        }
        let optimizer = AdamW::new(config.munet.optimizer, mlp.parameter_count())?;
        let store_len = store.len();
        let mut mapper = Mapper {
            camera,
            map_camera,
            rng: SplitMix64::new(seed),
            munet: MunetTrainer { mlp, optimizer },
            store,
            keyframes,
            iteration,
            version: map_version,
            initialised,
            stats: MapperStats { gaussians: store_len, peak_gaussians: store_len, ..MapperStats::default() },
            cap_warned: false,
            config,
            rasterizer,
        };
        for slot in 1..mapper.keyframes.len() {
            mapper.mark_free_space(slot, 0..slot);
        }
        Ok(mapper)
    }
}

fn corrupt_with_path(error: EngineError, path: &Path) -> EngineError {
    match error {
        EngineError::Dataset(m) => EngineError::Dataset(format!("{}: {m}", path.display())),
        other => other,
    }
}

fn read_keyframe<R: Read>(r: &mut Reading<R>, pixels: usize, channels: usize) -> Result<MapKeyframe, EngineError> {
    let index = r.u32()?;
    let timestamp_s = r.f64()?;
    let v: Vec<f64> = (0..7).map(|_| r.f64()).collect::<Result<_, _>>()?;
    if !timestamp_s.is_finite() || v.iter().any(|x| !x.is_finite()) {
        return Err(corrupt(format!("keyframe {index} pose or timestamp not finite")));
    }
    let rotation = UnitQuaternion::from_quaternion(Quaternion::new(v[3], v[4], v[5], v[6]));
    let camera_from_world = Isometry3::from_parts(Translation3::new(v[0], v[1], v[2]), rotation);
    let ab = r.finite_f32s(2, "exposure")?;
    let exposure_adam = ExposureAdam { m: [r.f64()?, r.f64()?], v: [r.f64()?, r.f64()?], step: r.u32()? };
    let color = r.finite_f32s(3 * pixels, "keyframe colour")?;
    let depth = match r.u8()? {
        0 => None,
        _ => Some(r.finite_f32s(pixels, "keyframe depth")?),
    };
    let features = match r.u8()? {
        0 => None,
        _ => {
            let (fw, fh, fc) = (r.u32()?, r.u32()?, r.u32()?);
            if fw == 0 || fh == 0 || fw > MAX_FEATURE_SIDE || fh > MAX_FEATURE_SIDE || fc > MAX_FEATURE_CHANNELS {
                return Err(corrupt(format!("keyframe {index} feature map {fw}x{fh}x{fc}")));
            }
            if fc as usize != channels {
                return Err(corrupt(format!("keyframe {index} features have {fc} channels, MUNet takes {channels}")));
            }
            let (fw, fh, fc) = (fw as usize, fh as usize, fc as usize);
            Some(FeatureMap::new(fw, fh, fc, r.finite_f32s(fw * fh * fc, "features")?))
        }
    };
    let confidence = match r.u8()? {
        0 => None,
        _ => {
            let cells = features
                .as_ref()
                .map(|f| f.width * f.height)
                .ok_or_else(|| corrupt(format!("keyframe {index} has a confidence map but no features")))?;
            Some(r.finite_f32s(cells, "confidence")?)
        }
    };
    Ok(MapKeyframe {
        index,
        timestamp_s,
        camera_from_world,
        color,
        depth,
        features,
        confidence,
        exposure: Exposure { a: ab[0], b: ab[1] },
        exposure_adam,
        last_u: None,
        moved: Vec::new(),
    }
    .with_free_space_marks_cleared())
}
