//! [`ModelTrainer`]: the model with its Adam state, its statistics updates, one training step
//! (optionally split over two threads) and pretraining.
//!
//! The stateful side of model training (optimizer, random stream, reused buffers), kept apart
//! from the loss it drives ([`super::Unroll`]) and from the model it owns.

use candle_core::DType;
use mscv_types::WindowBatch;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::dynamics::DynamicsModel;
use super::unroll::{ModelView, Unroll, WindowView};
use crate::adam::Adam;
use crate::config::{AlgoConfig, ModelConfig};
use crate::dense::RowNorm;
use crate::error::{AlgoError, Result, ensure_finite};
use crate::normalizer::RunningNorm;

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
    crate::error::check_shapes(&shapes)?;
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
