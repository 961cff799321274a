//! Dataset and file I/O: TUM / Bonn dataset readers, calibration files, TUM trajectory files.

pub mod calib;
pub mod fixtures;
pub mod tum;

pub use calib::Calibration;
pub use tum::{DatasetFrame, TrajectoryEntry, TumDataset, read_trajectory, write_trajectory};
