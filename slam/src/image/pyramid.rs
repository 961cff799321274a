//! Image pyramids for coarse-to-fine alignment.
