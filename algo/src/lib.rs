//! MSCV and TRPO: "Combining model-based and model-free RL via multi-step control variates",
//! as made concrete by ALGORITHM.md. Pure computation: no async, no network, no shared memory;
//! the only I/O is reading and writing the snapshot files a caller names.
//!
//! # Layout
//! - [`config`]: every hyperparameter, documented, with the paper's defaults.
//! - [`error`]: the crate's one error enum.
//! - [`nets`]: MLPs, trainable (candle) and plain (`f32` vectors); [`ops`]: a fast f32 tanh.
//! - [`normalizer`]: running observation statistics, and who owns which.
//! - [`policy`]: the Gaussian policy, its log-density and KL, and [`policy::PolicyInference`],
//!   the actors' candle-free forward pass.
//! - [`value`]: V_psi with its Polyak target, the off-policy importance-weighted fit and the
//!   TRPO baseline's on-policy fit.
//! - [`model`]: the residual multi-step dynamics model with its reward head, its K-step
//!   training and pretraining.
//! - [`gae`]: batch checks, GAE, Monte Carlo and k-step returns.
//! - [`adam`]: Adam with host-side, checkpointable state.
//! - [`snapshot`]: safetensors encoding of every snapshot and checkpoint.

pub mod adam;
pub mod config;
pub mod error;
pub mod gae;
pub mod model;
pub mod nets;
pub mod normalizer;
pub mod ops;
pub mod policy;
pub mod snapshot;
pub mod value;

pub use config::AlgoConfig;
pub use error::{AlgoError, Result};
