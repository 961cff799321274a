//! Analytic Jacobians of direct-alignment residuals with respect to an SE(3) pose update.
//!
//! The pose being estimated is `camera_from_keyframe` (`T`); a keyframe point `X` lands at
//! `X' = T·X` in the current camera. Updates are left-multiplied, `T ← exp(δ)·T` with
//! `δ = [ρ; ω]`, so `∂(exp(δ)·X')/∂δ = [I₃, −[X']×]` at `δ = 0`. A residual whose value depends
//! on `X'` through a 3-vector gradient `g = ∂r/∂X'` then has the pose Jacobian
//! `gᵀ[I₃, −[X']×] = [g; X' × g]ᵀ`.

use nalgebra::{Vector3, Vector6};

use crate::geom::PinholeCamera;

/// Rows of the projection Jacobian `∂π(X')/∂X'` (pixels per metre): `(∂u/∂X', ∂v/∂X')`.
/// The caller keeps `X'.z > 0`.
#[inline]
pub fn projection_jacobian(camera: &PinholeCamera, point: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let inv_z = 1.0 / point.z;
    let a = camera.fx * inv_z;
    let b = camera.fy * inv_z;
    (Vector3::new(a, 0.0, -a * point.x * inv_z), Vector3::new(0.0, b, -b * point.y * inv_z))
}

/// Pose Jacobian `[g; X' × g]` of a residual with point gradient `g = ∂r/∂X'` at `X'`
/// (see the module doc for the derivation).
#[inline]
pub fn pose_jacobian(point: &Vector3<f64>, point_gradient: &Vector3<f64>) -> Vector6<f64> {
    let w = point.cross(point_gradient);
    Vector6::new(point_gradient.x, point_gradient.y, point_gradient.z, w.x, w.y, w.z)
}

/// Jacobian of the photometric residual `I_cur(π(X')) − I_kf(p)` with respect to `δ`, given the
/// current image's gradient `(grad_x, grad_y)` (intensity per pixel) at `π(X')`.
#[inline]
pub fn photometric_jacobian(camera: &PinholeCamera, point: &Vector3<f64>, grad_x: f64, grad_y: f64) -> Vector6<f64> {
    let (du, dv) = projection_jacobian(camera, point);
    pose_jacobian(point, &(du * grad_x + dv * grad_y))
}

/// Jacobian of the geometric residual `Z_cur(π(X')) − X'.z` with respect to `δ`, given the
/// current depth image's gradient `(grad_x, grad_y)` (metres per pixel) at `π(X')`.
#[inline]
pub fn depth_jacobian(camera: &PinholeCamera, point: &Vector3<f64>, grad_x: f64, grad_y: f64) -> Vector6<f64> {
    let (du, dv) = projection_jacobian(camera, point);
    pose_jacobian(point, &(du * grad_x + dv * grad_y - Vector3::z()))
}

#[cfg(test)]
mod tests {
    use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};

    use super::*;
    use crate::EngineError;
    use crate::geom::se3;

    /// A smooth "image" with an analytic gradient, so the finite differences test the chain rule
    /// and not an interpolation scheme.
    fn intensity(u: f64, v: f64) -> f64 {
        (0.05 * u).sin() * (0.07 * v).cos() + 0.001 * u * v
    }

    fn intensity_gradient(u: f64, v: f64) -> (f64, f64) {
        (
            0.05 * (0.05 * u).cos() * (0.07 * v).cos() + 0.001 * v,
            -0.07 * (0.05 * u).sin() * (0.07 * v).sin() + 0.001 * u,
        )
    }

    fn depth_surface(u: f64, v: f64) -> f64 {
        1.5 + 0.002 * u - 0.001 * v + 0.3 * (0.02 * u).sin()
    }

    fn depth_gradient(u: f64, v: f64) -> (f64, f64) {
        let _ = v;
        (0.002 + 0.006 * (0.02 * u).cos(), -0.001)
    }

    fn setup() -> Result<(PinholeCamera, Isometry3<f64>, Point3<f64>), EngineError> {
        let camera = PinholeCamera::new(520.0, 515.0, 320.0, 240.0, 640, 480)?;
        let pose = Isometry3::from_parts(
            Translation3::new(0.05, -0.02, 0.1),
            UnitQuaternion::from_euler_angles(0.03, -0.05, 0.02),
        );
        Ok((camera, pose, Point3::new(0.3, -0.2, 1.8)))
    }

    fn central_difference(f: impl Fn(&Vector6<f64>) -> f64) -> Vector6<f64> {
        const STEP: f64 = 1e-6;
        let mut out = Vector6::zeros();
        for k in 0..6 {
            let mut plus = Vector6::zeros();
            plus[k] = STEP;
            out[k] = (f(&plus) - f(&(-plus))) / (2.0 * STEP);
        }
        out
    }

    fn warped(pose: &Isometry3<f64>, point: &Point3<f64>, delta: &Vector6<f64>) -> Point3<f64> {
        se3::exp(delta) * pose * point
    }

    #[test]
    fn projection_jacobian_matches_finite_differences() -> Result<(), EngineError> {
        let (camera, pose, point) = setup()?;
        let x = (pose * point).coords;
        let (du, dv) = projection_jacobian(&camera, &x);
        for (k, row) in [du, dv].iter().enumerate() {
            for j in 0..3 {
                let step = 1e-6;
                let mut plus = x;
                plus[j] += step;
                let mut minus = x;
                minus[j] -= step;
                let p = camera.project(&Point3::from(plus)).ok_or(EngineError::Numerical("behind".into()))?;
                let m = camera.project(&Point3::from(minus)).ok_or(EngineError::Numerical("behind".into()))?;
                let numeric = (p[k] - m[k]) / (2.0 * step);
                assert!((numeric - row[j]).abs() < 1e-4 * (1.0 + row[j].abs()), "d{k}/dX{j}: {numeric} vs {}", row[j]);
            }
        }
        Ok(())
    }

    #[test]
    fn photometric_jacobian_matches_finite_differences() -> Result<(), EngineError> {
        let (camera, pose, point) = setup()?;
        let x = (pose * point).coords;
        let pixel = camera.project(&Point3::from(x)).ok_or(EngineError::Numerical("behind".into()))?;
        let (gx, gy) = intensity_gradient(pixel.x, pixel.y);
        let analytic = photometric_jacobian(&camera, &x, gx, gy);
        let numeric = central_difference(|delta| {
            let p = warped(&pose, &point, delta);
            let q = camera.project(&p).map_or(f64::NAN, |q| intensity(q.x, q.y));
            q - 0.25 // the keyframe intensity is a constant offset
        });
        for k in 0..6 {
            assert!((analytic[k] - numeric[k]).abs() < 1e-5 * (1.0 + numeric[k].abs()), "{analytic} vs {numeric}");
        }
        Ok(())
    }

    #[test]
    fn depth_jacobian_matches_finite_differences() -> Result<(), EngineError> {
        let (camera, pose, point) = setup()?;
        let x = (pose * point).coords;
        let pixel = camera.project(&Point3::from(x)).ok_or(EngineError::Numerical("behind".into()))?;
        let (gx, gy) = depth_gradient(pixel.x, pixel.y);
        let analytic = depth_jacobian(&camera, &x, gx, gy);
        let numeric = central_difference(|delta| {
            let p = warped(&pose, &point, delta);
            camera.project(&p).map_or(f64::NAN, |q| depth_surface(q.x, q.y)) - p.z
        });
        for k in 0..6 {
            assert!((analytic[k] - numeric[k]).abs() < 1e-5 * (1.0 + numeric[k].abs()), "{analytic} vs {numeric}");
        }
        Ok(())
    }
}
