//! Tracking: camera pose estimation from RGB-D frames.
//!
//! Two trackers behind [`crate::pipeline::Pipeline`]:
//! - [`bundle`]: the SCOUT/DROID-style tracker — a keyframe graph ([`graph`]) optimised by dense
//!   bundle adjustment ([`dba`]) over flow targets from an update operator ([`flow`]), on frames
//!   prepared by [`input`]; RGB-D or monocular.
//! - [`odometry`]: dense direct RGB-D odometry, frame to keyframe (the first tracker, kept as the
//!   `fast` profile), run as a session's tracker by [`odometry_tracker`].
//!
//! Both predict each frame's pose with the same [`motion_model`].

pub mod bundle;
pub mod consensus;
pub mod consistency;
pub mod dba;
pub mod flow;
pub mod graph;
pub mod input;
pub mod jacobian;
pub mod keyframe;
pub mod motion_model;
pub mod odometry;
pub mod odometry_tracker;
pub mod robust;
pub mod tracked;
pub mod uncertainty;

pub use keyframe::Keyframe;
pub use odometry::{DirectOdometry, OdometryConfig, TrackingResult};

#[cfg(test)]
mod alignment_tests;
#[cfg(test)]
mod bundle_tests;
#[cfg(test)]
mod synth_tests;
#[cfg(test)]
pub(crate) use scout_synth::test_scene;
#[cfg(test)]
mod tum_tests;
