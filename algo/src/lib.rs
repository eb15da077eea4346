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
//! - [`mscv`]: the estimator: embedding, Q-bar^(k), dynamic k, G1 + G2, the surrogate L.
//! - [`fisher`]: the analytic Fisher-vector product with exact forward-mode tangents.
//! - [`trpo`]: conjugate gradient and the backtracking line search.
//! - [`learner`]: [`Learner`], one policy update per batch, and its [`IterationStats`].
//! - [`adam`]: Adam with host-side, checkpointable state.
//! - [`snapshot`]: safetensors encoding of every snapshot and checkpoint.
//! - [`data`]: windows and transitions cut from a batch; a synthetic batch.
//!
//! # Wiring one iteration
//! ```text
//! actors:  PolicyInference::new(&PolicySnapshot::from_bytes(bytes)?)  -> Batch, replay
//! trainer: ModelTrainer::train_step(&WindowBatch), ValueTrainer::train_step(&TransitionBatch, policy)
//! learner: Learner::update(&batch, trainer.model(), values.value(), Algo::Mscv) -> IterationStats
//!          Learner::snapshot()?.to_bytes()  -> actors
//! trpo:    Learner::update(.., Algo::Trpo), then ValueTrainer::fit_on_policy(&batch)
//! ```

pub mod adam;
pub mod config;
pub mod data;
pub mod error;
pub mod fisher;
pub mod gae;
pub mod learner;
pub mod model;
pub mod mscv;
pub mod nets;
pub mod normalizer;
pub mod ops;
pub mod policy;
pub mod snapshot;
pub mod trpo;
pub mod value;

pub use config::{Algo, AlgoConfig};
pub use error::{AlgoError, Result};
pub use learner::{IterationStats, Learner, PhaseTimings};
pub use model::{DynamicsModel, ModelSnapshot, ModelTrainer};
pub use policy::{GaussianPolicy, PolicyInference, PolicySnapshot};
pub use value::{ValueFunction, ValueSnapshot, ValueTrainer};
