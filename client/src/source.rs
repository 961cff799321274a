//! Frame sources the client streams or runs: TUM/Bonn dataset folders and generated scenes.
//!
//! A source hands out frames already encoded for the wire, so the offline runner and the
//! gRPC client decode them through the same engine code the server uses.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use scout_proto::v1;
use scout_slam::geom::PinholeCamera;
use scout_slam::image::{ColorEncoding, DepthEncoding, decode_color, decode_depth};
use scout_slam::io::TrajectoryEntry;
use scout_slam::io::calib::Calibration;
use scout_slam::io::tum::TumDataset;
use scout_slam::pipeline::InputFrame;
use scout_synth::{SynthConfig, Synthesizer};

/// One frame, encoded as it goes on the wire.
#[derive(Debug, Clone)]
pub struct EncodedFrame {
    /// Capture time, seconds.
    pub timestamp_s: f64,
    /// Colour bytes.
    pub color: Vec<u8>,
    /// How `color` is encoded.
    pub color_encoding: ColorEncoding,
    /// Depth bytes, when the source has depth for this frame.
    pub depth: Option<Vec<u8>>,
    /// How `depth` is encoded.
    pub depth_encoding: DepthEncoding,
}

impl EncodedFrame {
    /// The proto frame with sequence number `sequence`.
    pub fn to_proto(&self, sequence: u64) -> v1::Frame {
        v1::Frame {
            sequence,
            timestamp_s: self.timestamp_s,
            color: self.color.clone(),
            color_encoding: match self.color_encoding {
                ColorEncoding::Png => v1::ColorEncoding::Png,
                ColorEncoding::Jpeg => v1::ColorEncoding::Jpeg,
                ColorEncoding::RawRgb8 => v1::ColorEncoding::RawRgb8,
            } as i32,
            depth: self.depth.clone().unwrap_or_default(),
            depth_encoding: match self.depth_encoding {
                DepthEncoding::Png16 => v1::DepthEncoding::Png16,
                DepthEncoding::RawU16 => v1::DepthEncoding::RawU16,
            } as i32,
        }
    }

    /// Decodes the frame for the engine, as the server would.
    pub fn decode(&self, sequence: u64, camera: &PinholeCamera, depth_scale: f64) -> anyhow::Result<InputFrame> {
        let color = decode_color(&self.color, self.color_encoding, camera.width, camera.height)?;
        let depth = match &self.depth {
            Some(bytes) => Some(decode_depth(bytes, self.depth_encoding, camera.width, camera.height, depth_scale)?),
            None => None,
        };
        Ok(InputFrame { sequence, timestamp_s: self.timestamp_s, color, depth })
    }
}

/// Something that yields a camera and a sequence of frames.
pub trait FrameSource: Send + Sync {
    /// A short name for logs and session labels.
    fn name(&self) -> String;
    /// The camera of every frame.
    fn camera(&self) -> PinholeCamera;
    /// Raw depth units per metre.
    fn depth_scale(&self) -> f64;
    /// Number of frames.
    fn len(&self) -> usize;
    /// True when there are no frames.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Frame `index`, encoded.
    fn frame(&self, index: usize) -> anyhow::Result<EncodedFrame>;
    /// Ground truth, when the source has it.
    fn ground_truth(&self) -> Option<Vec<TrajectoryEntry>>;
}

/// How to find a dataset's intrinsics.
#[derive(Debug, Clone, Default)]
pub struct CameraChoice {
    /// A named preset (`tum-fr1`, `tum-fr2`, `tum-fr3`, `bonn`).
    pub preset: Option<String>,
    /// Explicit `fx fy cx cy`.
    pub intrinsics: Option<[f64; 4]>,
    /// Drop distortion even if the calibration has it.
    pub ignore_distortion: bool,
}

/// A TUM RGB-D or Bonn dataset folder.
pub struct TumSource {
    dataset: TumDataset,
    camera: PinholeCamera,
    depth_scale: f64,
}

impl TumSource {
    /// Opens `root`. Intrinsics come from, in order: `choice.intrinsics`, `choice.preset`,
    /// the folder's `calib.txt`, or a preset recognised from the folder name.
    pub fn open(root: &Path, choice: &CameraChoice, depth_scale: f64) -> anyhow::Result<Self> {
        let dataset = TumDataset::open(root).with_context(|| format!("cannot open dataset {}", root.display()))?;
        let first = dataset.frames.first().with_context(|| format!("dataset {} has no frames", root.display()))?;
        let (width, height) = image::image_dimensions(&first.rgb_path)
            .with_context(|| format!("cannot read image size of {}", first.rgb_path.display()))?;
        let calibration = if let Some([fx, fy, cx, cy]) = choice.intrinsics {
            Calibration { fx, fy, cx, cy, distortion: None }
        } else if let Some(name) = &choice.preset {
            Calibration::preset(name).with_context(|| {
                format!("unknown camera preset {name:?}; known: {}", Calibration::PRESET_NAMES.join(", "))
            })?
        } else if let Some(calibration) = dataset.calibration {
            calibration
        } else {
            let folder = root.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            let name = Calibration::preset_name_for(&folder).with_context(|| {
                format!(
                    "no intrinsics for {}: add a calib.txt (`fx fy cx cy [k1 k2 p1 p2 k3]`), or pass \
                     --camera {} or --fx --fy --cx --cy",
                    root.display(),
                    Calibration::PRESET_NAMES.join("|")
                )
            })?;
            Calibration::preset(name).with_context(|| format!("preset {name} is missing"))?
        };
        let mut camera = calibration.camera(width, height)?;
        if choice.ignore_distortion {
            camera.distortion = None;
        }
        if dataset.frames.iter().all(|f| f.depth_path.is_none()) {
            bail!("dataset {} has no depth images (depth.txt): Scout's RGB-D tracker needs depth", root.display());
        }
        Ok(Self { dataset, camera, depth_scale })
    }

    /// The dataset folder.
    pub fn root(&self) -> &Path {
        &self.dataset.root
    }

    /// The colour file of frame `index` (renders for evaluation are named like it).
    pub fn color_path(&self, index: usize) -> Option<PathBuf> {
        self.dataset.frames.get(index).map(|f| f.rgb_path.clone())
    }
}

fn read(path: &Path) -> anyhow::Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))
}

impl FrameSource for TumSource {
    fn name(&self) -> String {
        self.dataset.root.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "dataset".into())
    }

    fn camera(&self) -> PinholeCamera {
        self.camera
    }

    fn depth_scale(&self) -> f64 {
        self.depth_scale
    }

    fn len(&self) -> usize {
        self.dataset.frames.len()
    }

    fn frame(&self, index: usize) -> anyhow::Result<EncodedFrame> {
        let frame = self.dataset.frames.get(index).with_context(|| format!("no frame {index}"))?;
        let extension = frame.rgb_path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase());
        let color_encoding = match extension.as_deref() {
            Some("jpg" | "jpeg") => ColorEncoding::Jpeg,
            _ => ColorEncoding::Png,
        };
        let depth = frame.depth_path.as_deref().map(read).transpose()?;
        Ok(EncodedFrame {
            timestamp_s: frame.timestamp_s,
            color: read(&frame.rgb_path)?,
            color_encoding,
            depth,
            depth_encoding: DepthEncoding::Png16,
        })
    }

    fn ground_truth(&self) -> Option<Vec<TrajectoryEntry>> {
        self.dataset.groundtruth.clone()
    }
}

/// A generated scene (see `scout_synth`), rendered frame by frame on demand.
pub struct SynthSource {
    name: String,
    synth: Synthesizer,
}

impl SynthSource {
    /// A source for a named preset, optionally with another frame count.
    pub fn preset(name: &str, frames: Option<usize>) -> anyhow::Result<Self> {
        let mut config = SynthConfig::preset(name)
            .with_context(|| format!("unknown scene preset {name:?}; known: {}", scout_synth::PRESETS.join(", ")))?;
        if let Some(frames) = frames {
            config.frames = frames;
        }
        Self::new(name, config)
    }

    /// A source for any generator configuration.
    pub fn new(name: &str, config: SynthConfig) -> anyhow::Result<Self> {
        Ok(Self { name: name.to_string(), synth: Synthesizer::new(config)? })
    }

    /// The generator.
    pub fn synthesizer(&self) -> &Synthesizer {
        &self.synth
    }
}

impl FrameSource for SynthSource {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn camera(&self) -> PinholeCamera {
        self.synth.camera()
    }

    fn depth_scale(&self) -> f64 {
        scout_synth::DEPTH_SCALE
    }

    fn len(&self) -> usize {
        self.synth.len()
    }

    fn frame(&self, index: usize) -> anyhow::Result<EncodedFrame> {
        let frame = self.synth.frame(index);
        // Raw encodings: the frames never touch disk, so PNG compression would only cost time.
        let depth: Vec<u8> = frame
            .depth
            .data
            .iter()
            .flat_map(|d| ((d * scout_synth::DEPTH_SCALE as f32).round().clamp(0.0, 65535.0) as u16).to_le_bytes())
            .collect();
        Ok(EncodedFrame {
            timestamp_s: frame.timestamp_s,
            color: frame.color.data,
            color_encoding: ColorEncoding::RawRgb8,
            depth: Some(depth),
            depth_encoding: DepthEncoding::RawU16,
        })
    }

    fn ground_truth(&self) -> Option<Vec<TrajectoryEntry>> {
        Some(
            self.synth
                .ground_truth()
                .into_iter()
                .map(|(timestamp_s, world_from_camera)| TrajectoryEntry { timestamp_s, world_from_camera })
                .collect(),
        )
    }
}

/// Frames held in memory: a source encoded once up front, so benchmarks time only tracking
/// and transport, not file reads or scene rendering.
pub struct MemorySource {
    name: String,
    camera: PinholeCamera,
    depth_scale: f64,
    frames: Vec<EncodedFrame>,
    ground_truth: Option<Vec<TrajectoryEntry>>,
}

impl MemorySource {
    /// Reads every frame of `source` into memory.
    pub fn capture(source: &dyn FrameSource) -> anyhow::Result<Self> {
        let frames = (0..source.len()).map(|i| source.frame(i)).collect::<anyhow::Result<Vec<_>>>()?;
        Ok(Self {
            name: source.name(),
            camera: source.camera(),
            depth_scale: source.depth_scale(),
            frames,
            ground_truth: source.ground_truth(),
        })
    }
}

impl FrameSource for MemorySource {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn camera(&self) -> PinholeCamera {
        self.camera
    }

    fn depth_scale(&self) -> f64 {
        self.depth_scale
    }

    fn len(&self) -> usize {
        self.frames.len()
    }

    fn frame(&self, index: usize) -> anyhow::Result<EncodedFrame> {
        self.frames.get(index).cloned().with_context(|| format!("no frame {index}"))
    }

    fn ground_truth(&self) -> Option<Vec<TrajectoryEntry>> {
        self.ground_truth.clone()
    }
}
