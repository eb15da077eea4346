//! The policy learner: one TRPO step per on-policy batch, with or without the model-based
//! control variate (ALGORITHM.md "The policy update, one iteration").
//!
//! The same component serves an in-process trainer and the distributed learner process:
//! it consumes a [`Batch`], a [`DynamicsModel`] and a [`ValueFunction`] (whatever process
//! trained them) and produces the next [`PolicySnapshot`].

use std::path::Path;
use std::time::Instant;

use candle_core::{DType, Tensor};
use mscv_types::Batch;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::config::{Algo, AlgoConfig, ModelSource};
use crate::error::{AlgoError, Result};
use crate::exact::SharedExactModel;
use crate::fisher::Fisher;
use crate::model::DynamicsModel;
use crate::mscv::{self, ControlVariate, GradientEstimate, Objective};
use crate::nets::DEVICE;
use crate::policy::{GaussianPolicy, PolicySnapshot, entropy};
use crate::quality::GradientQuality;
use crate::snapshot;
use crate::trpo::{self, StepOutcome};
use crate::value::ValueFunction;

/// Wall time of each phase of one update, seconds.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PhaseTimings {
    /// V over the batch, the learning signal.
    pub advantages: f64,
    /// Live policy forward pass and log-density over the batch.
    pub policy_forward: f64,
    /// Each imagined step j = 0..k_max-1 of the embedding (empty for TRPO).
    pub embedding_steps: Vec<f64>,
    /// Q-bar^(k), A-bar^(k) and the covariance test.
    pub selection: f64,
    /// The one backward pass giving G1 + G2 (including `bptt`).
    pub gradient: f64,
    /// Its part that is G2's BPTT through the embedding to a'_t (0 for TRPO).
    pub bptt: f64,
    /// Fisher setup on the subsample, conjugate gradient, the step's curvature.
    pub fisher_cg: f64,
    pub line_search: f64,
    pub total: f64,
}

/// Everything ALGORITHM.md asks to log about one iteration.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct IterationStats {
    /// The policy version after the update (the batch was acted by `version - 1`).
    pub version: u64,
    pub algo: Option<Algo>,
    /// Steps in the batch.
    pub steps: usize,
    /// Chosen rollout length k (k_max when eta = 0).
    pub k: usize,
    pub eta: f64,
    /// Cov(A^, A-bar^(k)) and corr(A^, A-bar^(k)) for k = 1..=k_max (empty for TRPO).
    pub cov: Vec<f64>,
    pub corr: Vec<f64>,
    /// Var(A^ - eta A-bar) / Var(A^): below 1 means the control variate reduced variance.
    pub var_ratio: f64,
    /// How well V_psi predicted this batch's discounted returns (see `GradientEstimate`).
    pub value_explained_variance: f64,
    /// Normalized state and reward error of imagined step j = 1..=k_max against the real
    /// trajectory (see `mscv::ModelStepError`; empty for TRPO).
    pub model_state_nmse: Vec<f64>,
    pub model_reward_nmse: Vec<f64>,
    pub adv_mean: f64,
    pub adv_std: f64,
    /// |g| = |G1 + G2|.
    pub grad_norm: f64,
    /// Mean KL(pi_old || pi_new) of the accepted step (0 if none).
    pub kl: f64,
    /// Entropy of the new policy.
    pub entropy: f64,
    /// Line-search trials evaluated; `accepted` = one satisfied the trust region and improved L.
    pub line_search_steps: usize,
    pub accepted: bool,
    /// L(theta_new) - L(theta_old), and its first-order prediction g . step.
    pub surrogate_improvement: f64,
    pub expected_improvement: f64,
    pub timings: PhaseTimings,
    /// Sub-batch agreement of this batch's gradient (`gradient_splits`; `None` when off).
    pub quality: Option<GradientQuality>,
    /// What came out non-finite with the model's control variate when this MSCV iteration
    /// fell back to eta = 0 (`mscv/cv_fallback` = 1 in the metrics).
    pub cv_fallback: Option<&'static str>,
}

impl IterationStats {
    /// Namespaced scalar metrics (`mscv/k`, `losses/policy_kl`, `time/gradient_s`, ...).
    pub fn metrics(&self) -> Vec<(String, f64)> {
        let mut m: Vec<(String, f64)> = vec![
            ("charts/policy_version".into(), self.version as f64),
            ("mscv/k".into(), self.k as f64),
            ("mscv/eta".into(), self.eta),
            ("mscv/var_ratio".into(), self.var_ratio),
            (
                "mscv/cv_fallback".into(),
                if self.cv_fallback.is_some() { 1.0 } else { 0.0 },
            ),
            (
                "losses/value_explained_variance".into(),
                self.value_explained_variance,
            ),
            ("losses/adv_mean".into(), self.adv_mean),
            ("losses/adv_std".into(), self.adv_std),
            ("losses/grad_norm".into(), self.grad_norm),
            ("losses/policy_kl".into(), self.kl),
            ("losses/entropy".into(), self.entropy),
            (
                "losses/surrogate_improvement".into(),
                self.surrogate_improvement,
            ),
            (
                "losses/expected_improvement".into(),
                self.expected_improvement,
            ),
            (
                "trpo/line_search_steps".into(),
                self.line_search_steps as f64,
            ),
            (
                "trpo/accepted".into(),
                if self.accepted { 1.0 } else { 0.0 },
            ),
        ];
        for (i, (c, r)) in self.cov.iter().zip(&self.corr).enumerate() {
            m.push((format!("mscv/cov_k{}", i + 1), *c));
            m.push((format!("mscv/corr_k{}", i + 1), *r));
        }
        for (j, (s, r)) in self
            .model_state_nmse
            .iter()
            .zip(&self.model_reward_nmse)
            .enumerate()
        {
            m.push((format!("model/state_nmse_j{}", j + 1), *s));
            m.push((format!("model/reward_nmse_j{}", j + 1), *r));
        }
        let t = &self.timings;
        for (name, v) in [
            ("advantages", t.advantages),
            ("policy_forward", t.policy_forward),
            ("selection", t.selection),
            ("gradient", t.gradient),
            ("bptt", t.bptt),
            ("fisher_cg", t.fisher_cg),
            ("line_search", t.line_search),
            ("total", t.total),
        ] {
            m.push((format!("time/{name}_s"), v));
        }
        for (j, v) in t.embedding_steps.iter().enumerate() {
            m.push((format!("time/embedding_step{}_s", j + 1), *v));
        }
        if let Some(q) = &self.quality {
            m.extend(q.metrics());
        }
        m
    }
}

/// The estimate, the objective of its line search, the search direction x, (F + damping) x,
/// and the seconds the Fisher and CG took.
struct Estimated {
    est: GradientEstimate,
    objective: Objective,
    x: Vec<f64>,
    fx: Vec<f64>,
    fisher_cg: f64,
}

/// What one batch says about the policy update, before any step: see [`Learner::direction`].
#[derive(Debug, Clone, PartialEq)]
pub struct Direction {
    /// g = G1 + G2, flat in `GaussianPolicy::vars` order.
    pub g: Vec<f64>,
    /// The TRPO search direction, (F + damping I)^-1 g.
    pub x: Vec<f64>,
    pub k: usize,
    pub eta: f64,
    /// corr(A^, A-bar^(k)) at the chosen k (`None` for TRPO).
    pub corr: Option<f64>,
    /// Var(A^ - eta A-bar) / Var(A^).
    pub var_ratio: f64,
    pub value_explained_variance: f64,
}

/// Owns the policy (with its normalizer) and the TRPO state between iterations.
#[derive(Debug)]
pub struct Learner {
    cfg: AlgoConfig,
    policy: GaussianPolicy,
    version: u64,
    /// Fresh rollout noise (`mscv.noise = "fresh"`) only.
    rng: ChaCha8Rng,
    /// The simulator the imagined rollouts step with `mscv.model = "exact"`.
    exact: Option<SharedExactModel>,
}

/// Evenly spaced rows: the Fisher subsample (`trpo.fisher_fraction`).
fn subsample(len: usize, fraction: f64) -> Vec<u32> {
    let count = ((len as f64 * fraction).ceil() as usize).clamp(1, len);
    (0..count).map(|i| (i * len / count) as u32).collect()
}

impl Learner {
    /// A fresh f32 policy at version 0.
    pub fn new(cfg: AlgoConfig, obs_dim: usize, act_dim: usize, seed: u64) -> Result<Self> {
        Self::with_dtype(cfg, obs_dim, act_dim, DType::F32, seed)
    }

    pub fn with_dtype(
        cfg: AlgoConfig,
        obs_dim: usize,
        act_dim: usize,
        dtype: DType,
        seed: u64,
    ) -> Result<Self> {
        cfg.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let policy = GaussianPolicy::new(&cfg.policy, obs_dim, act_dim, dtype, &mut rng)?;
        Ok(Learner {
            cfg,
            policy,
            version: 0,
            rng,
            exact: None,
        })
    }

    /// A learner around an existing policy at `version`.
    pub fn from_policy(
        cfg: AlgoConfig,
        policy: GaussianPolicy,
        version: u64,
        seed: u64,
    ) -> Result<Self> {
        cfg.validate()?;
        Ok(Learner {
            cfg,
            policy,
            version,
            rng: ChaCha8Rng::seed_from_u64(seed),
            exact: None,
        })
    }

    /// The simulator the imagined rollouts step with `mscv.model = "exact"` (a perfect model;
    /// the learned one is then used for nothing but its normalizer). Required by that setting.
    pub fn set_exact_model(&mut self, exact: SharedExactModel) {
        self.exact = Some(exact);
    }

    pub fn config(&self) -> &AlgoConfig {
        &self.cfg
    }
    pub fn policy(&self) -> &GaussianPolicy {
        &self.policy
    }
    /// The version of the current policy; the next batch must have been acted by it.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// Names the current policy `version` from now on, when that is newer than its own (an
    /// older one is ignored: versions only grow). A resumed learner whose predecessor published
    /// versions past its last checkpoint must not reuse their numbers for other weights: its
    /// followers skip every version they have seen.
    pub fn renumber(&mut self, version: u64) {
        self.version = self.version.max(version);
    }

    /// The current policy as actors receive it.
    pub fn snapshot(&self) -> Result<PolicySnapshot> {
        self.policy.snapshot(self.version)
    }

    /// One policy update on an on-policy batch acted by the current version. `algo` =
    /// `Trpo` ignores `model` (eta = 0). Afterwards the batch's observations are folded into
    /// the policy's normalizer and the version is bumped, whether or not a step was accepted.
    /// Any error (bad batch, stale version, non-finite gradient) leaves theta, the normalizer
    /// and the version unchanged.
    pub fn update(
        &mut self,
        batch: &Batch,
        model: &DynamicsModel,
        value: &ValueFunction,
        algo: Algo,
    ) -> Result<IterationStats> {
        if batch.policy_version != self.version {
            return Err(AlgoError::StaleBatch {
                got: batch.policy_version,
                expected: self.version,
            });
        }
        let refined;
        let value = if self.cfg.mscv.refine_value && algo == Algo::Mscv {
            let mut t = crate::ValueTrainer::from_value(&self.cfg, value.clone(), self.version)?;
            t.fit_on_policy(batch)?;
            refined = t.value().clone();
            &refined
        } else {
            value
        };
        let theta_old = self.policy.flat()?;
        let out = self.step(batch, model, value, algo, &theta_old);
        if out.is_err() {
            self.policy.set_flat(&theta_old)?;
        }
        out
    }

    /// The gradient estimate for `batch` at the current policy and the TRPO search direction
    /// x solving (F + damping I) x = g, with (F + damping I) x: steps 1-6 up to the line
    /// search. Changes nothing but the fresh-noise stream.
    fn estimate_direction(
        &mut self,
        batch: &Batch,
        model: &DynamicsModel,
        value: &ValueFunction,
        algo: Algo,
    ) -> Result<Estimated> {
        let cv = match (algo, self.cfg.mscv.model, &self.exact) {
            (Algo::Trpo, ..) => ControlVariate::None,
            (Algo::Mscv, ModelSource::Learned, _) => ControlVariate::Model(model),
            (Algo::Mscv, ModelSource::Exact, Some(exact)) => ControlVariate::Exact(model, exact),
            (Algo::Mscv, ModelSource::Exact, None) => {
                return Err(AlgoError::InvalidConfig {
                    field: "mscv.model",
                    reason: "\"exact\" needs the task's simulator, and this learner was given \
                             none (Learner::set_exact_model)"
                        .into(),
                });
            }
        };
        let (est, objective) = mscv::estimate(
            &self.cfg,
            &self.policy,
            batch,
            cv,
            value,
            &mut self.rng,
            false,
        )?;

        // (F + damping I) x = g on the Fisher subsample
        let start = Instant::now();
        let obs_n = &objective.prepared().obs_n;
        let idx = subsample(batch.len(), self.cfg.trpo.fisher_fraction);
        let sub = obs_n.index_select(&Tensor::from_vec(idx.clone(), idx.len(), &DEVICE)?, 0)?;
        let fisher = Fisher::new(&self.policy, &sub)?;
        let damping = self.cfg.trpo.cg_damping;
        let fvp = |v: &[f64]| -> Result<Vec<f64>> {
            let mut f = fisher.product(v)?;
            f.iter_mut().zip(v).for_each(|(f, v)| *f += damping * v);
            Ok(f)
        };
        let x = trpo::conjugate_gradient(
            fvp,
            &est.g,
            self.cfg.trpo.cg_iters,
            self.cfg.trpo.cg_residual_tol,
        )?;
        let fx = fvp(&x)?;
        Ok(Estimated {
            est,
            objective,
            x,
            fx,
            fisher_cg: start.elapsed().as_secs_f64(),
        })
    }

    /// The raw gradient g and the search direction x this batch would give, without taking
    /// the step (gradient-quality measurements). The batch must be acted by the current
    /// version.
    pub fn direction(
        &mut self,
        batch: &Batch,
        model: &DynamicsModel,
        value: &ValueFunction,
        algo: Algo,
    ) -> Result<Direction> {
        if batch.policy_version != self.version {
            return Err(AlgoError::StaleBatch {
                got: batch.policy_version,
                expected: self.version,
            });
        }
        let Estimated { est, x, .. } = self.estimate_direction(batch, model, value, algo)?;
        let k = est.selection.k;
        Ok(Direction {
            corr: est.selection.corr.get(k.wrapping_sub(1)).copied(),
            k,
            eta: est.selection.eta,
            var_ratio: est.var_ratio,
            value_explained_variance: est.value_explained_variance,
            g: est.g,
            x,
        })
    }

    fn step(
        &mut self,
        batch: &Batch,
        model: &DynamicsModel,
        value: &ValueFunction,
        algo: Algo,
        theta_old: &[f64],
    ) -> Result<IterationStats> {
        let total = Instant::now();
        let Estimated {
            est,
            objective,
            x,
            fx,
            fisher_cg,
        } = self.estimate_direction(batch, model, value, algo)?;
        let quality = if self.cfg.gradient_splits >= 2 {
            Some(self.gradient_quality(batch, model, value, algo, &est.g, &x)?)
        } else {
            None
        };

        let start = Instant::now();
        let policy = &self.policy;
        let (theta, outcome): (Vec<f64>, StepOutcome) = trpo::line_search(
            &self.cfg.trpo,
            theta_old,
            &est.g,
            &x,
            &fx,
            est.surrogate_old,
            |theta| {
                policy.set_flat(theta)?;
                let p = policy.detached()?;
                Ok((objective.surrogate(&p)?, objective.kl(&p)?))
            },
        )?;
        self.policy.set_flat(&theta)?;
        let line_search = start.elapsed().as_secs_f64();

        // the normalizer moves only between iterations
        self.policy.obs_norm.update(&batch.obs)?;
        self.version += 1;

        let log_std: Vec<f64> = self
            .policy
            .log_std()
            .as_tensor()
            .to_dtype(DType::F64)?
            .to_vec1()?;
        let a = &est.a_hat;
        let adv_mean = a.iter().sum::<f64>() / a.len() as f64;
        let t = est.timings;
        Ok(IterationStats {
            version: self.version,
            algo: Some(algo),
            steps: batch.len(),
            k: est.selection.k,
            eta: est.selection.eta,
            cov: est.selection.cov,
            corr: est.selection.corr,
            var_ratio: est.var_ratio,
            value_explained_variance: est.value_explained_variance,
            model_state_nmse: est.model_error.iter().map(|e| e.state_nmse).collect(),
            model_reward_nmse: est.model_error.iter().map(|e| e.reward_nmse).collect(),
            adv_mean,
            adv_std: mscv::variance(a).sqrt(),
            grad_norm: est.g.iter().map(|x| x * x).sum::<f64>().sqrt(),
            kl: outcome.kl,
            entropy: entropy(&log_std),
            line_search_steps: outcome.trials,
            accepted: outcome.accepted.is_some(),
            surrogate_improvement: outcome.improvement,
            expected_improvement: outcome.expected_improvement,
            timings: PhaseTimings {
                advantages: t.advantages,
                policy_forward: t.policy_forward,
                embedding_steps: t.embedding_steps,
                selection: t.selection,
                gradient: t.gradient,
                bptt: t.bptt,
                fisher_cg,
                line_search,
                total: total.elapsed().as_secs_f64(),
            },
            quality,
            cv_fallback: est.fallback,
        })
    }

    /// The estimate of each of `gradient_splits` disjoint sub-batches against the whole
    /// batch's (`g`, `x`). The fresh-noise stream is restored after, so measuring changes
    /// nothing the update does.
    fn gradient_quality(
        &mut self,
        batch: &Batch,
        model: &DynamicsModel,
        value: &ValueFunction,
        algo: Algo,
        g: &[f64],
        x: &[f64],
    ) -> Result<GradientQuality> {
        let parts = batch.split_trajectories(self.cfg.gradient_splits);
        let saved = self.rng.clone();
        let estimates: Result<Vec<(Vec<f64>, Vec<f64>)>> = parts
            .iter()
            .filter(|p| p.len() >= 2)
            .map(|part| {
                self.estimate_direction(part, model, value, algo)
                    .map(|e| (e.est.g, e.x))
            })
            .collect();
        self.rng = saved;
        let (gs, xs): (Vec<_>, Vec<_>) = estimates?.into_iter().unzip();
        Ok(GradientQuality::from_splits(g, x, &gs, &xs))
    }

    /// Policy, normalizer, version and RNG, as safetensors bytes.
    pub fn checkpoint_bytes(&self) -> Result<Vec<u8>> {
        Ok(snapshot::encode_learner(&self.snapshot()?, &self.rng))
    }

    /// Resumes from [`Learner::checkpoint_bytes`] with the hyperparameters of `cfg`.
    pub fn from_checkpoint(cfg: AlgoConfig, bytes: &[u8], dtype: DType) -> Result<Self> {
        cfg.validate()?;
        let (snap, rng) = snapshot::decode_learner(bytes, &cfg)?;
        Ok(Learner {
            cfg,
            policy: GaussianPolicy::from_snapshot(&snap, dtype)?,
            version: snap.version,
            rng,
            exact: None,
        })
    }

    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        snapshot::write_file(path.as_ref(), &self.checkpoint_bytes()?)
    }

    pub fn load(cfg: AlgoConfig, path: impl AsRef<Path>, dtype: DType) -> Result<Self> {
        Self::from_checkpoint(cfg, &std::fs::read(path)?, dtype)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn subsample_is_evenly_spaced_and_in_range() {
        assert_eq!(subsample(10, 0.2), vec![0, 5]);
        assert_eq!(subsample(5000, 0.2).len(), 1000);
        assert_eq!(subsample(3, 1.0), vec![0, 1, 2]);
        assert_eq!(subsample(1, 0.01), vec![0]);
    }
}
