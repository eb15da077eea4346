//! The generated servers of the three `mscv.v1` services, wrapped with this crate's message
//! size limits (and, for replay, the compressions it accepts).
//!
//! One constructor per service so that no server is built with tonic's defaults by mistake:
//! 4 MiB is too small for a batch and unbounded is too large for an open service.

use crate::MAX_MESSAGE_BYTES;
use crate::v1::model_service_server::{ModelService, ModelServiceServer};
use crate::v1::policy_service_server::{PolicyService, PolicyServiceServer};
use crate::v1::replay_service_server::{ReplayService, ReplayServiceServer};

/// `PolicyServiceServer` with this crate's message size limits ([`crate::POLICY_REQUEST_BYTES`]
/// in, [`MAX_MESSAGE_BYTES`] out); a larger request is answered OUT_OF_RANGE (tonic's code).
pub fn policy_service<T: PolicyService>(svc: T) -> PolicyServiceServer<T> {
    PolicyServiceServer::new(svc)
        .max_decoding_message_size(crate::POLICY_REQUEST_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// `ReplayServiceServer` with this crate's message size limits (on the decompressed message),
/// taking `Insert` bodies plain or compressed with gzip or zstd
/// ([`crate::client::Compression`]).
pub fn replay_service<T: ReplayService>(svc: T) -> ReplayServiceServer<T> {
    ReplayServiceServer::new(svc)
        .accept_compressed(tonic::codec::CompressionEncoding::Gzip)
        .accept_compressed(tonic::codec::CompressionEncoding::Zstd)
        .max_decoding_message_size(crate::REPLAY_REQUEST_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// `ModelServiceServer` with this crate's message size limits.
pub fn model_service<T: ModelService>(svc: T) -> ModelServiceServer<T> {
    ModelServiceServer::new(svc)
        .max_decoding_message_size(crate::MODEL_REQUEST_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}
