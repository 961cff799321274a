//! Deterministic synthetic RGB-D scenes with exact ground truth.
