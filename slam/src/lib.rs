//! `scout-slam`: the SCOUT-SLAM engine.
//!
//! A synchronous library with no gRPC and no async runtime: the server wraps it in a session
//! actor, and `scout run` drives it offline over a dataset. The main entry point is
//! `pipeline::Pipeline`, which owns one session's tracking state and turns decoded frames into
//! poses.
//!
//! Conventions (see `ARCHITECTURE.md`): column vectors; a pose is named `world_from_camera`
//! and maps camera coordinates to world coordinates; units in names (`depth_m`, `latency_ms`);
//! images are row-major with pixel centres at integer coordinates, (0, 0) top-left.

pub mod compute;
pub mod error;
pub mod eval;
pub mod features;
pub mod gpu;
pub mod io;
pub mod map;
pub mod memory;
pub mod onnx;
pub mod parallel;
pub mod pipeline;
pub mod track;
pub mod uncertainty;

pub use error::EngineError;
/// Cameras, poses, images and the generator, from `scout-core` (re-exported so engine code and
/// its users name them as `scout_slam::geom`, `scout_slam::image`, `scout_slam::rng`).
pub use scout_core::{geom, image, rng};

/// The synthetic sequences, for the engine's own tests.
#[cfg(test)]
use scout_synth as synth;
