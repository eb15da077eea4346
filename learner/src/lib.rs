//! The learner: runs MSCV or TRPO policy updates, in process or as the hub of a distributed run.
//!
//! # Layout
//! - [`config`]: [`TrainConfig`], the run's one configuration struct, with its `[cluster]`
//!   section ([`config::ClusterConfig`]) for the distributed wiring.
//! - `iteration`: one iteration's bookkeeping for both wirings (resume, update, evaluation,
//!   metrics, checkpoints).
//! - [`local`]: the in-process trainer (every component on a thread, channels, in-memory replay).
//! - [`distributed`]: the same iteration against the replay and model-trainer processes:
//!   batches and model snapshots over gRPC, updates on a blocking thread.
//! - [`service`]: the `PolicyService` (WatchPolicy, GetPolicy, PublishPolicy, Act, Status).
//! - [`supervisor`]: `learner --actors N`, the whole local cluster as child processes.
//! - [`checkpoint`]: atomic checkpoints and `--resume`.
//! - [`eval`]: deterministic-policy evaluation.
//! - [`report`]: the metrics row, `summary.json`, the learning-curve PNG, the progress bar.
//! - [`error`]: [`Error`], the distributed side's error type, and its one mapping to
//!   `tonic::Status`.

pub mod checkpoint;
pub mod config;
pub mod distributed;
pub mod error;
pub mod eval;
mod iteration;
pub mod local;
pub mod report;
pub mod service;
pub mod supervisor;

pub use config::{AlgoKind, ClusterConfig, TrainConfig};
pub use error::Error;
