//! The actor: steps MuJoCo environments with the current policy and ships what happened as
//! trajectory segments.
//!
//! # Layout
//! - [`segments`]: [`SegmentBuilder`], one per environment, cuts steps into segments of one
//!   policy version each.
//! - [`worker`]: [`RolloutWorker`], a vectorized environment stepped with an [`ActingPolicy`].
//! - `inference` (private): [`ActingPolicy`] for [`mscv_algo::policy::PolicyInference`], the
//!   policy actors really act with.
//! - [`process`]: [`run`], the actor process: follows the learner's policy, steps on a blocking
//!   thread, delivers segments to replay; `main.rs` only parses flags ([`ActorArgs`]) and sets up
//!   tracing.
//! - [`config`]: [`ActorConfig`], defaults, TOML, flags, validation.
//! - [`policy_watch`]: the learner's `WatchPolicy` stream, each snapshot checked against the
//!   environment.
//! - `delivery` (private): segments to replay over shared memory or gRPC `Insert`, retried,
//!   never dropped while running.
//! - [`backoff`]: exponential backoff with jitter.
//! - [`ActorError`]: the crate's one error type.

pub use mscv_runtime::backoff;
pub mod config;
mod delivery;
mod inference;
pub mod policy_watch;
pub mod process;
pub mod segments;
pub mod worker;

pub use config::{ActorArgs, ActorConfig, Transport};
pub use process::run;
pub use segments::SegmentBuilder;
pub use worker::{ActingPolicy, RolloutWorker};

#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error("environment: {0}")]
    Env(#[from] mscv_envs::EnvError),
    #[error("the policy produced a non-finite action for environment {index}")]
    NonFiniteAction { index: usize },
    /// A configuration value is out of range; raised once, at start.
    #[error("invalid config: {field} {why}")]
    InvalidConfig { field: &'static str, why: String },
    #[error(transparent)]
    ConfigFile(#[from] mscv_runtime::config_file::ConfigFileError),
    /// A policy snapshot that does not fit this actor's environment, or does not decode. The
    /// watcher logs it and keeps the current policy.
    #[error("policy version {version} refused: {why}")]
    BadSnapshot { version: u64, why: String },
    /// The shared-memory channel failed in a way retrying cannot fix (another build's peer, an
    /// invalid segment).
    #[error("segment channel: {0}")]
    Channel(#[from] mscv_replay::ReplayError),
    /// A bad token or address.
    #[error(transparent)]
    Wire(#[from] mscv_proto::Error),
    /// Replay refused the token.
    #[error("replay refused the token: {0}")]
    Unauthenticated(String),
    /// A thread of the actor panicked or a task ended unexpectedly.
    #[error("internal: {0}")]
    Panicked(String),
}

impl ActorError {
    pub(crate) fn config(field: &'static str, why: impl Into<String>) -> Self {
        ActorError::InvalidConfig {
            field,
            why: why.into(),
        }
    }
}
