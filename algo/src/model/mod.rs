//! The residual multi-step dynamics model (ALGORITHM.md "Objects", section 5 of the paper):
//!
//! - `s' = s + D_phi(s, a)`: D is an MLP on `[norm_m(s), a]` predicting the **normalized**
//!   delta, de-normalized with the model's running delta statistics;
//! - `r^ = R_phi(s, a, s')`: the reward head, an MLP on `[norm_m(s), a, norm_m(s')]`.
//!
//! Unrolled for k steps it is the paper's RNN. The model owns its observation and delta
//! statistics (see `normalizer`); actions enter raw.
//!
//! Training (ALGORITHM.md "Model training"): windows of K real steps, unrolled with the real
//! actions, loss `mean_j |norm(s^_{j+1}) - norm(s_{j+1})|^2 + alpha (r_j - r^_j)^2`. The state
//! term uses the difference scaled by 1/std without the clip, so that outliers still get a
//! gradient; it equals the normalized difference wherever nothing is clipped.
//!
//! The loss and its backpropagation through the K-step unroll are written out by hand on the
//! dense kernels ([`Unroll`]); the learner uses the model as candle tensors ([`ModelGraph`]).

mod dynamics;
mod trainer;
mod unroll;

pub use dynamics::{DynamicsModel, ModelGraph, ModelSnapshot};
pub use trainer::{ModelStats, ModelTrainer};
pub use unroll::{ModelView, Unroll, WindowView};
