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

use candle_core::{DType, Tensor};
use mscv_types::WindowBatch;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::adam::Adam;
use crate::config::{AlgoConfig, ModelConfig};
use crate::dense::{DenseMlp, MlpShape, Real, RowNorm, Tape, ensure_len};
use crate::error::{AlgoError, Result, ensure_finite};
use crate::nets::{MlpParams, MlpWeights};
use crate::normalizer::{FrozenNorm, RunningNorm};

#[derive(Debug, Clone)]
pub struct DynamicsModel {
    delta: DenseMlp,
    reward: DenseMlp,
    /// Statistics of observations: the inputs of D and R.
    pub obs_norm: RunningNorm,
    /// Statistics of one-step deltas s_{t+1} - s_t: the scale of D's output.
    pub delta_norm: RunningNorm,
    /// The dtype of the graphs the learner builds from it ([`DynamicsModel::frozen`]); the
    /// weights themselves are f32.
    dtype: DType,
}

/// The model as constants inside a graph.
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
            delta: DenseMlp::new(&ds, cfg.activation, 1.0, rng)?,
            reward: DenseMlp::new(&rs, cfg.activation, 1.0, rng)?,
            obs_norm: RunningNorm::new(obs_dim, cfg.normalize, cfg.obs_clip),
            delta_norm: RunningNorm::new(obs_dim, cfg.normalize, f64::MAX),
            dtype,
        })
    }

    /// A model from explicit networks (e.g. a linear model: `delta` with no hidden layer),
    /// whose graphs the learner builds in `dtype`.
    pub fn from_parts(
        delta: &MlpWeights,
        reward: &MlpWeights,
        obs_norm: RunningNorm,
        delta_norm: RunningNorm,
        dtype: DType,
    ) -> Result<Self> {
        delta.check()?;
        reward.check()?;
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
            delta: DenseMlp::from_weights(delta),
            reward: DenseMlp::from_weights(reward),
            obs_norm,
            delta_norm,
            dtype,
        })
    }

    pub fn obs_dim(&self) -> usize {
        self.delta.output_dim()
    }
    pub fn act_dim(&self) -> usize {
        self.delta.input_dim() - self.delta.output_dim()
    }
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    pub fn delta_net(&self) -> &DenseMlp {
        &self.delta
    }
    pub fn reward_net(&self) -> &DenseMlp {
        &self.reward
    }

    /// phi frozen: the form the learner uses.
    pub fn frozen(&self) -> Result<ModelGraph> {
        let dt = self.dtype;
        Ok(ModelGraph {
            obs: self.obs_norm.frozen(dt)?,
            delta: self.delta_norm.frozen(dt)?,
            d: self.delta.to_params(dt)?,
            r: self.reward.to_params(dt)?,
        })
    }

    pub fn snapshot(&self, version: u64) -> Result<ModelSnapshot> {
        Ok(ModelSnapshot {
            version,
            delta: self.delta.to_weights(),
            reward: self.reward.to_weights(),
            obs_norm: self.obs_norm.clone(),
            delta_norm: self.delta_norm.clone(),
        })
    }

    pub fn from_snapshot(s: &ModelSnapshot, dtype: DType) -> Result<Self> {
        s.check()?;
        Self::from_parts(
            &s.delta,
            &s.reward,
            s.obs_norm.clone(),
            s.delta_norm.clone(),
            dtype,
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

/// The model's parameters and statistics as the kernels read them.
#[derive(Debug, Clone, Copy)]
pub struct ModelView<'a, T> {
    pub d_shape: &'a MlpShape,
    pub d: &'a [T],
    pub r_shape: &'a MlpShape,
    pub r: &'a [T],
    pub obs: &'a RowNorm<T>,
    pub delta: &'a RowNorm<T>,
}

/// `count` windows of `k` steps: states `[count, k + 1, n]`, actions `[count, k, m]`,
/// rewards `[count, k]`, as in [`WindowBatch`].
#[derive(Debug, Clone, Copy)]
pub struct WindowView<'a, T> {
    pub obs: &'a [T],
    pub actions: &'a [T],
    pub rewards: &'a [T],
    pub count: usize,
    pub k: usize,
    pub n: usize,
    pub m: usize,
}

impl<'a, T> WindowView<'a, T> {
    /// Windows `r` of these.
    pub fn windows(&self, r: std::ops::Range<usize>) -> Self {
        let (k, n, m) = (self.k, self.n, self.m);
        WindowView {
            obs: &self.obs[r.start * (k + 1) * n..r.end * (k + 1) * n],
            actions: &self.actions[r.start * k * m..r.end * k * m],
            rewards: &self.rewards[r.start * k..r.end * k],
            count: r.len(),
            k,
            n,
            m,
        }
    }
}

impl<'a> WindowView<'a, f32> {
    pub fn of(w: &'a WindowBatch) -> Self {
        WindowView {
            obs: &w.obs,
            actions: &w.actions,
            rewards: &w.rewards,
            count: w.count(),
            k: w.k,
            n: w.obs_dim,
            m: w.act_dim,
        }
    }
}

/// What the forward pass of imagined step j keeps (rows are windows).
#[derive(Debug, Clone, Default)]
struct StepTape<T> {
    /// norm(s^_j), `[c, n]`.
    sn: Vec<T>,
    /// D's input `[norm(s^_j), a_j]`.
    d_in: Vec<T>,
    d_tape: Tape<T>,
    /// s^_{j+1}.
    s_next: Vec<T>,
    /// norm(s^_{j+1}).
    sn_next: Vec<T>,
    /// R's input `[norm(s^_j), a_j, norm(s^_{j+1})]`.
    r_in: Vec<T>,
    r_tape: Tape<T>,
    /// (s^_{j+1} - s_{j+1}) / std.
    err_s: Vec<T>,
    /// r^_j - r_j.
    err_r: Vec<T>,
}

/// The multi-step loss of ALGORITHM.md "Model training" and its gradient by backpropagation
/// through the K-step unroll, by hand: forward with [`Unroll::loss`], then
/// [`Unroll::backward`]. Generic so the tests can check the f32 kernels against the same
/// code in f64 and against finite differences.
#[derive(Debug, Clone, Default)]
pub struct Unroll<T> {
    steps: Vec<StepTape<T>>,
    rows: usize,
    s_hat0: Vec<T>,
    g_snext: Vec<T>,
    g_dout: Vec<T>,
    g_din: Vec<T>,
    g_rin: Vec<T>,
    g_r: Vec<T>,
    carry: Vec<T>,
    /// D's and R's weights transposed, once per backward pass through the K steps.
    d_t: Vec<T>,
    r_t: Vec<T>,
}

// index loops over the state's coordinates read like the equations they implement
#[allow(clippy::needless_range_loop)]
impl<T: Real> Unroll<T> {
    pub fn new() -> Self {
        Unroll {
            steps: Vec::new(),
            rows: 0,
            s_hat0: Vec::new(),
            g_snext: Vec::new(),
            g_dout: Vec::new(),
            g_din: Vec::new(),
            g_rin: Vec::new(),
            g_r: Vec::new(),
            carry: Vec::new(),
            d_t: Vec::new(),
            r_t: Vec::new(),
        }
    }

    /// The loss of the model on `w`: `(loss, state part, reward part before alpha)`. Keeps
    /// the unroll for [`Unroll::backward`].
    pub fn loss(
        &mut self,
        p: &ModelView<'_, T>,
        w: &WindowView<'_, T>,
        alpha: f64,
    ) -> (f64, f64, f64) {
        let (c, k, n, m) = (w.count, w.k, w.n, w.m);
        self.rows = c;
        if self.steps.len() < k {
            self.steps.resize_with(k, StepTape::default);
        }
        ensure_len(&mut self.s_hat0, c * n);
        for r in 0..c {
            self.s_hat0[r * n..(r + 1) * n]
                .copy_from_slice(&w.obs[r * (k + 1) * n..r * (k + 1) * n + n]);
        }
        let (din, rin) = (n + m, 2 * n + m);
        let (mut state, mut reward) = (0.0f64, 0.0f64);
        for j in 0..k {
            let (done, rest) = self.steps.split_at_mut(j);
            let st = &mut rest[0];
            let s_hat: &[T] = if j == 0 {
                &self.s_hat0
            } else {
                &done[j - 1].s_next
            };
            for v in [&mut st.sn, &mut st.s_next, &mut st.sn_next, &mut st.err_s] {
                ensure_len(v, c * n);
            }
            ensure_len(&mut st.d_in, c * din);
            ensure_len(&mut st.r_in, c * rin);
            ensure_len(&mut st.err_r, c);
            // norm(s^_j) is the previous step's norm(s^_{j+1})
            if j == 0 {
                p.obs.normalize_rows(&s_hat[..c * n], &mut st.sn[..c * n]);
            } else {
                st.sn[..c * n].copy_from_slice(&done[j - 1].sn_next[..c * n]);
            }
            for r in 0..c {
                let a = &w.actions[(r * k + j) * m..(r * k + j + 1) * m];
                let row = &mut st.d_in[r * din..(r + 1) * din];
                row[..n].copy_from_slice(&st.sn[r * n..(r + 1) * n]);
                row[n..].copy_from_slice(a);
            }
            p.d_shape.forward(p.d, &st.d_in, c, &mut st.d_tape);
            // s^_{j+1} = s^_j + denorm(D)
            let d_out = st.d_tape.output();
            for r in 0..c {
                for i in 0..n {
                    let d = d_out[r * n + i];
                    let delta = if p.delta.enabled {
                        d * p.delta.std[i] + p.delta.mean[i]
                    } else {
                        d
                    };
                    st.s_next[r * n + i] = s_hat[r * n + i] + delta;
                }
            }
            p.obs
                .normalize_rows(&st.s_next[..c * n], &mut st.sn_next[..c * n]);
            for r in 0..c {
                let a = &w.actions[(r * k + j) * m..(r * k + j + 1) * m];
                let row = &mut st.r_in[r * rin..(r + 1) * rin];
                row[..n].copy_from_slice(&st.sn[r * n..(r + 1) * n]);
                row[n..n + m].copy_from_slice(a);
                row[n + m..].copy_from_slice(&st.sn_next[r * n..(r + 1) * n]);
            }
            p.r_shape.forward(p.r, &st.r_in, c, &mut st.r_tape);
            let (mut sj, mut rj) = (0.0f64, 0.0f64);
            for r in 0..c {
                let real = &w.obs[r * (k + 1) * n + (j + 1) * n..r * (k + 1) * n + (j + 2) * n];
                for i in 0..n {
                    let diff = st.s_next[r * n + i] - real[i];
                    let e = if p.obs.enabled {
                        diff * p.obs.inv_std[i]
                    } else {
                        diff
                    };
                    st.err_s[r * n + i] = e;
                    sj += (e * e).to_f64();
                }
                let er = st.r_tape.output()[r] - w.rewards[r * k + j];
                st.err_r[r] = er;
                rj += (er * er).to_f64();
            }
            state += sj / c as f64;
            reward += rj / c as f64;
        }
        let (state, reward) = (state / k as f64, reward / k as f64);
        (state + alpha * reward, state, reward)
    }

    /// Adds the gradient of the last [`Unroll::loss`] with respect to D's and R's parameters
    /// to `g_d` and `g_r`: backpropagation through the unroll, last step first.
    pub fn backward(
        &mut self,
        p: &ModelView<'_, T>,
        w: &WindowView<'_, T>,
        alpha: f64,
        g_d: &mut [T],
        g_r: &mut [T],
    ) {
        let (c, k, n, m) = (self.rows, w.k, w.n, w.m);
        let (din, rin) = (n + m, 2 * n + m);
        let ck = T::from_f64((c * k) as f64);
        let two = T::ONE + T::ONE;
        let (ws, wr) = (two / ck, T::from_f64(alpha) * two / ck);
        for v in [&mut self.g_snext, &mut self.g_dout, &mut self.carry] {
            ensure_len(v, c * n);
        }
        ensure_len(&mut self.g_din, c * din);
        ensure_len(&mut self.g_rin, c * rin);
        ensure_len(&mut self.g_r, c);
        p.d_shape.transpose_weights(p.d, &mut self.d_t);
        p.r_shape.transpose_weights(p.r, &mut self.r_t);
        for j in (0..k).rev() {
            let st = &mut self.steps[j];
            // the reward head first: its input holds s^_{j+1} too
            for r in 0..c {
                self.g_r[r] = wr * st.err_r[r];
            }
            p.r_shape.backward_with(
                p.r,
                Some(&self.r_t),
                &st.r_in,
                &mut st.r_tape,
                &self.g_r,
                Some(&mut *g_r),
                Some(&mut self.g_rin[..c * rin]),
            );
            // dL/ds^_{j+1}: the state term, R's input norm(s^_{j+1}), and the steps after j
            for r in 0..c {
                let g = &mut self.g_snext[r * n..(r + 1) * n];
                g.copy_from_slice(&self.g_rin[r * rin + n + m..(r + 1) * rin]);
                p.obs.backward_row(&st.sn_next[r * n..(r + 1) * n], g);
                for i in 0..n {
                    let e = st.err_s[r * n + i];
                    let scale = if p.obs.enabled {
                        p.obs.inv_std[i]
                    } else {
                        T::ONE
                    };
                    g[i] += ws * e * scale;
                    if j + 1 < k {
                        g[i] += self.carry[r * n + i];
                    }
                }
            }
            // through the de-normalization into D's output
            for r in 0..c {
                for i in 0..n {
                    let g = self.g_snext[r * n + i];
                    self.g_dout[r * n + i] = if p.delta.enabled {
                        g * p.delta.std[i]
                    } else {
                        g
                    };
                }
            }
            let need_input = j > 0;
            p.d_shape.backward_with(
                p.d,
                Some(&self.d_t),
                &st.d_in,
                &mut st.d_tape,
                &self.g_dout,
                Some(&mut *g_d),
                need_input.then_some(&mut self.g_din[..c * din]),
            );
            if need_input {
                // dL/ds^_j: the residual path, and norm(s^_j) in both D's and R's inputs
                for r in 0..c {
                    let carry = &mut self.carry[r * n..(r + 1) * n];
                    for i in 0..n {
                        carry[i] = self.g_din[r * din + i] + self.g_rin[r * rin + i];
                    }
                    p.obs.backward_row(&st.sn[r * n..(r + 1) * n], carry);
                    for i in 0..n {
                        carry[i] += self.g_snext[r * n + i];
                    }
                }
            }
        }
    }
}

/// Buffers of a model training step, reused.
#[derive(Debug, Clone, Default)]
struct Scratch {
    unroll: Unroll<f32>,
    obs: RowNorm<f32>,
    delta: RowNorm<f32>,
    g_d: Vec<f32>,
    g_r: Vec<f32>,
    /// The second half of a step split over two threads.
    second: Option<Box<Half>>,
    deltas: Vec<f32>,
    saved: Option<(RunningNorm, RunningNorm)>,
}

#[derive(Debug, Clone, Default)]
struct Half {
    unroll: Unroll<f32>,
    g_d: Vec<f32>,
    g_r: Vec<f32>,
}

fn zeroed(v: &mut Vec<f32>, len: usize) {
    v.clear();
    v.resize(len, 0.0);
}

/// Owns the dynamics model and its optimizer.
#[derive(Debug)]
pub struct ModelTrainer {
    cfg: ModelConfig,
    model: DynamicsModel,
    adam: Adam,
    rng: ChaCha8Rng,
    scratch: Scratch,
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
        let segments: Vec<usize> = model
            .delta
            .shape
            .tensor_lens()
            .chain(model.reward.shape.tensor_lens())
            .collect();
        let adam = Adam::new(&cfg.model.adam, segments);
        Ok(ModelTrainer {
            cfg: cfg.model.clone(),
            model,
            adam,
            rng: ChaCha8Rng::seed_from_u64(seed),
            scratch: Scratch::default(),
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
        let deltas = &mut self.scratch.deltas;
        deltas.clear();
        for win in w.obs.chunks_exact((k + 1) * n) {
            for j in 0..k {
                for i in 0..n {
                    deltas.push(win[(j + 1) * n + i] - win[j * n + i]);
                }
            }
        }
        self.model.obs_norm.update(&w.obs)?;
        self.model.delta_norm.update(deltas)
    }

    /// One Adam step of the multi-step loss on `w`, after folding its data into the
    /// statistics. A non-finite loss or gradient is refused: weights, optimizer and
    /// statistics unchanged.
    pub fn train_step(&mut self, w: &WindowBatch) -> Result<ModelStats> {
        check_windows(w, &self.model)?;
        match &mut self.scratch.saved {
            Some((o, d)) => {
                o.clone_from(&self.model.obs_norm);
                d.clone_from(&self.model.delta_norm);
            }
            None => {
                self.scratch.saved =
                    Some((self.model.obs_norm.clone(), self.model.delta_norm.clone()))
            }
        }
        let out = self.observe(w).and_then(|()| self.step(w, false));
        if out.is_err()
            && let Some((o, d)) = &self.scratch.saved
        {
            self.model.obs_norm.clone_from(o);
            self.model.delta_norm.clone_from(d);
        }
        out
    }

    /// The multi-step loss of the current model on `w` (no step, no statistics update).
    pub fn loss(&mut self, w: &WindowBatch) -> Result<ModelStats> {
        check_windows(w, &self.model)?;
        let (loss, state_loss, reward_loss) = self.forward(w);
        Ok(ModelStats {
            loss,
            state_loss,
            reward_loss,
            grad_norm: 0.0,
        })
    }

    fn forward(&mut self, w: &WindowBatch) -> (f64, f64, f64) {
        let s = &mut self.scratch;
        s.obs.set(&self.model.obs_norm);
        s.delta.set(&self.model.delta_norm);
        let view = ModelView {
            d_shape: &self.model.delta.shape,
            d: &self.model.delta.params,
            r_shape: &self.model.reward.shape,
            r: &self.model.reward.params,
            obs: &s.obs,
            delta: &s.delta,
        };
        s.unroll.loss(&view, &WindowView::of(w), self.cfg.alpha)
    }

    /// The multi-step loss on `w` at the current parameters and statistics, and its gradient
    /// (flat: D's W_0, b_0, ..., then R's), without a step or a statistics update.
    pub fn gradient(&mut self, w: &WindowBatch) -> Result<(ModelStats, Vec<f32>)> {
        check_windows(w, &self.model)?;
        let (loss, state_loss, reward_loss) = self.loss_and_gradient(w, false)?;
        let s = &self.scratch;
        let stats = ModelStats {
            loss,
            state_loss,
            reward_loss,
            grad_norm: s
                .g_d
                .iter()
                .chain(&s.g_r)
                .map(|&g| (g as f64).powi(2))
                .sum::<f64>()
                .sqrt(),
        };
        Ok((stats, [s.g_d.as_slice(), &s.g_r].concat()))
    }

    fn step(&mut self, w: &WindowBatch, split: bool) -> Result<ModelStats> {
        let (loss, state_loss, reward_loss) = self.loss_and_gradient(w, split)?;
        let s = &mut self.scratch;
        let grad_norm = self.adam.step_parts(&mut [
            (&mut self.model.delta.params, &s.g_d),
            (&mut self.model.reward.params, &s.g_r),
        ])?;
        self.updates += 1;
        Ok(ModelStats {
            loss,
            state_loss,
            reward_loss,
            grad_norm,
        })
    }

    /// The loss and its gradient into `scratch.g_d`, `scratch.g_r`; a non-finite loss is
    /// refused. `split` computes the two halves of the windows on two threads and combines
    /// them (the same gradient up to rounding).
    fn loss_and_gradient(&mut self, w: &WindowBatch, split: bool) -> Result<(f64, f64, f64)> {
        let alpha = self.cfg.alpha;
        let Scratch {
            unroll,
            obs,
            delta,
            g_d,
            g_r,
            second,
            ..
        } = &mut self.scratch;
        obs.set(&self.model.obs_norm);
        delta.set(&self.model.delta_norm);
        let view = ModelView {
            d_shape: &self.model.delta.shape,
            d: &self.model.delta.params,
            r_shape: &self.model.reward.shape,
            r: &self.model.reward.params,
            obs,
            delta,
        };
        let (ld, lr) = (self.model.delta.shape.len(), self.model.reward.shape.len());
        zeroed(g_d, ld);
        zeroed(g_r, lr);
        let all = WindowView::of(w);
        let c = all.count;
        if !split || c < 2 {
            let (loss, state, reward) = unroll.loss(&view, &all, alpha);
            let loss = ensure_finite("model loss", loss)?;
            unroll.backward(&view, &all, alpha, g_d, g_r);
            return Ok((loss, state, reward));
        }
        let half = c / 2;
        let (a, b) = (all.windows(0..half), all.windows(half..c));
        let other = second.get_or_insert_with(Default::default);
        zeroed(&mut other.g_d, ld);
        zeroed(&mut other.g_r, lr);
        let (la, lb) = std::thread::scope(|scope| {
            let h = scope.spawn(|| {
                let l = other.unroll.loss(&view, &b, alpha);
                other
                    .unroll
                    .backward(&view, &b, alpha, &mut other.g_d, &mut other.g_r);
                l
            });
            let l = unroll.loss(&view, &a, alpha);
            unroll.backward(&view, &a, alpha, g_d, g_r);
            (l, h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
        });
        // each half is the mean over its own windows
        let (fa, fb) = (half as f64 / c as f64, (c - half) as f64 / c as f64);
        let (fa32, fb32) = (fa as f32, fb as f32);
        for (g, o) in g_d.iter_mut().zip(&other.g_d) {
            *g = *g * fa32 + o * fb32;
        }
        for (g, o) in g_r.iter_mut().zip(&other.g_r) {
            *g = *g * fa32 + o * fb32;
        }
        let mix = |x: f64, y: f64| fa * x + fb * y;
        let loss = ensure_finite("model loss", mix(la.0, lb.0))?;
        Ok((loss, mix(la.1, lb.1), mix(la.2, lb.2)))
    }

    /// Pretraining on the initial policy's data (Algorithm 1: "initialize f to pretrained
    /// model"): the statistics are set from all of `data` once, then `steps` Adam steps on
    /// minibatches of `minibatch` windows drawn uniformly with replacement. Returns the loss
    /// of every step. Both wirings pretrain this way: the in-process trainer on every window
    /// of the initial batch, the model-trainer process on as many windows sampled from
    /// replay ([`ModelTrainer::begin_pretraining`] and [`ModelTrainer::pretrain_steps`], so
    /// that it can stop in between).
    pub fn pretrain(
        &mut self,
        data: &WindowBatch,
        steps: usize,
        minibatch: usize,
    ) -> Result<Vec<f64>> {
        self.begin_pretraining(data)?;
        self.pretrain_steps(data, steps, minibatch)
    }

    /// Checks the pretraining data and folds all of it into the statistics.
    pub fn begin_pretraining(&mut self, data: &WindowBatch) -> Result<()> {
        check_windows(data, &self.model)?;
        self.observe(data)
    }

    /// `steps` pretraining steps on minibatches drawn from `data` (after
    /// [`ModelTrainer::begin_pretraining`] on the same data). Nothing else trains meanwhile,
    /// so each step is split over two threads.
    pub fn pretrain_steps(
        &mut self,
        data: &WindowBatch,
        steps: usize,
        minibatch: usize,
    ) -> Result<Vec<f64>> {
        check_windows(data, &self.model)?;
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
            losses.push(self.step(&mb, true)?.loss);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{synthetic_batch, windows_from_batch};

    #[test]
    fn a_step_split_over_two_threads_has_the_unsplit_gradient() {
        let mut cfg = AlgoConfig::default();
        cfg.model.hidden = vec![32, 24];
        let learner = crate::Learner::new(cfg.clone(), 4, 2, 0).unwrap();
        let batch = synthetic_batch(learner.policy(), 0, 300, 2).unwrap();
        let mut w = windows_from_batch(&batch, 4);
        // an odd count: the halves differ in size
        let keep = 77;
        w.obs.truncate(keep * 5 * 4);
        w.actions.truncate(keep * 4 * 2);
        w.rewards.truncate(keep * 4);
        let mut t = ModelTrainer::new(&cfg, 4, 2, DType::F32, 3).unwrap();
        t.begin_pretraining(&w).unwrap();
        let whole = t.loss_and_gradient(&w, false).unwrap();
        let g_whole = [t.scratch.g_d.clone(), t.scratch.g_r.clone()].concat();
        let split = t.loss_and_gradient(&w, true).unwrap();
        let g_split = [t.scratch.g_d.clone(), t.scratch.g_r.clone()].concat();
        assert!(
            (whole.0 - split.0).abs() < 1e-6 * whole.0,
            "{whole:?} vs {split:?}"
        );
        let scale = g_whole.iter().fold(0f32, |m, x| m.max(x.abs()));
        for (a, b) in g_whole.iter().zip(&g_split) {
            assert!((a - b).abs() <= 1e-5 * scale, "{a} vs {b}");
        }
    }
}
