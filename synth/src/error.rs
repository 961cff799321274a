//! The generator's error: a configuration it cannot render, or a file it cannot write.

use thiserror::Error;

/// Errors of the synthetic sequences.
#[derive(Debug, Error)]
pub enum SynthError {
    /// A configuration or buffer the generator cannot use.
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// A file of a written sequence could not be written.
    // The cause is part of the message, so every consumer shows it exactly once.
    #[error("i/o error on {path}: {cause}")]
    Io {
        /// The file that was being written.
        path: String,
        /// The underlying error.
        cause: std::io::Error,
    },
}

impl SynthError {
    /// Wraps an I/O error with the path it happened on.
    pub fn io(path: impl AsRef<std::path::Path>, cause: std::io::Error) -> Self {
        Self::Io { path: path.as_ref().display().to_string(), cause }
    }
}

impl From<scout_core::CoreError> for SynthError {
    /// The shared types' errors (an invalid camera, an image that will not encode) as input errors.
    fn from(error: scout_core::CoreError) -> Self {
        Self::InvalidInput(error.to_string())
    }
}
