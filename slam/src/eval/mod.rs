//! Evaluation: absolute trajectory error with evo-compatible association and Umeyama alignment.

pub mod ate;
pub mod render_quality;

pub use ate::{Alignment, AteResult, DEFAULT_MAX_DT_S, absolute_trajectory_error, associate};
