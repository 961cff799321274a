//! Sim(3): a similarity transform `p ↦ s R p + t`, the result of scale-aware trajectory alignment.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

/// A similarity transform: `p ↦ scale · rotation · p + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sim3 {
    /// Uniform scale factor (positive; 1 for a rigid transform).
    pub scale: f64,
    /// Rotation.
    pub rotation: UnitQuaternion<f64>,
    /// Translation, applied after scaling and rotating.
    pub translation: Vector3<f64>,
}

impl Default for Sim3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl Sim3 {
    /// The identity transform.
    pub fn identity() -> Self {
        Self { scale: 1.0, rotation: UnitQuaternion::identity(), translation: Vector3::zeros() }
    }

    /// The rigid transform of an isometry, with scale 1.
    pub fn from_isometry(pose: &Isometry3<f64>) -> Self {
        Self { scale: 1.0, rotation: pose.rotation, translation: pose.translation.vector }
    }

    /// The rotation and translation as an isometry (drops the scale).
    pub fn rigid_part(&self) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::from(self.translation), self.rotation)
    }

    /// Applies the transform to a point: `s R p + t`.
    pub fn transform_point(&self, point: &Point3<f64>) -> Point3<f64> {
        Point3::from(self.rotation * point.coords * self.scale + self.translation)
    }

    /// Applies the transform to a camera pose: the camera centre moves as a point and the
    /// orientation is rotated, as evo does when it aligns a trajectory.
    pub fn transform_pose(&self, world_from_camera: &Isometry3<f64>) -> Isometry3<f64> {
        let centre = self.transform_point(&Point3::from(world_from_camera.translation.vector));
        Isometry3::from_parts(Translation3::from(centre.coords), self.rotation * world_from_camera.rotation)
    }

    /// The inverse transform: `p ↦ (1/s) R⁻¹ (p - t)`. The scale must be non-zero.
    pub fn inverse(&self) -> Self {
        let rotation = self.rotation.inverse();
        let scale = 1.0 / self.scale;
        Self { scale, rotation, translation: -(rotation * self.translation) * scale }
    }

    /// The composition `self ∘ other`: applies `other` first, then `self`.
    pub fn compose(&self, other: &Sim3) -> Self {
        Self {
            scale: self.scale * other.scale,
            rotation: self.rotation * other.rotation,
            translation: self.rotation * other.translation * self.scale + self.translation,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::test_rng::SplitMix64;

    fn random_sim3(rng: &mut SplitMix64) -> Sim3 {
        Sim3 {
            scale: rng.uniform(0.2, 5.0),
            rotation: UnitQuaternion::from_scaled_axis(rng.unit_vector() * rng.uniform(0.0, 3.0)),
            translation: rng.vector3(4.0),
        }
    }

    #[test]
    fn inverse_and_compose_are_consistent_with_points() {
        let mut rng = SplitMix64::new(0x5eed_0201);
        for _ in 0..50 {
            let a = random_sim3(&mut rng);
            let b = random_sim3(&mut rng);
            let p = rng.point3(3.0);
            let composed = a.compose(&b).transform_point(&p);
            assert!((composed - a.transform_point(&b.transform_point(&p))).norm() < 1e-12);
            let back = a.inverse().transform_point(&a.transform_point(&p));
            assert!((back - p).norm() < 1e-12);
            let ident = a.compose(&a.inverse());
            assert!((ident.scale - 1.0).abs() < 1e-14 && ident.translation.norm() < 1e-12);
            assert!(ident.rotation.angle() < 1e-12);
        }
    }

    #[test]
    fn rigid_sim3_matches_isometry() {
        let pose = Isometry3::new(Vector3::new(1.0, -2.0, 0.5), Vector3::new(0.3, 0.2, -0.1));
        let sim = Sim3::from_isometry(&pose);
        let p = Point3::new(0.4, 0.5, 0.6);
        assert!((sim.transform_point(&p) - pose * p).norm() < 1e-15);
        assert_eq!(sim.rigid_part(), pose);
        let moved = sim.transform_pose(&Isometry3::identity());
        assert!((moved.translation.vector - pose.translation.vector).norm() < 1e-15);
        assert_eq!(Sim3::default(), Sim3::identity());
    }
}
