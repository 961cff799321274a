//! Geometry: Lie groups (SO(3), SE(3), Sim(3)) with exp/log/adjoint and Jacobians, the pinhole
//! camera with Brown–Conrady distortion, and Umeyama alignment.
//!
//! Poses are `nalgebra::Isometry3<f64>` throughout the engine; this module adds the Lie-group
//! operations nalgebra lacks. Tangent vectors of SE(3) are ordered `[ρ (translation); ω (rotation)]`.

pub mod camera;
pub mod se3;
pub mod sim3;
pub mod so3;
pub mod umeyama;

#[cfg(any(test, feature = "test-util"))]
pub mod test_rng;

pub use camera::{Distortion, PinholeCamera};
pub use nalgebra::{Isometry3, Matrix3, Matrix6, Point3, UnitQuaternion, Vector3, Vector6};
pub use sim3::Sim3;
pub use umeyama::umeyama;
