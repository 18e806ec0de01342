//! The balltraj wire contract: the Rust types and tonic stubs generated from
//! `proto/balltraj/v1/predictor.proto`, and the encoded file descriptor set for gRPC reflection.
//! No logic lives here.
#![forbid(unsafe_code)]

/// Package `balltraj.v1`.
pub mod v1 {
    #![allow(clippy::all, missing_docs)]
    tonic::include_proto!("balltraj.v1");
}

/// The encoded `FileDescriptorSet` of the contract, for tonic-reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("balltraj_descriptor");
