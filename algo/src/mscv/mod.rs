//! The MSCV gradient estimator (ALGORITHM.md "The policy update, one iteration", steps 1-5).
//!
//! For every step t of the batch, all at once as rows of one tensor:
//!
//! 1. the learning signal A^_t from the real trajectory ([`Signal`]);
//! 2. the embedding: s'_t = s_t, a'_t = a_t, s'_{i+1} = s'_i + D(s'_i, a'_i),
//!    a'_{i+1} = mu_theta(s'_{i+1}) + exp(log_std) eps_{i+1} with the recorded eps, and
//!    Q-bar^(k)_t = sum_{j<k'} gamma^j r'_{t+j} + gamma^k' V(s'_{t+k'}), k' = min(k, steps
//!    left) where the trajectory was truncated or cut; where it *terminated*, as
//!    `mscv.episode_end` says ([`EpisodeEnd`]): the spec's first reading stops there without
//!    a bootstrap (biased), `imagine` rolls on past the end with fresh noise, `continuation`
//!    also weights each imagined step by the task's smoothed termination rule c(s');
//! 3. the dynamic rollout: the largest k <= k_max with Cov(A^, A-bar^(k)) > 0, eta = 1; none:
//!    eta = 0;
//! 4. G1 = (1/N) sum_t grad log pi(a_t|s_t) (A^_t - eta A-bar_t);
//! 5. G2 = (eta/N) sum_t grad^t Q-bar_t.
//!
//! The per-step stop-gradient of G2 is structural: theta enters row t's rollout only through
//! its first action a'_t = mu_theta(s_t) + exp(log_std) eps_t (numerically a_t); every later
//! action uses a frozen copy of theta_old, a function of its input s'_i only. The backward
//! pass is hand-written: BPTT carries the adjoint from Q-bar back through the reward head,
//! value net, model and later policy evaluations *in their inputs* to a'_t (model and value
//! parameters are constants), and then one adjoint pass through the policy network turns the
//! adjoint of mu_theta(s_t) from G1 and G2 together into g. One backward pass over the whole
//! batch, no per-step loop over t, no autodiff graph.
//!
//! # Layout
//! - `prepared`: the batch as tensors, the learning signal A^ and the coefficients of
//!   Q-bar^(k) (step 1 and the bookkeeping of step 2).
//! - `imagination`: the embedding, its rollout on frozen parameters and the hand-written
//!   BPTT back to a'_t (step 2 and the adjoint half of step 5).
//! - `selection`: the covariance test choosing k and eta (step 3).
//! - `gradient`: G1 + G2 and the surrogate the line search evaluates (steps 4-5).
//!
//! [`Signal`]: crate::config::Signal
//! [`EpisodeEnd`]: crate::config::EpisodeEnd

mod gradient;
mod host;
mod imagination;
mod prepared;
mod selection;

pub use gradient::{ControlVariate, EstimatorTimings, GradientEstimate, Objective, estimate};
pub use imagination::{Imagination, ModelStepError};
pub use prepared::Prepared;
pub use selection::{KSelection, covariance, select, select_k, variance};
