//! Dataset and file I/O: TUM / Bonn dataset readers, TUM trajectory files.

pub mod tum;

pub use tum::TrajectoryEntry;
