//! Scout server library (filled in below).
