//! SE(3): exponential and logarithm maps, hat/vee, adjoint, Jacobians and interpolation on
//! `Isometry3<f64>`.
//!
//! Tangent vectors are `[ρ; ω]` (translation part first). `exp(ξ)` is the group element whose
//! rotation is `exp(ω)` and whose translation is `V(ω) ρ`. The Jacobians follow Barfoot, *State
//! Estimation for Robotics* (same ordering): `exp(ξ + δ) ≈ exp(J_l(ξ) δ) exp(ξ) ≈ exp(ξ) exp(J_r(ξ) δ)`.

use nalgebra::{Isometry3, Matrix3, Matrix3x6, Matrix4, Matrix6, Point3, Translation3, Vector3, Vector6};

use super::so3;

/// Below this rotation angle the `Q` block of the SE(3) Jacobian uses its Taylor series: its
/// closed form divides `O(θ⁴)` differences by `θ⁴`/`θ⁵` and still loses ~1e-12 at θ = 1e-2,
/// while the four-term series is exact to ~1e-17 up to here.
const Q_SERIES_ANGLE: f64 = 0.1;

/// The left Jacobian `V(ω)` of SO(3), which maps `ρ` to the translation of `exp([ρ; ω])`.
pub fn so3_left_jacobian(omega: &Vector3<f64>) -> Matrix3<f64> {
    so3::left_jacobian(omega)
}

/// Inverse of [`so3_left_jacobian`].
pub fn so3_left_jacobian_inverse(omega: &Vector3<f64>) -> Matrix3<f64> {
    so3::left_jacobian_inverse(omega)
}

fn split(xi: &Vector6<f64>) -> (Vector3<f64>, Vector3<f64>) {
    (xi.fixed_rows::<3>(0).into_owned(), xi.fixed_rows::<3>(3).into_owned())
}

fn join(rho: &Vector3<f64>, omega: &Vector3<f64>) -> Vector6<f64> {
    Vector6::new(rho.x, rho.y, rho.z, omega.x, omega.y, omega.z)
}

/// Exponential map `ξ = [ρ; ω] ↦ exp(ξ)`.
pub fn exp(xi: &Vector6<f64>) -> Isometry3<f64> {
    let (rho, omega) = split(xi);
    let rotation = so3::exp(&omega);
    let translation = so3::left_jacobian(&omega) * rho;
    Isometry3::from_parts(Translation3::from(translation), rotation)
}

/// The pose with its rotation quaternion renormalised. nalgebra composes and inverts unit
/// quaternions without renormalising; where poses feed back into each other (a constant-velocity
/// prediction, repeated BA updates) the norm error grows geometrically until rotations scale
/// points, so every pose an estimator keeps goes through this.
pub fn renormalized(mut pose: Isometry3<f64>) -> Isometry3<f64> {
    pose.rotation.renormalize();
    pose
}

/// Logarithm map, the inverse of [`exp`] for rotation angles below π.
pub fn log(pose: &Isometry3<f64>) -> Vector6<f64> {
    let omega = so3::log(&pose.rotation);
    let rho = so3::left_jacobian_inverse(&omega) * pose.translation.vector;
    join(&rho, &omega)
}

/// The 4×4 matrix of a tangent vector: `[[ω]×, ρ; 0, 0]`.
pub fn hat(xi: &Vector6<f64>) -> Matrix4<f64> {
    let (rho, omega) = split(xi);
    let mut m = Matrix4::zeros();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&so3::hat(&omega));
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(&rho);
    m
}

/// Inverse of [`hat`]: reads `ρ` from the last column and `ω` from the skew part of the top-left block.
pub fn vee(m: &Matrix4<f64>) -> Vector6<f64> {
    let rho = m.fixed_view::<3, 1>(0, 3).into_owned();
    let omega = so3::vee(&m.fixed_view::<3, 3>(0, 0).into_owned());
    join(&rho, &omega)
}

/// The adjoint `Ad_T = [[R, [t]× R]; [0, R]]`, so that `exp(Ad_T ξ) = T exp(ξ) T⁻¹`.
pub fn adjoint(pose: &Isometry3<f64>) -> Matrix6<f64> {
    let r = pose.rotation.to_rotation_matrix().into_inner();
    let t = so3::hat(&pose.translation.vector);
    let mut ad = Matrix6::zeros();
    ad.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    ad.fixed_view_mut::<3, 3>(0, 3).copy_from(&(t * r));
    ad.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    ad
}

/// Barfoot's `Q(ρ, ω)`, the off-diagonal block of the SE(3) left Jacobian.
fn q_block(rho: &Vector3<f64>, omega: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = omega.norm_squared();
    let (c1, c2, c3) = if theta2 < Q_SERIES_ANGLE * Q_SERIES_ANGLE {
        let t4 = theta2 * theta2;
        let t6 = t4 * theta2;
        (
            1.0 / 6.0 - theta2 / 120.0 + t4 / 5040.0 - t6 / 362_880.0,
            1.0 / 24.0 - theta2 / 720.0 + t4 / 40320.0 - t6 / 3_628_800.0,
            1.0 / 120.0 - theta2 / 2520.0 + t4 / 120_960.0 - t6 / 9_979_200.0,
        )
    } else {
        let theta = theta2.sqrt();
        let (s, c) = theta.sin_cos();
        (
            (theta - s) / (theta2 * theta),
            (theta2 + 2.0 * c - 2.0) / (2.0 * theta2 * theta2),
            (2.0 * theta - 3.0 * s + theta * c) / (2.0 * theta2 * theta2 * theta),
        )
    };
    let p = so3::hat(rho);
    let w = so3::hat(omega);
    let wp = w * p;
    let pw = p * w;
    let wpw = wp * w;
    0.5 * p + c1 * (wp + pw + wpw) + c2 * (w * wp + pw * w - 3.0 * wpw) + c3 * (wpw * w + w * wpw)
}

/// The SE(3) left Jacobian: `exp(ξ + δ) ≈ exp(J_l(ξ) δ) exp(ξ)` for small `δ`.
pub fn left_jacobian(xi: &Vector6<f64>) -> Matrix6<f64> {
    let (rho, omega) = split(xi);
    let j = so3::left_jacobian(&omega);
    let mut out = Matrix6::zeros();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&j);
    out.fixed_view_mut::<3, 3>(0, 3).copy_from(&q_block(&rho, &omega));
    out.fixed_view_mut::<3, 3>(3, 3).copy_from(&j);
    out
}

/// Inverse of [`left_jacobian`], in closed form (no matrix inversion).
pub fn left_jacobian_inverse(xi: &Vector6<f64>) -> Matrix6<f64> {
    let (rho, omega) = split(xi);
    let j_inv = so3::left_jacobian_inverse(&omega);
    let mut out = Matrix6::zeros();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&j_inv);
    out.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-j_inv * q_block(&rho, &omega) * j_inv));
    out.fixed_view_mut::<3, 3>(3, 3).copy_from(&j_inv);
    out
}

/// The SE(3) right Jacobian `J_r(ξ) = J_l(-ξ)`: `exp(ξ + δ) ≈ exp(ξ) exp(J_r(ξ) δ)`.
pub fn right_jacobian(xi: &Vector6<f64>) -> Matrix6<f64> {
    left_jacobian(&-xi)
}

/// Inverse of [`right_jacobian`].
pub fn right_jacobian_inverse(xi: &Vector6<f64>) -> Matrix6<f64> {
    left_jacobian_inverse(&-xi)
}

/// `∂(exp(δ) T p)/∂δ` at `δ = 0`: `[I, -[T p]×]`, for a perturbation applied on the left (in the
/// frame `T` maps into).
pub fn point_jacobian_left(pose: &Isometry3<f64>, point: &Point3<f64>) -> Matrix3x6<f64> {
    let moved = pose * point;
    let mut j = Matrix3x6::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&Matrix3::identity());
    j.fixed_view_mut::<3, 3>(0, 3).copy_from(&-so3::hat(&moved.coords));
    j
}

/// `∂(T exp(δ) p)/∂δ` at `δ = 0`: `[R, -R [p]×]`, for a perturbation applied on the right (in the
/// frame of `p`).
pub fn point_jacobian_right(pose: &Isometry3<f64>, point: &Point3<f64>) -> Matrix3x6<f64> {
    let r = pose.rotation.to_rotation_matrix().into_inner();
    let mut j = Matrix3x6::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    j.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-r * so3::hat(&point.coords)));
    j
}

/// Geodesic interpolation `a · exp(t · log(a⁻¹ b))`: `t = 0` gives `a`, `t = 1` gives `b`.
///
/// This is the SE(3) (screw-motion) interpolation used to fill non-keyframe poses; `t` outside
/// `[0, 1]` extrapolates along the same screw.
pub fn interpolate(a: &Isometry3<f64>, b: &Isometry3<f64>, t: f64) -> Isometry3<f64> {
    let delta = log(&(a.inverse() * b));
    a * exp(&(delta * t))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::geom::test_rng::SplitMix64;
    use std::f64::consts::PI;

    fn pose_distance(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
        (a.translation.vector - b.translation.vector).norm() + a.rotation.angle_to(&b.rotation)
    }

    fn random_tangents() -> Vec<Vector6<f64>> {
        let mut rng = SplitMix64::new(0x5eed_0001);
        let mut out = Vec::new();
        for angle in [0.0, 1e-10, 1e-7, 1e-4, 5e-3, 2e-2, 0.3, 1.5, 3.0] {
            for _ in 0..40 {
                let f = rng.uniform(0.5, 1.0);
                out.push(rng.tangent(2.0, angle * f));
            }
        }
        for _ in 0..40 {
            let gap = rng.uniform(1e-9, 1e-3);
            out.push(rng.tangent(2.0, PI - gap));
        }
        for _ in 0..20 {
            let angle = rng.uniform(0.0, 1e-10);
            out.push(rng.tangent(1e-10, angle));
        }
        out
    }

    #[test]
    fn log_of_exp_round_trips() {
        for xi in random_tangents() {
            let back = log(&exp(&xi));
            // Near π the rotation part loses conditioning, so allow a looser bound there.
            let tol = if xi.fixed_rows::<3>(3).norm() > 3.0 { 1e-8 } else { 1e-11 };
            assert!((back - xi).norm() <= tol * xi.norm().max(1e-10), "xi {xi:?} back {back:?}");
        }
    }

    #[test]
    fn exp_of_log_round_trips() {
        let mut rng = SplitMix64::new(0x5eed_0002);
        for xi in random_tangents() {
            let pose = exp(&xi);
            assert!(pose_distance(&pose, &exp(&log(&pose))) < 1e-11, "xi {xi:?}");
        }
        for _ in 0..100 {
            let pose = Isometry3::new(rng.vector3(5.0), rng.unit_vector() * rng.uniform(0.0, PI));
            assert!(pose_distance(&pose, &exp(&log(&pose))) < 1e-11);
        }
    }

    #[test]
    fn exp_matches_matrix_exponential() {
        // Truncated power series of the 4x4 hat matrix, a definition independent of the closed form.
        for xi in random_tangents().into_iter().filter(|xi| xi.norm() < 3.5) {
            let m = hat(&xi);
            let mut term = Matrix4::identity();
            let mut sum = Matrix4::identity();
            for k in 1..60 {
                term = term * m / f64::from(k);
                sum += term;
            }
            assert!((sum - exp(&xi).to_homogeneous()).norm() < 1e-10, "xi {xi:?}");
        }
    }

    #[test]
    fn hat_vee_round_trip() {
        let xi = Vector6::new(0.1, -0.2, 0.3, 0.4, -0.5, 0.6);
        assert_eq!(vee(&hat(&xi)), xi);
    }

    #[test]
    fn adjoint_conjugates_exponentials() {
        let mut rng = SplitMix64::new(0x5eed_0005);
        for _ in 0..50 {
            let angle = rng.uniform(0.0, 3.0);
            let pose = exp(&rng.tangent(3.0, angle));
            let angle = rng.uniform(0.0, 2.0);
            let xi = rng.tangent(1.0, angle);
            let lhs = exp(&(adjoint(&pose) * xi));
            let rhs = pose * exp(&xi) * pose.inverse();
            assert!(pose_distance(&lhs, &rhs) < 1e-11);
            // Ad is a group homomorphism: Ad(T⁻¹) = Ad(T)⁻¹.
            assert!((adjoint(&pose.inverse()) * adjoint(&pose) - Matrix6::identity()).norm() < 1e-12);
        }
        assert_eq!(adjoint(&Isometry3::identity()), Matrix6::identity());
    }

    fn numeric_se3_jacobian(xi: &Vector6<f64>, left: bool) -> Matrix6<f64> {
        let h = 1e-6;
        let base = exp(xi);
        let mut j = Matrix6::zeros();
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = h;
            let f = |delta: Vector6<f64>| {
                let moved = exp(&(xi + delta));
                if left { log(&(moved * base.inverse())) } else { log(&(base.inverse() * moved)) }
            };
            j.set_column(k, &((f(d) - f(-d)) / (2.0 * h)));
        }
        j
    }

    #[test]
    fn se3_jacobians_match_finite_differences() {
        let mut rng = SplitMix64::new(0x5eed_0006);
        let mut tangents = vec![Vector6::zeros(), Vector6::new(0.5, -0.2, 0.1, 1e-9, 0.0, 2e-9)];
        for angle in [1e-5, 5e-3, 0.05, 0.15, 0.4, 1.2, 2.8] {
            for _ in 0..8 {
                tangents.push(rng.tangent(1.5, angle));
            }
        }
        for xi in tangents {
            let jl = left_jacobian(&xi);
            let jr = right_jacobian(&xi);
            let err_l = (jl - numeric_se3_jacobian(&xi, true)).norm();
            let err_r = (jr - numeric_se3_jacobian(&xi, false)).norm();
            assert!(err_l < 1e-7, "J_l at {xi:?}: {err_l}");
            assert!(err_r < 1e-7, "J_r at {xi:?}: {err_r}");
            assert!((left_jacobian_inverse(&xi) * jl - Matrix6::identity()).norm() < 1e-11);
            assert!((right_jacobian_inverse(&xi) * jr - Matrix6::identity()).norm() < 1e-11);
        }
    }

    #[test]
    fn q_block_is_continuous_at_the_series_switch() {
        let rho = Vector3::new(0.7, -1.1, 0.4);
        let axis = Vector3::new(0.3, 0.5, -0.8).normalize();
        let below = q_block(&rho, &(axis * Q_SERIES_ANGLE * (1.0 - 1e-13)));
        let above = q_block(&rho, &(axis * Q_SERIES_ANGLE * (1.0 + 1e-13)));
        assert!((below - above).norm() < 1e-12);
    }

    #[test]
    fn point_jacobians_match_finite_differences() {
        let mut rng = SplitMix64::new(0x5eed_0007);
        let h = 1e-6;
        for _ in 0..30 {
            let angle = rng.uniform(0.0, 3.0);
            let pose = exp(&rng.tangent(2.0, angle));
            let p = rng.point3(3.0);
            let mut num_left = Matrix3x6::zeros();
            let mut num_right = Matrix3x6::zeros();
            for k in 0..6 {
                let mut d = Vector6::zeros();
                d[k] = h;
                let l = (exp(&d) * pose * p - exp(&-d) * pose * p) / (2.0 * h);
                let r = (pose * exp(&d) * p - pose * exp(&-d) * p) / (2.0 * h);
                num_left.set_column(k, &l);
                num_right.set_column(k, &r);
            }
            assert!((point_jacobian_left(&pose, &p) - num_left).norm() < 1e-8);
            assert!((point_jacobian_right(&pose, &p) - num_right).norm() < 1e-8);
        }
    }

    #[test]
    fn interpolation_hits_endpoints_and_follows_the_geodesic() {
        let mut rng = SplitMix64::new(0x5eed_0008);
        for _ in 0..30 {
            let angle_a = rng.uniform(0.0, 3.0);
            let a = exp(&rng.tangent(2.0, angle_a));
            let angle_b = rng.uniform(0.0, 2.5);
            let b = a * exp(&rng.tangent(1.0, angle_b));
            assert!(pose_distance(&interpolate(&a, &b, 0.0), &a) < 1e-12);
            assert!(pose_distance(&interpolate(&a, &b, 1.0), &b) < 1e-11);
            // Halfway twice equals the whole step: constant-velocity screw motion.
            let mid = interpolate(&a, &b, 0.5);
            let step = a.inverse() * mid;
            assert!(pose_distance(&(mid * step), &b) < 1e-11);
            let quarter = interpolate(&a, &b, 0.25);
            assert!(pose_distance(&interpolate(&a, &mid, 0.5), &quarter) < 1e-11);
        }
        // Pure translation interpolates linearly.
        let a = Isometry3::translation(1.0, 2.0, 3.0);
        let b = Isometry3::translation(3.0, 2.0, -1.0);
        let m = interpolate(&a, &b, 0.25);
        assert!((m.translation.vector - Vector3::new(1.5, 2.0, 2.0)).norm() < 1e-15);
    }
}
