//! Tracking: camera pose estimation from RGB-D frames.
