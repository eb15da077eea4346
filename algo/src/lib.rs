//! MSCV and TRPO: "Combining model-based and model-free RL via multi-step control variates",
//! as made concrete by ALGORITHM.md. Pure computation: no async, no network, no shared memory;
//! the only I/O is reading and writing the snapshot files a caller names.
//!
//! # Layout
//! - [`config`]: every hyperparameter, documented, with the paper's defaults.
//! - [`error`]: the crate's one error enum.
//! - [`nets`]: MLPs, trainable (candle) and plain (`f32` vectors); [`ops`]: a fast f32 tanh.
//! - [`dense`]: the small networks' training kernels: MLP forward and backward passes on flat
//!   f32 buffers over a register-tiled matrix product; [`reference`]: the same losses in
//!   candle, for tests and benchmarks.
//! - [`update`]: one update of the model trainer's inner loop, model and value steps on two
//!   threads.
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
//! ```no_run
//! use mscv_algo::{Algo, AlgoConfig, Learner, ModelTrainer, PolicyInference, ValueTrainer};
//! use mscv_algo::data::{synthetic_batch, windows_from_batch};
//! # fn main() -> mscv_algo::Result<()> {
//! let cfg = AlgoConfig::default();
//! cfg.validate()?;
//! let mut learner = Learner::new(cfg.clone(), 11, 3, 0)?;
//! let mut models = ModelTrainer::new(&cfg, 11, 3, candle_core::DType::F32, 1)?;
//! let mut values = ValueTrainer::new(&cfg, 11, candle_core::DType::F32, 2)?;
//! // actors act with the snapshot's plain-Rust copy; here a synthetic batch stands in
//! let bytes = learner.snapshot()?.to_bytes();
//! let _actor = PolicyInference::new(&mscv_algo::PolicySnapshot::from_bytes(&bytes)?)?;
//! let batch = synthetic_batch(learner.policy(), learner.version(), 5000, 7)?;
//! // before the first update: pretrain the model on the initial policy's data
//! models.pretrain(&windows_from_batch(&batch, cfg.model.window), cfg.model.pretrain_steps, cfg.model.minibatch)?;
//! // (continuously, in the model trainer: models.train_step(&windows),
//! //  values.train_step(&transitions, &PolicyDensity::new(&newest_policy)?))
//! let stats = learner.update(&batch, models.model(), values.value(), Algo::Mscv)?;
//! println!("k = {}, eta = {}, kl = {}", stats.k, stats.eta, stats.kl);
//! // the TRPO baseline instead: learner.update(&batch, models.model(), values.value(),
//! // Algo::Trpo) and then values.fit_on_policy(&batch)
//! # Ok(()) }
//! ```
//!
//! # Choices where ALGORITHM.md is silent
//! - **Normalizers.** The policy's statistics are frozen within an iteration and folded in
//!   after it (the recorded log pi_old stays consistent); the value net and the model own
//!   theirs, updated by their trainers, so a snapshot of each is self-contained and does not
//!   change meaning when the learner's statistics move (see [`normalizer`]).
//! - **Value targets** are normalized PopArt-style with the last layer rescaled to preserve
//!   outputs (`value.normalize_returns`): Adam at lr 1e-3 then fits returns in the hundreds as
//!   fast as returns of one.
//! - **TRPO baseline value fit**: sb3-contrib's (10 epochs of minibatch-128 Adam, lr 1e-3, on
//!   the GAE lambda-returns computed before the fit) plus observation and return normalization.
//! - **Fisher subsample**: evenly spaced rows, 20% of the batch (OpenAI baselines: every 5th).
//!   **Step size** uses the damped curvature x^T (F + 0.1 I) x, as baselines and sb3-contrib.
//! - **Fresh noise draws** (`mscv.noise = "fresh"`) replace eps only after step t: a'_t stays
//!   the real action, so the control variate is evaluated where the score function is.
//! - **k' and termination**: k' = min(k, steps left in the batch's trajectory); a trajectory
//!   cut by the batch or a policy change is bootstrapped at the cut like a truncation.
//! - **Advantages** are centered (a constant baseline), not scaled.
//! - **Initialisation**: orthogonal, gain sqrt(2) on hidden layers, 0.01 on the policy output
//!   (baselines / sb3), 1 elsewhere; log_std starts at 0.
//! - **Model**: ReLU, actions enter raw, the state loss uses (s^ - s) / std unclipped.
//!
//! # Speed
//! The learner's hot path runs on frozen parameters with hand-written adjoint and tangent
//! passes (fused bias + activation kernels, a rational f32 tanh) instead of candle's autodiff:
//! every op is batched over the whole batch, none loops over t. The small networks' training
//! (value fits, the model's K-step loss) runs on [`dense`]'s kernels, with every gradient
//! written out by hand; [`reference`] keeps candle's formulation of the same losses to test
//! and time them against. `learner-bench` measures both (docs/bench-learner.md,
//! docs/bench-kernels.md).

pub mod adam;
pub mod config;
pub mod data;
pub mod dense;
pub mod error;
pub mod exact;
pub mod fisher;
pub mod gae;
pub mod learner;
pub mod model;
pub mod mscv;
pub mod nets;
pub mod normalizer;
pub mod ops;
pub mod policy;
pub mod probe;
pub mod quality;
pub mod reference;
pub mod snapshot;
pub mod trpo;
pub mod update;
pub mod value;

pub use config::{Algo, AlgoConfig};
pub use error::{AlgoError, Result};
pub use learner::{Direction, IterationStats, Learner, PhaseTimings};
pub use model::{DynamicsModel, ModelSnapshot, ModelTrainer};
pub use policy::{GaussianPolicy, PolicyInference, PolicySnapshot};
pub use value::{ValueFunction, ValueSnapshot, ValueTrainer};
