//! The local cluster: the two ways one command runs every component of a training job, and the
//! `learner` binary that offers them (and the distributed learner of [`mscv_learner`]).
//!
//! - [`local`]: the in-process wiring: the actor and the model trainer on threads of this
//!   process, an in-memory replay, channels. Deterministic per seed.
//! - [`supervisor`]: `learner --actors N`: replay, the model trainer and N actors as child
//!   processes, supervised, with this process as the distributed learner.
//! - [`Error`]: the crate's error type.
//!
//! The policy-update loop both run is the learner crate's ([`mscv_learner`]); the model
//! trainer's inner loop both run is [`mscv_model_trainer::fit::Fit`].

mod error;
pub mod local;
pub mod secrets;
pub mod supervisor;

pub use error::Error;
