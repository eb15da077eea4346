//! The batch as the estimator sees it ([`Prepared`]): tensors, trajectory bookkeeping, the
//! learning signal A^_t, the noise ahead of each step and the coefficients of Q-bar^(k).
//!
//! Built once per iteration and read by every later phase; separate from the rollout because
//! it depends on the real trajectories only, never on the model.

use candle_core::{DType, Tensor};
use mscv_types::{Batch, StepEnd};
use rand::Rng;
use rand_distr::StandardNormal;

use super::host::sub;
use crate::config::{EpisodeEnd, Signal};
use crate::error::{AlgoError, Result};
use crate::gae::{self, StepValues};
use crate::nets::DEVICE;
use crate::normalizer::FrozenNorm;
use crate::policy::GaussianPolicy;
use crate::value::ValueFunction;

/// A batch as tensors plus the per-step bookkeeping every phase needs; built once per
/// iteration with the policy's frozen normalizer.
#[derive(Debug, Clone)]
pub struct Prepared {
    pub len: usize,
    pub dtype: DType,
    /// s_t, raw `[N, n]`.
    pub obs: Tensor,
    /// norm_pi(s_t) `[N, n]`.
    pub obs_n: Tensor,
    /// a_t `[N, m]`.
    pub actions: Tensor,
    /// eps_t `[N, m]`.
    pub noise: Tensor,
    /// log pi_old(a_t|s_t) as recorded `[N]`.
    pub logp_old: Tensor,
    pub rewards: Vec<f32>,
    pub ends: Vec<StepEnd>,
    /// Steps of t's trajectory from t on (1 at a boundary).
    pub steps_left: Vec<usize>,
    /// The trajectory through t ends in a termination (no bootstrap there).
    pub ends_in_termination: Vec<bool>,
    /// V(s_t) and V(s_{t+1}) (0 after termination).
    pub values: StepValues,
    pub policy_norm: FrozenNorm,
    noise_host: Vec<f32>,
    act_dim: usize,
}

impl Prepared {
    pub fn new(batch: &Batch, policy: &GaussianPolicy, value: &ValueFunction) -> Result<Self> {
        let (n, m) = (policy.obs_dim(), policy.act_dim());
        gae::check_batch(batch, n, m)?;
        if value.obs_dim() != n {
            return Err(AlgoError::BadShape {
                what: "value net input",
                got: value.obs_dim(),
                expected: n,
            });
        }
        let dtype = policy.dtype();
        let len = batch.len();
        let t = |v: &[f32], cols: usize| -> Result<Tensor> {
            Ok(Tensor::from_slice(v, (len, cols), &DEVICE)?.to_dtype(dtype)?)
        };
        let obs = t(&batch.obs, n)?;
        let policy_norm = policy.obs_norm.frozen(dtype)?;
        let obs_n = policy_norm.normalize(&obs)?;
        let steps_left = batch.steps_left();
        let ends_in_termination = (0..len)
            .map(|i| batch.ends[i + steps_left[i] - 1].terminated)
            .collect();
        Ok(Prepared {
            len,
            dtype,
            obs_n,
            obs,
            actions: t(&batch.actions, m)?,
            noise: t(&batch.noise, m)?,
            logp_old: Tensor::from_slice(&batch.logp, len, &DEVICE)?.to_dtype(dtype)?,
            rewards: batch.rewards.clone(),
            ends: batch.ends.clone(),
            steps_left,
            ends_in_termination,
            values: value.step_values(batch)?,
            policy_norm,
            noise_host: batch.noise.clone(),
            act_dim: m,
        })
    }

    /// A^_t for `signal`; `k` is the rollout length a `kstep` signal pairs with.
    pub fn signal(&self, signal: Signal, gamma: f64, lambda: f64, k: usize) -> Vec<f64> {
        let v = &self.values;
        match signal {
            Signal::Gae => gae::gae(&self.rewards, &self.ends, v, gamma, lambda),
            Signal::Full => sub(
                &gae::discounted_returns(&self.rewards, &self.ends, v, gamma),
                &v.v,
            ),
            Signal::Kstep => sub(
                &gae::kstep_returns(&self.rewards, &self.steps_left, v, gamma, k),
                &v.v,
            ),
        }
    }

    /// The rollout runs on past t's real end: it terminated and `end` imagines beyond it.
    fn imagines_past_end(&self, t: usize, end: EpisodeEnd) -> bool {
        end != EpisodeEnd::Realized && self.ends_in_termination[t]
    }

    /// eps_{t+j} for every t: the recorded one while t+j is in t's trajectory; past a
    /// termination that `end` imagines beyond, a fresh draw (no eps was recorded there, and a
    /// fresh one is, like the recorded ones, independent of a_t); zero past any other end
    /// (never used there: the coefficients of those steps are zero).
    pub(super) fn noise_ahead(
        &self,
        j: usize,
        end: EpisodeEnd,
        rng: &mut impl Rng,
    ) -> Result<Tensor> {
        let m = self.act_dim;
        let mut v = vec![0f32; self.len * m];
        for t in 0..self.len {
            let row = &mut v[t * m..(t + 1) * m];
            if j < self.steps_left[t] {
                row.copy_from_slice(&self.noise_host[(t + j) * m..(t + j + 1) * m]);
            } else if self.imagines_past_end(t, end) {
                row.iter_mut().for_each(|x| *x = rng.sample(StandardNormal));
            }
        }
        Ok(Tensor::from_vec(v, (self.len, m), &DEVICE)?.to_dtype(self.dtype)?)
    }

    /// Coefficients of Q-bar^(k): Q-bar^(k)_t = sum_j cr_j[t] r'_{t+j} + cv_j[t] V(s'_{t+j+1}),
    /// with cr_j = gamma^j for j < k' and cv_j = gamma^k' at j = k' - 1, except where t's
    /// trajectory terminated at k' and `end` is the spec's first reading (no bootstrap). Rows
    /// that `end` imagines past a termination have k' = k.
    ///
    /// With `lambda` (the lambda-matched form, [`CvForm::Lambda`]) the same sum is
    /// V(s_t) + sum_{j<k'} (gamma lambda)^j delta'_{t+j}: rewards weighted (gamma lambda)^j and
    /// the intermediate values gamma^{j+1} lambda^j (1 - lambda), the last gamma^k' lambda^(k'-1);
    /// lambda = 1 is Q-bar^(k).
    ///
    /// [`CvForm::Lambda`]: crate::config::CvForm::Lambda
    pub(super) fn qbar_coefficients(
        &self,
        k: usize,
        gamma: f64,
        lambda: f64,
        end: EpisodeEnd,
    ) -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
        let mut cr = vec![vec![0.0; self.len]; k];
        let mut cv = vec![vec![0.0; self.len]; k];
        for t in 0..self.len {
            if self.imagines_past_end(t, end) {
                for j in 0..k {
                    cr[j][t] = (gamma * lambda).powi(j as i32);
                    if j + 1 < k {
                        cv[j][t] =
                            gamma.powi(j as i32 + 1) * lambda.powi(j as i32) * (1.0 - lambda);
                    }
                }
                cv[k - 1][t] = gamma.powi(k as i32) * lambda.powi(k as i32 - 1);
                continue;
            }
            let kk = k.min(self.steps_left[t]);
            for (j, c) in cr.iter_mut().enumerate().take(kk) {
                c[t] = (gamma * lambda).powi(j as i32);
            }
            for (j, c) in cv.iter_mut().enumerate().take(kk - 1) {
                c[t] = gamma.powi(j as i32 + 1) * lambda.powi(j as i32) * (1.0 - lambda);
            }
            let terminated = kk == self.steps_left[t] && self.ends_in_termination[t];
            if !terminated {
                cv[kk - 1][t] = gamma.powi(kk as i32) * lambda.powi(kk as i32 - 1);
            }
        }
        (cr, cv)
    }
}
