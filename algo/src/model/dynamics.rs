//! The model itself: [`DynamicsModel`] (D and R with the model's own statistics), its frozen
//! form inside the learner's graphs ([`ModelGraph`]) and the [`ModelSnapshot`] shipped
//! between processes.
//!
//! What the model is and how it travels, apart from how it is trained: the learner and the
//! snapshot code need these types, never the training kernels.

use candle_core::{DType, Tensor};
use rand::Rng;

use crate::config::ModelConfig;
use crate::dense::DenseMlp;
use crate::error::{AlgoError, Result};
use crate::nets::{MlpParams, MlpWeights};
use crate::normalizer::{FrozenNorm, RunningNorm};

#[derive(Debug, Clone)]
pub struct DynamicsModel {
    pub(super) delta: DenseMlp,
    pub(super) reward: DenseMlp,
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
