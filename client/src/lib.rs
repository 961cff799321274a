//! Scout client library.
