//! The error of the shared types: what was wrong with an image, a camera or a numerical input.

use thiserror::Error;

/// Errors of cameras, poses and images. The engine's `CoreError` has a variant for each, so
/// `?` carries them through unchanged.
#[derive(Debug, Error)]
pub enum CoreError {
    /// Data that cannot be used (wrong size, undecodable bytes).
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// Camera intrinsics or distortion were not usable (NaN, non-positive focal length, ...).
    #[error("invalid camera: {0}")]
    InvalidCamera(String),
    /// A numerical routine failed (singular system, no convergence).
    #[error("numerical failure: {0}")]
    Numerical(String),
}
