//! Fuzz targets: the server's parsers of untrusted bytes, each a function over `&[u8]` that must
//! return (never panic, abort, hang or allocate without bound) whatever the bytes are.
//!
//! One target per input surface: frame decoding ([`image`], [`frame`]), proto-to-engine
//! conversion ([`request`]), configuration and tenants files ([`files`]) and checkpoint loading
//! ([`checkpoint`]). The afl binaries in the repository's `fuzz/` package call [`TARGETS`] by
//! name; `tests.rs` replays the committed seed corpus and regression inputs through them. A
//! target that finds something it parsed inconsistent (a round trip that changes the value)
//! panics, so the fuzzer reports it like a crash.
//!
//! Compiled for tests and with the `fuzzing` feature only; nothing in the server calls it.

pub mod checkpoint;
mod draw;
pub mod files;
pub mod frame;
pub mod image;
pub mod request;
#[cfg(feature = "fuzzing")]
pub mod seeds;
#[cfg(test)]
mod tests;

/// What a target made of its input: the seed corpus is checked to be accepted, so a seed that
/// stops reaching the code behind the first check is noticed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The input parsed and passed every check the server makes.
    Accepted,
    /// The input was refused with an error, as bad input should be.
    Rejected,
}

impl<T, E> From<Result<T, E>> for Outcome {
    fn from(result: Result<T, E>) -> Self {
        if result.is_ok() { Self::Accepted } else { Self::Rejected }
    }
}

/// A fuzz target.
pub type Target = fn(&[u8]) -> Outcome;

/// Every target by the name its afl binary, corpus and regression directories have.
pub const TARGETS: &[(&str, Target)] = &[
    ("decode_image", image::decode_image),
    ("frame", frame::frame),
    ("create_session", request::create_session),
    ("render_request", request::render_request),
    ("session_options", request::session_options),
    ("config_toml", files::config_toml),
    ("tenants_toml", files::tenants_toml),
    ("manifest", checkpoint::manifest),
    ("journal", checkpoint::journal),
    ("engine_state", checkpoint::engine_state),
    ("map_checkpoint", checkpoint::map_checkpoint),
];

/// The target called `name`.
pub fn target(name: &str) -> Option<Target> {
    TARGETS.iter().find(|(n, _)| *n == name).map(|(_, target)| *target)
}
