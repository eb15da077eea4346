//! What replay reports: why it refused a segment ([`RejectReason`], [`Reject`]) and what it
//! holds ([`ReplayStats`], [`VersionStats`]). Apart from the table itself because the replay
//! service, its gRPC Stats and the in-process wiring read these without touching the table.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

// for the documentation's links only
#[cfg(doc)]
use crate::Replay;
#[cfg(doc)]
use mscv_types::Segment;

/// Why [`Replay::insert`] refused a segment. Each reason has its own counter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RejectReason {
    /// [`Segment::validate`] failed: sizes, flags or non-finite values.
    Malformed,
    /// Observation or action size differs from the config.
    DimMismatch,
    /// More steps than the whole capacity.
    TooLong,
    /// Acted by a policy version newer than the latest announced one.
    FutureVersion,
    /// Acted by a policy version older than the staleness bound.
    StaleVersion,
    /// Same sequence number as the stream's last segment.
    Duplicate,
    /// Lower sequence number than the stream's last segment.
    OutOfOrder,
    /// Never reached [`Replay::insert`]: the transport could not decode it (counted with
    /// [`Replay::count_undecodable`]).
    Undecodable,
    /// A reward, observation or action beyond [`crate::DataBounds`]: finite, but not data a
    /// task and a policy can make.
    OutOfBounds,
    /// A sequence number that jumps past the stream's last one by more than
    /// [`crate::ReplayConfig::max_seq_gap`] segments: no actor loses that many on the way.
    SeqJump,
}

impl RejectReason {
    pub const ALL: [RejectReason; 10] = [
        RejectReason::Malformed,
        RejectReason::DimMismatch,
        RejectReason::TooLong,
        RejectReason::FutureVersion,
        RejectReason::StaleVersion,
        RejectReason::Duplicate,
        RejectReason::OutOfOrder,
        RejectReason::Undecodable,
        RejectReason::OutOfBounds,
        RejectReason::SeqJump,
    ];

    /// Short snake-case name, for metric labels.
    pub fn as_str(self) -> &'static str {
        match self {
            RejectReason::Malformed => "malformed",
            RejectReason::DimMismatch => "dim_mismatch",
            RejectReason::TooLong => "too_long",
            RejectReason::FutureVersion => "future_version",
            RejectReason::StaleVersion => "stale_version",
            RejectReason::Duplicate => "duplicate",
            RejectReason::OutOfOrder => "out_of_order",
            RejectReason::Undecodable => "undecodable",
            RejectReason::OutOfBounds => "out_of_bounds",
            RejectReason::SeqJump => "seq_jump",
        }
    }
}

impl std::fmt::Display for RejectReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A refused segment: the counted reason and a message naming the segment.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("segment rejected ({reason}): {detail}")]
pub struct Reject {
    pub reason: RejectReason,
    pub detail: String,
}

impl Reject {
    pub(crate) fn new(reason: RejectReason, detail: impl Into<String>) -> Self {
        Reject {
            reason,
            detail: detail.into(),
        }
    }
}

/// Stored data of one policy version.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct VersionStats {
    pub segments: usize,
    pub steps: usize,
    /// Steps not yet handed out in an on-policy batch.
    pub unused_steps: usize,
}

/// Counters and sizes, see [`Replay::stats`].
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ReplayStats {
    /// Steps stored now.
    pub steps: usize,
    /// Segments stored now.
    pub segments: usize,
    pub capacity_steps: usize,
    /// Segments accepted since creation.
    pub inserts: u64,
    /// Steps accepted since creation.
    pub inserted_steps: u64,
    /// Refusals by reason; every reason is present, zeros included.
    pub rejects: BTreeMap<RejectReason, u64>,
    /// Number of forward jumps in a stream's sequence.
    pub sequence_gaps: u64,
    /// Segments missing in those jumps.
    pub lost_segments: u64,
    /// Streams that started over at sequence 0 (restarted actors).
    pub restarts: u64,
    /// `(actor_id, env_index)` streams tracked now (at most
    /// [`crate::ReplayConfig::max_streams`]).
    pub streams: usize,
    /// Streams forgotten to make room for new ones, least recently accepted first.
    pub evicted_streams: u64,
    pub evicted_segments: u64,
    pub evicted_steps: u64,
    /// Evicted steps that no on-policy batch had used: capacity too small for the batch size,
    /// or a version the learner never asked for.
    pub evicted_unused_steps: u64,
    /// On-policy batches handed out, and their steps.
    pub batches: u64,
    pub batch_steps: u64,
    pub latest_version: u64,
    /// Stored data per policy version (versions with nothing stored are absent).
    pub versions: BTreeMap<u64, VersionStats>,
}

impl ReplayStats {
    pub fn rejected(&self, reason: RejectReason) -> u64 {
        self.rejects.get(&reason).copied().unwrap_or(0)
    }

    pub fn total_rejects(&self) -> u64 {
        self.rejects.values().sum()
    }
}
