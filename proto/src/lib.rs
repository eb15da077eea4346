//! The wire between MSCV's processes: the `mscv.v1` gRPC schema, its generated code, and the
//! plumbing every server and client shares.
//!
//! # Layout
//! - `mscv/v1/*.proto`: the schema, documented rpc by rpc (message order on streams, what a
//!   version number means, which rpcs change state).
//! - [`v1`]: the generated messages, clients (`v1::policy_service_client`, ...) and server
//!   traits (`v1::policy_service_server::PolicyService`, ...), and the file descriptor set.
//! - [`server`]: [`serve`] a set of [`Services`] on a listener until a shutdown future resolves,
//!   with health and reflection added; [`bind`] (loopback unless told otherwise); [`Auth`], the
//!   bearer-token check in front of the state-changing rpcs.
//! - [`client`]: [`connect`] (HTTP/2 keepalive: [`Keepalive`]), clients that attach the bearer
//!   token ([`BearerToken`]), and [`client::open_policies`], the stream policy followers open.
//! - [`convert`]: messages ⇄ `mscv-types` ([`mscv_types::Segment`], [`mscv_types::Batch`],
//!   [`mscv_types::WindowBatch`], [`mscv_types::TransitionBatch`]), validating what comes in.
//! - [`error`]: [`Error`], the one error type of the crate, and [`to_status`], the one mapping
//!   to `tonic::Status`.
//!
//! What a process runs on besides the wire (backoff, following a stream, TLS settings, config
//! layering, logging, signals, metrics) is `mscv-runtime`'s; servers and clients here take
//! their TLS settings from it. No algorithm lives here: the learner, replay and model trainer
//! implement the service traits.

pub mod client;
pub mod codec;
pub mod convert;
pub mod error;
pub mod server;

pub use client::{BearerToken, Keepalive, connect, connect_with};
pub use error::{Error, check_next_version, to_status};
pub use prost::bytes::Bytes;
pub use server::{Auth, Services, bind, listen, serve};

/// Largest message a server or client of this crate encodes or decodes.
///
/// tonic decodes at most 4 MiB by default; an on-policy batch of a few thousand steps of a large
/// observation (Humanoid: 348 floats) is already bigger.
/// Clients decode answers up to this size; servers encode up to it.
pub const MAX_MESSAGE_BYTES: usize = 256 << 20;

/// Largest request the policy service decodes (an `Act` batch of observations, or a
/// `PublishPolicy` snapshot: 16 MiB holds 4M floats, a policy far beyond [64, 64]). The
/// service is open to any client for `Act`, so it must not buffer hundreds of MiB per call.
pub const POLICY_REQUEST_BYTES: usize = 16 << 20;

/// Largest request message replay decodes: one `Insert` segment (a 500-step Humanoid segment is
/// under 1 MiB) or a sampling request.
pub const REPLAY_REQUEST_BYTES: usize = 32 << 20;

/// Largest request the model service decodes: a `PublishModel` snapshot with its value function.
pub const MODEL_REQUEST_BYTES: usize = 64 << 20;

/// Generated code for the `mscv.v1` package.
pub mod v1 {
    // The generated code is not ours to restyle.
    #![allow(clippy::all, clippy::pedantic)]
    tonic::include_proto!("mscv.v1");

    /// The encoded `FileDescriptorSet` of the `mscv.v1` protos, served by reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/mscv_v1_descriptor.bin"));
}
