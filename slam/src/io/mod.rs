//! Dataset and file I/O: TUM / Bonn dataset readers, calibration files, TUM trajectory files,
//! and the binary encoding of checkpoints.

pub mod calib;
pub mod codec;
pub mod fixtures;
pub mod tum;

pub use calib::Calibration;
pub use tum::{DatasetFrame, TrajectoryEntry, TumDataset, read_trajectory, write_trajectory};
