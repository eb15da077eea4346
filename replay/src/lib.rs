//! Replay: bounded segment storage that serves on-policy batches to the learner and windows and
//! transitions to the model trainer, the rate limiting between them, and the shared-memory
//! channel that carries segments from actors to replay.
//!
//! # Layout
//! - [`replay`]: [`Replay`], the storage object (no I/O, no async): admission checks with counted
//!   [`RejectReason`]s, FIFO removal by capacity, [`Replay::take_batch`],
//!   [`Replay::sample_windows`], [`Replay::sample_transitions`], [`Replay::stats`]. The replay
//!   service and the in-process wiring both wrap it.
//! - [`config`]: [`ReplayConfig`], what a replay accepts and holds, validated at construction.
//! - [`rate_limiter`]: [`RateLimiter`] (Reverb's `MinSize` and `SampleToInsertRatio`) and
//!   [`UpdateGate`], the minimum number of model updates per batch before the learner may use a
//!   snapshot.
//! - [`shm`]: [`shm::SegmentPublisher`] (actor side) and [`shm::SegmentSubscriber`] (replay side)
//!   over iceoryx2 publish-subscribe: lossless, versioned header, dead-node cleanup.
//! - `index` (private): prefix sums over a FIFO, which make every uniform draw O(log n).
//! - [`ReplayError`]: the crate's one error type.
//!
//! The transport benchmark (`transport-bench`, shared memory against gRPC `Insert`) lives in
//! `mscv-replay-service`, which has both transports.

pub mod config;
mod error;
mod index;
pub mod rate_limiter;
pub mod replay;
pub mod shm;
mod stats;

pub use config::{DataBounds, ReplayConfig};
pub use error::ReplayError;
pub use rate_limiter::{Convergence, RateLimiter, RateLimiterConfig, UpdateGate, UpdateGateConfig};
pub use replay::{Reject, RejectReason, Replay, ReplayStats, VersionStats};
