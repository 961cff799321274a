//! TUM RGB-D layout: `rgb.txt`, `depth.txt`, `groundtruth.txt`, timestamp association, and the
//! TUM trajectory format (`timestamp tx ty tz qx qy qz qw`).
//!
//! The Bonn RGB-D Dynamic dataset uses the same layout, so [`TumDataset`] reads both.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use super::calib::Calibration;
use crate::EngineError;

/// Depth PNG units per metre in TUM and Bonn datasets (16-bit values of 5000 mean 1 m).
pub const DEPTH_UNITS_PER_M: f64 = 5000.0;

/// Largest RGB–depth timestamp difference (seconds) accepted when pairing frames, as in TUM's
/// `associate.py`.
pub const MAX_RGB_DEPTH_DT_S: f64 = 0.02;

/// One pose of a trajectory: a timestamp in seconds and the camera-to-world transform.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryEntry {
    /// Timestamp, seconds (TUM files use Unix time with sub-millisecond digits).
    pub timestamp_s: f64,
    /// Pose of the camera in the world frame.
    pub world_from_camera: Isometry3<f64>,
}

/// Splits a TUM text file into `(line number, fields)` for its non-blank, non-comment lines.
fn data_lines(text: &str) -> impl Iterator<Item = (usize, Vec<&str>)> {
    text.lines().enumerate().filter_map(|(i, line)| {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') { None } else { Some((i + 1, line.split_whitespace().collect())) }
    })
}

fn parse_number(field: &str, what: &str, source: &str, line: usize) -> Result<f64, EngineError> {
    let value: f64 = field
        .parse()
        .map_err(|_| EngineError::Dataset(format!("{source}:{line}: {what} {field:?} is not a number")))?;
    if !value.is_finite() {
        return Err(EngineError::Dataset(format!("{source}:{line}: {what} is {value}, must be finite")));
    }
    Ok(value)
}

fn read_text(path: &Path) -> Result<String, EngineError> {
    std::fs::read_to_string(path).map_err(|e| EngineError::io(path, e))
}

/// Parses TUM trajectory text; `source` names it in error messages (usually the file path).
///
/// Each data line is `timestamp tx ty tz qx qy qz qw`; `#` comments and blank lines are skipped.
/// Quaternions are normalised; a zero or non-finite one is an error.
pub fn parse_trajectory(text: &str, source: &str) -> Result<Vec<TrajectoryEntry>, EngineError> {
    let mut entries = Vec::new();
    for (line, fields) in data_lines(text) {
        if fields.len() != 8 {
            return Err(EngineError::Dataset(format!(
                "{source}:{line}: expected 8 fields `timestamp tx ty tz qx qy qz qw`, got {}",
                fields.len()
            )));
        }
        const NAMES: [&str; 8] = ["timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw"];
        let mut v = [0.0; 8];
        for (k, field) in fields.iter().enumerate() {
            v[k] = parse_number(field, NAMES[k], source, line)?;
        }
        let q = Quaternion::new(v[7], v[4], v[5], v[6]);
        let norm = q.norm();
        if norm < 1e-6 {
            return Err(EngineError::Dataset(format!("{source}:{line}: quaternion has norm {norm}, cannot normalise")));
        }
        entries.push(TrajectoryEntry {
            timestamp_s: v[0],
            world_from_camera: Isometry3::from_parts(
                Translation3::new(v[1], v[2], v[3]),
                UnitQuaternion::from_quaternion(q),
            ),
        });
    }
    Ok(entries)
}

/// Reads a TUM trajectory file (`timestamp tx ty tz qx qy qz qw` per line).
pub fn read_trajectory(path: impl AsRef<Path>) -> Result<Vec<TrajectoryEntry>, EngineError> {
    let path = path.as_ref();
    parse_trajectory(&read_text(path)?, &path.display().to_string())
}

/// Formats a trajectory in TUM format with a header comment: timestamps with 6 decimals
/// (microseconds, as TUM's files), translations and quaternions with 9.
pub fn format_trajectory(entries: &[TrajectoryEntry]) -> String {
    let mut out = String::with_capacity(32 + entries.len() * 100);
    out.push_str("# timestamp tx ty tz qx qy qz qw\n");
    for e in entries {
        let t = e.world_from_camera.translation.vector;
        let q = e.world_from_camera.rotation.quaternion();
        // Writing to a String cannot fail.
        let _ = writeln!(
            out,
            "{:.6} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}",
            e.timestamp_s, t.x, t.y, t.z, q.i, q.j, q.k, q.w
        );
    }
    out
}

/// Writes a trajectory file in TUM format (see [`format_trajectory`]).
pub fn write_trajectory(path: impl AsRef<Path>, entries: &[TrajectoryEntry]) -> Result<(), EngineError> {
    let path = path.as_ref();
    std::fs::write(path, format_trajectory(entries)).map_err(|e| EngineError::io(path, e))
}

/// One `timestamp path` line of `rgb.txt` or `depth.txt`.
#[derive(Debug, Clone, PartialEq)]
pub struct ListEntry {
    /// Timestamp, seconds.
    pub timestamp_s: f64,
    /// The path as written in the file (relative to the dataset root).
    pub path: String,
}

/// Parses a TUM file list (`rgb.txt`, `depth.txt`): `timestamp path` per line.
pub fn parse_file_list(text: &str, source: &str) -> Result<Vec<ListEntry>, EngineError> {
    data_lines(text)
        .map(|(line, fields)| {
            if fields.len() < 2 {
                return Err(EngineError::Dataset(format!(
                    "{source}:{line}: expected `timestamp path`, got {} field(s)",
                    fields.len()
                )));
            }
            Ok(ListEntry {
                timestamp_s: parse_number(fields[0], "timestamp", source, line)?,
                path: fields[1].to_owned(),
            })
        })
        .collect()
}

/// Pairs two timestamp lists one-to-one as TUM's `associate.py` does: every pair closer than
/// `max_dt_s` is a candidate, candidates are taken greedily by increasing time difference (ties by
/// first then second timestamp), each entry is used at most once. Returns `(first, second)` index
/// pairs sorted by the first index.
pub fn associate_greedy(first_s: &[f64], second_s: &[f64], max_dt_s: f64) -> Vec<(usize, usize)> {
    let mut candidates: Vec<(f64, usize, usize)> = Vec::new();
    // Both lists are sorted in practice, so a window scan keeps this near-linear; the sort of
    // candidates below does not rely on it.
    let mut order: Vec<usize> = (0..second_s.len()).collect();
    order.sort_by(|&a, &b| second_s[a].total_cmp(&second_s[b]));
    let sorted: Vec<f64> = order.iter().map(|&k| second_s[k]).collect();
    for (i, &a) in first_s.iter().enumerate() {
        let start = sorted.partition_point(|&b| b <= a - max_dt_s);
        for (k, &b) in sorted.iter().enumerate().skip(start) {
            if b >= a + max_dt_s {
                break;
            }
            let dt = (a - b).abs();
            if dt < max_dt_s {
                candidates.push((dt, i, order[k]));
            }
        }
    }
    candidates.sort_by(|x, y| {
        x.0.total_cmp(&y.0).then(first_s[x.1].total_cmp(&first_s[y.1])).then(second_s[x.2].total_cmp(&second_s[y.2]))
    });
    let mut used_first = vec![false; first_s.len()];
    let mut used_second = vec![false; second_s.len()];
    let mut pairs = Vec::new();
    for (_, i, j) in candidates {
        if !used_first[i] && !used_second[j] {
            used_first[i] = true;
            used_second[j] = true;
            pairs.push((i, j));
        }
    }
    pairs.sort_unstable();
    pairs
}

/// One RGB frame of a dataset with its paired depth image, if any.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetFrame {
    /// Timestamp of the colour image, seconds.
    pub timestamp_s: f64,
    /// Absolute path of the colour image.
    pub rgb_path: PathBuf,
    /// Absolute path of the paired depth image; `None` when no depth is close enough in time or
    /// the dataset has none.
    pub depth_path: Option<PathBuf>,
    /// Timestamp of the paired depth image, seconds.
    pub depth_timestamp_s: Option<f64>,
}

/// A TUM RGB-D or Bonn dataset folder.
#[derive(Debug, Clone, PartialEq)]
pub struct TumDataset {
    /// The dataset folder, absolute.
    pub root: PathBuf,
    /// Every colour frame in time order.
    pub frames: Vec<DatasetFrame>,
    /// `groundtruth.txt`, when present.
    pub groundtruth: Option<Vec<TrajectoryEntry>>,
    /// `calib.txt`, when present.
    pub calibration: Option<Calibration>,
}

impl TumDataset {
    /// Opens a dataset folder.
    ///
    /// Frames come from `associations.txt` (`t_rgb rgb_path t_depth depth_path`) when it exists;
    /// otherwise from `rgb.txt`, each paired with the `depth.txt` entry chosen by
    /// [`associate_greedy`] within [`MAX_RGB_DEPTH_DT_S`] (frames left unpaired keep
    /// `depth_path: None`, and without `depth.txt` every frame has none). `groundtruth.txt` and
    /// `calib.txt` are read when present. Image files are not opened here.
    pub fn open(root: &Path) -> Result<TumDataset, EngineError> {
        let root = std::path::absolute(root).map_err(|e| EngineError::io(root, e))?;
        if !root.is_dir() {
            return Err(EngineError::Dataset(format!("{} is not a directory", root.display())));
        }
        let associations = root.join("associations.txt");
        let mut frames = if associations.is_file() {
            Self::frames_from_associations(&root, &associations)?
        } else {
            Self::frames_from_lists(&root)?
        };
        frames.sort_by(|a, b| a.timestamp_s.total_cmp(&b.timestamp_s));

        let gt_path = root.join("groundtruth.txt");
        let groundtruth = if gt_path.is_file() { Some(read_trajectory(&gt_path)?) } else { None };
        let calib_path = root.join("calib.txt");
        let calibration = if calib_path.is_file() { Some(Calibration::read(&calib_path)?) } else { None };
        Ok(TumDataset { root, frames, groundtruth, calibration })
    }

    fn frames_from_associations(root: &Path, path: &Path) -> Result<Vec<DatasetFrame>, EngineError> {
        let source = path.display().to_string();
        data_lines(&read_text(path)?)
            .map(|(line, fields)| {
                if fields.len() < 4 {
                    return Err(EngineError::Dataset(format!(
                        "{source}:{line}: expected `t_rgb rgb_path t_depth depth_path`, got {} field(s)",
                        fields.len()
                    )));
                }
                Ok(DatasetFrame {
                    timestamp_s: parse_number(fields[0], "rgb timestamp", &source, line)?,
                    rgb_path: root.join(fields[1]),
                    depth_timestamp_s: Some(parse_number(fields[2], "depth timestamp", &source, line)?),
                    depth_path: Some(root.join(fields[3])),
                })
            })
            .collect()
    }

    fn frames_from_lists(root: &Path) -> Result<Vec<DatasetFrame>, EngineError> {
        let rgb_path = root.join("rgb.txt");
        if !rgb_path.is_file() {
            return Err(EngineError::Dataset(format!(
                "{} has neither associations.txt nor rgb.txt: not a TUM/Bonn dataset",
                root.display()
            )));
        }
        let rgb = parse_file_list(&read_text(&rgb_path)?, &rgb_path.display().to_string())?;
        let depth_path = root.join("depth.txt");
        let depth = if depth_path.is_file() {
            parse_file_list(&read_text(&depth_path)?, &depth_path.display().to_string())?
        } else {
            Vec::new()
        };
        let rgb_s: Vec<f64> = rgb.iter().map(|e| e.timestamp_s).collect();
        let depth_s: Vec<f64> = depth.iter().map(|e| e.timestamp_s).collect();
        let mut depth_of = vec![None; rgb.len()];
        for (i, j) in associate_greedy(&rgb_s, &depth_s, MAX_RGB_DEPTH_DT_S) {
            depth_of[i] = Some(j);
        }
        Ok(rgb
            .iter()
            .zip(depth_of)
            .map(|(entry, j)| DatasetFrame {
                timestamp_s: entry.timestamp_s,
                rgb_path: root.join(&entry.path),
                depth_path: j.map(|j| root.join(&depth[j].path)),
                depth_timestamp_s: j.map(|j| depth[j].timestamp_s),
            })
            .collect())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use std::fs;

    fn write(dir: &Path, name: &str, text: &str) {
        fs::write(dir.join(name), text).unwrap();
    }

    #[test]
    fn trajectory_write_read_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let entries: Vec<TrajectoryEntry> = (0..50)
            .map(|i| {
                let k = f64::from(i);
                TrajectoryEntry {
                    timestamp_s: 1305031453.359684 + k / 30.0,
                    world_from_camera: Isometry3::new(
                        Vector3::new(0.1 * k, -0.02 * k * k, 1.5 - 0.3 * k.sin()),
                        Vector3::new(0.01 * k, 0.5 * (0.1 * k).cos(), -0.03 * k),
                    ),
                }
            })
            .collect();
        let path = dir.path().join("traj.txt");
        write_trajectory(&path, &entries).unwrap();
        let back = read_trajectory(&path).unwrap();
        assert_eq!(back.len(), entries.len());
        for (a, b) in entries.iter().zip(&back) {
            assert!((a.timestamp_s - b.timestamp_s).abs() <= 5e-7);
            let dt = (a.world_from_camera.translation.vector - b.world_from_camera.translation.vector).norm();
            assert!(dt < 1e-8);
            assert!(a.world_from_camera.rotation.angle_to(&b.world_from_camera.rotation) < 1e-8);
        }
        assert!(fs::read_to_string(&path).unwrap().starts_with("# timestamp tx ty tz qx qy qz qw\n1305031453.359684 "));
    }

    #[test]
    fn parse_skips_comments_and_blank_lines_and_normalises() {
        let text = "# header\n\n  1.5 1 2 3 0 0 0 2\n# mid\n2.0 0 0 0 0 0 1 0\n";
        let t = parse_trajectory(text, "mem").unwrap();
        assert_eq!(t.len(), 2);
        assert_eq!(t[0].timestamp_s, 1.5);
        assert_eq!(t[0].world_from_camera.translation.vector, Vector3::new(1.0, 2.0, 3.0));
        assert!(t[0].world_from_camera.rotation.angle() < 1e-15);
        assert!((t[1].world_from_camera.rotation.angle() - std::f64::consts::PI).abs() < 1e-12);
    }

    #[test]
    fn malformed_trajectory_lines_name_the_line() {
        let err = |text: &str| parse_trajectory(text, "traj.txt").unwrap_err().to_string();
        let e = err("# c\n1 0 0 0 0 0 0 1\n2 0 0 0 0 0 1\n");
        assert!(e.contains("traj.txt:3") && e.contains("expected 8 fields"), "{e}");
        let e = err("1 0 0 x 0 0 0 1\n");
        assert!(e.contains("traj.txt:1") && e.contains("tz"), "{e}");
        let e = err("1 0 0 0 0 0 0 0\n");
        assert!(e.contains("norm"), "{e}");
        let e = err("nan 0 0 0 0 0 0 1\n");
        assert!(e.contains("finite"), "{e}");
        let missing = read_trajectory("/nonexistent/dir/traj.txt").unwrap_err();
        assert!(matches!(missing, EngineError::Io { .. }));
    }

    #[test]
    fn greedy_association_is_one_to_one_by_smallest_difference() {
        // Depth 0 is 5 ms from rgb 0 and 3 ms from rgb 1: rgb 1 wins it, and rgb 0 falls back to
        // depth 1, 15 ms away. Nearest-neighbour matching would give both rgb frames depth 0.
        let rgb = [1.000, 1.008, 1.100];
        let depth = [1.005, 0.985, 1.2];
        assert_eq!(associate_greedy(&rgb, &depth, 0.02), vec![(0, 1), (1, 0)]);
        // The bound is strict, as in associate.py.
        assert_eq!(associate_greedy(&[0.0], &[0.5], 0.5), vec![]);
        assert_eq!(associate_greedy(&[], &[1.0], 0.02), vec![]);
    }

    #[test]
    fn dataset_without_associations_pairs_rgb_and_depth() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        write(
            root,
            "rgb.txt",
            "# color images\n10.000 rgb/a.png\n10.033 rgb/b.png\n10.066 rgb/c.png\n10.500 rgb/d.png\n",
        );
        write(root, "depth.txt", "# depth\n10.010 depth/a.png\n10.040 depth/b.png\n10.060 depth/c.png\n");
        let ds = TumDataset::open(root).unwrap();
        assert_eq!(ds.frames.len(), 4);
        assert!(ds.groundtruth.is_none() && ds.calibration.is_none());
        let depth: Vec<_> = ds.frames.iter().map(|f| f.depth_timestamp_s).collect();
        assert_eq!(depth, vec![Some(10.010), Some(10.040), Some(10.060), None]);
        assert_eq!(ds.frames[1].rgb_path, root.join("rgb/b.png"));
        assert!(ds.frames[1].rgb_path.is_absolute());
        assert_eq!(ds.frames[2].depth_path.as_deref(), Some(root.join("depth/c.png").as_path()));
        assert_eq!(ds.frames[3].depth_path, None);
    }

    #[test]
    fn dataset_prefers_associations_and_reads_gt_and_calibration() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        write(root, "rgb.txt", "1.0 rgb/x.png\n");
        write(root, "associations.txt", "2.0 rgb/b.png 2.01 depth/b.png\n1.0 rgb/a.png 1.02 depth/a.png\n");
        write(root, "groundtruth.txt", "# gt\n1.0 0 0 0 0 0 0 1\n");
        write(root, "calib.txt", "500 501 320 240\n");
        let ds = TumDataset::open(root).unwrap();
        let names: Vec<_> = ds.frames.iter().map(|f| f.rgb_path.file_name().unwrap().to_owned()).collect();
        assert_eq!(names, vec!["a.png", "b.png"]);
        assert_eq!(ds.frames[0].depth_timestamp_s, Some(1.02));
        assert_eq!(ds.groundtruth.unwrap().len(), 1);
        assert_eq!(ds.calibration.unwrap().fx, 500.0);
    }

    #[test]
    fn dataset_errors_are_clear() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let e = TumDataset::open(root).unwrap_err().to_string();
        assert!(e.contains("neither associations.txt nor rgb.txt"), "{e}");
        write(root, "rgb.txt", "1.0 rgb/a.png\n2.0\n");
        let e = TumDataset::open(root).unwrap_err().to_string();
        assert!(e.contains("rgb.txt:2"), "{e}");
        write(root, "rgb.txt", "1.0 rgb/a.png\n");
        write(root, "associations.txt", "1.0 rgb/a.png 1.01\n");
        let e = TumDataset::open(root).unwrap_err().to_string();
        assert!(e.contains("associations.txt:1"), "{e}");
        let e = TumDataset::open(&root.join("missing")).unwrap_err().to_string();
        assert!(e.contains("not a directory"), "{e}");
    }

    #[test]
    fn reads_the_tum_fr1_desk_fixture() {
        let root = super::super::fixtures::tum_fr1_desk_9()
            .expect("fixture tum_fr1_desk_9 missing: set SCOUT_TUM_FIXTURE or clone ../shared next to the repo");
        let ds = TumDataset::open(&root).unwrap();
        assert_eq!(ds.frames.len(), 9);
        let first = &ds.frames[0];
        assert_eq!(first.timestamp_s, 1305031453.359684);
        assert_eq!(first.depth_timestamp_s, Some(1305031453.374112));
        assert!(first.rgb_path.is_file(), "{}", first.rgb_path.display());
        assert!(first.depth_path.as_ref().unwrap().is_file());
        assert!(ds.frames.windows(2).all(|w| w[0].timestamp_s < w[1].timestamp_s));
        let gt = ds.groundtruth.as_ref().unwrap();
        assert_eq!(gt.len(), 2335);
        assert_eq!(gt[0].timestamp_s, 1305031449.7996);
        assert_eq!(gt[0].world_from_camera.translation.vector, Vector3::new(1.2334, -0.0113, 1.6941));
        let calib = ds.calibration.unwrap();
        assert_eq!(calib, Calibration::preset("tum-fr1").unwrap());
        let camera = calib.camera(640, 480).unwrap();
        assert_eq!((camera.fx, camera.cy), (517.3, 255.3));

        // Without associations.txt the greedy pairing reproduces the shipped associations.
        let copy = tempfile::tempdir().unwrap();
        for name in ["rgb.txt", "depth.txt"] {
            fs::copy(root.join(name), copy.path().join(name)).unwrap();
        }
        let paired = TumDataset::open(copy.path()).unwrap();
        let shipped: Vec<_> = ds.frames.iter().map(|f| (f.timestamp_s, f.depth_timestamp_s)).collect();
        let ours: Vec<_> = paired.frames.iter().map(|f| (f.timestamp_s, f.depth_timestamp_s)).collect();
        assert_eq!(ours, shipped);
    }
}
