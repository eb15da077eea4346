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

use candle_core::{DType, Tensor};
use mscv_types::WindowBatch;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::adam::Adam;
use crate::config::{AlgoConfig, ModelConfig};
use crate::error::{AlgoError, Result, ensure_finite};
use crate::nets::{DEVICE, Mlp, MlpParams, MlpWeights};
use crate::normalizer::{FrozenNorm, RunningNorm};

#[derive(Debug)]
pub struct DynamicsModel {
    delta: Mlp,
    reward: Mlp,
    /// Statistics of observations: the inputs of D and R.
    pub obs_norm: RunningNorm,
    /// Statistics of one-step deltas s_{t+1} - s_t: the scale of D's output.
    pub delta_norm: RunningNorm,
}

/// The model as constants inside a graph (or with live parameters, for training).
#[derive(Debug, Clone)]
pub struct ModelGraph {
    pub obs: FrozenNorm,
    pub delta: FrozenNorm,
    pub d: MlpParams,
    pub r: MlpParams,
}

impl ModelGraph {
    /// One imagined step from raw states `[N, n]` and actions `[N, m]`: `(s', r^)`, `r^` of
    /// shape `[N]`. Differentiable in `s` and `a`.
    pub fn step(&self, s: &Tensor, a: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let sn = self.obs.normalize(s)?;
        let d = self.d.forward(&Tensor::cat(&[&sn, a], 1)?)?;
        let s_next = s.add(&self.delta.denormalize(&d)?)?;
        let sn_next = self.obs.normalize(&s_next)?;
        let r = self
            .r
            .forward(&Tensor::cat(&[&sn, a, &sn_next], 1)?)?
            .squeeze(1)?;
        Ok((s_next, r))
    }
}

impl DynamicsModel {
    pub fn new(
        cfg: &ModelConfig,
        obs_dim: usize,
        act_dim: usize,
        dtype: DType,
        rng: &mut impl Rng,
    ) -> Result<Self> {
        let mut ds = vec![obs_dim + act_dim];
        ds.extend(&cfg.hidden);
        ds.push(obs_dim);
        let mut rs = vec![2 * obs_dim + act_dim];
        rs.extend(&cfg.hidden);
        rs.push(1);
        Ok(DynamicsModel {
            delta: Mlp::new(&ds, cfg.activation, 1.0, dtype, rng)?,
            reward: Mlp::new(&rs, cfg.activation, 1.0, dtype, rng)?,
            obs_norm: RunningNorm::new(obs_dim, cfg.normalize, cfg.obs_clip),
            delta_norm: RunningNorm::new(obs_dim, cfg.normalize, f64::MAX),
        })
    }

    /// A model from explicit networks (e.g. a linear model: `delta` with no hidden layer).
    pub fn from_parts(
        delta: Mlp,
        reward: Mlp,
        obs_norm: RunningNorm,
        delta_norm: RunningNorm,
    ) -> Result<Self> {
        let (n, m) = (
            delta.output_dim(),
            delta.input_dim().saturating_sub(delta.output_dim()),
        );
        if m == 0
            || reward.input_dim() != 2 * n + m
            || reward.output_dim() != 1
            || obs_norm.dim() != n
            || delta_norm.dim() != n
        {
            return Err(AlgoError::SnapshotMismatch(
                "model parts disagree in size".into(),
            ));
        }
        Ok(DynamicsModel {
            delta,
            reward,
            obs_norm,
            delta_norm,
        })
    }

    pub fn obs_dim(&self) -> usize {
        self.delta.output_dim()
    }
    pub fn act_dim(&self) -> usize {
        self.delta.input_dim() - self.delta.output_dim()
    }
    pub fn dtype(&self) -> DType {
        self.delta.dtype()
    }
    pub fn delta_net(&self) -> &Mlp {
        &self.delta
    }
    pub fn reward_net(&self) -> &Mlp {
        &self.reward
    }

    pub fn vars(&self) -> Vec<candle_core::Var> {
        let mut v = self.delta.vars();
        v.extend(self.reward.vars());
        v
    }

    /// phi frozen: the form the learner uses.
    pub fn frozen(&self) -> Result<ModelGraph> {
        self.graph(false)
    }

    fn graph(&self, live: bool) -> Result<ModelGraph> {
        let dt = self.dtype();
        Ok(ModelGraph {
            obs: self.obs_norm.frozen(dt)?,
            delta: self.delta_norm.frozen(dt)?,
            d: if live {
                self.delta.params()
            } else {
                self.delta.detached()?
            },
            r: if live {
                self.reward.params()
            } else {
                self.reward.detached()?
            },
        })
    }

    pub fn snapshot(&self, version: u64) -> Result<ModelSnapshot> {
        Ok(ModelSnapshot {
            version,
            delta: self.delta.to_weights()?,
            reward: self.reward.to_weights()?,
            obs_norm: self.obs_norm.clone(),
            delta_norm: self.delta_norm.clone(),
        })
    }

    pub fn from_snapshot(s: &ModelSnapshot, dtype: DType) -> Result<Self> {
        s.delta.check()?;
        s.reward.check()?;
        Self::from_parts(
            Mlp::from_weights(&s.delta, dtype)?,
            Mlp::from_weights(&s.reward, dtype)?,
            s.obs_norm.clone(),
            s.delta_norm.clone(),
        )
    }
}

/// A dynamics model as shipped between processes (encoded in `snapshot`).
#[derive(Debug, Clone, PartialEq)]
pub struct ModelSnapshot {
    /// How many model updates produced it.
    pub version: u64,
    pub delta: MlpWeights,
    pub reward: MlpWeights,
    pub obs_norm: RunningNorm,
    pub delta_norm: RunningNorm,
}

impl ModelSnapshot {
    pub(crate) fn check(&self) -> Result<()> {
        self.delta.check()?;
        self.reward.check()?;
        let n = self.delta.output_dim();
        let ok = self.delta.input_dim() > n
            && self.reward.input_dim() == n + self.delta.input_dim()
            && self.reward.output_dim() == 1
            && self.obs_norm.dim() == n
            && self.delta_norm.dim() == n;
        if !ok {
            return Err(AlgoError::SnapshotMismatch(
                "model parts disagree in size".into(),
            ));
        }
        Ok(())
    }
}

/// What one model training step measured.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ModelStats {
    /// The whole loss, mean over the K steps and the windows.
    pub loss: f64,
    /// Its state part: mean over j of |norm(s^_{j+1}) - norm(s_{j+1})|^2.
    pub state_loss: f64,
    /// Its reward part before alpha: mean over j of (r_j - r^_j)^2.
    pub reward_loss: f64,
    pub grad_norm: f64,
}

/// Owns the dynamics model and its optimizer.
#[derive(Debug)]
pub struct ModelTrainer {
    cfg: ModelConfig,
    model: DynamicsModel,
    adam: Adam,
    rng: ChaCha8Rng,
    /// Adam steps taken so far: the version of the model snapshots this trainer publishes.
    pub updates: u64,
}

impl ModelTrainer {
    pub fn new(
        cfg: &AlgoConfig,
        obs_dim: usize,
        act_dim: usize,
        dtype: DType,
        seed: u64,
    ) -> Result<Self> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let model = DynamicsModel::new(&cfg.model, obs_dim, act_dim, dtype, &mut rng)?;
        Self::from_model(cfg, model, seed)
    }

    /// A trainer around an existing model, with a fresh optimizer.
    pub fn from_model(cfg: &AlgoConfig, model: DynamicsModel, seed: u64) -> Result<Self> {
        cfg.validate()?;
        let adam = Adam::new(&cfg.model.adam, &model.vars());
        Ok(ModelTrainer {
            cfg: cfg.model.clone(),
            model,
            adam,
            rng: ChaCha8Rng::seed_from_u64(seed),
            updates: 0,
        })
    }

    pub fn model(&self) -> &DynamicsModel {
        &self.model
    }

    pub fn adam(&self) -> &Adam {
        &self.adam
    }

    pub(crate) fn parts_mut(&mut self) -> (&mut DynamicsModel, &mut Adam, &mut ChaCha8Rng) {
        (&mut self.model, &mut self.adam, &mut self.rng)
    }

    pub(crate) fn rng_state(&self) -> &ChaCha8Rng {
        &self.rng
    }

    /// Folds a batch's states and deltas into the model's statistics.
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
        self.model.obs_norm.update(&w.obs)?;
        self.model.delta_norm.update(&deltas)
    }

    /// One Adam step of the multi-step loss on `w`, after folding its data into the
    /// statistics. A non-finite loss or gradient is refused: weights and statistics unchanged.
    pub fn train_step(&mut self, w: &WindowBatch) -> Result<ModelStats> {
        check_windows(w, &self.model)?;
        let saved = (self.model.obs_norm.clone(), self.model.delta_norm.clone());
        self.observe(w)?;
        let out = self.step(w);
        if out.is_err() {
            (self.model.obs_norm, self.model.delta_norm) = saved;
        }
        out
    }

    /// The multi-step loss of the current model on `w` (no step, no statistics update).
    pub fn loss(&self, w: &WindowBatch) -> Result<ModelStats> {
        check_windows(w, &self.model)?;
        let (loss, s, r) = self.loss_graph(w, false)?;
        Ok(ModelStats {
            loss: loss.to_dtype(DType::F64)?.to_scalar()?,
            state_loss: s,
            reward_loss: r,
            grad_norm: 0.0,
        })
    }

    fn loss_graph(&self, w: &WindowBatch, live: bool) -> Result<(Tensor, f64, f64)> {
        let (c, k, n, m) = (w.count(), w.k, w.obs_dim, w.act_dim);
        let dt = self.model.dtype();
        let g = self.model.graph(live)?;
        // rows of step j of every window, as [c, dim] tensors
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
            // unrolled with the real actions: s^_{j+1} = s^_j + D(s^_j, a_j)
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

    fn step(&mut self, w: &WindowBatch) -> Result<ModelStats> {
        let (loss, s, r) = self.loss_graph(w, true)?;
        let l = ensure_finite("model loss", loss.to_dtype(DType::F64)?.to_scalar()?)?;
        let grad_norm = self.adam.step(&self.model.vars(), &loss.backward()?)?;
        self.updates += 1;
        Ok(ModelStats {
            loss: l,
            state_loss: s,
            reward_loss: r,
            grad_norm,
        })
    }

    /// Pretraining on the initial policy's data (Algorithm 1: "initialize f to pretrained
    /// model"): the statistics are set from all of `data` once, then `steps` Adam steps on
    /// minibatches of `minibatch` windows drawn uniformly with replacement. Returns the loss
    /// of every step.
    pub fn pretrain(
        &mut self,
        data: &WindowBatch,
        steps: usize,
        minibatch: usize,
    ) -> Result<Vec<f64>> {
        check_windows(data, &self.model)?;
        self.observe(data)?;
        let (c, k, n, m) = (data.count(), data.k, data.obs_dim, data.act_dim);
        let mut losses = Vec::with_capacity(steps);
        let mut mb = WindowBatch {
            k,
            obs_dim: n,
            act_dim: m,
            ..WindowBatch::default()
        };
        for _ in 0..steps {
            mb.obs.clear();
            mb.actions.clear();
            mb.rewards.clear();
            for _ in 0..minibatch.max(1) {
                let i = self.rng.random_range(0..c);
                mb.obs
                    .extend_from_slice(&data.obs[i * (k + 1) * n..(i + 1) * (k + 1) * n]);
                mb.actions
                    .extend_from_slice(&data.actions[i * k * m..(i + 1) * k * m]);
                mb.rewards
                    .extend_from_slice(&data.rewards[i * k..(i + 1) * k]);
            }
            losses.push(self.step(&mb)?.loss);
        }
        Ok(losses)
    }
}

fn check_windows(w: &WindowBatch, model: &DynamicsModel) -> Result<()> {
    let c = w.count();
    if c == 0 || w.k == 0 {
        return Err(AlgoError::Empty("window batch"));
    }
    if w.obs_dim != model.obs_dim() || w.act_dim != model.act_dim() {
        return Err(AlgoError::BadShape {
            what: "window obs_dim/act_dim",
            got: w.obs_dim * 1000 + w.act_dim,
            expected: model.obs_dim() * 1000 + model.act_dim(),
        });
    }
    let shapes: [(&'static str, usize, usize); 3] = [
        ("window obs", w.obs.len(), c * (w.k + 1) * w.obs_dim),
        ("window actions", w.actions.len(), c * w.k * w.act_dim),
        ("window rewards", w.rewards.len(), c * w.k),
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
    crate::error::ensure_all_finite("window obs", &w.obs)?;
    crate::error::ensure_all_finite("window actions", &w.actions)?;
    crate::error::ensure_all_finite("window rewards", &w.rewards)
}
