//! Geometry samples for tests (unit vectors, points, SE(3) tangents) from the engine's
//! generator ([`crate::rng`]), so tests need no `rand` dependency and every run sees the same
//! numbers.

use nalgebra::{Point3, Vector3, Vector6};

pub use crate::rng::SplitMix64;

impl SplitMix64 {
    /// Uniform on the unit sphere.
    pub fn unit_vector(&mut self) -> Vector3<f64> {
        loop {
            let v = Vector3::new(self.normal(), self.normal(), self.normal());
            let n = v.norm();
            if n > 1e-6 {
                return v / n;
            }
        }
    }

    /// A vector with components uniform in `[-scale, scale)`.
    pub fn vector3(&mut self, scale: f64) -> Vector3<f64> {
        Vector3::new(self.uniform(-scale, scale), self.uniform(-scale, scale), self.uniform(-scale, scale))
    }

    /// A point with coordinates uniform in `[-scale, scale)`.
    pub fn point3(&mut self, scale: f64) -> Point3<f64> {
        Point3::from(self.vector3(scale))
    }

    /// An SE(3) tangent `[ρ; ω]` with translation up to `rho_scale` and rotation angle `angle`.
    pub fn tangent(&mut self, rho_scale: f64, angle: f64) -> Vector6<f64> {
        let rho = self.vector3(rho_scale);
        let omega = self.unit_vector() * angle;
        Vector6::new(rho.x, rho.y, rho.z, omega.x, omega.y, omega.z)
    }
}
