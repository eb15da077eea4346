//! The value function V_psi with its Polyak target copy psi', and the two ways it is fitted:
//!
//! - **off-policy, importance weighted** (ALGORITHM.md "Value function", Algorithm 2), run
//!   continuously by the model trainer on transitions from all of replay;
//! - **on-policy**, the TRPO baseline's fit on the batch's GAE returns (ALGORITHM.md step 7),
//!   done the way sb3-contrib's TRPO does it: `onpolicy_epochs` passes of shuffled minibatch
//!   Adam steps over the batch, targets the lambda-returns computed with V before the fit.

use candle_core::{DType, Tensor};
use mscv_types::{Batch, TransitionBatch};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use crate::adam::Adam;
use crate::config::{AlgoConfig, ValueConfig};
use crate::error::{AlgoError, Result, ensure_all_finite, ensure_finite};
use crate::gae;
use crate::nets::{DEVICE, Mlp, MlpParams, MlpWeights};
use crate::normalizer::{FrozenNorm, RunningNorm};
use crate::policy::{GaussianPolicy, log_prob};

/// V_psi(s) = MLP(norm_v(s)), n-64-64-1 tanh, plus the target copy psi'.
#[derive(Debug)]
pub struct ValueFunction {
    net: Mlp,
    target: Mlp,
    /// The value net's own observation statistics (see `normalizer`).
    pub obs_norm: RunningNorm,
    /// Running statistics of the fit's targets: V = std * net + mean (`normalize_returns`).
    pub ret_norm: RunningNorm,
}

/// A value net frozen for use inside a graph: constant psi, differentiable in s.
#[derive(Debug, Clone)]
pub struct FrozenValue {
    pub norm: FrozenNorm,
    pub params: MlpParams,
    /// V = scale * net + shift (the target statistics).
    pub scale: f64,
    pub shift: f64,
}

impl FrozenValue {
    /// V(s) for raw states `[N, n]`, shape `[N]`.
    pub fn forward(&self, s: &Tensor) -> candle_core::Result<Tensor> {
        self.params
            .forward(&self.norm.normalize(s)?)?
            .squeeze(1)?
            .affine(self.scale, self.shift)
    }
}

impl ValueFunction {
    pub fn new(
        cfg: &ValueConfig,
        obs_dim: usize,
        dtype: DType,
        rng: &mut impl rand::Rng,
    ) -> Result<Self> {
        let mut sizes = vec![obs_dim];
        sizes.extend(&cfg.hidden);
        sizes.push(1);
        let net = Mlp::new(&sizes, cfg.activation, 1.0, dtype, rng)?;
        let target = net.deep_clone()?;
        Ok(ValueFunction {
            net,
            target,
            obs_norm: RunningNorm::new(obs_dim, cfg.normalize_obs, cfg.obs_clip),
            ret_norm: RunningNorm::new(1, cfg.normalize_returns, f64::MAX),
        })
    }

    /// (scale, shift) of the output: V = scale * net + shift.
    pub fn output_affine(&self) -> (f64, f64) {
        if self.ret_norm.enabled {
            (self.ret_norm.std()[0], self.ret_norm.mean()[0])
        } else {
            (1.0, 0.0)
        }
    }

    /// Folds targets into the return statistics and rescales the last layer of net and target
    /// so that V(s) is unchanged (PopArt, van Hasselt et al. 2016, "preserving outputs"):
    /// W' = W s / s', b' = (s b + m - m') / s'.
    fn observe_targets(&mut self, y: &[f64]) -> Result<()> {
        if !self.ret_norm.enabled {
            return Ok(());
        }
        let (s0, m0) = self.output_affine();
        let ys: Vec<f32> = y.iter().map(|&v| v as f32).collect();
        self.ret_norm.update(&ys)?;
        let (s1, m1) = self.output_affine();
        for net in [&self.net, &self.target] {
            let vars = net.vars();
            let (w, b) = (&vars[vars.len() - 2], &vars[vars.len() - 1]);
            w.set(&w.as_tensor().affine(s0 / s1, 0.0)?)?;
            b.set(&b.as_tensor().affine(s0 / s1, (m0 - m1) / s1)?)?;
        }
        Ok(())
    }

    pub fn obs_dim(&self) -> usize {
        self.net.input_dim()
    }
    pub fn dtype(&self) -> DType {
        self.net.dtype()
    }
    pub fn net(&self) -> &Mlp {
        &self.net
    }
    pub fn target(&self) -> &Mlp {
        &self.target
    }

    /// psi frozen (constants), with the current statistics.
    pub fn frozen(&self) -> Result<FrozenValue> {
        let (scale, shift) = self.output_affine();
        Ok(FrozenValue {
            norm: self.obs_norm.frozen(self.dtype())?,
            params: self.net.detached()?,
            scale,
            shift,
        })
    }

    /// psi' frozen.
    pub fn frozen_target(&self) -> Result<FrozenValue> {
        let (scale, shift) = self.output_affine();
        Ok(FrozenValue {
            norm: self.obs_norm.frozen(self.dtype())?,
            params: self.target.detached()?,
            scale,
            shift,
        })
    }

    /// V_psi of raw observations (`rows * obs_dim` values), on the host.
    pub fn predict(&self, obs: &[f32]) -> Result<Vec<f32>> {
        let n = self.obs_dim();
        if !obs.len().is_multiple_of(n) {
            return Err(AlgoError::BadShape {
                what: "value observations",
                got: obs.len(),
                expected: obs.len() / n * n,
            });
        }
        if obs.is_empty() {
            return Ok(Vec::new());
        }
        let s = Tensor::from_slice(obs, (obs.len() / n, n), &DEVICE)?.to_dtype(self.dtype())?;
        Ok(self
            .frozen()?
            .forward(&s)?
            .to_dtype(DType::F32)?
            .to_vec1()?)
    }

    /// psi' <- sigma psi' + (1 - sigma) psi.
    fn polyak(&self, sigma: f64) -> Result<()> {
        for (t, p) in self.target.vars().iter().zip(self.net.vars()) {
            let new =
                (t.as_tensor().affine(sigma, 0.0)? + p.as_tensor().affine(1.0 - sigma, 0.0)?)?;
            t.set(&new)?;
        }
        Ok(())
    }

    pub fn snapshot(&self, version: u64) -> Result<ValueSnapshot> {
        Ok(ValueSnapshot {
            version,
            net: self.net.to_weights()?,
            target: self.target.to_weights()?,
            obs_norm: self.obs_norm.clone(),
            ret_norm: self.ret_norm.clone(),
        })
    }

    pub fn from_snapshot(s: &ValueSnapshot, dtype: DType) -> Result<Self> {
        s.check()?;
        Ok(ValueFunction {
            net: Mlp::from_weights(&s.net, dtype)?,
            target: Mlp::from_weights(&s.target, dtype)?,
            obs_norm: s.obs_norm.clone(),
            ret_norm: s.ret_norm.clone(),
        })
    }
}

/// A value function as shipped between processes (encoded in `snapshot`).
#[derive(Debug, Clone, PartialEq)]
pub struct ValueSnapshot {
    /// How many value updates produced it.
    pub version: u64,
    pub net: MlpWeights,
    pub target: MlpWeights,
    pub obs_norm: RunningNorm,
    pub ret_norm: RunningNorm,
}

impl ValueSnapshot {
    pub(crate) fn check(&self) -> Result<()> {
        self.net.check()?;
        self.target.check()?;
        if self.net.sizes != self.target.sizes
            || self.net.output_dim() != 1
            || self.obs_norm.dim() != self.net.input_dim()
            || self.ret_norm.dim() != 1
        {
            return Err(AlgoError::SnapshotMismatch(
                "value net, target and normalizer disagree".into(),
            ));
        }
        Ok(())
    }
}

/// What one value fit did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ValueStats {
    /// The (weighted) loss before the step in the targets' units, mean over steps for a
    /// multi-step fit.
    pub loss: f64,
    /// Adam steps taken.
    pub steps: usize,
    /// Off-policy fit: fraction of importance weights truncated at w_max.
    pub truncated_fraction: f64,
    /// Off-policy fit: effective sample size of the self-normalized weights over the batch.
    pub effective_sample_size: f64,
}

/// Owns the value function and its optimizer.
#[derive(Debug)]
pub struct ValueTrainer {
    cfg: ValueConfig,
    gamma: f64,
    gae_lambda: f64,
    value: ValueFunction,
    adam: Adam,
    rng: ChaCha8Rng,
    /// Adam steps taken so far: the version of the value snapshots this trainer publishes.
    pub updates: u64,
}

impl ValueTrainer {
    pub fn new(cfg: &AlgoConfig, obs_dim: usize, dtype: DType, seed: u64) -> Result<Self> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let value = ValueFunction::new(&cfg.value, obs_dim, dtype, &mut rng)?;
        Self::from_value(cfg, value, seed)
    }

    /// A trainer around an existing value function, with a fresh optimizer.
    pub fn from_value(cfg: &AlgoConfig, value: ValueFunction, seed: u64) -> Result<Self> {
        cfg.validate()?;
        let adam = Adam::new(&cfg.value.adam, &value.net.vars());
        Ok(ValueTrainer {
            cfg: cfg.value.clone(),
            gamma: cfg.gamma,
            gae_lambda: cfg.gae_lambda,
            value,
            adam,
            rng: ChaCha8Rng::seed_from_u64(seed),
            updates: 0,
        })
    }

    pub fn value(&self) -> &ValueFunction {
        &self.value
    }

    pub fn adam(&self) -> &Adam {
        &self.adam
    }

    pub(crate) fn parts_mut(&mut self) -> (&mut ValueFunction, &mut Adam, &mut ChaCha8Rng) {
        (&mut self.value, &mut self.adam, &mut self.rng)
    }

    pub(crate) fn rng_state(&self) -> &ChaCha8Rng {
        &self.rng
    }

    /// One step of Algorithm 2 on `batch`: w = min(pi_theta(a|s) / pi_behaviour(a|s), w_max),
    /// self-normalized over the batch; loss sum_i w~_i / 2 (y_i - V_psi(s_i))^2 with
    /// y = r + gamma (1 - terminated) V_psi'(s'); then the Polyak update of psi'.
    /// A non-finite loss or gradient is refused: weights and statistics stay unchanged.
    pub fn train_step(
        &mut self,
        batch: &TransitionBatch,
        policy: &GaussianPolicy,
    ) -> Result<ValueStats> {
        check_transitions(batch, self.value.obs_dim(), policy)?;
        let saved = (
            self.value.obs_norm.clone(),
            self.value.ret_norm.clone(),
            self.value.net.deep_clone()?,
            self.value.target.deep_clone()?,
        );
        let out = self.off_policy_step(batch, policy);
        if out.is_err() {
            self.value.obs_norm = saved.0;
            self.value.ret_norm = saved.1;
            self.value.net.assign(&saved.2)?;
            self.value.target.assign(&saved.3)?;
        }
        out
    }

    fn off_policy_step(
        &mut self,
        batch: &TransitionBatch,
        policy: &GaussianPolicy,
    ) -> Result<ValueStats> {
        let (b, n, m) = (batch.count(), batch.obs_dim, batch.act_dim);
        let dtype = self.value.dtype();
        self.value.obs_norm.update(&batch.obs)?;
        let obs = Tensor::from_slice(&batch.obs, (b, n), &DEVICE)?.to_dtype(dtype)?;
        let next = Tensor::from_slice(&batch.next_obs, (b, n), &DEVICE)?.to_dtype(dtype)?;

        // importance weights, current policy over behaviour
        let pn = policy.obs_norm.frozen(policy.dtype())?;
        let pobs = obs.to_dtype(policy.dtype())?;
        let actions =
            Tensor::from_slice(&batch.actions, (b, m), &DEVICE)?.to_dtype(policy.dtype())?;
        let pd = policy.detached()?;
        let logp: Vec<f64> = log_prob(&pd.mean(&pn.normalize(&pobs)?)?, &pd.log_std, &actions)?
            .to_dtype(DType::F64)?
            .to_vec1()?;
        let mut w: Vec<f64> = logp
            .iter()
            .zip(&batch.logp)
            .map(|(lp, lb)| (lp - *lb as f64).exp().min(self.cfg.w_max))
            .collect();
        let truncated = w.iter().filter(|&&x| x >= self.cfg.w_max).count();
        let sum: f64 = w.iter().sum();
        ensure_finite("importance weights", sum)?;
        w.iter_mut().for_each(|x| *x /= sum);
        let ess = 1.0 / w.iter().map(|x| x * x).sum::<f64>();

        // y = r + gamma (1 - terminated) V_psi'(s')
        let v_next: Vec<f64> = self
            .value
            .frozen_target()?
            .forward(&next)?
            .to_dtype(DType::F64)?
            .to_vec1()?;
        let y: Vec<f64> = (0..b)
            .map(|i| {
                let cont = if batch.terminated[i] { 0.0 } else { 1.0 };
                batch.rewards[i] as f64 + self.gamma * cont * v_next[i]
            })
            .collect();
        ensure_all_finite("value targets", &y)?;
        // the net is fitted in the units of the target statistics
        self.value.observe_targets(&y)?;
        let (scale, shift) = self.value.output_affine();
        let y: Vec<f64> = y.iter().map(|v| (v - shift) / scale).collect();
        let y = Tensor::from_vec(y, b, &DEVICE)?.to_dtype(dtype)?;
        let w = Tensor::from_vec(w, b, &DEVICE)?.to_dtype(dtype)?;

        let x = self.value.obs_norm.frozen(dtype)?.normalize(&obs)?;
        let loss_value = weighted_step(&self.value.net, &mut self.adam, &x, &y, &w)?;
        self.value.polyak(self.cfg.polyak)?;
        self.updates += 1;
        Ok(ValueStats {
            loss: loss_value,
            steps: 1,
            truncated_fraction: truncated as f64 / b as f64,
            effective_sample_size: ess,
        })
    }

    /// The TRPO baseline's on-policy fit: targets are the GAE(gamma, lambda) returns
    /// A^_t + V(s_t) computed with V before the fit (call it after the policy update, on the
    /// same batch, as sb3-contrib's TRPO does); then `onpolicy_epochs` passes of shuffled
    /// minibatch Adam on (1/2) mean (target - V(s))^2. The target net is set to the result.
    /// A non-finite loss or gradient stops the fit and restores V (weights, target,
    /// statistics and optimizer) as it was before the call.
    pub fn fit_on_policy(&mut self, batch: &Batch) -> Result<ValueStats> {
        let saved = (
            self.value.net.deep_clone()?,
            self.value.target.deep_clone()?,
            self.value.obs_norm.clone(),
            self.value.ret_norm.clone(),
            self.adam.clone(),
        );
        let out = self.on_policy_fit(batch);
        if out.is_err() {
            self.value.net.assign(&saved.0)?;
            self.value.target.assign(&saved.1)?;
            self.value.obs_norm = saved.2;
            self.value.ret_norm = saved.3;
            self.adam = saved.4;
        }
        out
    }

    fn on_policy_fit(&mut self, batch: &Batch) -> Result<ValueStats> {
        let returns = gae::lambda_returns(batch, &self.value, self.gamma, self.gae_lambda)?;
        ensure_all_finite("value targets", &returns)?;
        let (nb, n) = (batch.len(), batch.obs_dim);
        self.value.obs_norm.update(&batch.obs)?;
        self.value.observe_targets(&returns)?;
        let (scale, shift) = self.value.output_affine();
        let returns: Vec<f64> = returns.iter().map(|v| (v - shift) / scale).collect();
        let dtype = self.value.dtype();
        let norm = self.value.obs_norm.frozen(dtype)?;
        let obs =
            norm.normalize(&Tensor::from_slice(&batch.obs, (nb, n), &DEVICE)?.to_dtype(dtype)?)?;
        let targets = Tensor::from_vec(returns, nb, &DEVICE)?.to_dtype(dtype)?;
        let mut order: Vec<u32> = (0..nb as u32).collect();
        let mb = self.cfg.onpolicy_minibatch.min(nb);
        let (mut total, mut steps) = (0.0, 0);
        for _ in 0..self.cfg.onpolicy_epochs {
            order.shuffle(&mut self.rng);
            for chunk in order.chunks(mb) {
                let idx = Tensor::from_slice(chunk, chunk.len(), &DEVICE)?;
                let x = obs.index_select(&idx, 0)?;
                let y = targets.index_select(&idx, 0)?;
                let w = Tensor::full(1.0 / chunk.len() as f64, chunk.len(), &DEVICE)?
                    .to_dtype(dtype)?;
                total += weighted_step(&self.value.net, &mut self.adam, &x, &y, &w)?;
                steps += 1;
            }
        }
        self.value.target.assign(&self.value.net)?;
        self.updates += 1;
        Ok(ValueStats {
            loss: scale * scale * total / steps.max(1) as f64,
            steps,
            ..ValueStats::default()
        })
    }
}

/// One Adam step on sum_i w_i / 2 (y_i - net(x_i))^2, returning the loss before the step.
/// The gradient comes from the hand-written adjoint pass rather than candle's autodiff: the
/// step runs hundreds of times per batch on small minibatches, where graph bookkeeping would
/// dominate. A non-finite loss or gradient is refused before anything is written.
fn weighted_step(net: &Mlp, adam: &mut Adam, x: &Tensor, y: &Tensor, w: &Tensor) -> Result<f64> {
    let params = net.params();
    let (out, cache) = params.forward_cached(x)?;
    let err = out.squeeze(1)?.sub(y)?;
    let loss = err
        .sqr()?
        .mul(w)?
        .sum_all()?
        .to_dtype(DType::F64)?
        .to_scalar::<f64>()?
        * 0.5;
    ensure_finite("value loss", loss)?;
    let flat = params.backward_params(&cache, &err.mul(w)?.unsqueeze(1)?)?;
    let vars = net.vars();
    let mut grads = Vec::with_capacity(vars.len());
    let mut off = 0;
    for v in &vars {
        grads.push(flat[off..off + v.elem_count()].to_vec());
        off += v.elem_count();
    }
    adam.step_host(&vars, grads)?;
    Ok(loss)
}

fn check_transitions(b: &TransitionBatch, obs_dim: usize, policy: &GaussianPolicy) -> Result<()> {
    let c = b.count();
    if c == 0 {
        return Err(AlgoError::Empty("transition batch"));
    }
    if b.obs_dim != obs_dim || policy.obs_dim() != obs_dim {
        return Err(AlgoError::BadShape {
            what: "transition obs_dim",
            got: b.obs_dim,
            expected: obs_dim,
        });
    }
    if b.act_dim != policy.act_dim() {
        return Err(AlgoError::BadShape {
            what: "transition act_dim",
            got: b.act_dim,
            expected: policy.act_dim(),
        });
    }
    let shapes: [(&'static str, usize, usize); 5] = [
        ("transition obs", b.obs.len(), c * b.obs_dim),
        ("transition next_obs", b.next_obs.len(), c * b.obs_dim),
        ("transition actions", b.actions.len(), c * b.act_dim),
        ("transition logp", b.logp.len(), c),
        ("transition terminated", b.terminated.len(), c),
    ];
    for (what, got, expected) in shapes {
        if got != expected {
            return Err(AlgoError::BadShape {
                what,
                got,
                expected,
            });
        }
    }
    Ok(())
}
