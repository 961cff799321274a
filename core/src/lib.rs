//! `scout-core`: the types every Scout crate shares, with no engine, GPU or network behind them.
//!
//! - [`geom`]: the pinhole camera with Brown–Conrady distortion, SO(3) / SE(3) / Sim(3) with
//!   exp/log/adjoint and Jacobians, Umeyama alignment;
//! - [`image`]: RGB, depth and float images, their decoders and encoders (PNG, JPEG, raw),
//!   resizing, pyramids, undistortion;
//! - [`rng`]: the one deterministic generator (SplitMix64);
//! - [`CoreError`]: what was wrong with an input.
//!
//! `scout-proto` converts its messages to these types; the engine (`scout-slam`) re-exports them.

pub mod error;
pub mod geom;
pub mod image;
pub mod rng;

pub use error::CoreError;
