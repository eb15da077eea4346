//! The learner: runs MSCV or TRPO policy updates, over either wiring: the policy-update loop
//! once ([`iteration`]), the distributed learner that drives it from the replay and
//! model-trainer processes ([`distributed`]), and the policy service. The in-process wiring and
//! the local cluster's supervisor drive the same loop from the `mscv-cluster` crate.
//!
//! # Layout
//! - [`config`]: [`TrainConfig`], the run's one configuration struct, with its `[cluster]`
//!   section ([`config::ClusterConfig`]) for the distributed wiring.
//! - [`driver`]: Algorithm 1's outer loop for both wirings, over a [`driver::Wiring`] (where the
//!   batch and the model come from, where the policy goes), and the progress display.
//! - [`health`]: collapse detection on every fresh batch (bounds no healthy run crosses).
//! - [`iteration`]: one iteration for both wirings ([`iteration::RunCore`]: resume, update,
//!   evaluation, metrics, checkpoints); a wiring brings the batch and the model inputs.
//! - [`distributed`]: the wiring against the replay and model-trainer processes: batches and
//!   model snapshots over gRPC, updates on a blocking thread.
//! - [`service`]: the `PolicyService` (WatchPolicy, GetPolicy, PublishPolicy, Act, Status).
//! - [`checkpoint`]: atomic checkpoints and `--resume`.
//! - [`eval`]: deterministic-policy evaluation.
//! - [`report`]: the metrics row, `summary.json`, the learning-curve PNG, the progress bar.
//! - [`error`]: [`Error`], the distributed side's error type, and its one mapping to
//!   `tonic::Status`.

pub mod checkpoint;
pub mod config;
pub mod distributed;
pub mod driver;
pub mod error;
pub mod eval;
pub mod follower;
pub mod health;
pub mod iteration;
pub mod report;
pub mod service;
pub mod simulator;

pub use config::{AlgoKind, ClusterConfig, TrainConfig};
pub use error::Error;
