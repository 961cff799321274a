//! Umeyama alignment: the least-squares similarity (or rigid) transform between two point sets.
//!
//! Follows Umeyama (1991) exactly as evo's `geometry.umeyama_alignment` does, including its
//! reflection correction and rank test, so trajectory alignment matches `evo_ape -a [-s]`.

use nalgebra::{Matrix3, Point3, UnitQuaternion, Vector3};

use super::sim3::Sim3;
use crate::CoreError;

/// Finds `Sim3 { s, R, t }` minimising `Σ ‖target_i − (s R source_i + t)‖²`.
///
/// With `with_scale == false` the scale is fixed to 1 (SE(3) alignment). Needs at least 3
/// corresponding points that are not all collinear; otherwise, or when the inputs differ in
/// length or contain non-finite values, returns an error ([`CoreError::Numerical`] for
/// degenerate geometry, [`CoreError::InvalidInput`] for mismatched input).
pub fn umeyama(source: &[Point3<f64>], target: &[Point3<f64>], with_scale: bool) -> Result<Sim3, CoreError> {
    if source.len() != target.len() {
        return Err(CoreError::InvalidInput(format!(
            "umeyama needs corresponding points, got {} source and {} target",
            source.len(),
            target.len()
        )));
    }
    let n = source.len();
    if n < 3 {
        return Err(CoreError::Numerical(format!("umeyama alignment needs at least 3 points, got {n}")));
    }
    if source.iter().chain(target).any(|p| !p.coords.iter().all(|c| c.is_finite())) {
        return Err(CoreError::InvalidInput("umeyama alignment got a non-finite point".into()));
    }
    let inv_n = 1.0 / n as f64;
    let mean_source = source.iter().fold(Vector3::zeros(), |acc, p| acc + p.coords) * inv_n;
    let mean_target = target.iter().fold(Vector3::zeros(), |acc, p| acc + p.coords) * inv_n;
    let mut sigma_source = 0.0;
    let mut covariance = Matrix3::zeros();
    for (s, t) in source.iter().zip(target) {
        let ds = s.coords - mean_source;
        let dt = t.coords - mean_target;
        sigma_source += ds.norm_squared();
        covariance += dt * ds.transpose();
    }
    sigma_source *= inv_n;
    covariance *= inv_n;

    let svd = covariance.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(CoreError::Numerical("umeyama: SVD did not produce singular vectors".into()));
    };
    let d = svd.singular_values;
    // evo's rank test: fewer than two non-negligible singular values means the points are
    // collinear (or coincident) and the rotation about that line is undetermined.
    let rank = d.iter().filter(|s| **s > f64::EPSILON).count();
    if rank < 2 {
        return Err(CoreError::Numerical(format!(
            "umeyama: degenerate point set (covariance rank {rank}, points collinear or coincident)"
        )));
    }
    // Reflection correction: flip the axis of the smallest singular value when U Vᵀ would be a
    // reflection. nalgebra sorts singular values, but find the smallest explicitly to be safe.
    let mut signs = Vector3::new(1.0, 1.0, 1.0);
    if u.determinant() * v_t.determinant() < 0.0 {
        let smallest = d.imin();
        signs[smallest] = -1.0;
    }
    let s_mat = Matrix3::from_diagonal(&signs);
    let rotation_matrix = u * s_mat * v_t;
    let scale = if with_scale {
        if sigma_source <= f64::EPSILON {
            return Err(CoreError::Numerical("umeyama: source points have no spread".into()));
        }
        d.component_mul(&signs).sum() / sigma_source
    } else {
        1.0
    };
    let rotation = UnitQuaternion::from_matrix_eps(&rotation_matrix, 1e-12, 100, UnitQuaternion::identity());
    let translation = mean_target - rotation * mean_source * scale;
    Ok(Sim3 { scale, rotation, translation })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::geom::test_rng::SplitMix64;

    fn random_points(rng: &mut SplitMix64, n: usize) -> Vec<Point3<f64>> {
        (0..n).map(|_| rng.point3(2.0)).collect()
    }

    fn known(rng: &mut SplitMix64, scale: f64) -> Sim3 {
        Sim3 {
            scale,
            rotation: UnitQuaternion::from_scaled_axis(rng.unit_vector() * rng.uniform(0.1, 3.1)),
            translation: rng.vector3(5.0),
        }
    }

    #[test]
    fn recovers_known_sim3_from_noiseless_points() {
        let mut rng = SplitMix64::new(0x5eed_0301);
        for _ in 0..30 {
            let scale = rng.uniform(0.1, 10.0);
            let truth = known(&mut rng, scale);
            let source = random_points(&mut rng, 20);
            let target: Vec<_> = source.iter().map(|p| truth.transform_point(p)).collect();
            let found = umeyama(&source, &target, true).unwrap();
            assert!((found.scale - truth.scale).abs() < 1e-10 * truth.scale);
            assert!(found.rotation.angle_to(&truth.rotation) < 1e-10);
            assert!((found.translation - truth.translation).norm() < 1e-9);
        }
    }

    #[test]
    fn recovers_known_se3_with_scale_fixed() {
        let mut rng = SplitMix64::new(0x5eed_0302);
        for _ in 0..30 {
            let truth = known(&mut rng, 1.0);
            let source = random_points(&mut rng, 3);
            let target: Vec<_> = source.iter().map(|p| truth.transform_point(p)).collect();
            let found = umeyama(&source, &target, false).unwrap();
            assert_eq!(found.scale, 1.0);
            assert!(found.rotation.angle_to(&truth.rotation) < 1e-9);
            assert!((found.translation - truth.translation).norm() < 1e-9);
        }
    }

    #[test]
    fn planar_points_are_enough() {
        let mut rng = SplitMix64::new(0x5eed_0303);
        let truth = known(&mut rng, 2.0);
        let source: Vec<_> =
            (0..10).map(|_| Point3::new(rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), 0.0)).collect();
        let target: Vec<_> = source.iter().map(|p| truth.transform_point(p)).collect();
        let found = umeyama(&source, &target, true).unwrap();
        assert!(found.rotation.angle_to(&truth.rotation) < 1e-9);
        assert!((found.scale - 2.0).abs() < 1e-10);
    }

    #[test]
    fn mirrored_target_yields_a_proper_rotation() {
        // A reflected copy has no exact rigid fit; the result must still be a rotation (det +1)
        // and, for mirrored planar points, recover the in-plane part exactly.
        let mut rng = SplitMix64::new(0x5eed_0304);
        let source = random_points(&mut rng, 12);
        let target: Vec<_> = source.iter().map(|p| Point3::new(p.x, p.y, -p.z)).collect();
        let found = umeyama(&source, &target, false).unwrap();
        let det = found.rotation.to_rotation_matrix().into_inner().determinant();
        assert!((det - 1.0).abs() < 1e-12);
        let planar: Vec<_> = source.iter().map(|p| Point3::new(p.x, p.y, 0.0)).collect();
        let mirrored: Vec<_> = planar.iter().map(|p| Point3::new(p.x, -p.y, 0.0)).collect();
        let found = umeyama(&planar, &mirrored, false).unwrap();
        let det = found.rotation.to_rotation_matrix().into_inner().determinant();
        assert!((det - 1.0).abs() < 1e-12);
    }

    #[test]
    fn rejects_too_few_and_degenerate_sets() {
        let p = |x: f64| Point3::new(x, 2.0 * x, -x);
        let two = [p(0.0), p(1.0)];
        assert!(matches!(umeyama(&two, &two, true), Err(CoreError::Numerical(_))));
        let collinear = [p(0.0), p(1.0), p(2.5), p(-3.0)];
        assert!(matches!(umeyama(&collinear, &collinear, false), Err(CoreError::Numerical(_))));
        let same = [p(1.0); 5];
        assert!(matches!(umeyama(&same, &same, true), Err(CoreError::Numerical(_))));
        assert!(matches!(umeyama(&two, &collinear, true), Err(CoreError::InvalidInput(_))));
        let bad = [p(0.0), p(1.0), Point3::new(f64::NAN, 0.0, 0.0)];
        assert!(matches!(umeyama(&bad, &bad, true), Err(CoreError::InvalidInput(_))));
    }
}
