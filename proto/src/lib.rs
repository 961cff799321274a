//! `scout-proto`: the Scout v1 gRPC API.
//!
//! The generated messages and service stubs live in [`v1`]; [`convert`] turns them into the shared
//! types of `scout-core` (`nalgebra` poses, [`scout_core::geom::PinholeCamera`], decoder enums,
//! per-pixel maps) and back, so neither the server nor the client touches raw proto fields for
//! geometry.

pub mod convert;

/// Generated code of `scout/v1/scout.proto`.
#[allow(missing_docs, unreachable_pub, clippy::all)]
pub mod v1 {
    tonic::include_proto!("scout.v1");
}

/// The encoded `FileDescriptorSet` of the API, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("scout_descriptor");

pub use convert::ConversionError;
