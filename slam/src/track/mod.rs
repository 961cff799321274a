//! Tracking: camera pose estimation from RGB-D frames.
//!
//! For now a dense direct RGB-D odometry, frame to keyframe ([`odometry`]); the dense bundle
//! adjustment of the design replaces it later behind the same [`crate::pipeline::Pipeline`].

pub mod dba;
pub mod jacobian;
pub mod keyframe;
pub mod odometry;
pub mod robust;

pub use keyframe::Keyframe;
pub use odometry::{DirectOdometry, OdometryConfig, TrackingResult};

#[cfg(test)]
mod alignment_tests;
#[cfg(test)]
pub(crate) mod test_scene;
#[cfg(test)]
mod tum_tests;
