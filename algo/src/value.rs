//! The value function V_psi with its Polyak target copy psi', and the two ways it is fitted:
//!
//! - **off-policy, importance weighted** (ALGORITHM.md "Value function", Algorithm 2), run
//!   continuously by the model trainer on transitions from all of replay;
//! - **on-policy**, the TRPO baseline's fit on the batch's GAE returns (ALGORITHM.md step 7),
//!   done the way sb3-contrib's TRPO does it: `onpolicy_epochs` passes of shuffled minibatch
//!   Adam steps over the batch, targets the lambda-returns computed with V before the fit.
//!
//! Both fits run on the dense kernels ([`crate::dense`]): a step allocates nothing once its
//! scratch has grown to the minibatch, and a refused step restores the weights from copies
//! kept in that scratch rather than cloning the networks.

use candle_core::{DType, Tensor};
use mscv_types::{Batch, TransitionBatch};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use crate::adam::Adam;
use crate::config::{AlgoConfig, ValueConfig};
use crate::dense::{DenseMlp, RowNorm, Tape, ensure_len};
use crate::error::{AlgoError, Result, ensure_all_finite, ensure_finite};
use crate::gae::{self, StepValues};
use crate::nets::{MlpParams, MlpWeights};
use crate::normalizer::{FrozenNorm, RunningNorm};
use crate::policy::{DensityScratch, PolicyDensity};

/// V_psi(s) = MLP(norm_v(s)), n-64-64-1 tanh, plus the target copy psi'.
#[derive(Debug, Clone)]
pub struct ValueFunction {
    net: DenseMlp,
    /// psi', flat in the layout of `net.params`.
    target: Vec<f32>,
    /// The value net's own observation statistics (see `normalizer`).
    pub obs_norm: RunningNorm,
    /// Running statistics of the fit's targets: V = std * net + mean (`normalize_returns`).
    pub ret_norm: RunningNorm,
    /// The dtype of the graphs the learner builds from it ([`ValueFunction::frozen`]); the
    /// weights themselves are f32.
    dtype: DType,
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
        let net = DenseMlp::new(&sizes, cfg.activation, 1.0, rng)?;
        let target = net.params.clone();
        Ok(ValueFunction {
            net,
            target,
            obs_norm: RunningNorm::new(obs_dim, cfg.normalize_obs, cfg.obs_clip),
            ret_norm: RunningNorm::new(1, cfg.normalize_returns, f64::MAX),
            dtype,
        })
    }

    /// (scale, shift) of the output: V = scale * net + shift.
    pub fn output_affine(&self) -> (f64, f64) {
        if self.ret_norm.enabled {
            (self.ret_norm.std_at(0), self.ret_norm.mean()[0])
        } else {
            (1.0, 0.0)
        }
    }

    /// Folds targets (given in f32 in `y`) into the return statistics and rescales the last
    /// layer of net and target so that V(s) is unchanged (PopArt, van Hasselt et al. 2016,
    /// "preserving outputs"): W' = W s / s', b' = (s b + m - m') / s'.
    fn observe_targets(&mut self, y: &[f32]) -> Result<()> {
        if !self.ret_norm.enabled {
            return Ok(());
        }
        let (s0, m0) = self.output_affine();
        self.ret_norm.update(y)?;
        let (s1, m1) = self.output_affine();
        let (mul, add) = ((s0 / s1) as f32, ((m0 - m1) / s1) as f32);
        let shape = &self.net.shape;
        let last = shape.layers() - 1;
        for p in [&mut self.net.params, &mut self.target] {
            p[shape.weight(last)].iter_mut().for_each(|w| *w *= mul);
            p[shape.bias(last)]
                .iter_mut()
                .for_each(|b| *b = *b * mul + add);
        }
        Ok(())
    }

    pub fn obs_dim(&self) -> usize {
        self.net.input_dim()
    }
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    /// psi, shape and flat weights.
    pub fn net(&self) -> &DenseMlp {
        &self.net
    }
    /// psi', flat in the layout of [`ValueFunction::net`].
    pub fn target(&self) -> &[f32] {
        &self.target
    }

    fn frozen_with(&self, params: &[f32]) -> Result<FrozenValue> {
        let (scale, shift) = self.output_affine();
        let net = DenseMlp {
            shape: self.net.shape.clone(),
            params: params.to_vec(),
        };
        Ok(FrozenValue {
            norm: self.obs_norm.frozen(self.dtype)?,
            params: net.to_params(self.dtype)?,
            scale,
            shift,
        })
    }

    /// psi frozen (constants), with the current statistics.
    pub fn frozen(&self) -> Result<FrozenValue> {
        self.frozen_with(&self.net.params)
    }

    /// psi' frozen.
    pub fn frozen_target(&self) -> Result<FrozenValue> {
        self.frozen_with(&self.target)
    }

    /// How much of the batch's discounted returns (bootstrapped with V itself where a segment
    /// is cut) V predicts: `1 - Var(G - V) / Var(G)`. 1 is perfect, 0 no better than a
    /// constant; far below 0, V has collapsed.
    pub fn explained_variance(&self, b: &Batch, gamma: f64) -> Result<f64> {
        let sv = self.step_values(b)?;
        let g = crate::gae::discounted_returns(&b.rewards, &b.ends, &sv, gamma);
        let var = |x: &mut dyn Iterator<Item = f64>, n: usize| {
            let xs: Vec<f64> = x.collect();
            let mean = xs.iter().sum::<f64>() / n.max(1) as f64;
            xs.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n.max(1) as f64
        };
        let n = g.len();
        let residual = var(&mut g.iter().zip(&sv.v).map(|(g, v)| g - v), n);
        Ok(1.0 - residual / var(&mut g.iter().copied(), n).max(1e-300))
    }

    /// V(s_t) and V(s_{t+1}) for every step of `b` (0 after a termination): one forward over
    /// the batch's observations and its bootstrap observations.
    pub fn step_values(&self, b: &Batch) -> Result<StepValues> {
        let mut all = b.obs.clone();
        all.extend_from_slice(&b.bootstrap_obs);
        let vs = self.predict(&all)?;
        ensure_all_finite("value predictions", &vs)?;
        let len = b.len();
        let boot = &vs[len..];
        let v: Vec<f64> = vs[..len].iter().map(|&x| x as f64).collect();
        let mut v_next = vec![0.0; len];
        let mut bi = 0;
        for t in 0..len {
            let e = b.ends[t];
            if e.boundary {
                v_next[t] = if e.terminated { 0.0 } else { boot[bi] as f64 };
                bi += 1;
            } else {
                v_next[t] = v[t + 1];
            }
        }
        Ok(StepValues { v, v_next })
    }

    /// GAE lambda-returns A^_t + V(s_t) of `b`: the on-policy value targets.
    pub fn lambda_returns(&self, b: &Batch, gamma: f64, lambda: f64) -> Result<Vec<f64>> {
        gae::check_batch(b, self.obs_dim(), b.act_dim)?;
        let sv = self.step_values(b)?;
        let adv = gae::gae(&b.rewards, &b.ends, &sv, gamma, lambda);
        Ok(adv.iter().zip(&sv.v).map(|(a, v)| a + v).collect())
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
        let rows = obs.len() / n;
        let mut xn = vec![0.0; obs.len()];
        RowNorm::from_running(&self.obs_norm).normalize_rows(obs, &mut xn);
        let mut tape = Tape::new();
        let mut out = vec![0.0; rows];
        self.forward_into(&self.net.params, &xn, rows, &mut tape, &mut out);
        Ok(out)
    }

    /// `scale * net(xn) + shift` for normalized inputs, with the parameters `params`.
    fn forward_into(
        &self,
        params: &[f32],
        xn: &[f32],
        rows: usize,
        tape: &mut Tape<f32>,
        out: &mut [f32],
    ) {
        if rows == 0 {
            return;
        }
        let (scale, shift) = self.output_affine();
        let (scale, shift) = (scale as f32, shift as f32);
        self.net.shape.forward(params, xn, rows, tape);
        for (o, &v) in out.iter_mut().zip(tape.output()) {
            *o = v * scale + shift;
        }
    }

    /// psi' <- sigma psi' + (1 - sigma) psi.
    fn polyak(&mut self, sigma: f64) {
        let (a, b) = (sigma as f32, (1.0 - sigma) as f32);
        for (t, &p) in self.target.iter_mut().zip(&self.net.params) {
            *t = *t * a + p * b;
        }
    }

    pub fn snapshot(&self, version: u64) -> Result<ValueSnapshot> {
        Ok(ValueSnapshot {
            version,
            net: self.net.to_weights(),
            target: self.net.shape.unflatten(&self.target),
            obs_norm: self.obs_norm.clone(),
            ret_norm: self.ret_norm.clone(),
        })
    }

    pub fn from_snapshot(s: &ValueSnapshot, dtype: DType) -> Result<Self> {
        s.check()?;
        let net = DenseMlp::from_weights(&s.net);
        let target = net.shape.flatten(&s.target);
        Ok(ValueFunction {
            net,
            target,
            obs_norm: s.obs_norm.clone(),
            ret_norm: s.ret_norm.clone(),
            dtype,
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
            || self.net.activation != self.target.activation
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
    /// Off-policy fit: mean of min(pi(a|s) / pi_behaviour(a|s), w_max) before the
    /// self-normalization, how far the policy has moved from the data (1 on its own data in
    /// expectation).
    pub mean_weight: f64,
}

/// Rows of a [`TransitionBatch`], borrowed: one minibatch of a larger sampled batch.
#[derive(Debug, Clone, Copy)]
struct Rows<'a> {
    count: usize,
    obs_dim: usize,
    obs: &'a [f32],
    next_obs: &'a [f32],
    actions: &'a [f32],
    rewards: &'a [f32],
    logp: &'a [f32],
    terminated: &'a [bool],
}

impl<'a> Rows<'a> {
    /// Rows `r` of a checked batch.
    fn of(b: &'a TransitionBatch, r: std::ops::Range<usize>) -> Self {
        let (n, m) = (b.obs_dim, b.act_dim);
        Rows {
            count: r.len(),
            obs_dim: n,
            obs: &b.obs[r.start * n..r.end * n],
            next_obs: &b.next_obs[r.start * n..r.end * n],
            actions: &b.actions[r.start * m..r.end * m],
            rewards: &b.rewards[r.clone()],
            logp: &b.logp[r.clone()],
            terminated: &b.terminated[r],
        }
    }
}

/// Every buffer a value step needs, grown to the largest minibatch and then reused.
#[derive(Debug, Clone, Default)]
struct Scratch {
    norm: RowNorm<f32>,
    density: DensityScratch,
    tape: Tape<f32>,
    xn: Vec<f32>,
    logp: Vec<f64>,
    w: Vec<f64>,
    y: Vec<f64>,
    y32: Vec<f32>,
    w32: Vec<f32>,
    v_next: Vec<f32>,
    g_out: Vec<f32>,
    grads: Vec<f32>,
    /// The on-policy fit's normalized batch and targets, and one gathered minibatch.
    batch_xn: Vec<f32>,
    batch_y: Vec<f32>,
    order: Vec<u32>,
    /// What a refused step restores.
    saved_net: Vec<f32>,
    saved_target: Vec<f32>,
    saved_obs_norm: Option<RunningNorm>,
    saved_ret_norm: Option<RunningNorm>,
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
    scratch: Scratch,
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
        let adam = Adam::new(&cfg.value.adam, value.net.shape.tensor_lens());
        Ok(ValueTrainer {
            cfg: cfg.value.clone(),
            gamma: cfg.gamma,
            gae_lambda: cfg.gae_lambda,
            value,
            adam,
            rng: ChaCha8Rng::seed_from_u64(seed),
            scratch: Scratch::default(),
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

    /// Keeps what a refused step must restore, in buffers reused from step to step.
    fn save_for_refusal(&mut self) {
        let s = &mut self.scratch;
        s.saved_net.clear();
        s.saved_net.extend_from_slice(&self.value.net.params);
        s.saved_target.clear();
        s.saved_target.extend_from_slice(&self.value.target);
        match &mut s.saved_obs_norm {
            Some(n) => n.clone_from(&self.value.obs_norm),
            None => s.saved_obs_norm = Some(self.value.obs_norm.clone()),
        }
        match &mut s.saved_ret_norm {
            Some(n) => n.clone_from(&self.value.ret_norm),
            None => s.saved_ret_norm = Some(self.value.ret_norm.clone()),
        }
    }

    fn restore(&mut self) {
        let s = &self.scratch;
        self.value.net.params.copy_from_slice(&s.saved_net);
        self.value.target.copy_from_slice(&s.saved_target);
        if let Some(n) = &s.saved_obs_norm {
            self.value.obs_norm.clone_from(n);
        }
        if let Some(n) = &s.saved_ret_norm {
            self.value.ret_norm.clone_from(n);
        }
    }

    /// One step of Algorithm 2 on `batch`: w = min(pi_theta(a|s) / pi_behaviour(a|s), w_max),
    /// self-normalized over the batch; loss sum_i w~_i / 2 (y_i - V_psi(s_i))^2 with
    /// y = r + gamma (1 - terminated) V_psi'(s'); then the Polyak update of psi'.
    /// A non-finite loss or gradient is refused: weights, optimizer and statistics stay
    /// unchanged.
    pub fn train_step(
        &mut self,
        batch: &TransitionBatch,
        policy: &PolicyDensity,
    ) -> Result<ValueStats> {
        self.train_step_rows(batch, 0..batch.count(), policy)
    }

    /// [`ValueTrainer::train_step`] on rows `rows` of `batch` (one minibatch of a larger
    /// sampled batch), without copying them out.
    pub fn train_step_rows(
        &mut self,
        batch: &TransitionBatch,
        rows: std::ops::Range<usize>,
        policy: &PolicyDensity,
    ) -> Result<ValueStats> {
        check_transitions(batch, self.value.obs_dim(), policy)?;
        if rows.is_empty() || rows.end > batch.count() {
            return Err(AlgoError::BadShape {
                what: "transition rows",
                got: rows.end,
                expected: batch.count(),
            });
        }
        let rows = Rows::of(batch, rows);
        self.save_for_refusal();
        let out = self.off_policy_step(rows, policy);
        if out.is_err() {
            self.restore();
        }
        out
    }

    fn off_policy_step(&mut self, batch: Rows<'_>, policy: &PolicyDensity) -> Result<ValueStats> {
        self.value.obs_norm.update(batch.obs)?;
        let (truncated, ess, mean_weight) = self.weights_and_targets(batch, policy)?;
        // the net is fitted in the units of the target statistics
        let s = &mut self.scratch;
        s.y32.clear();
        s.y32.extend(s.y.iter().map(|&v| v as f32));
        self.value.observe_targets(&s.y32)?;
        let loss = self.loss_and_gradient(batch)?;
        self.adam
            .step(&mut self.value.net.params, &self.scratch.grads)?;
        self.value.polyak(self.cfg.polyak);
        self.updates += 1;
        let b = batch.count;
        Ok(ValueStats {
            loss,
            steps: 1,
            truncated_fraction: truncated as f64 / b as f64,
            effective_sample_size: ess,
            mean_weight,
        })
    }

    /// Into the scratch: the self-normalized importance weights w~ (current policy over
    /// behaviour, truncated at w_max) and the targets y = r + gamma (1 - terminated)
    /// V_psi'(s'). Returns (weights truncated, effective sample size, mean weight before the
    /// normalization).
    fn weights_and_targets(
        &mut self,
        batch: Rows<'_>,
        policy: &PolicyDensity,
    ) -> Result<(usize, f64, f64)> {
        let (b, n) = (batch.count, batch.obs_dim);
        let s = &mut self.scratch;
        ensure_len(&mut s.logp, b);
        policy.log_prob_rows(batch.obs, batch.actions, b, &mut s.density, &mut s.logp);
        s.w.clear();
        s.w.extend(
            s.logp[..b]
                .iter()
                .zip(batch.logp)
                .map(|(lp, lb)| (lp - *lb as f64).exp().min(self.cfg.w_max)),
        );
        let truncated = s.w.iter().filter(|&&x| x >= self.cfg.w_max).count();
        let sum: f64 = s.w.iter().sum();
        ensure_finite("importance weights", sum)?;
        s.w.iter_mut().for_each(|x| *x /= sum);
        let ess = 1.0 / s.w.iter().map(|x| x * x).sum::<f64>();
        let mean_weight = sum / b as f64;

        s.norm.set(&self.value.obs_norm);
        ensure_len(&mut s.xn, b * n);
        s.norm.normalize_rows(batch.next_obs, &mut s.xn[..b * n]);
        ensure_len(&mut s.v_next, b);
        self.value
            .forward_into(&self.value.target, &s.xn, b, &mut s.tape, &mut s.v_next);
        s.y.clear();
        s.y.extend((0..b).map(|i| {
            let cont = if batch.terminated[i] { 0.0 } else { 1.0 };
            batch.rewards[i] as f64 + self.gamma * cont * s.v_next[i] as f64
        }));
        ensure_all_finite("value targets", &s.y)?;
        Ok((truncated, ess, mean_weight))
    }

    /// The weighted loss sum_i w~_i / 2 (y_i - net(norm(s_i)))^2 in the net's units (targets
    /// scaled by the current return statistics), with its gradient into `scratch.grads`.
    fn loss_and_gradient(&mut self, batch: Rows<'_>) -> Result<f64> {
        let (b, n) = (batch.count, batch.obs_dim);
        let (scale, shift) = self.value.output_affine();
        let s = &mut self.scratch;
        s.y32.clear();
        s.y32
            .extend(s.y.iter().map(|v| ((v - shift) / scale) as f32));
        s.w32.clear();
        s.w32.extend(s.w.iter().map(|&v| v as f32));
        // s.norm holds the statistics weights_and_targets used
        s.norm.normalize_rows(batch.obs, &mut s.xn[..b * n]);
        weighted_loss_grad(&self.value.net, s, b)
    }

    /// Algorithm 2's loss on `batch` at the current psi, psi' and statistics, in the net's
    /// units, and its gradient with respect to psi (flat, in the layout of
    /// [`ValueFunction::net`]): what [`ValueTrainer::train_step`] steps on, without folding
    /// the batch into the statistics first.
    pub fn off_policy_gradient(
        &mut self,
        batch: &TransitionBatch,
        policy: &PolicyDensity,
    ) -> Result<(f64, Vec<f32>)> {
        check_transitions(batch, self.value.obs_dim(), policy)?;
        let rows = Rows::of(batch, 0..batch.count());
        self.weights_and_targets(rows, policy)?;
        let loss = self.loss_and_gradient(rows)?;
        Ok((loss, self.scratch.grads.clone()))
    }

    /// The TRPO baseline's on-policy fit: targets are the GAE(gamma, lambda) returns
    /// A^_t + V(s_t) computed with V before the fit (call it after the policy update, on the
    /// same batch, as sb3-contrib's TRPO does); then `onpolicy_epochs` passes of shuffled
    /// minibatch Adam on (1/2) mean (target - V(s))^2. The target net is set to the result.
    /// A non-finite loss or gradient stops the fit and restores V (weights, target,
    /// statistics and optimizer) as it was before the call.
    pub fn fit_on_policy(&mut self, batch: &Batch) -> Result<ValueStats> {
        self.save_for_refusal();
        let adam = self.adam.clone();
        let out = self.on_policy_fit(batch);
        if out.is_err() {
            self.restore();
            self.adam = adam;
        }
        out
    }

    fn on_policy_fit(&mut self, batch: &Batch) -> Result<ValueStats> {
        let returns = self
            .value
            .lambda_returns(batch, self.gamma, self.gae_lambda)?;
        ensure_all_finite("value targets", &returns)?;
        let (nb, n) = (batch.len(), batch.obs_dim);
        self.value.obs_norm.update(&batch.obs)?;
        let r32: Vec<f32> = returns.iter().map(|&v| v as f32).collect();
        self.value.observe_targets(&r32)?;
        let (scale, shift) = self.value.output_affine();
        let s = &mut self.scratch;
        s.batch_y.clear();
        s.batch_y
            .extend(returns.iter().map(|v| ((v - shift) / scale) as f32));
        s.norm.set(&self.value.obs_norm);
        ensure_len(&mut s.batch_xn, nb * n);
        s.norm.normalize_rows(&batch.obs, &mut s.batch_xn[..nb * n]);
        s.order.clear();
        s.order.extend(0..nb as u32);
        let mb = self.cfg.onpolicy_minibatch.min(nb);
        let (mut total, mut steps) = (0.0, 0);
        for _ in 0..self.cfg.onpolicy_epochs {
            s.order.shuffle(&mut self.rng);
            for c in 0..nb.div_ceil(mb) {
                let chunk_len = mb.min(nb - c * mb);
                ensure_len(&mut s.xn, chunk_len * n);
                s.y32.clear();
                for (r, &i) in s.order[c * mb..c * mb + chunk_len].iter().enumerate() {
                    let i = i as usize;
                    s.xn[r * n..(r + 1) * n].copy_from_slice(&s.batch_xn[i * n..(i + 1) * n]);
                    s.y32.push(s.batch_y[i]);
                }
                s.w32.clear();
                s.w32.resize(chunk_len, (1.0 / chunk_len as f64) as f32);
                total += weighted_step(&mut self.value.net, &mut self.adam, s, chunk_len)?;
                steps += 1;
            }
        }
        self.value.target.copy_from_slice(&self.value.net.params);
        self.updates += 1;
        Ok(ValueStats {
            loss: scale * scale * total / steps.max(1) as f64,
            steps,
            ..ValueStats::default()
        })
    }
}

/// The loss sum_i w_i / 2 (y_i - net(x_i))^2 over the `rows` rows of `s.xn`, `s.y32` and
/// `s.w32`, with its gradient into `s.grads`. A non-finite loss is refused.
fn weighted_loss_grad(net: &DenseMlp, s: &mut Scratch, rows: usize) -> Result<f64> {
    let shape = &net.shape;
    shape.forward(&net.params, &s.xn, rows, &mut s.tape);
    ensure_len(&mut s.g_out, rows);
    let mut loss = 0.0f64;
    for (((g, &out), &y), &w) in s.g_out[..rows]
        .iter_mut()
        .zip(s.tape.output())
        .zip(&s.y32)
        .zip(&s.w32)
    {
        let err = out - y;
        loss += (err * err * w) as f64;
        *g = err * w;
    }
    let loss = ensure_finite("value loss", loss * 0.5)?;
    s.grads.clear();
    s.grads.resize(shape.len(), 0.0);
    shape.backward(
        &net.params,
        &s.xn,
        &mut s.tape,
        &s.g_out,
        Some(&mut s.grads),
        None,
    );
    Ok(loss)
}

/// [`weighted_loss_grad`] and one Adam step on it, returning the loss before the step. A
/// non-finite loss or gradient is refused before anything is written.
fn weighted_step(net: &mut DenseMlp, adam: &mut Adam, s: &mut Scratch, rows: usize) -> Result<f64> {
    let loss = weighted_loss_grad(net, s, rows)?;
    adam.step(&mut net.params, &s.grads)?;
    Ok(loss)
}

fn check_transitions(b: &TransitionBatch, obs_dim: usize, policy: &PolicyDensity) -> Result<()> {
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
    crate::error::check_shapes(&shapes)
}
