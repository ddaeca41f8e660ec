//! The generated protobuf and gRPC code of `proto/lanet/v1/` (package `lanet.v1`).

#![allow(clippy::all, missing_docs)]

tonic::include_proto!("lanet.v1");

/// The encoded file descriptor set of the `lanet.v1` protos, served by server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("lanet_v1_descriptor");
