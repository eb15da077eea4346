//! Steps 4-5 and the objective: [`estimate`] runs the phases in order and forms g = G1 + G2
//! by one adjoint pass through the policy, and [`Objective`] is the surrogate L and the KL
//! that the line search evaluates at trial parameters.
//!
//! The orchestration of one estimate, separate from the phases it calls so that what the
//! update consumes ([`GradientEstimate`], [`Objective`]) is defined in one place.

use std::time::Instant;

use candle_core::{DType, Tensor};
use mscv_types::Batch;
use rand::Rng;

use super::host::{mean, sub, tensor, to_host};
use super::imagination::{Imagination, ModelStepError};
use super::prepared::Prepared;
use super::selection::{KSelection, select, variance};
use crate::config::{AlgoConfig, Signal};
use crate::error::{AlgoError, Result, ensure_all_finite};
use crate::exact::SharedExactModel;
use crate::gae;
use crate::model::DynamicsModel;
use crate::policy::{GaussianPolicy, PolicyParams, mean_kl};
use crate::value::ValueFunction;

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
