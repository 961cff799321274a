//! The engine's error type: every fallible engine call returns [`EngineError`].

use thiserror::Error;

/// Errors produced by the engine. Each variant says what was wrong with the input, so a caller
/// can map it to a user-facing status without string matching.
#[derive(Debug, Error)]
pub enum EngineError {
    /// A frame or request carried data the engine cannot use (wrong size, undecodable bytes).
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// Camera intrinsics or distortion were not usable (NaN, non-positive focal length, ...).
    #[error("invalid camera: {0}")]
    InvalidCamera(String),
    /// A dataset on disk could not be read or parsed.
    #[error("dataset error: {0}")]
    Dataset(String),
    /// An I/O error while reading or writing a file.
    // The cause is part of the message (not a `#[source]`), so every consumer — a gRPC status,
    // a log line, an anyhow chain — shows it exactly once.
    #[error("i/o error on {path}: {cause}")]
    Io {
        /// The file that was being read or written.
        path: String,
        /// The underlying error.
        cause: std::io::Error,
    },
    /// A numerical routine failed (singular system, no convergence) in a way the caller should see.
    #[error("numerical failure: {0}")]
    Numerical(String),
    /// A learned model (an ONNX network or the runtime that runs it) could not be loaded or run:
    /// missing or corrupt file, inputs/outputs other than the documented contract, no ONNX Runtime
    /// library. The message names the file and what to change.
    #[error("model error: {0}")]
    Model(String),
    /// The rasteriser failed on its device (shader compilation, a buffer past the device's limits,
    /// a failed readback) or was handed data that does not fit the call. The message says which.
    #[error("GPU error: {0}")]
    Gpu(String),
}

impl From<scout_core::CoreError> for EngineError {
    /// The shared types' errors keep their kind and message.
    fn from(error: scout_core::CoreError) -> Self {
        match error {
            scout_core::CoreError::InvalidInput(message) => Self::InvalidInput(message),
            scout_core::CoreError::InvalidCamera(message) => Self::InvalidCamera(message),
            scout_core::CoreError::Numerical(message) => Self::Numerical(message),
        }
    }
}

#[cfg(test)]
impl From<scout_synth::SynthError> for EngineError {
    /// Test scenes that cannot be built fail the test like bad input.
    fn from(error: scout_synth::SynthError) -> Self {
        Self::InvalidInput(error.to_string())
    }
}

impl From<crate::gpu::RasterError> for EngineError {
    /// Every rasteriser error becomes [`EngineError::Gpu`], keeping the rasteriser's message.
    fn from(error: crate::gpu::RasterError) -> Self {
        Self::Gpu(error.to_string())
    }
}

impl EngineError {
    /// Wraps an I/O error with the path it happened on.
    pub fn io(path: impl AsRef<std::path::Path>, source: std::io::Error) -> Self {
        Self::Io { path: path.as_ref().display().to_string(), cause: source }
    }
}
