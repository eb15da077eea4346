//! The embedding ([`Imagination`]): the imagined k-step rollout from every step of the batch
//! on frozen model, value and later policy, Q-bar^(k) from it, the hand-written BPTT of
//! Q-bar back to a'_t, and the model's error along the real trajectories.
//!
//! This is the model-based half of the estimator, the only part that touches the dynamics
//! model; the gradient code around it sees only Q-bar and the adjoint of a'_t.

use std::time::Instant;

use candle_core::Tensor;
use rand::Rng;
use rand_distr::StandardNormal;

use super::host::{tensor, to_host};
use super::prepared::Prepared;
use crate::config::{AlgoConfig, CvForm, EpisodeEnd, HealthyBound, RolloutNoise};
use crate::error::{AlgoError, Result};
use crate::exact::{self, SharedExactModel};
use crate::model::{DynamicsModel, ModelGraph};
use crate::nets::{Cache, DEVICE};
use crate::normalizer::FrozenNorm;
use crate::policy::{GaussianPolicy, PolicyParams};
use crate::value::{FrozenValue, ValueFunction};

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
    pub(super) model: ModelGraph,
    /// With `mscv.model = "exact"`: the simulator, which then replaces `model`'s D and R.
    exact: Option<SharedExactModel>,
    value: FrozenValue,
    /// eps for steps t+1 .. t+k_max-1, one `[N * draws, m]` tensor each.
    eps_ahead: Vec<Tensor>,
    /// (cr_j, cv_j) of Q-bar^(k) for k = 1..=k_max, each `[N * draws]`.
    coefficients: Vec<Vec<(Tensor, Tensor)>>,
    /// The smoothed termination rule weighting each imagined step (`continuation`; empty: c = 1).
    continuation: Vec<HealthyBound>,
    pub(super) draws: usize,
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
    pub(super) fn rollout(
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
    pub(super) fn qbar_of(&self, ro: &Rollout, k: usize) -> Result<Vec<Tensor>> {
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
    pub(super) fn adjoint_a0(&self, ro: &Rollout, k: usize, weight: f64) -> Result<Tensor> {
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
    pub(super) fn model_error(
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
