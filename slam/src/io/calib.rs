//! Camera calibration of a dataset: `calib.txt` (`fx fy cx cy [k1 k2 p1 p2 [k3]]`) and named
//! presets for the TUM RGB-D and Bonn sequences.

use std::path::Path;

use crate::EngineError;
use crate::geom::{Distortion, PinholeCamera};

/// Intrinsics and distortion of a dataset's colour camera, independent of image size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Distortion of the raw images; `None` when the images are rectified.
    pub distortion: Option<Distortion>,
}

impl Calibration {
    /// The names [`Calibration::preset`] accepts.
    pub const PRESET_NAMES: &'static [&'static str] = &["tum-fr1", "tum-fr2", "tum-fr3", "bonn"];

    /// A published calibration by name: `tum-fr1`, `tum-fr2`, `tum-fr3` (TUM RGB-D, from the
    /// dataset's camera calibration page; fr3 images are already undistorted) or `bonn` (Bonn
    /// RGB-D Dynamic). Case-insensitive; `_` may stand for `-`.
    pub fn preset(name: &str) -> Option<Calibration> {
        let name = name.trim().to_ascii_lowercase().replace('_', "-");
        let (fx, fy, cx, cy, d) = match name.as_str() {
            "tum-fr1" => (517.3, 516.5, 318.6, 255.3, Some([0.2624, -0.9531, -0.0054, 0.0026, 1.1633])),
            "tum-fr2" => (520.9, 521.0, 325.1, 249.7, Some([0.2312, -0.7849, -0.0033, -0.0001, 0.9172])),
            "tum-fr3" => (535.4, 539.2, 320.1, 247.6, None),
            "bonn" => {
                (542.822841, 542.576870, 315.593520, 237.756098, Some([0.039903, -0.099343, -0.000730, -0.000144, 0.0]))
            }
            _ => return None,
        };
        let distortion = d.map(|[k1, k2, p1, p2, k3]| Distortion { k1, k2, p1, p2, k3 });
        Some(Calibration { fx, fy, cx, cy, distortion })
    }

    /// The preset that matches a dataset folder's name, e.g. `rgbd_dataset_freiburg1_desk` →
    /// `tum-fr1`, `rgbd_bonn_balloon` → `bonn`; `None` when the name says nothing.
    pub fn preset_name_for(dataset_name: &str) -> Option<&'static str> {
        let name = dataset_name.to_ascii_lowercase();
        if name.contains("freiburg1") || name.contains("fr1") {
            Some("tum-fr1")
        } else if name.contains("freiburg2") || name.contains("fr2") {
            Some("tum-fr2")
        } else if name.contains("freiburg3") || name.contains("fr3") {
            Some("tum-fr3")
        } else if name.contains("bonn") {
            Some("bonn")
        } else {
            None
        }
    }

    /// Parses `calib.txt` text: one data line `fx fy cx cy`, optionally followed by `k1 k2 p1 p2`
    /// and `k3` (OpenCV order; a missing k3 is 0). `#` comments and blank lines are skipped.
    /// All-zero distortion is stored as `None`. `source` names the text in errors.
    pub fn parse(text: &str, source: &str) -> Result<Calibration, EngineError> {
        let mut lines = text
            .lines()
            .enumerate()
            .map(|(i, l)| (i + 1, l.trim()))
            .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
        let Some((line, data)) = lines.next() else {
            return Err(EngineError::Dataset(format!("{source}: no calibration line found")));
        };
        if let Some((extra, _)) = lines.next() {
            return Err(EngineError::Dataset(format!(
                "{source}:{extra}: expected a single calibration line `fx fy cx cy [k1 k2 p1 p2 [k3]]`"
            )));
        }
        let values = data
            .split_whitespace()
            .map(|f| {
                f.parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| EngineError::Dataset(format!("{source}:{line}: {f:?} is not a finite number")))
            })
            .collect::<Result<Vec<f64>, _>>()?;
        let distortion = match values.len() {
            4 => None,
            8 => Some(Distortion { k1: values[4], k2: values[5], p1: values[6], p2: values[7], k3: 0.0 }),
            9 => Some(Distortion { k1: values[4], k2: values[5], p1: values[6], p2: values[7], k3: values[8] }),
            n => {
                return Err(EngineError::Dataset(format!(
                    "{source}:{line}: expected 4, 8 or 9 numbers `fx fy cx cy [k1 k2 p1 p2 [k3]]`, got {n}"
                )));
            }
        };
        let calibration = Calibration {
            fx: values[0],
            fy: values[1],
            cx: values[2],
            cy: values[3],
            distortion: distortion.filter(|d| !d.is_zero()),
        };
        if calibration.fx <= 0.0 || calibration.fy <= 0.0 {
            return Err(EngineError::Dataset(format!("{source}:{line}: focal lengths must be positive")));
        }
        Ok(calibration)
    }

    /// Reads a `calib.txt` file (see [`Calibration::parse`]).
    pub fn read(path: &Path) -> Result<Calibration, EngineError> {
        let text = std::fs::read_to_string(path).map_err(|e| EngineError::io(path, e))?;
        Self::parse(&text, &path.display().to_string())
    }

    /// The camera for images of `width` × `height` pixels, validated.
    pub fn camera(&self, width: u32, height: u32) -> Result<PinholeCamera, EngineError> {
        let camera = PinholeCamera {
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
            width,
            height,
            distortion: self.distortion,
        };
        camera.validate()?;
        Ok(camera)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_name_resolves() {
        for name in Calibration::PRESET_NAMES {
            let c = Calibration::preset(name).unwrap();
            c.camera(640, 480).unwrap();
        }
        assert_eq!(Calibration::preset("TUM_FR3").unwrap().distortion, None);
        assert_eq!(Calibration::preset("bonn").unwrap().distortion.unwrap().k1, 0.039903);
        assert_eq!(Calibration::preset("tum-fr2").unwrap().fx, 520.9);
        assert!(Calibration::preset("kitti").is_none());
    }

    #[test]
    fn preset_names_from_dataset_folders() {
        assert_eq!(Calibration::preset_name_for("rgbd_dataset_freiburg1_desk"), Some("tum-fr1"));
        assert_eq!(Calibration::preset_name_for("rgbd_dataset_freiburg3_walking_xyz"), Some("tum-fr3"));
        assert_eq!(Calibration::preset_name_for("rgbd_bonn_balloon"), Some("bonn"));
        assert_eq!(Calibration::preset_name_for("tum_fr1_desk_9"), Some("tum-fr1"));
        assert_eq!(Calibration::preset_name_for("my_room"), None);
    }

    #[test]
    fn parses_the_accepted_forms() {
        let c =
            Calibration::parse("# fx fy cx cy\n517.3 516.5 318.6 255.3 0.2624 -0.9531 -0.0054 0.0026 1.1633\n", "c")
                .unwrap();
        assert_eq!(c, Calibration::preset("tum-fr1").unwrap());
        let c = Calibration::parse("500 500 320 240", "c").unwrap();
        assert_eq!(c.distortion, None);
        let c = Calibration::parse("500 500 320 240 0.1 0 0 0", "c").unwrap();
        assert_eq!(c.distortion.unwrap().k3, 0.0);
        let c = Calibration::parse("500 500 320 240 0 0 0 0 0", "c").unwrap();
        assert_eq!(c.distortion, None);
    }

    #[test]
    fn rejects_malformed_calibration() {
        let err = |t: &str| Calibration::parse(t, "calib.txt").unwrap_err().to_string();
        assert!(err("").contains("no calibration line"));
        assert!(err("500 500 320").contains("got 3"));
        assert!(err("# c\n500 500 x 240").contains("calib.txt:2"));
        assert!(err("500 500 320 240\n1 2 3 4").contains("calib.txt:2"));
        assert!(err("-500 500 320 240").contains("positive"));
        assert!(err("500 inf 320 240").contains("finite"));
        let c = Calibration::parse("500 500 320 240", "c").unwrap();
        assert!(matches!(c.camera(0, 480), Err(EngineError::InvalidCamera(_))));
    }
}
