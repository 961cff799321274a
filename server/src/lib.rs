//! `scout-server`: the Scout gRPC service.
//!
//! [`server::start`] binds and runs everything; the pieces, each in its own module:
//! - [`config`]: one TOML file with `SCOUT_*` environment and flag overrides,
//! - [`auth`]: bearer tokens to tenants,
//! - [`options`]: what a session runs (profile, uncertainty, mapping, tracker settings),
//! - [`manager`] and [`session`]: the session manager and one actor per session,
//! - [`checkpoint`]: session checkpoints on disk, so a restarted server resumes its sessions,
//! - [`scheduler`]: the shared compute scheduler (priorities, fair share, concurrency limit),
//! - [`budget`]: device memory admission (each session reserves its estimate),
//! - [`service`]: the `scout.v1.ScoutService` handlers, including the Track stream,
//! - [`error`]: engine and server errors mapped to `tonic::Status` in one place,
//! - [`metrics`]: Prometheus metrics and their endpoint.

pub mod auth;
pub mod budget;
pub mod checkpoint;
pub mod config;
pub mod error;
pub mod manager;
pub mod metrics;
pub mod options;
pub mod scheduler;
pub mod server;
pub mod service;
pub mod session;

pub use config::Config;
pub use server::{RunningServer, ServeError, start};
