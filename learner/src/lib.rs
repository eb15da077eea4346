//! The learner: runs MSCV or TRPO policy updates.
//!
//! # Layout
//! - [`config`]: [`TrainConfig`], the run's one configuration struct.
//! - [`local`]: the in-process trainer (every component on a thread, channels, in-memory replay).
//! - [`checkpoint`]: atomic checkpoints and `--resume`.
//! - [`eval`]: deterministic-policy evaluation.
//! - [`report`]: `summary.json`, the learning-curve PNG, the progress bar.

pub mod checkpoint;
pub mod config;
pub mod eval;
pub mod local;
pub mod report;

pub use config::{AlgoKind, TrainConfig};
