//! The small networks' fits as candle computes them: the formulation this crate trained with
//! before the dense kernels ([`crate::dense`]), kept as the independent reference the kernels
//! are tested against (same loss curves from the same start) and that `learner-bench` times
//! them against. Not used in training.
//!
//! - [`CandleValueTrainer`]: Algorithm 2's off-policy step and the on-policy fit on candle
//!   tensors: the networks as `Var`s, deep copies of both for rollback, the policy's
//!   log-density through candle, the loss gradient from candle ops.
//! - [`CandleModelTrainer`]: the K-step model loss built as a candle graph and differentiated
//!   by candle's autodiff.

use candle_core::{DType, Tensor, Var};
use mscv_types::{TransitionBatch, WindowBatch};

use crate::adam::Adam;
use crate::config::{AlgoConfig, ModelConfig, ValueConfig};
use crate::error::{Result, ensure_all_finite, ensure_finite};
use crate::model::{DynamicsModel, ModelGraph, ModelStats};
use crate::nets::{DEVICE, Mlp};
use crate::normalizer::RunningNorm;
use crate::policy::{GaussianPolicy, log_prob};
use crate::value::{ValueFunction, ValueStats};

/// Adam on `Var`s: the parameters are read to the host, stepped, and written back.
fn adam_step_vars(adam: &mut Adam, vars: &[Var], grads: &[Vec<f32>]) -> Result<f64> {
    let mut flat: Vec<f32> = Vec::with_capacity(adam.len());
    for v in vars {
        flat.extend(
            v.as_tensor()
                .to_dtype(DType::F32)?
                .flatten_all()?
                .to_vec1::<f32>()?,
        );
    }
    let g: Vec<f32> = grads.concat();
    let norm = adam.step(&mut flat, &g)?;
    let mut off = 0;
    for v in vars {
        let n = v.elem_count();
        v.set(&Tensor::from_slice(&flat[off..off + n], v.shape(), &DEVICE)?.to_dtype(v.dtype())?)?;
        off += n;
    }
    Ok(norm)
}

/// The value fits on candle tensors.
#[derive(Debug)]
pub struct CandleValueTrainer {
    cfg: ValueConfig,
    gamma: f64,
    net: Mlp,
    target: Mlp,
    pub obs_norm: RunningNorm,
    pub ret_norm: RunningNorm,
    adam: Adam,
    pub updates: u64,
}

impl CandleValueTrainer {
    /// A copy of `value`'s networks and statistics in `dtype`, with a fresh optimizer.
    pub fn from_value(cfg: &AlgoConfig, value: &ValueFunction, dtype: DType) -> Result<Self> {
        let snap = value.snapshot(0)?;
        let net = Mlp::from_weights(&snap.net, dtype)?;
        let adam = Adam::new(&cfg.value.adam, net.vars().iter().map(|v| v.elem_count()));
        Ok(CandleValueTrainer {
            cfg: cfg.value.clone(),
            gamma: cfg.gamma,
            target: Mlp::from_weights(&snap.target, dtype)?,
            net,
            obs_norm: snap.obs_norm,
            ret_norm: snap.ret_norm,
            adam,
            updates: 0,
        })
    }

    pub fn net(&self) -> &Mlp {
        &self.net
    }

    fn output_affine(&self) -> (f64, f64) {
        if self.ret_norm.enabled {
            (self.ret_norm.std_at(0), self.ret_norm.mean()[0])
        } else {
            (1.0, 0.0)
        }
    }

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

    /// One step of Algorithm 2 (see [`crate::ValueTrainer::train_step`]), restoring
    /// everything from deep copies when it is refused.
    pub fn train_step(
        &mut self,
        batch: &TransitionBatch,
        policy: &GaussianPolicy,
    ) -> Result<ValueStats> {
        let saved = (
            self.obs_norm.clone(),
            self.ret_norm.clone(),
            self.net.deep_clone()?,
            self.target.deep_clone()?,
        );
        let out = self.off_policy_step(batch, policy);
        if out.is_err() {
            self.obs_norm = saved.0;
            self.ret_norm = saved.1;
            self.net.assign(&saved.2)?;
            self.target.assign(&saved.3)?;
        }
        out
    }

    fn off_policy_step(
        &mut self,
        batch: &TransitionBatch,
        policy: &GaussianPolicy,
    ) -> Result<ValueStats> {
        let (b, n, m) = (batch.count(), batch.obs_dim, batch.act_dim);
        let dtype = self.net.dtype();
        self.obs_norm.update(&batch.obs)?;
        let obs = Tensor::from_slice(&batch.obs, (b, n), &DEVICE)?.to_dtype(dtype)?;
        let next = Tensor::from_slice(&batch.next_obs, (b, n), &DEVICE)?.to_dtype(dtype)?;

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
        let mean_weight = sum / b as f64;

        let (scale, shift) = self.output_affine();
        let norm = self.obs_norm.frozen(dtype)?;
        let v_next: Vec<f64> = self
            .target
            .detached()?
            .forward(&norm.normalize(&next)?)?
            .squeeze(1)?
            .affine(scale, shift)?
            .to_dtype(DType::F64)?
            .to_vec1()?;
        let y: Vec<f64> = (0..b)
            .map(|i| {
                let cont = if batch.terminated[i] { 0.0 } else { 1.0 };
                batch.rewards[i] as f64 + self.gamma * cont * v_next[i]
            })
            .collect();
        ensure_all_finite("value targets", &y)?;
        self.observe_targets(&y)?;
        let (scale, shift) = self.output_affine();
        let y: Vec<f64> = y.iter().map(|v| (v - shift) / scale).collect();
        let y = Tensor::from_vec(y, b, &DEVICE)?.to_dtype(dtype)?;
        let w = Tensor::from_vec(w, b, &DEVICE)?.to_dtype(dtype)?;
        let x = norm.normalize(&obs)?;
        let loss = weighted_step(&self.net, &mut self.adam, &x, &y, &w)?;
        for (t, p) in self.target.vars().iter().zip(self.net.vars()) {
            let s = self.cfg.polyak;
            t.set(&(t.as_tensor().affine(s, 0.0)? + p.as_tensor().affine(1.0 - s, 0.0)?)?)?;
        }
        self.updates += 1;
        Ok(ValueStats {
            loss,
            steps: 1,
            truncated_fraction: truncated as f64 / b as f64,
            effective_sample_size: ess,
            mean_weight,
        })
    }

    /// The dense form of this trainer's value function (for GAE and comparisons).
    pub fn to_value(&self) -> Result<ValueFunction> {
        ValueFunction::from_snapshot(
            &crate::value::ValueSnapshot {
                version: self.updates,
                net: self.net.to_weights()?,
                target: self.target.to_weights()?,
                obs_norm: self.obs_norm.clone(),
                ret_norm: self.ret_norm.clone(),
            },
            self.net.dtype(),
        )
    }

    /// The TRPO baseline's on-policy fit (see [`crate::ValueTrainer::fit_on_policy`]), its
    /// minibatches shuffled by `rng`; returns the mean loss in the targets' units.
    pub fn fit_on_policy(
        &mut self,
        batch: &mscv_types::Batch,
        gae_lambda: f64,
        rng: &mut impl rand::Rng,
    ) -> Result<f64> {
        use rand::seq::SliceRandom;
        let returns = self
            .to_value()?
            .lambda_returns(batch, self.gamma, gae_lambda)?;
        let (nb, n) = (batch.len(), batch.obs_dim);
        self.obs_norm.update(&batch.obs)?;
        self.observe_targets(&returns)?;
        let (scale, shift) = self.output_affine();
        let returns: Vec<f64> = returns.iter().map(|v| (v - shift) / scale).collect();
        let dtype = self.net.dtype();
        let obs = self
            .obs_norm
            .frozen(dtype)?
            .normalize(&Tensor::from_slice(&batch.obs, (nb, n), &DEVICE)?.to_dtype(dtype)?)?;
        let targets = Tensor::from_vec(returns, nb, &DEVICE)?.to_dtype(dtype)?;
        let mut order: Vec<u32> = (0..nb as u32).collect();
        let mb = self.cfg.onpolicy_minibatch.min(nb);
        let (mut total, mut steps) = (0.0, 0);
        for _ in 0..self.cfg.onpolicy_epochs {
            order.shuffle(rng);
            for chunk in order.chunks(mb) {
                let idx = Tensor::from_slice(chunk, chunk.len(), &DEVICE)?;
                let x = obs.index_select(&idx, 0)?;
                let y = targets.index_select(&idx, 0)?;
                let w = Tensor::full(1.0 / chunk.len() as f64, chunk.len(), &DEVICE)?
                    .to_dtype(dtype)?;
                total += weighted_step(&self.net, &mut self.adam, &x, &y, &w)?;
                steps += 1;
            }
        }
        self.target.assign(&self.net)?;
        self.updates += 1;
        Ok(scale * scale * total / steps.max(1) as f64)
    }

    /// One on-policy minibatch step on already normalized inputs `x` (`[rows, n]`) and
    /// targets `y` in the net's units: the TRPO baseline's inner step.
    pub fn on_policy_step(&mut self, x: &[f32], y: &[f32]) -> Result<f64> {
        let rows = y.len();
        let dtype = self.net.dtype();
        let x = Tensor::from_slice(x, (rows, x.len() / rows), &DEVICE)?.to_dtype(dtype)?;
        let y = Tensor::from_slice(y, rows, &DEVICE)?.to_dtype(dtype)?;
        let w = Tensor::full(1.0 / rows as f64, rows, &DEVICE)?.to_dtype(dtype)?;
        weighted_step(&self.net, &mut self.adam, &x, &y, &w)
    }
}

/// One Adam step on sum_i w_i / 2 (y_i - net(x_i))^2, the gradient from candle ops.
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
        grads.push(
            flat[off..off + v.elem_count()]
                .iter()
                .map(|&x| x as f32)
                .collect(),
        );
        off += v.elem_count();
    }
    adam_step_vars(adam, &vars, &grads)?;
    Ok(loss)
}

/// The model's K-step fit as a candle graph with autodiff.
#[derive(Debug)]
pub struct CandleModelTrainer {
    cfg: ModelConfig,
    delta: Mlp,
    reward: Mlp,
    pub obs_norm: RunningNorm,
    pub delta_norm: RunningNorm,
    adam: Adam,
    pub updates: u64,
}

impl CandleModelTrainer {
    /// A copy of `model`'s networks and statistics in `dtype`, with a fresh optimizer.
    pub fn from_model(cfg: &AlgoConfig, model: &DynamicsModel, dtype: DType) -> Result<Self> {
        let snap = model.snapshot(0)?;
        let delta = Mlp::from_weights(&snap.delta, dtype)?;
        let reward = Mlp::from_weights(&snap.reward, dtype)?;
        let adam = Adam::new(
            &cfg.model.adam,
            delta
                .vars()
                .iter()
                .chain(&reward.vars())
                .map(|v| v.elem_count())
                .collect::<Vec<_>>(),
        );
        Ok(CandleModelTrainer {
            cfg: cfg.model.clone(),
            delta,
            reward,
            obs_norm: snap.obs_norm,
            delta_norm: snap.delta_norm,
            adam,
            updates: 0,
        })
    }

    pub fn vars(&self) -> Vec<Var> {
        let mut v = self.delta.vars();
        v.extend(self.reward.vars());
        v
    }

    fn observe(&mut self, w: &WindowBatch) -> Result<()> {
        let (k, n) = (w.k, w.obs_dim);
        let mut deltas = Vec::with_capacity(w.count() * k * n);
        for win in w.obs.chunks_exact((k + 1) * n) {
            for j in 0..k {
                for i in 0..n {
                    deltas.push(win[(j + 1) * n + i] - win[j * n + i]);
                }
            }
        }
        self.obs_norm.update(&w.obs)?;
        self.delta_norm.update(&deltas)
    }

    /// The loss graph with live parameters: `(loss, state part, reward part)`.
    pub fn loss_graph(&self, w: &WindowBatch) -> Result<(Tensor, f64, f64)> {
        let (c, k, n, m) = (w.count(), w.k, w.obs_dim, w.act_dim);
        let dt = self.delta.dtype();
        let g = ModelGraph {
            obs: self.obs_norm.frozen(dt)?,
            delta: self.delta_norm.frozen(dt)?,
            d: self.delta.params(),
            r: self.reward.params(),
        };
        let take = |src: &[f32], per: usize, len: usize, j: usize| -> Result<Tensor> {
            let mut v = Vec::with_capacity(c * len);
            for win in src.chunks_exact(per) {
                v.extend_from_slice(&win[j * len..(j + 1) * len]);
            }
            Ok(Tensor::from_vec(v, (c, len), &DEVICE)?.to_dtype(dt)?)
        };
        let mut s_hat = take(&w.obs, (k + 1) * n, n, 0)?;
        let mut state_terms = Vec::with_capacity(k);
        let mut reward_terms = Vec::with_capacity(k);
        for j in 0..k {
            let a = take(&w.actions, k * m, m, j)?;
            let s_real = take(&w.obs, (k + 1) * n, n, j + 1)?;
            let r_real = take(&w.rewards, k, 1, j)?.squeeze(1)?;
            let (s_next, r_hat) = g.step(&s_hat, &a)?;
            state_terms.push(
                g.obs
                    .scale_difference(&s_next.sub(&s_real)?)?
                    .sqr()?
                    .sum(1)?
                    .mean_all()?,
            );
            reward_terms.push(r_real.sub(&r_hat)?.sqr()?.mean_all()?);
            s_hat = s_next;
        }
        let state = Tensor::stack(&state_terms, 0)?.mean_all()?;
        let reward = Tensor::stack(&reward_terms, 0)?.mean_all()?;
        let loss = state.add(&reward.affine(self.cfg.alpha, 0.0)?)?;
        let sv = state.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        let rv = reward.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        Ok((loss, sv, rv))
    }

    /// The gradient of the loss on `w` by autodiff, flat in the order of the dense layout
    /// (D's W_0, b_0, ..., then R's).
    pub fn gradient(&self, w: &WindowBatch) -> Result<Vec<f64>> {
        let (loss, _, _) = self.loss_graph(w)?;
        let grads = loss.backward()?;
        let mut out = Vec::new();
        for v in self.vars() {
            match grads.get(v.as_tensor()) {
                Some(g) => out.extend(g.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?),
                None => out.extend(std::iter::repeat_n(0.0, v.elem_count())),
            }
        }
        Ok(out)
    }

    /// Folds `w` into the statistics, then one Adam step (see
    /// [`crate::ModelTrainer::train_step`]).
    pub fn train_step(&mut self, w: &WindowBatch) -> Result<ModelStats> {
        let saved = (self.obs_norm.clone(), self.delta_norm.clone());
        self.observe(w)?;
        let out = (|| {
            let (loss, s, r) = self.loss_graph(w)?;
            let l = ensure_finite("model loss", loss.to_dtype(DType::F64)?.to_scalar()?)?;
            let grads = loss.backward()?;
            let vars = self.vars();
            let host: Vec<Vec<f32>> = vars
                .iter()
                .map(|v| match grads.get(v.as_tensor()) {
                    Some(g) => Ok(g.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?),
                    None => Ok(vec![0.0; v.elem_count()]),
                })
                .collect::<Result<_>>()?;
            let grad_norm = adam_step_vars(&mut self.adam, &vars, &host)?;
            self.updates += 1;
            Ok(ModelStats {
                loss: l,
                state_loss: s,
                reward_loss: r,
                grad_norm,
            })
        })();
        if out.is_err() {
            (self.obs_norm, self.delta_norm) = saved;
        }
        out
    }
}
