//! A tiny deterministic random generator (SplitMix64) for geometry tests, so tests need no
//! `rand` dependency and every run sees the same numbers.

use nalgebra::{Point3, Vector3, Vector6};

/// SplitMix64 (Steele, Lea, Flood 2014): one u64 of state, good enough statistics for tests.
pub(crate) struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// A generator seeded with `seed`.
    pub(crate) fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    /// The next raw 64-bit value.
    pub(crate) fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)`.
    pub(crate) fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in `[lo, hi)`.
    pub(crate) fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next_f64()
    }

    /// Standard normal via Box–Muller.
    pub(crate) fn normal(&mut self) -> f64 {
        let u1 = self.next_f64().max(1e-300);
        let u2 = self.next_f64();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    /// Uniform on the unit sphere.
    pub(crate) fn unit_vector(&mut self) -> Vector3<f64> {
        loop {
            let v = Vector3::new(self.normal(), self.normal(), self.normal());
            let n = v.norm();
            if n > 1e-6 {
                return v / n;
            }
        }
    }

    /// A vector with components uniform in `[-scale, scale)`.
    pub(crate) fn vector3(&mut self, scale: f64) -> Vector3<f64> {
        Vector3::new(self.uniform(-scale, scale), self.uniform(-scale, scale), self.uniform(-scale, scale))
    }

    /// A point with coordinates uniform in `[-scale, scale)`.
    pub(crate) fn point3(&mut self, scale: f64) -> Point3<f64> {
        Point3::from(self.vector3(scale))
    }

    /// An SE(3) tangent `[ρ; ω]` with translation up to `rho_scale` and rotation angle `angle`.
    pub(crate) fn tangent(&mut self, rho_scale: f64, angle: f64) -> Vector6<f64> {
        let rho = self.vector3(rho_scale);
        let omega = self.unit_vector() * angle;
        Vector6::new(rho.x, rho.y, rho.z, omega.x, omega.y, omega.z)
    }
}
