//! The differentiable 3D Gaussian Splatting rasteriser (DESIGN.md §4.6).
//!
//! Two backends with one API: WGSL compute kernels on wgpu, and the CPU reference they are
//! tested against.

pub mod reference;
pub mod types;

pub use types::*;
