//! The actor: steps MuJoCo environments with the current policy and ships what happened as
//! trajectory segments.
//!
//! # Layout
//! - [`segments`]: [`SegmentBuilder`], one per environment, cuts steps into segments of one
//!   policy version each.
//! - [`worker`]: [`RolloutWorker`], a vectorized environment stepped with an [`ActingPolicy`].

pub mod segments;
pub mod worker;

pub use segments::SegmentBuilder;
pub use worker::{ActingPolicy, RolloutWorker};

#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error("environment: {0}")]
    Env(#[from] mscv_envs::EnvError),
    #[error("the policy produced a non-finite action for environment {index}")]
    NonFiniteAction { index: usize },
}
