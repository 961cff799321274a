//! One session's engine state: decoded frames in, poses out.
