//! Absolute trajectory error (ATE) exactly as `evo_ape tum GT EST [-a [-s]]` computes it:
//! evo's timestamp association, Umeyama alignment of the estimate onto the ground truth, and
//! statistics of the per-pose translation error.

use nalgebra::Point3;

use crate::EngineError;
use crate::geom::sim3::Sim3;
use crate::geom::umeyama::umeyama;
use crate::io::tum::TrajectoryEntry;

/// evo's default `--t_max_diff`: the largest timestamp difference (seconds) of an associated pair.
pub const DEFAULT_MAX_DT_S: f64 = 0.01;

/// How the estimate is aligned to the ground truth before the errors are measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Alignment {
    /// No alignment (evo without `-a`).
    None,
    /// Rigid Umeyama alignment (evo `-a`), for RGB-D runs with metric scale.
    Se3,
    /// Similarity Umeyama alignment (evo `-a -s`), for monocular runs with unknown scale.
    Sim3,
}

/// ATE statistics over the associated poses, in metres.
#[derive(Debug, Clone, PartialEq)]
pub struct AteResult {
    /// Root mean square of the translation errors.
    pub rmse_m: f64,
    /// Mean translation error.
    pub mean_m: f64,
    /// Median translation error (mean of the middle two for an even count, as NumPy).
    pub median_m: f64,
    /// Population standard deviation of the translation errors.
    pub std_m: f64,
    /// Smallest translation error.
    pub min_m: f64,
    /// Largest translation error.
    pub max_m: f64,
    /// Number of associated (ground truth, estimate) pose pairs the statistics are over.
    pub matched: usize,
    /// Scale of the alignment (1 unless [`Alignment::Sim3`]).
    pub scale: f64,
    /// The transform applied to the estimate's positions: `gt ≈ alignment · est`.
    pub alignment: Sim3,
}

/// evo's `matching_time_indices`: for each stamp of `short`, the index of the nearest stamp of
/// `long` within `max_dt_s` (inclusive), as `(short index, long index)` pairs. Several `short`
/// stamps may map to the same `long` stamp. On an exact tie the earlier `long` stamp wins.
fn matching_time_indices(short: &[f64], long: &[f64], max_dt_s: f64) -> Vec<(usize, usize)> {
    let mut pairs = Vec::new();
    if long.is_empty() {
        return pairs;
    }
    let sorted = long.windows(2).all(|w| w[1] - w[0] >= 0.0);
    if !sorted {
        // evo falls back to a linear search: argmin of |long - t| (first minimum), kept if <= max.
        for (i, &t) in short.iter().enumerate() {
            let mut best = 0;
            let mut best_diff = f64::INFINITY;
            for (j, &s) in long.iter().enumerate() {
                let d = (s - t).abs();
                if d < best_diff {
                    best_diff = d;
                    best = j;
                }
            }
            if best_diff <= max_dt_s {
                pairs.push((i, best));
            }
        }
        return pairs;
    }
    let first = long[0];
    let last = long[long.len() - 1];
    for (i, &t) in short.iter().enumerate() {
        // Same skip test and float expressions as evo, so boundary cases agree bit for bit.
        if t < first - max_dt_s || t > last + max_dt_s {
            continue;
        }
        // np.searchsorted(long, t, side="right"), clamped to the last index.
        let upper = long.partition_point(|&s| s <= t).min(long.len() - 1);
        let diff_ub = long[upper] - t;
        let diff_lb = if upper > 0 { t - long[upper - 1] } else { f64::INFINITY };
        if diff_ub <= max_dt_s && diff_ub < diff_lb {
            pairs.push((i, upper));
        } else if diff_lb <= max_dt_s && diff_lb <= diff_ub {
            pairs.push((i, upper - 1));
        }
    }
    pairs
}

/// Associates ground-truth and estimated poses by timestamp exactly as evo's
/// `associate_trajectories` (nearest-time method, no offset): the trajectory with fewer poses
/// (the estimate when both have the same count) is iterated, and each of its stamps is matched to
/// the nearest stamp of the other within `max_dt_s` inclusive. Returns `(gt index, est index)`
/// pairs in the order of the iterated trajectory. The match is not one-to-one: two stamps of the
/// shorter trajectory may share the same nearest stamp of the longer one.
pub fn associate(gt: &[TrajectoryEntry], est: &[TrajectoryEntry], max_dt_s: f64) -> Vec<(usize, usize)> {
    let gt_s: Vec<f64> = gt.iter().map(|e| e.timestamp_s).collect();
    let est_s: Vec<f64> = est.iter().map(|e| e.timestamp_s).collect();
    if est.len() > gt.len() {
        matching_time_indices(&gt_s, &est_s, max_dt_s)
    } else {
        matching_time_indices(&est_s, &gt_s, max_dt_s).into_iter().map(|(e, g)| (g, e)).collect()
    }
}

/// Absolute trajectory error of `est` against `gt`: [`associate`] with `max_dt_s`, align the
/// associated estimate positions onto the ground truth as `alignment` says (Umeyama on all
/// associated pairs), then statistics of `‖p_gt − aligned p_est‖`. Agrees with
/// `evo_ape tum GT EST` (no flag, `-a`, `-a -s`) APE translation-part statistics.
///
/// Errors: [`EngineError::InvalidInput`] for a negative or non-finite `max_dt_s` or when no
/// timestamps associate; [`EngineError::Numerical`] when alignment is impossible (fewer than 3
/// pairs, or all associated positions collinear).
pub fn absolute_trajectory_error(
    gt: &[TrajectoryEntry],
    est: &[TrajectoryEntry],
    alignment: Alignment,
    max_dt_s: f64,
) -> Result<AteResult, EngineError> {
    if !max_dt_s.is_finite() || max_dt_s < 0.0 {
        return Err(EngineError::InvalidInput(format!("max_dt_s is {max_dt_s}, must be finite and >= 0")));
    }
    let pairs = associate(gt, est, max_dt_s);
    if pairs.is_empty() {
        return Err(EngineError::InvalidInput(format!(
            "no timestamps of the estimate ({} poses) match the ground truth ({} poses) within {max_dt_s} s",
            est.len(),
            gt.len()
        )));
    }
    let position = |e: &TrajectoryEntry| Point3::from(e.world_from_camera.translation.vector);
    let gt_points: Vec<Point3<f64>> = pairs.iter().map(|&(g, _)| position(&gt[g])).collect();
    let est_points: Vec<Point3<f64>> = pairs.iter().map(|&(_, e)| position(&est[e])).collect();
    let transform = match alignment {
        Alignment::None => Sim3::identity(),
        Alignment::Se3 => umeyama(&est_points, &gt_points, false)?,
        Alignment::Sim3 => umeyama(&est_points, &gt_points, true)?,
    };
    let errors: Vec<f64> =
        gt_points.iter().zip(&est_points).map(|(g, e)| (g - transform.transform_point(e)).norm()).collect();
    let stats = Statistics::of(&errors);
    Ok(AteResult {
        rmse_m: stats.rmse,
        mean_m: stats.mean,
        median_m: stats.median,
        std_m: stats.std,
        min_m: stats.min,
        max_m: stats.max,
        matched: errors.len(),
        scale: transform.scale,
        alignment: transform,
    })
}

/// Summary statistics as evo (NumPy) computes them.
struct Statistics {
    rmse: f64,
    mean: f64,
    median: f64,
    std: f64,
    min: f64,
    max: f64,
}

impl Statistics {
    /// Statistics of a non-empty slice.
    fn of(values: &[f64]) -> Self {
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let rmse = (values.iter().map(|v| v * v).sum::<f64>() / n).sqrt();
        let std = (values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n).sqrt();
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        let mid = sorted.len() / 2;
        let median = if sorted.len().is_multiple_of(2) { 0.5 * (sorted[mid - 1] + sorted[mid]) } else { sorted[mid] };
        Self {
            rmse,
            mean,
            median,
            std,
            min: sorted.first().copied().unwrap_or(f64::NAN),
            max: sorted.last().copied().unwrap_or(f64::NAN),
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::io::tum::read_trajectory;
    use nalgebra::{Isometry3, UnitQuaternion, Vector3};
    use std::path::PathBuf;

    fn entries(stamps: &[f64]) -> Vec<TrajectoryEntry> {
        stamps
            .iter()
            .map(|&t| TrajectoryEntry { timestamp_s: t, world_from_camera: Isometry3::translation(t, 0.0, 0.0) })
            .collect()
    }

    #[test]
    fn association_iterates_the_shorter_trajectory() {
        let gt = entries(&[0.0, 0.1, 0.2, 0.3]);
        // The estimate is shorter: each estimate stamp takes its nearest gt stamp.
        let est = entries(&[0.004, 0.199, 0.5]);
        assert_eq!(associate(&gt, &est, 0.01), vec![(0, 0), (2, 1)]);
        // The estimate is longer: each gt stamp takes its nearest estimate stamp, so the
        // estimate at 0.004 loses to the one at 0.001.
        let est = entries(&[0.001, 0.004, 0.105, 0.199, 0.309, 0.9]);
        assert_eq!(associate(&gt, &est, 0.01), vec![(0, 0), (1, 2), (2, 3), (3, 4)]);
        // Equal lengths: the estimate is iterated and may reuse a gt stamp.
        let est = entries(&[0.0, 0.002, 0.2, 0.3]);
        assert_eq!(associate(&gt, &est, 0.01), vec![(0, 0), (0, 1), (2, 2), (3, 3)]);
    }

    #[test]
    fn association_bounds_and_ties_follow_evo() {
        let gt = entries(&[1.0, 2.0, 3.0]);
        // max_diff is inclusive; values chosen exactly representable.
        assert_eq!(associate(&gt, &entries(&[1.5, 2.25]), 0.25), vec![(1, 1)]);
        assert_eq!(associate(&gt, &entries(&[1.5, 2.25]), 0.5), vec![(0, 0), (1, 1)]);
        // On an exact tie (1.5 is 0.5 from both 1 and 2), the earlier stamp wins.
        assert_eq!(associate(&gt, &entries(&[1.5]), 0.5), vec![(0, 0)]);
        // Unsorted stamps use the linear search, first minimum wins.
        let unsorted = entries(&[3.0, 1.0, 2.0]);
        assert_eq!(associate(&unsorted, &entries(&[0.995, 2.004]), 0.01), vec![(1, 0), (2, 1)]);
        assert!(associate(&gt, &[], 0.01).is_empty());
        assert!(associate(&[], &gt, 0.01).is_empty());
    }

    #[test]
    fn aligned_ate_of_a_transformed_copy_is_zero() {
        let gt: Vec<_> = (0..60)
            .map(|i| {
                let t = f64::from(i) / 30.0;
                TrajectoryEntry {
                    timestamp_s: t,
                    world_from_camera: Isometry3::new(
                        Vector3::new(t.sin(), (2.0 * t).cos(), 0.3 * t),
                        Vector3::new(0.0, 0.1 * t, 0.0),
                    ),
                }
            })
            .collect();
        let sim = Sim3 {
            scale: 0.4,
            rotation: UnitQuaternion::from_euler_angles(0.3, -0.2, 1.0),
            translation: Vector3::new(1.0, 2.0, 3.0),
        };
        let est: Vec<_> = gt
            .iter()
            .map(|e| TrajectoryEntry { world_from_camera: sim.transform_pose(&e.world_from_camera), ..*e })
            .collect();
        let r = absolute_trajectory_error(&gt, &est, Alignment::Sim3, DEFAULT_MAX_DT_S).unwrap();
        assert!(r.rmse_m < 1e-12 && r.max_m < 1e-12, "{r:?}");
        assert!((r.scale - 2.5).abs() < 1e-12);
        let se3 = absolute_trajectory_error(&gt, &est, Alignment::Se3, DEFAULT_MAX_DT_S).unwrap();
        assert!(se3.rmse_m > 0.1 && se3.scale == 1.0);
        let same = absolute_trajectory_error(&gt, &gt, Alignment::None, DEFAULT_MAX_DT_S).unwrap();
        assert_eq!((same.rmse_m, same.matched), (0.0, 60));
    }

    #[test]
    fn statistics_match_numpy_conventions() {
        let s = Statistics::of(&[3.0, 1.0, 4.0, 2.0]);
        assert_eq!((s.median, s.min, s.max, s.mean), (2.5, 1.0, 4.0, 2.5));
        assert!((s.std - 1.25f64.sqrt()).abs() < 1e-15);
        assert!((s.rmse - 7.5f64.sqrt()).abs() < 1e-15);
        assert_eq!(Statistics::of(&[5.0, 1.0, 3.0]).median, 3.0);
    }

    #[test]
    fn errors_are_reported() {
        let gt = entries(&[0.0, 1.0, 2.0, 3.0]);
        let far = entries(&[10.0, 11.0]);
        assert!(matches!(
            absolute_trajectory_error(&gt, &far, Alignment::None, 0.01),
            Err(EngineError::InvalidInput(_))
        ));
        assert!(matches!(
            absolute_trajectory_error(&gt, &gt, Alignment::None, f64::NAN),
            Err(EngineError::InvalidInput(_))
        ));
        // The positions all lie on the x axis: rotation about it is undetermined.
        assert!(matches!(absolute_trajectory_error(&gt, &gt, Alignment::Se3, 0.01), Err(EngineError::Numerical(_))));
        let two = entries(&[0.0, 1.0]);
        assert!(matches!(absolute_trajectory_error(&two, &two, Alignment::Sim3, 0.01), Err(EngineError::Numerical(_))));
    }

    fn evo_dir() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/evo")
    }

    /// One line of `expected.txt`, written by `bench/evo_reference.py` from evo's own output.
    struct Expected {
        case: String,
        mode: String,
        values: Vec<f64>,
    }

    fn expected() -> (String, Vec<Expected>) {
        let text = std::fs::read_to_string(evo_dir().join("expected.txt")).unwrap();
        let mut version = String::new();
        let mut rows = Vec::new();
        for line in text.lines().filter(|l| !l.trim().is_empty() && !l.starts_with('#')) {
            let fields: Vec<&str> = line.split_whitespace().collect();
            if fields[0] == "evo_version" {
                version = fields[1].to_owned();
                continue;
            }
            assert_eq!(fields.len(), 10, "bad expected.txt line {line:?}");
            rows.push(Expected {
                case: fields[0].to_owned(),
                mode: fields[1].to_owned(),
                values: fields[2..].iter().map(|f| f.parse().unwrap()).collect(),
            });
        }
        (version, rows)
    }

    #[test]
    fn agrees_with_evo_on_fixtures() {
        let (version, rows) = expected();
        assert!(!version.is_empty(), "expected.txt lacks evo_version");
        assert_eq!(rows.len(), 9, "expected 3 estimates x 3 modes");
        let gt = read_trajectory(evo_dir().join("gt.txt")).unwrap();
        for row in rows {
            let est = read_trajectory(evo_dir().join(format!("{}.txt", row.case))).unwrap();
            let alignment = match row.mode.as_str() {
                "none" => Alignment::None,
                "se3" => Alignment::Se3,
                "sim3" => Alignment::Sim3,
                other => panic!("unknown mode {other}"),
            };
            let r = absolute_trajectory_error(&gt, &est, alignment, DEFAULT_MAX_DT_S).unwrap();
            let what = format!("{} {} (evo {version})", row.case, row.mode);
            assert_eq!(r.matched, row.values[0] as usize, "matched poses, {what}");
            let ours = [r.rmse_m, r.mean_m, r.median_m, r.std_m, r.min_m, r.max_m];
            for (k, (name, ours)) in ["rmse", "mean", "median", "std", "min", "max"].iter().zip(ours).enumerate() {
                let evo = row.values[k + 1];
                assert!((ours - evo).abs() < 1e-6, "{name}: ours {ours} evo {evo}, {what}");
            }
            assert!((r.scale - row.values[7]).abs() < 1e-6, "scale: ours {} evo {}, {what}", r.scale, row.values[7]);
        }
    }
}
