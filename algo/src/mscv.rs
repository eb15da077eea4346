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

use std::time::Instant;

use candle_core::{DType, Tensor};
use mscv_types::{Batch, StepEnd};
use rand::Rng;
use rand_distr::StandardNormal;

use crate::config::{AlgoConfig, CvForm, EpisodeEnd, EtaRule, HealthyBound, RolloutNoise, Signal};
use crate::error::{AlgoError, Result, ensure_all_finite};
use crate::exact::{self, SharedExactModel};
use crate::gae::{self, StepValues};
use crate::model::{DynamicsModel, ModelGraph};
use crate::nets::{Cache, DEVICE};
use crate::normalizer::FrozenNorm;
use crate::policy::{GaussianPolicy, PolicyParams, mean_kl};
use crate::value::{FrozenValue, ValueFunction};

fn tensor(v: Vec<f64>, dtype: DType) -> Result<Tensor> {
    let n = v.len();
    Ok(Tensor::from_vec(v, n, &DEVICE)?.to_dtype(dtype)?)
}

fn to_host(t: &Tensor) -> Result<Vec<f64>> {
    Ok(t.to_dtype(DType::F64)?.to_vec1()?)
}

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
    fn noise_ahead(&self, j: usize, end: EpisodeEnd, rng: &mut impl Rng) -> Result<Tensor> {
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
    fn qbar_coefficients(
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

fn sub(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x - y).collect()
}

fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len().max(1) as f64
}

/// Population covariance.
pub fn covariance(x: &[f64], y: &[f64]) -> f64 {
    let (mx, my) = (mean(x), mean(y));
    x.iter()
        .zip(y)
        .map(|(a, b)| (a - mx) * (b - my))
        .sum::<f64>()
        / x.len().max(1) as f64
}

/// Population variance.
pub fn variance(x: &[f64]) -> f64 {
    covariance(x, x)
}

/// Multiplies by an optional elementwise derivative (`None` = identity).
fn scale_by(g: &Tensor, d: &Option<Tensor>) -> candle_core::Result<Tensor> {
    match d {
        Some(d) => g.mul(d),
        None => Ok(g.clone()),
    }
}

/// log sigmoid(u) and 1 - sigmoid(u) (its derivative), stable for large |u|.
fn log_sigmoid(u: f64) -> (f64, f64) {
    if u > 0.0 {
        let e = (-u).exp();
        (-e.ln_1p(), e / (1.0 + e))
    } else {
        let e = u.exp();
        (u - e.ln_1p(), 1.0 / (1.0 + e))
    }
}

/// The smoothed healthy region at raw states `s` (`[R, n]`): c(s) `[R]` and d log c / d s
/// `[R, n]`, c = prod sigmoid((s_i - lo) / w) sigmoid((hi - s_i) / w). Evaluated on the host:
/// a few bounds per row cost less than the tensor plumbing.
fn soft_alive(bounds: &[HealthyBound], s: &Tensor) -> Result<(Tensor, Tensor)> {
    let (rows, n) = s.dims2()?;
    let dtype = s.dtype();
    let host = to_host(&s.flatten_all()?)?;
    let mut c = vec![0.0; rows];
    let mut d = vec![0.0; rows * n];
    for r in 0..rows {
        let mut log_c = 0.0;
        for b in bounds {
            let x = host[r * n + b.index];
            if let Some(lo) = b.lo {
                let (l, dl) = log_sigmoid((x - lo) / b.width);
                log_c += l;
                d[r * n + b.index] += dl / b.width;
            }
            if let Some(hi) = b.hi {
                let (l, dl) = log_sigmoid((hi - x) / b.width);
                log_c += l;
                d[r * n + b.index] -= dl / b.width;
            }
        }
        c[r] = log_c.exp();
    }
    Ok((
        tensor(c, dtype)?,
        Tensor::from_vec(d, (rows, n), &DEVICE)?.to_dtype(dtype)?,
    ))
}

/// What the adjoint pass needs from imagined step j.
struct StepCache {
    /// The learned model: D and R on `[norm(s'_j), a'_j]` and
    /// `[norm(s'_j), a'_j, norm(s'_{j+1})]`; the exact one: d(s'_{j+1}, r'_j) / d(s'_j, a'_j)
    /// per row.
    model: StepModelCache,
    /// V on norm_v(s'_{j+1}) and norm_v's derivative there.
    v: Cache,
    v_norm: Option<Tensor>,
    /// The later policy on norm_pi(s'_{j+1}) (when there is an action a'_{j+1}).
    p: Option<(Cache, Option<Tensor>)>,
}

enum StepModelCache {
    Learned { d: Cache, r: Cache },
    Exact { jacobian: Vec<f64> },
}

/// An imagined rollout's outputs, and (when kept) what its adjoint pass needs.
pub(crate) struct Rollout {
    /// r'_{t+j}, `[R]` each.
    rewards: Vec<Tensor>,
    /// V(s'_{t+j+1}), `[R]` each.
    values: Vec<Tensor>,
    steps: Vec<StepCache>,
    /// norm_m's derivative at s'_{t+j}, j = 0..=k.
    model_norm: Vec<Option<Tensor>>,
    /// s'_{t+j+1} in the model's normalized units, `[R, n]` each: what the model error
    /// along the real trajectory is measured on.
    states_n: Vec<Tensor>,
    /// With a continuation: c(s'_{t+j+1}) `[R]` and d log c / d s' `[R, n]` there.
    alive: Vec<(Tensor, Tensor)>,
}

/// Everything frozen that an imagined rollout needs, built once per iteration so that the
/// gradient and every line-search trial see the same model, value, noise and later policy.
///
/// The rollout runs on frozen parameters with hand-written adjoints instead of an autodiff
/// graph: candle's backward computes gradients for constant weights too and allocates a zero
/// gradient per node, which made the BPTT several times the cost of the forward pass.
#[derive(Debug, Clone)]
pub struct Imagination {
    obs: Tensor,
    policy_norm: FrozenNorm,
    /// theta_old, frozen: the policy at steps after t.
    later: PolicyParams,
    later_std: Tensor,
    model: ModelGraph,
    /// With `mscv.model = "exact"`: the simulator, which then replaces `model`'s D and R.
    exact: Option<SharedExactModel>,
    value: FrozenValue,
    /// eps for steps t+1 .. t+k_max-1, one `[N * draws, m]` tensor each.
    eps_ahead: Vec<Tensor>,
    /// (cr_j, cv_j) of Q-bar^(k) for k = 1..=k_max, each `[N * draws]`.
    coefficients: Vec<Vec<(Tensor, Tensor)>>,
    /// The smoothed termination rule weighting each imagined step (`continuation`; empty: c = 1).
    continuation: Vec<HealthyBound>,
    draws: usize,
    len: usize,
    obs_dim: usize,
    act_dim: usize,
}

impl Imagination {
    pub fn new(
        p: &Prepared,
        policy: &GaussianPolicy,
        model: &DynamicsModel,
        exact: Option<&SharedExactModel>,
        value: &ValueFunction,
        cfg: &AlgoConfig,
        rng: &mut impl Rng,
    ) -> Result<Self> {
        if let Some(e) = exact
            && (e.obs_dim() != policy.obs_dim() || e.act_dim() != policy.act_dim())
        {
            return Err(AlgoError::BadShape {
                what: "exact model obs_dim/act_dim",
                got: e.obs_dim() * 1000 + e.act_dim(),
                expected: policy.obs_dim() * 1000 + policy.act_dim(),
            });
        }
        if model.obs_dim() != policy.obs_dim() || model.act_dim() != policy.act_dim() {
            return Err(AlgoError::BadShape {
                what: "model obs_dim/act_dim",
                got: model.obs_dim() * 1000 + model.act_dim(),
                expected: policy.obs_dim() * 1000 + policy.act_dim(),
            });
        }
        if model.dtype() != p.dtype || value.dtype() != p.dtype {
            return Err(AlgoError::DType(format!(
                "policy {:?}, model {:?}, value {:?}",
                p.dtype,
                model.dtype(),
                value.dtype()
            )));
        }
        let k_max = cfg.mscv.k_max;
        let end = cfg.mscv.episode_end;
        let continuation = match end {
            EpisodeEnd::Continuation => cfg.mscv.continuation.bounds.clone(),
            _ => Vec::new(),
        };
        if let Some(b) = continuation.iter().find(|b| b.index >= policy.obs_dim()) {
            return Err(AlgoError::BadShape {
                what: "mscv.continuation bound index",
                got: b.index,
                expected: policy.obs_dim(),
            });
        }
        let draws = match cfg.mscv.noise {
            RolloutNoise::Recorded => 1,
            RolloutNoise::Fresh => cfg.mscv.draws,
        };
        let rows = p.len * draws;
        let m = policy.act_dim();
        let mut eps_ahead = Vec::with_capacity(k_max.saturating_sub(1));
        for j in 1..k_max {
            eps_ahead.push(match cfg.mscv.noise {
                RolloutNoise::Recorded => p.noise_ahead(j, end, rng)?,
                RolloutNoise::Fresh => {
                    let v: Vec<f64> = (0..rows * m).map(|_| rng.sample(StandardNormal)).collect();
                    Tensor::from_vec(v, (rows, m), &DEVICE)?.to_dtype(p.dtype)?
                }
            });
        }
        let mut coefficients = Vec::with_capacity(k_max);
        for k in 1..=k_max {
            let lambda = match cfg.mscv.cv_form {
                CvForm::Qbar => 1.0,
                CvForm::Lambda => cfg.gae_lambda,
            };
            let (cr, cv) = p.qbar_coefficients(k, cfg.gamma, lambda, end);
            let rep = |v: &Vec<f64>| tensor(v.repeat(draws), p.dtype);
            coefficients.push(
                cr.iter()
                    .zip(&cv)
                    .map(|(r, v)| Ok((rep(r)?, rep(v)?)))
                    .collect::<Result<Vec<_>>>()?,
            );
        }
        let obs = if draws == 1 {
            p.obs.clone()
        } else {
            Tensor::cat(&vec![&p.obs; draws], 0)?
        };
        let later = policy.detached()?;
        Ok(Imagination {
            obs,
            policy_norm: p.policy_norm.clone(),
            later_std: later.log_std.exp()?,
            later,
            model: model.frozen()?,
            exact: exact.cloned(),
            value: value.frozen()?,
            eps_ahead,
            coefficients,
            continuation,
            draws,
            len: p.len,
            obs_dim: policy.obs_dim(),
            act_dim: m,
        })
    }

    /// The embedding for k steps from s'_t = s_t and a'_t = `a0` (`[N, m]`): each step is
    /// s'_{j+1} = s'_j + D(s'_j, a'_j), r'_j = R(s'_j, a'_j, s'_{j+1}), V(s'_{j+1}) and
    /// a'_{j+1} = mu_old(s'_{j+1}) + exp(log_std_old) eps_{t+j+1}. `keep` keeps what the
    /// adjoint pass needs. The wall time of each step is pushed onto `step_secs`.
    fn rollout(
        &self,
        a0: &Tensor,
        k: usize,
        keep: bool,
        step_secs: &mut Vec<f64>,
    ) -> Result<Rollout> {
        let mut s = self.obs.clone();
        let mut a = if self.draws == 1 {
            a0.clone()
        } else {
            Tensor::cat(&vec![a0; self.draws], 0)?
        };
        let g = &self.model;
        let (mut sn, mut sn_d) = g.obs.normalize_with_grad(&s)?;
        let mut out = Rollout {
            rewards: Vec::with_capacity(k),
            values: Vec::with_capacity(k),
            steps: Vec::with_capacity(k),
            model_norm: vec![sn_d.clone()],
            states_n: Vec::with_capacity(k),
            alive: Vec::new(),
        };
        for j in 0..k {
            let start = Instant::now();
            let (s_next, sn_next, sn_next_d, r, mc) = match &self.exact {
                None => {
                    let x = Tensor::cat(&[&sn, &a], 1)?;
                    let (d, dc) = if keep {
                        let (d, c) = g.d.forward_cached(&x)?;
                        (d, Some(c))
                    } else {
                        (g.d.forward_frozen(&x)?, None)
                    };
                    let s_next = s.add(&g.delta.denormalize(&d)?)?;
                    let (sn_next, sn_next_d) = g.obs.normalize_with_grad(&s_next)?;
                    let y = Tensor::cat(&[&sn, &a, &sn_next], 1)?;
                    let (r, rc) = if keep {
                        let (r, rc) = g.r.forward_cached(&y)?;
                        (r, Some(rc))
                    } else {
                        (g.r.forward_frozen(&y)?, None)
                    };
                    let mc = dc.zip(rc).map(|(d, r)| StepModelCache::Learned { d, r });
                    (s_next, sn_next, sn_next_d, r.squeeze(1)?, mc)
                }
                Some(e) => {
                    let (rows, n) = s.dims2()?;
                    let st = exact::step(
                        e.as_ref(),
                        &to_host(&s.flatten_all()?)?,
                        &to_host(&a.flatten_all()?)?,
                        keep,
                    )?;
                    let s_next =
                        Tensor::from_vec(st.next, (rows, n), &DEVICE)?.to_dtype(s.dtype())?;
                    let mc = st
                        .jacobian
                        .map(|jacobian| StepModelCache::Exact { jacobian });
                    // normalized as the learned model would, for the error along the real
                    // trajectory (rounding, by construction)
                    let (sn_next, sn_next_d) = g.obs.normalize_with_grad(&s_next)?;
                    (
                        s_next,
                        sn_next,
                        sn_next_d,
                        tensor(st.reward, s.dtype())?,
                        mc,
                    )
                }
            };
            let (vn, vn_d) = self.value.norm.normalize_with_grad(&s_next)?;
            let (v, vc) = if keep {
                let (v, vc) = self.value.params.forward_cached(&vn)?;
                (v, Some(vc))
            } else {
                (self.value.params.forward_frozen(&vn)?, None)
            };
            out.rewards.push(r);
            out.values
                .push(v.squeeze(1)?.affine(self.value.scale, self.value.shift)?);
            let mut pc = None;
            if j + 1 < k {
                // a'_{t+j+1} = mu_old(s') + exp(log_std_old) eps_{t+j+1}: constant in theta,
                // a function of s'
                let (pn, pn_d) = self.policy_norm.normalize_with_grad(&s_next)?;
                let mu = if keep {
                    let (mu, c) = self.later.mu.forward_cached(&pn)?;
                    pc = Some((c, pn_d));
                    mu
                } else {
                    self.later.mu.forward_frozen(&pn)?
                };
                a = mu.add(&self.eps_ahead[j].broadcast_mul(&self.later_std)?)?;
            }
            if let (Some(model), Some(v)) = (mc, vc) {
                out.steps.push(StepCache {
                    model,
                    v,
                    v_norm: vn_d,
                    p: pc,
                });
                out.model_norm.push(sn_next_d.clone());
            }
            out.states_n.push(sn_next.clone());
            if !self.continuation.is_empty() {
                out.alive.push(soft_alive(&self.continuation, &s_next)?);
            }
            s = s_next;
            sn = sn_next;
            sn_d = sn_next_d;
            step_secs.push(start.elapsed().as_secs_f64());
        }
        let _ = sn_d;
        Ok(out)
    }

    /// Q-bar^(kk) for kk = 1..=k from a rollout: sum_j cr_j r'_j + cv_j V(s'_{j+1}), the mean
    /// over draws, `[N]` each.
    fn qbar_of(&self, ro: &Rollout, k: usize) -> Result<Vec<Tensor>> {
        let mut out = Vec::with_capacity(k);
        for kk in 1..=k {
            let mut q: Option<Tensor> = None;
            for (j, (cr, cv)) in self.coefficients[kk - 1].iter().enumerate() {
                let (wr, wv) = ro.continued(j, cr, cv)?;
                let term = ro.rewards[j].mul(&wr)?.add(&ro.values[j].mul(&wv)?)?;
                q = Some(match q {
                    None => term,
                    Some(q) => q.add(&term)?,
                });
            }
            let q = q.expect("k >= 1");
            out.push(if self.draws == 1 {
                q
            } else {
                q.reshape((self.draws, self.len))?.mean(0)?
            });
        }
        Ok(out)
    }

    /// Q-bar^(kk)_t for kk = 1..=k (each `[N]`) from the embedding that starts at a'_t = `a0`,
    /// forward only.
    pub fn qbar(&self, a0: &Tensor, k: usize) -> Result<Vec<Tensor>> {
        let ro = self.rollout(a0, k, false, &mut Vec::new())?;
        self.qbar_of(&ro, k)
    }

    /// The adjoint of a'_t (`[N, m]`) for the objective `weight * sum_t Q-bar^(k)_t`: BPTT
    /// from step k-1 back to step 0 through reward head, value net, model and the later
    /// policy evaluations, all in their inputs only.
    fn adjoint_a0(&self, ro: &Rollout, k: usize, weight: f64) -> Result<Tensor> {
        let (n, m) = (self.obs_dim, self.act_dim);
        let g = &self.model;
        let coef = &self.coefficients[k - 1];
        let weights = (0..k)
            .map(|j| ro.continued(j, &coef[j].0, &coef[j].1))
            .collect::<Result<Vec<_>>>()?;
        // with a continuation, c(s'_{j+1}) scales every term from r'_{j+1} and V(s'_{j+1}) on:
        // d Q-bar / d s'_{j+1} gains (that tail of Q-bar) * d log c / d s'_{j+1}
        let mut tails = vec![None; k];
        if !ro.alive.is_empty() {
            let mut tail: Option<Tensor> = None;
            for j in (0..k).rev() {
                let (wr, wv) = &weights[j];
                let v_term = ro.values[j].mul(wv)?;
                tail = Some(match tail {
                    None => v_term,
                    Some(t) => t.add(&v_term)?,
                });
                tails[j] = tail.clone();
                let r_term = ro.rewards[j].mul(wr)?;
                tail = Some(tail.expect("set above").add(&r_term)?);
            }
        }
        // contributions to the adjoint of s'_{j+1} from step j+1 (its D, R and policy)
        let mut carry: Option<Tensor> = None;
        for j in (0..k).rev() {
            let st = &ro.steps[j];
            let (cr, cv) = &weights[j];
            // V(s'_{j+1}) = scale * net + shift with weight cv_j
            let g_v = cv.affine(weight * self.value.scale, 0.0)?.unsqueeze(1)?;
            let g_vn = scale_by(&self.value.params.backward_input(&st.v, &g_v)?, &st.v_norm)?;
            // the adjoint of s'_{j+1}: `g` (V's and R's parts), then the continuation's, then
            // step j+1's
            let mut downstream = |mut g: Tensor| -> Result<Tensor> {
                if let Some(tail) = &tails[j] {
                    let g_c = ro.alive[j]
                        .1
                        .broadcast_mul(&tail.affine(weight, 0.0)?.unsqueeze(1)?)?;
                    g = g.add(&g_c)?;
                }
                if let Some(c) = carry.take() {
                    g = g.add(&c)?;
                }
                Ok(g)
            };
            let (g_a, g_s) = match &st.model {
                StepModelCache::Learned { d, r } => {
                    // r'_j = R(norm s'_j, a'_j, norm s'_{j+1}) with weight cr_j
                    let g_r = cr.affine(weight, 0.0)?.unsqueeze(1)?;
                    let g_y = g.r.backward_input(r, &g_r)?;
                    let g_sn_r = g_y.narrow(1, 0, n)?;
                    let g_a_r = g_y.narrow(1, n, m)?;
                    let g_snn = g_y.narrow(1, n + m, n)?;
                    let g_s1 = downstream(g_vn.add(&scale_by(&g_snn, &ro.model_norm[j + 1])?)?)?;
                    // s'_{j+1} = s'_j + denorm(D(norm s'_j, a'_j))
                    let g_d = if g.delta.enabled {
                        g_s1.broadcast_mul(&g.delta.std)?
                    } else {
                        g_s1.clone()
                    };
                    let g_x = g.d.backward_input(d, &g_d)?;
                    let g_a = g_a_r.add(&g_x.narrow(1, n, m)?)?;
                    if j == 0 {
                        return Ok(g_a);
                    }
                    let g_sn = g_sn_r.add(&g_x.narrow(1, 0, n)?)?;
                    (g_a, g_s1.add(&scale_by(&g_sn, &ro.model_norm[j])?)?)
                }
                StepModelCache::Exact { jacobian } => {
                    // (s'_{j+1}, r'_j) = step(s'_j, a'_j): one transposed Jacobian product
                    let g_s1 = downstream(g_vn)?;
                    let (rows, dtype) = (g_s1.dim(0)?, g_s1.dtype());
                    let g_r = to_host(&cr.affine(weight, 0.0)?)?;
                    let g_in = exact::transpose_product(
                        jacobian,
                        &to_host(&g_s1.flatten_all()?)?,
                        &g_r,
                        n,
                        m,
                    );
                    let g_in = Tensor::from_vec(g_in, (rows, n + m), &DEVICE)?.to_dtype(dtype)?;
                    let g_a = g_in.narrow(1, n, m)?.contiguous()?;
                    if j == 0 {
                        return Ok(g_a);
                    }
                    (g_a, g_in.narrow(1, 0, n)?.contiguous()?)
                }
            };
            let mut g_s = g_s;
            // a'_j = mu_old(norm_pi s'_j) + sigma_old eps: the policy is constant in theta
            // here, only its input carries the gradient
            let (pc, pn_d) = ro.steps[j - 1].p.as_ref().expect("an action after step 0");
            let g_pn = scale_by(&self.later.mu.backward_input(pc, &g_a.contiguous()?)?, pn_d)?;
            g_s = g_s.add(&g_pn)?;
            carry = Some(g_s);
        }
        unreachable!("k >= 1")
    }
}

/// The outcome of the dynamic rollout (ALGORITHM.md step 3).
#[derive(Debug, Clone, PartialEq)]
pub struct KSelection {
    /// The chosen k (k_max when no k passes the test, for reporting; with
    /// `mscv.control_variate = false`, the k the test chose although eta is 0).
    pub k: usize,
    pub eta: f64,
    /// Cov(A^, A-bar^(k)) for k = 1..=k_max.
    pub cov: Vec<f64>,
    /// corr(A^, A-bar^(k)) for k = 1..=k_max.
    pub corr: Vec<f64>,
}

/// The paper's rule: the largest k with Cov(A^(k), A-bar^(k)) > 0 and eta = 1; none: eta = 0.
/// `a_hat[k-1]` and `a_bar[k-1]` belong to rollout length k. `fixed` skips the test: that k,
/// eta = 1. See [`select`] for the rule of `mscv.eta_rule`.
pub fn select_k(a_hat: &[&[f64]], a_bar: &[Vec<f64>], fixed: Option<usize>) -> KSelection {
    select(a_hat, a_bar, fixed, EtaRule::Paper)
}

/// k and eta by `rule` ([`EtaRule`]); `fixed` fixes k (and, for the paper's rule, eta = 1).
pub fn select(
    a_hat: &[&[f64]],
    a_bar: &[Vec<f64>],
    fixed: Option<usize>,
    rule: EtaRule,
) -> KSelection {
    let cov: Vec<f64> = a_hat
        .iter()
        .zip(a_bar)
        .map(|(h, b)| covariance(h, b))
        .collect();
    let corr: Vec<f64> = a_hat
        .iter()
        .zip(a_bar)
        .zip(&cov)
        .map(|((h, b), c)| c / (variance(h) * variance(b)).sqrt().max(1e-300))
        .collect();
    let k_max = a_bar.len();
    // eta* = Cov / Var(A-bar), clipped to [0, 1]
    let optimal = |k: usize| (cov[k - 1] / variance(&a_bar[k - 1]).max(1e-300)).clamp(0.0, 1.0);
    let (k, eta) = match (rule, fixed) {
        (EtaRule::Paper, Some(k)) => (k, 1.0),
        (EtaRule::Paper, None) => match (1..=k_max).rev().find(|&k| cov[k - 1] > 0.0) {
            Some(k) => (k, 1.0),
            None => (k_max, 0.0),
        },
        (EtaRule::Optimal, Some(k)) => (k, optimal(k)),
        (EtaRule::Optimal, None) => {
            let best = (1..=k_max)
                .filter(|&k| cov[k - 1] > 0.0)
                .max_by(|&a, &b| corr[a - 1].total_cmp(&corr[b - 1]));
            match best {
                Some(k) => (k, optimal(k)),
                None => (k_max, 0.0),
            }
        }
    };
    KSelection { k, eta, cov, corr }
}

/// How far the embedding drifts from the real trajectory it embeds, per imagined step: the
/// model's multi-step error on the fresh batch, with the policy's own feedback.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelStepError {
    /// Mean over t and state dimensions of (s'_{t+j} - s_{t+j})^2 in the model's normalized
    /// units (1 = an error as large as the spread of the states), for j = this step + 1.
    pub state_nmse: f64,
    /// Mean of (r'_{t+j-1} - r_{t+j-1})^2 over Var(r): 1 = no better than the mean reward.
    pub reward_nmse: f64,
}

impl Rollout {
    /// The weights of r'_{t+j} and V(s'_{t+j+1}) in Q-bar: (cr_j, cv_j), times the
    /// continuation C_j = prod_{i=1..j} c(s'_{t+i}) for the reward and C_{j+1} for the value
    /// when there is one.
    fn continued(&self, j: usize, cr: &Tensor, cv: &Tensor) -> Result<(Tensor, Tensor)> {
        if self.alive.is_empty() {
            return Ok((cr.clone(), cv.clone()));
        }
        let mut c = self.alive[0].0.clone();
        for a in &self.alive[1..j.max(1)] {
            c = c.mul(&a.0)?;
        }
        // c = C_j for j >= 1 (C_0 = 1); C_{j+1} = C_j c(s'_{t+j+1})
        let (wr, c_next) = if j == 0 {
            (cr.clone(), c)
        } else {
            (cr.mul(&c)?, c.mul(&self.alive[j].0)?)
        };
        Ok((wr, cv.mul(&c_next)?))
    }

    /// The error of each imagined step against the real trajectory, where the embedding
    /// reproduces it exactly under an exact model: every step with recorded noise, only the
    /// first with fresh noise (its action is the real one; later ones are not, by design).
    /// Steps past the end of t's trajectory are left out.
    fn model_error(
        &self,
        p: &Prepared,
        norm: &FrozenNorm,
        noise: RolloutNoise,
    ) -> Result<Vec<ModelStepError>> {
        let n = p.obs_n.dim(1)?;
        let real = to_host(&norm.normalize(&p.obs)?.flatten_all()?)?;
        let r_mean = p.rewards.iter().map(|&r| r as f64).sum::<f64>() / p.len.max(1) as f64;
        let r_var = p
            .rewards
            .iter()
            .map(|&r| (r as f64 - r_mean).powi(2))
            .sum::<f64>()
            / p.len.max(1) as f64;
        let steps = match noise {
            RolloutNoise::Recorded => self.states_n.len(),
            RolloutNoise::Fresh => 1,
        };
        let mut out = Vec::with_capacity(steps);
        for j in 0..steps {
            let imagined = to_host(&self.states_n[j].flatten_all()?)?;
            let rewards = to_host(&self.rewards[j])?;
            let (mut se, mut ns, mut re, mut nr) = (0.0, 0usize, 0.0, 0usize);
            for t in 0..p.len {
                // r'_{t+j} is the (j+1)-th imagined reward; r_{t+j} is real while j < steps_left
                if j < p.steps_left[t] {
                    re += (rewards[t] - p.rewards[t + j] as f64).powi(2);
                    nr += 1;
                }
                // s'_{t+j+1} against s_{t+j+1}, stored while j + 1 < steps_left
                if j + 1 < p.steps_left[t] {
                    let a = &imagined[t * n..(t + 1) * n];
                    let b = &real[(t + j + 1) * n..(t + j + 2) * n];
                    se += a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>();
                    ns += n;
                }
            }
            out.push(ModelStepError {
                state_nmse: if ns > 0 { se / ns as f64 } else { f64::NAN },
                reward_nmse: if nr > 0 {
                    re / nr as f64 / r_var.max(1e-300)
                } else {
                    f64::NAN
                },
            });
        }
        Ok(out)
    }
}

/// Wall time of the estimator's phases, seconds.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EstimatorTimings {
    /// V over the batch and the learning signal.
    pub advantages: f64,
    /// Policy forward pass and log-density over the batch.
    pub policy_forward: f64,
    /// Each imagined step j = 0..k_max-1 of the embedding (model, reward, value, next action).
    pub embedding_steps: Vec<f64>,
    /// Q-bar^(k), A-bar^(k), the covariance test.
    pub selection: f64,
    /// The one backward pass giving G1 + G2: BPTT to a'_t, then the policy's adjoint.
    pub gradient: f64,
    /// With `split`: the BPTT part alone (G2's adjoint of a'_t).
    pub bptt: f64,
}

/// The log-density of the recorded actions under frozen parameters, with the standardized
/// residual z = (a - mu) / sigma its gradient needs.
fn log_density(
    params: &PolicyParams,
    obs_n: &Tensor,
    actions: &Tensor,
) -> Result<(Tensor, Tensor, Tensor)> {
    let m = params.log_std.dim(0)? as f64;
    let mu = params.mu.forward_frozen(obs_n)?;
    let std = params.log_std.exp()?;
    let z = actions.sub(&mu)?.broadcast_div(&std)?;
    let logp = z
        .sqr()?
        .sum(1)?
        .affine(-0.5, -0.5 * m * (2.0 * std::f64::consts::PI).ln())?
        .broadcast_sub(&params.log_std.sum_all()?)?;
    Ok((mu, z, logp))
}

/// The surrogate L and the KL, to be evaluated at any theta during the line search.
#[derive(Debug, Clone)]
pub struct Objective {
    prepared: Prepared,
    imagination: Option<Imagination>,
    /// A^_t - eta A-bar_t (centered if configured), `[N]`.
    c: Tensor,
    eta: f64,
    k: usize,
    mu_old: Tensor,
    log_std_old: Tensor,
}

impl Objective {
    /// L(theta) = mean_t[rho_t (A^_t - eta A-bar_t)] + eta mean_t[Q-bar_t(theta at step t only)]
    /// with rho_t = pi_theta(a_t|s_t) / pi_old(a_t|s_t); its gradient at theta_old is g.
    /// `params` should be frozen (`GaussianPolicy::detached`).
    pub fn surrogate(&self, params: &PolicyParams) -> Result<f64> {
        let p = &self.prepared;
        let (mu, _, logp) = log_density(params, &p.obs_n, &p.actions)?;
        let rho = logp.sub(&p.logp_old)?.exp()?;
        let mut l = rho
            .mul(&self.c)?
            .mean_all()?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()?;
        if self.eta != 0.0
            && let Some(im) = &self.imagination
        {
            // a'_t with theta; every later step keeps theta_old
            let a0 = params.action(&mu, &p.noise)?;
            let q = im.qbar(&a0, self.k)?.pop().expect("k >= 1");
            l += self.eta * q.mean_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        }
        Ok(l)
    }

    /// Mean over the batch of KL(pi_old || pi_theta).
    pub fn kl(&self, params: &PolicyParams) -> Result<f64> {
        let mu = params.mu.forward_frozen(&self.prepared.obs_n)?;
        Ok(
            mean_kl(&self.mu_old, &self.log_std_old, &mu, &params.log_std)?
                .to_dtype(DType::F64)?
                .to_scalar()?,
        )
    }

    pub fn prepared(&self) -> &Prepared {
        &self.prepared
    }
}

/// One iteration's gradient, with what the update must log.
#[derive(Debug, Clone)]
pub struct GradientEstimate {
    /// g = G1 + G2, flat in `GaussianPolicy::vars` order.
    pub g: Vec<f64>,
    /// G1 and G2 separately, when asked for.
    pub g1: Option<Vec<f64>>,
    pub g2: Option<Vec<f64>>,
    pub selection: KSelection,
    /// A^ for the chosen k.
    pub a_hat: Vec<f64>,
    /// A-bar^(k) for the chosen k (empty for TRPO).
    pub a_bar: Vec<f64>,
    /// Var(A^ - eta A-bar) / Var(A^).
    pub var_ratio: f64,
    /// 1 - Var(R - V) / Var(R) over the batch, R the discounted return to the end of each
    /// trajectory (bootstrapped with V where it was cut, not terminated).
    pub value_explained_variance: f64,
    /// The model's error along the batch's real trajectories, per imagined step (empty for
    /// TRPO; only the first step with fresh noise).
    pub model_error: Vec<ModelStepError>,
    /// L(theta_old).
    pub surrogate_old: f64,
    pub timings: EstimatorTimings,
    /// What came out non-finite with the control variate, when this estimate fell back to
    /// eta = 0 (the plain TRPO gradient) for that reason.
    pub fallback: Option<&'static str>,
}

/// Whether the estimate uses the model (MSCV) or forces eta = 0 (TRPO).
#[derive(Debug, Clone, Copy)]
pub enum ControlVariate<'a> {
    Model(&'a DynamicsModel),
    /// The simulator steps the imagined rollout (`mscv.model = "exact"`); the learned model
    /// only lends its normalizer to the model-error diagnostics.
    Exact(&'a DynamicsModel, &'a SharedExactModel),
    None,
}

/// Steps 1-5: the gradient g = G1 + G2 at the policy's current theta, and the objective the
/// line search evaluates. `split` also returns G1 and G2 separately (tests, benchmarks).
///
/// One bad number from the model must not end a run: when the imagined advantages or the
/// gradient with G2 come out non-finite (a diverged or hostile model), the iteration falls
/// back to eta = 0, the control-variate-free gradient, with a warning, and says so in
/// [`GradientEstimate::fallback`]. A non-finite signal or plain gradient is still an error:
/// it does not involve the model.
pub fn estimate(
    cfg: &AlgoConfig,
    policy: &GaussianPolicy,
    batch: &Batch,
    cv: ControlVariate<'_>,
    value: &ValueFunction,
    rng: &mut impl Rng,
    split: bool,
) -> Result<(GradientEstimate, Objective)> {
    match estimate_with(cfg, policy, batch, cv, value, rng, split) {
        Err(AlgoError::NonFinite { what })
            if matches!(cv, ControlVariate::Model(_) | ControlVariate::Exact(..)) =>
        {
            tracing::warn!(
                what,
                "non-finite {what} with the model's control variate: this iteration falls back to eta = 0"
            );
            let (mut est, objective) =
                estimate_with(cfg, policy, batch, ControlVariate::None, value, rng, split)?;
            est.fallback = Some(what);
            Ok((est, objective))
        }
        r => r,
    }
}

fn estimate_with(
    cfg: &AlgoConfig,
    policy: &GaussianPolicy,
    batch: &Batch,
    cv: ControlVariate<'_>,
    value: &ValueFunction,
    rng: &mut impl Rng,
    split: bool,
) -> Result<(GradientEstimate, Objective)> {
    let mut tm = EstimatorTimings::default();
    let start = Instant::now();
    let p = Prepared::new(batch, policy, value)?;
    let (gamma, lambda) = (cfg.gamma, cfg.gae_lambda);
    let k_max = cfg.mscv.k_max;
    let kstep = cfg.mscv.signal == Signal::Kstep;
    // A^ for every k a kstep signal pairs with, else one signal for all k
    let signals: Vec<Vec<f64>> = if kstep {
        (1..=k_max)
            .map(|k| p.signal(Signal::Kstep, gamma, lambda, k))
            .collect()
    } else {
        vec![p.signal(cfg.mscv.signal, gamma, lambda, k_max)]
    };
    signals
        .iter()
        .try_for_each(|s| ensure_all_finite("learning signal", s))?;
    // every signal subtracts V(s_t), so how well V predicts the batch's returns tells an
    // off-policy V from an on-policy one in the logs
    let returns = gae::discounted_returns(&p.rewards, &p.ends, &p.values, gamma);
    let value_explained_variance =
        1.0 - variance(&sub(&returns, &p.values.v)) / variance(&returns).max(1e-300);
    tm.advantages = start.elapsed().as_secs_f64();

    // the policy at theta_old, frozen: every gradient below is a hand-written adjoint
    let start = Instant::now();
    let old = policy.detached()?;
    let (mu, pcache) = old.mu.forward_cached(&p.obs_n)?;
    let std = old.log_std.exp()?;
    let z = p.actions.sub(&mu)?.broadcast_div(&std)?;
    let m = policy.act_dim() as f64;
    let logp = z
        .sqr()?
        .sum(1)?
        .affine(-0.5, -0.5 * m * (2.0 * std::f64::consts::PI).ln())?
        .broadcast_sub(&old.log_std.sum_all()?)?;
    tm.policy_forward = start.elapsed().as_secs_f64();

    // steps 2-3: embedding, Q-bar^(k), dynamic k
    let mut rollout = None;
    let mut model_error = Vec::new();
    let (imagination, selection, a_bar) = match cv {
        ControlVariate::Model(_) | ControlVariate::Exact(..) => {
            let (model, exact) = match cv {
                ControlVariate::Exact(model, exact) => (model, Some(exact)),
                ControlVariate::Model(model) => (model, None),
                ControlVariate::None => unreachable!("matched above"),
            };
            let im = Imagination::new(&p, policy, model, exact, value, cfg, rng)?;
            // a'_t = mu_theta(s_t) + exp(log_std) eps_t, numerically a_t
            let a0 = mu.add(&p.noise.broadcast_mul(&std)?)?;
            let ro = im.rollout(&a0, k_max, true, &mut tm.embedding_steps)?;
            let start = Instant::now();
            let qbar = im.qbar_of(&ro, k_max)?;
            let a_bar: Vec<Vec<f64>> = qbar
                .iter()
                .map(|q| Ok(sub(&to_host(q)?, &p.values.v)))
                .collect::<Result<_>>()?;
            a_bar
                .iter()
                .try_for_each(|a| ensure_all_finite("imagined advantage", a))?;
            let hats: Vec<&[f64]> = (0..k_max)
                .map(|k| signals[if kstep { k } else { 0 }].as_slice())
                .collect();
            let mut sel = select(&hats, &a_bar, cfg.mscv.fixed_k, cfg.mscv.eta_rule);
            if !cfg.mscv.control_variate {
                sel.eta = 0.0;
            }
            tm.selection = start.elapsed().as_secs_f64();
            model_error = ro.model_error(&p, &im.model.obs, cfg.mscv.noise)?;
            rollout = Some(ro);
            (Some(im), sel, a_bar)
        }
        ControlVariate::None => (
            None,
            KSelection {
                k: k_max,
                eta: 0.0,
                cov: Vec::new(),
                corr: Vec::new(),
            },
            Vec::new(),
        ),
    };
    let (k, eta) = (selection.k, selection.eta);
    let a_hat = signals[if kstep { k - 1 } else { 0 }].clone();
    let a_bar_k = if a_bar.is_empty() {
        Vec::new()
    } else {
        a_bar[k - 1].clone()
    };
    let mut c: Vec<f64> = if eta != 0.0 {
        a_hat
            .iter()
            .zip(&a_bar_k)
            .map(|(h, b)| h - eta * b)
            .collect()
    } else {
        a_hat.clone()
    };
    let var_ratio = variance(&c) / variance(&a_hat).max(1e-300);
    if cfg.mscv.center_advantages {
        let mc = mean(&c);
        c.iter_mut().for_each(|x| *x -= mc);
    }
    let qbar_old = if eta != 0.0 {
        mean(&a_bar_k) + mean(&p.values.v)
    } else {
        0.0
    };
    let c_t = tensor(c, p.dtype)?;

    // steps 4-5: g = G1 + G2
    let start = Instant::now();
    let n = p.len as f64;
    let c_col = c_t.unsqueeze(1)?;
    // G1 = (1/N) sum_t c_t grad log pi(a_t|s_t):
    // d log pi / d mu = z / sigma, d log pi / d log_std = z^2 - 1
    let g_mu1 = z
        .broadcast_div(&std)?
        .broadcast_mul(&c_col)?
        .affine(1.0 / n, 0.0)?;
    let g_ls1 = z
        .sqr()?
        .affine(1.0, -1.0)?
        .broadcast_mul(&c_col)?
        .sum(0)?
        .affine(1.0 / n, 0.0)?;
    // G2 = (eta/N) sum_t grad^t Q-bar_t: BPTT to a'_t = mu + sigma eps_t, the only place theta
    // enters; d a'_t / d mu = I, d a'_t / d log_std = sigma eps_t
    let g2_parts = match (&imagination, &rollout) {
        (Some(im), Some(ro)) if eta != 0.0 => {
            let t0 = Instant::now();
            let mut g_a0 = im.adjoint_a0(ro, k, eta / (n * im.draws as f64))?;
            if im.draws > 1 {
                g_a0 = g_a0.reshape((im.draws, p.len, policy.act_dim()))?.sum(0)?;
            }
            let g_ls2 = g_a0.mul(&p.noise)?.broadcast_mul(&std)?.sum(0)?;
            tm.bptt = t0.elapsed().as_secs_f64();
            Some((g_a0, g_ls2))
        }
        _ => None,
    };
    let flat = |g_mu: &Tensor, g_ls: &Tensor| -> Result<Vec<f64>> {
        let mut g = old.mu.backward_params(&pcache, g_mu)?;
        g.extend(to_host(g_ls)?);
        Ok(g)
    };
    let (g, g1, g2) = if split {
        let g1 = flat(&g_mu1, &g_ls1)?;
        let g2 = match &g2_parts {
            Some((g_mu2, g_ls2)) => flat(g_mu2, g_ls2)?,
            None => vec![0.0; g1.len()],
        };
        let g = g1.iter().zip(&g2).map(|(a, b)| a + b).collect();
        (g, Some(g1), Some(g2))
    } else {
        let g = match &g2_parts {
            Some((g_mu2, g_ls2)) => flat(&g_mu1.add(g_mu2)?, &g_ls1.add(g_ls2)?)?,
            None => flat(&g_mu1, &g_ls1)?,
        };
        (g, None, None)
    };
    ensure_all_finite("policy gradient", &g)?;
    tm.gradient = start.elapsed().as_secs_f64();

    // L(theta_old): rho = 1 up to the rounding of the recorded log-density
    let rho = logp.sub(&p.logp_old)?.exp()?;
    let surrogate_old = rho
        .mul(&c_t)?
        .mean_all()?
        .to_dtype(DType::F64)?
        .to_scalar::<f64>()?
        + eta * qbar_old;
    let objective = Objective {
        mu_old: mu,
        log_std_old: old.log_std.clone(),
        prepared: p,
        imagination,
        c: c_t,
        eta,
        k,
    };
    Ok((
        GradientEstimate {
            g,
            g1,
            g2,
            selection,
            a_hat,
            a_bar: a_bar_k,
            var_ratio,
            value_explained_variance,
            model_error,
            surrogate_old,
            timings: tm,
            fallback: None,
        },
        objective,
    ))
}

#[cfg(test)]
mod selection_tests {
    use super::*;

    #[test]
    fn the_optimal_eta_minimizes_the_signal_variance_and_the_paper_rule_may_not() {
        // A^ = b + noise with Var(b) large: Cov > 0 but below Var(A-bar) / 2, where eta = 1
        // adds variance
        let b: Vec<f64> = (0..400)
            .map(|i| ((i * 37 % 101) as f64 - 50.0) * 0.1)
            .collect();
        let noise: Vec<f64> = (0..400)
            .map(|i| ((i * 53 % 97) as f64 - 48.0) * 0.1)
            .collect();
        let a_hat: Vec<f64> = b.iter().zip(&noise).map(|(x, n)| 0.3 * x + n).collect();
        let bars = vec![b.clone()];
        let paper = select(&[&a_hat], &bars, None, EtaRule::Paper);
        let best = select(&[&a_hat], &bars, None, EtaRule::Optimal);
        assert_eq!(paper.eta, 1.0);
        assert!((best.eta - 0.3).abs() < 0.05, "eta* = {}", best.eta);
        let var_with = |eta: f64| {
            variance(
                &a_hat
                    .iter()
                    .zip(&b)
                    .map(|(h, x)| h - eta * x)
                    .collect::<Vec<_>>(),
            )
        };
        assert!(
            var_with(1.0) > variance(&a_hat),
            "eta = 1 raises the variance here"
        );
        for d in [-0.05, 0.05] {
            assert!(var_with(best.eta) <= var_with(best.eta + d));
        }
        // no positive covariance: no control variate
        let neg: Vec<f64> = b.iter().map(|x| -x).collect();
        assert_eq!(select(&[&a_hat], &[neg], None, EtaRule::Optimal).eta, 0.0);
        // of two rollout lengths, the better correlated one
        let sel = select(
            &[&a_hat, &a_hat],
            &[b.clone(), noise.clone()],
            None,
            EtaRule::Optimal,
        );
        assert_eq!(sel.k, 2, "corr {:?}", sel.corr);
    }
}
