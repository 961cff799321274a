//! `scout-server`: the Scout gRPC service.
//!
//! [`server::start`] binds and runs everything; the pieces, each in its own module, listed so
//! that each uses only those above it (a test checks that the modules form no cycle):
//! - [`clock`]: wall-clock milliseconds as the API records them,
//! - [`config`]: one TOML file with `SCOUT_*` environment and flag overrides, and the ranges of
//!   its settings,
//! - [`tenants`]: the tenants file (token hashes, quota overrides) and making tokens,
//! - [`tls`]: TLS on the gRPC port (certificates reloaded on SIGHUP, client certificates to
//!   tenants),
//! - [`metrics`]: Prometheus metrics and their endpoint,
//! - [`scheduler`]: the shared compute scheduler (priorities, fair share, concurrency limit),
//! - [`error`]: engine and server errors mapped to `tonic::Status` in one place,
//! - [`auth`]: bearer tokens to tenants, by their hashes,
//! - [`budget`]: device memory admission (each session reserves its estimate),
//! - [`quotas`]: per-tenant quotas (sessions, memory, renders) and per-session frame rate,
//! - [`options`]: what a session runs (profile, uncertainty, mapping, tracker settings),
//! - [`spec`]: a session in domain terms (settings, spec, description),
//! - [`wire`]: every proto↔domain conversion,
//! - [`checkpoint`]: session checkpoints on disk (manifest, journal, store),
//! - [`session`]: one session's handle and its actor, which owns the engine pipeline,
//! - [`manager`]: creates, finds, lists, closes and restores sessions,
//! - [`api`]: the `scout.v1.ScoutService` handlers, including the Track stream.
//!
//! Beside them, with the `fuzzing` feature (and in tests), `fuzz_targets`: the parsers of
//! untrusted bytes as fuzz targets, which the afl binaries in `fuzz/` drive.

pub mod api;
pub mod auth;
pub mod budget;
pub mod checkpoint;
pub mod clock;
pub mod config;
pub mod error;
#[cfg(feature = "fault-injection")]
pub mod fault;
#[cfg(any(test, feature = "fuzzing"))]
pub mod fuzz_targets;
pub mod manager;
pub mod metrics;
pub mod options;
pub mod quotas;
pub mod scheduler;
pub mod server;
pub mod session;
pub mod spec;
pub mod tenants;
pub mod tls;
pub mod web;
pub mod wire;

pub use config::Config;
pub use server::{RunningServer, ServeError, start};
