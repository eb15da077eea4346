//! The crate's one error type.

use std::time::Duration;

use mscv_types::DataError;

use crate::replay::Reject;

/// Everything that can go wrong in replay and in the segment channel, one variant per condition
/// a caller handles differently.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReplayError {
    /// A configuration value is out of range; raised once, at construction.
    #[error("invalid config: {field} {why}")]
    InvalidConfig { field: &'static str, why: String },

    /// A segment was refused by [`crate::Replay::insert`].
    #[error(transparent)]
    Rejected(#[from] Reject),

    /// The run name cannot be part of a shared-memory service name.
    #[error("bad run name {name:?}: {why}")]
    BadRunName { name: String, why: &'static str },

    /// The shared-memory layer failed; the channel is unusable until it is recreated.
    #[error("shared memory: {op} failed: {detail}")]
    Transport { op: &'static str, detail: String },

    /// The segment service exists with a header or payload type of another layout (a peer built
    /// from a different version of this crate) or with incompatible settings.
    #[error("incompatible segment service {service}: {detail}")]
    IncompatibleService { service: String, detail: String },

    /// A sample's header does not carry this build's magic number and layout version. Only that
    /// sample is dropped; the subscriber stays usable.
    #[error(
        "segment header mismatch: magic {magic:#010x} layout {layout}, expected magic {expected_magic:#010x} layout {expected_layout}"
    )]
    HeaderMismatch {
        magic: u32,
        layout: u32,
        expected_magic: u32,
        expected_layout: u32,
    },

    /// A sample decoded to an invalid segment (bad sizes, non-finite values, bad flags). Only that
    /// sample is dropped.
    #[error("bad segment: {0}")]
    Data(#[from] DataError),

    /// The publisher has no subscriber, so the segment was not delivered; send it again later.
    #[error("no subscriber on {service}: segment not delivered")]
    NoSubscriber { service: String },

    /// A subscriber did not make room in its buffer within the send timeout: it is stuck or its
    /// process died. The segment was not delivered to it.
    #[error("delivery timed out after {0:?}: subscriber not draining")]
    DeliveryTimeout(Duration),
}

impl ReplayError {
    /// True for errors that concern one received sample only ([`ReplayError::HeaderMismatch`],
    /// [`ReplayError::Data`]); the subscriber that returned it can go on receiving.
    pub fn is_sample_error(&self) -> bool {
        matches!(
            self,
            ReplayError::HeaderMismatch { .. } | ReplayError::Data(_)
        )
    }

    pub(crate) fn config(field: &'static str, why: impl Into<String>) -> Self {
        ReplayError::InvalidConfig {
            field,
            why: why.into(),
        }
    }
}
