//! Uncertainty (placeholder, filled in below).

pub mod mlp;
pub mod rng;
