//! The Gaussian MLP policy pi_theta (ALGORITHM.md, "Objects"):
//! `a = mu_theta(norm(s)) + exp(log_std) * eps`, `eps ~ N(0, I)`, log_std state-independent.
//!
//! [`GaussianPolicy`] is the learner's trainable copy; [`PolicyInference`] is the actors'
//! plain-Rust copy, built from a [`PolicySnapshot`] (flat weights + normalizer + version),
//! that acts on one observation in a few microseconds without touching candle.

use std::f64::consts::PI;

use candle_core::{DType, Tensor, Var};
use rand::Rng;
use rand_distr::StandardNormal;

use crate::config::PolicyConfig;
use crate::dense::{DenseMlp, RowNorm, Tape, ensure_len};
use crate::error::{AlgoError, Result};
use crate::nets::{DEVICE, Mlp, MlpParams, MlpWeights};
use crate::normalizer::RunningNorm;

/// log N(a; mu, diag(exp(log_std)^2)) per row: `mu`, `a` are `[N, m]`, `log_std` is `[m]`.
pub fn log_prob(mu: &Tensor, log_std: &Tensor, a: &Tensor) -> candle_core::Result<Tensor> {
    let m = log_std.dim(0)? as f64;
    let z = a.sub(mu)?.broadcast_mul(&log_std.neg()?.exp()?)?;
    let quad = z.sqr()?.sum(1)?.affine(-0.5, -0.5 * m * (2.0 * PI).ln())?;
    quad.broadcast_sub(&log_std.sum_all()?)
}

/// Entropy of the policy's Gaussian: sum(log_std) + m/2 (1 + ln 2 pi).
pub fn entropy(log_std: &[f64]) -> f64 {
    log_std.iter().sum::<f64>() + 0.5 * log_std.len() as f64 * (1.0 + (2.0 * PI).ln())
}

/// Mean over rows of KL(N(mu_old, s_old) || N(mu_new, s_new)), diagonal Gaussians, computed
/// in f64 whatever the inputs' dtype: the trust-region test compares a small difference of
/// O(1) terms with delta, where f32 cancellation would be visible.
pub fn mean_kl(
    mu_old: &Tensor,
    log_std_old: &Tensor,
    mu_new: &Tensor,
    log_std_new: &Tensor,
) -> candle_core::Result<Tensor> {
    let f = |t: &Tensor| t.to_dtype(DType::F64);
    let (mu_old, log_std_old, mu_new, log_std_new) =
        (&f(mu_old)?, &f(log_std_old)?, &f(mu_new)?, &f(log_std_new)?);
    // sum_i [ls_new - ls_old + (s_old^2 + (mu_old - mu_new)^2) / (2 s_new^2) - 1/2]
    let var_old = log_std_old.affine(2.0, 0.0)?.exp()?;
    let inv_var_new = log_std_new.affine(-2.0, 0.0)?.exp()?;
    let quad = mu_old
        .sub(mu_new)?
        .sqr()?
        .broadcast_add(&var_old)?
        .broadcast_mul(&inv_var_new)?
        .affine(0.5, 0.0)?
        .sum(1)?
        .mean_all()?;
    let m = log_std_old.dim(0)? as f64;
    quad.add(&log_std_new.sub(log_std_old)?.sum_all()?)?
        .affine(1.0, -0.5 * m)
}

/// Policy parameters as tensors: live or frozen (see [`MlpParams`]).
#[derive(Clone, Debug)]
pub struct PolicyParams {
    pub mu: MlpParams,
    /// `[m]`
    pub log_std: Tensor,
}

impl PolicyParams {
    /// mu on already-normalized observations `[N, n]`.
    pub fn mean(&self, obs_n: &Tensor) -> candle_core::Result<Tensor> {
        self.mu.forward(obs_n)
    }

    /// a = mu + exp(log_std) * eps.
    pub fn action(&self, mu: &Tensor, eps: &Tensor) -> candle_core::Result<Tensor> {
        mu.add(&eps.broadcast_mul(&self.log_std.exp()?)?)
    }
}

/// The learner's policy: mean network, log_std and the frozen observation normalizer.
#[derive(Debug)]
pub struct GaussianPolicy {
    mu: Mlp,
    log_std: Var,
    /// Frozen within an iteration; the learner updates it after each policy update.
    pub obs_norm: RunningNorm,
}

impl GaussianPolicy {
    pub fn new(
        cfg: &PolicyConfig,
        obs_dim: usize,
        act_dim: usize,
        dtype: DType,
        rng: &mut impl Rng,
    ) -> Result<Self> {
        let mut sizes = vec![obs_dim];
        sizes.extend(&cfg.hidden);
        sizes.push(act_dim);
        let mu = Mlp::new(&sizes, cfg.activation, cfg.output_gain, dtype, rng)?;
        let log_std =
            Var::from_tensor(&Tensor::full(cfg.log_std_init, act_dim, &DEVICE)?.to_dtype(dtype)?)?;
        Ok(GaussianPolicy {
            mu,
            log_std,
            obs_norm: RunningNorm::new(obs_dim, cfg.normalize_obs, cfg.obs_clip),
        })
    }

    pub fn obs_dim(&self) -> usize {
        self.mu.input_dim()
    }
    pub fn act_dim(&self) -> usize {
        self.mu.output_dim()
    }
    pub fn dtype(&self) -> DType {
        self.mu.dtype()
    }
    pub fn mu(&self) -> &Mlp {
        &self.mu
    }
    pub fn log_std(&self) -> &Var {
        &self.log_std
    }

    /// theta in a fixed order: mu's W_0, b_0, ..., then log_std.
    pub fn vars(&self) -> Vec<Var> {
        let mut v = self.mu.vars();
        v.push(self.log_std.clone());
        v
    }

    pub fn num_params(&self) -> usize {
        self.mu.num_params() + self.act_dim()
    }

    /// Live parameters: gradients flow into theta.
    pub fn params(&self) -> PolicyParams {
        PolicyParams {
            mu: self.mu.params(),
            log_std: self.log_std.as_tensor().clone(),
        }
    }

    /// Frozen copies of the parameters: constants to autodiff, still differentiable in the
    /// input, and unaffected by later changes to theta.
    pub fn detached(&self) -> Result<PolicyParams> {
        Ok(PolicyParams {
            mu: self.mu.detached()?,
            log_std: self.log_std.as_tensor().copy()?.detach(),
        })
    }

    /// theta as one flat f64 vector, in [`GaussianPolicy::vars`] order.
    pub fn flat(&self) -> Result<Vec<f64>> {
        let mut out = Vec::with_capacity(self.num_params());
        for v in self.vars() {
            out.extend(
                v.as_tensor()
                    .to_dtype(DType::F64)?
                    .flatten_all()?
                    .to_vec1::<f64>()?,
            );
        }
        Ok(out)
    }

    /// Sets theta from a flat vector (see [`GaussianPolicy::flat`]).
    pub fn set_flat(&self, theta: &[f64]) -> Result<()> {
        if theta.len() != self.num_params() {
            return Err(AlgoError::BadShape {
                what: "policy parameters",
                got: theta.len(),
                expected: self.num_params(),
            });
        }
        let mut off = 0;
        for v in self.vars() {
            let n = v.elem_count();
            let t = Tensor::from_slice(&theta[off..off + n], v.shape(), &DEVICE)?
                .to_dtype(v.dtype())?;
            v.set(&t)?;
            off += n;
        }
        Ok(())
    }

    /// The policy as shipped to actors: f32 weights, log_std, normalizer and `version`.
    pub fn snapshot(&self, version: u64) -> Result<PolicySnapshot> {
        Ok(PolicySnapshot {
            version,
            mu: self.mu.to_weights()?,
            log_std: self.log_std.as_tensor().to_dtype(DType::F32)?.to_vec1()?,
            obs_norm: self.obs_norm.clone(),
        })
    }

    /// A trainable policy holding a snapshot's values.
    pub fn from_snapshot(s: &PolicySnapshot, dtype: DType) -> Result<Self> {
        s.check()?;
        let mu = Mlp::from_weights(&s.mu, dtype)?;
        let log_std = Var::from_tensor(
            &Tensor::from_slice(&s.log_std, s.log_std.len(), &DEVICE)?.to_dtype(dtype)?,
        )?;
        Ok(GaussianPolicy {
            mu,
            log_std,
            obs_norm: s.obs_norm.clone(),
        })
    }
}

/// A policy as actors receive it (encoded by `snapshot::encode_policy`).
#[derive(Debug, Clone, PartialEq)]
pub struct PolicySnapshot {
    /// The policy version: bumped by one per accepted-or-not policy update.
    pub version: u64,
    pub mu: MlpWeights,
    pub log_std: Vec<f32>,
    pub obs_norm: RunningNorm,
}

impl PolicySnapshot {
    pub fn obs_dim(&self) -> usize {
        self.mu.input_dim()
    }
    pub fn act_dim(&self) -> usize {
        self.mu.output_dim()
    }

    pub(crate) fn check(&self) -> Result<()> {
        self.mu.check()?;
        if self.log_std.len() != self.act_dim() || self.obs_norm.dim() != self.obs_dim() {
            return Err(AlgoError::SnapshotMismatch(
                "policy log_std or normalizer size does not match its network".into(),
            ));
        }
        Ok(())
    }
}

/// pi_theta's log-density over many rows at once, on the dense kernels: what the off-policy
/// value fit needs for its importance weights, without candle.
#[derive(Debug, Clone)]
pub struct PolicyDensity {
    version: u64,
    mu: DenseMlp,
    norm: RowNorm<f32>,
    inv_std: Vec<f32>,
    /// -sum(log_std) - m/2 ln(2 pi), as the candle path's `log_prob` adds it
    logp_const: f32,
}

/// Scratch for [`PolicyDensity::log_prob_rows`], reused across calls.
#[derive(Debug, Clone, Default)]
pub struct DensityScratch {
    xn: Vec<f32>,
    tape: Tape<f32>,
}

impl PolicyDensity {
    pub fn new(s: &PolicySnapshot) -> Result<Self> {
        s.check()?;
        let m = s.act_dim();
        let sum_log_std: f32 = s.log_std.iter().sum();
        Ok(PolicyDensity {
            version: s.version,
            mu: DenseMlp::from_weights(&s.mu),
            norm: RowNorm::from_running(&s.obs_norm),
            inv_std: s.log_std.iter().map(|l| (-l).exp()).collect(),
            logp_const: (-0.5 * m as f64 * (2.0 * PI).ln()) as f32 - sum_log_std,
        })
    }

    /// The learner's policy as it is now.
    pub fn from_policy(p: &GaussianPolicy) -> Result<Self> {
        Self::new(&p.snapshot(0)?)
    }

    pub fn version(&self) -> u64 {
        self.version
    }
    pub fn obs_dim(&self) -> usize {
        self.mu.input_dim()
    }
    pub fn act_dim(&self) -> usize {
        self.mu.output_dim()
    }

    /// log pi(a_i|s_i) for `rows` observations and actions, into `out`.
    pub fn log_prob_rows(
        &self,
        obs: &[f32],
        actions: &[f32],
        rows: usize,
        scratch: &mut DensityScratch,
        out: &mut [f64],
    ) {
        let (n, m) = (self.obs_dim(), self.act_dim());
        ensure_len(&mut scratch.xn, rows * n);
        self.norm
            .normalize_rows(&obs[..rows * n], &mut scratch.xn[..rows * n]);
        self.mu
            .shape
            .forward(&self.mu.params, &scratch.xn, rows, &mut scratch.tape);
        let mu = scratch.tape.output();
        for (i, o) in out[..rows].iter_mut().enumerate() {
            let sq: f32 = (0..m)
                .map(|j| {
                    let z = (actions[i * m + j] - mu[i * m + j]) * self.inv_std[j];
                    z * z
                })
                .sum();
            *o = (-0.5 * sq + self.logp_const) as f64;
        }
    }
}

/// The actors' policy: plain f32 arithmetic, no allocation per call.
#[derive(Debug, Clone)]
pub struct PolicyInference {
    version: u64,
    mu: MlpWeights,
    log_std: Vec<f32>,
    std: Vec<f32>,
    norm_enabled: bool,
    norm_mean: Vec<f32>,
    norm_inv_std: Vec<f32>,
    clip: f32,
    /// -sum(log_std) - m/2 ln(2 pi)
    logp_const: f32,
    xn: Vec<f32>,
    a: Vec<f32>,
    b: Vec<f32>,
}

impl PolicyInference {
    pub fn new(s: &PolicySnapshot) -> Result<Self> {
        s.check()?;
        let std: Vec<f64> = s.obs_norm.std();
        let w = s.mu.max_width();
        let m = s.act_dim();
        Ok(PolicyInference {
            version: s.version,
            mu: s.mu.clone(),
            log_std: s.log_std.clone(),
            std: s.log_std.iter().map(|l| l.exp()).collect(),
            norm_enabled: s.obs_norm.enabled,
            // the same f32 constants the learner's tensors hold, so both paths round alike
            norm_mean: s.obs_norm.mean().iter().map(|&x| x as f32).collect(),
            norm_inv_std: std.iter().map(|&x| (1.0 / x) as f32).collect(),
            clip: s.obs_norm.clip as f32,
            logp_const: (-s.log_std.iter().map(|&l| l as f64).sum::<f64>()
                - 0.5 * m as f64 * (2.0 * PI).ln()) as f32,
            xn: vec![0.0; s.obs_dim()],
            a: vec![0.0; w],
            b: vec![0.0; w],
        })
    }

    pub fn version(&self) -> u64 {
        self.version
    }
    pub fn obs_dim(&self) -> usize {
        self.mu.input_dim()
    }
    pub fn act_dim(&self) -> usize {
        self.mu.output_dim()
    }
    pub fn log_std(&self) -> &[f32] {
        &self.log_std
    }

    /// mu(norm(obs)) into `out` (`act_dim`): the deterministic action.
    pub fn mean(&mut self, obs: &[f32], out: &mut [f32]) {
        if self.norm_enabled {
            for (((x, &o), m), s) in self
                .xn
                .iter_mut()
                .zip(obs)
                .zip(&self.norm_mean)
                .zip(&self.norm_inv_std)
            {
                *x = ((o - m) * s).clamp(-self.clip, self.clip);
            }
        } else {
            self.xn.copy_from_slice(obs);
        }
        self.mu.forward(&self.xn, &mut self.a, &mut self.b, out);
    }

    /// Samples a = mu + exp(log_std) * eps; writes a and eps, returns log pi(a|s).
    pub fn sample(
        &mut self,
        obs: &[f32],
        rng: &mut impl Rng,
        action: &mut [f32],
        noise: &mut [f32],
    ) -> f32 {
        self.mean(obs, action);
        let mut sq = 0.0;
        for ((a, e), s) in action.iter_mut().zip(noise.iter_mut()).zip(&self.std) {
            *e = rng.sample(StandardNormal);
            *a += s * *e;
            sq += *e * *e;
        }
        -0.5 * sq + self.logp_const
    }

    /// log pi(a|s).
    pub fn log_prob(&mut self, obs: &[f32], action: &[f32]) -> f32 {
        let m = self.act_dim();
        let mut mu = [0f32; 64];
        let mut heap;
        let mu: &mut [f32] = if m <= 64 {
            &mut mu[..m]
        } else {
            heap = vec![0f32; m];
            &mut heap
        };
        self.mean(obs, mu);
        let sq: f32 = action
            .iter()
            .zip(mu.iter())
            .zip(&self.std)
            .map(|((a, u), s)| ((a - u) / s).powi(2))
            .sum();
        -0.5 * sq + self.logp_const
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn policy() -> GaussianPolicy {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let cfg = PolicyConfig {
            output_gain: 1.0,
            log_std_init: -0.3,
            ..PolicyConfig::default()
        };
        let mut p = GaussianPolicy::new(&cfg, 11, 3, DType::F32, &mut rng).unwrap();
        let data: Vec<f32> = (0..11 * 50)
            .map(|i| ((i * 31) % 17) as f32 * 0.5 - 2.0)
            .collect();
        p.obs_norm.update(&data).unwrap();
        p
    }

    #[test]
    fn inference_matches_the_candle_forward() {
        let p = policy();
        let mut inf = PolicyInference::new(&p.snapshot(4).unwrap()).unwrap();
        assert_eq!(inf.version(), 4);
        let obs: Vec<f32> = (0..11 * 8)
            .map(|i| (i as f32 * 0.731).sin() * 3.0)
            .collect();
        let x = Tensor::from_slice(&obs, (8, 11), &DEVICE).unwrap();
        let xn = p
            .obs_norm
            .frozen(DType::F32)
            .unwrap()
            .normalize(&x)
            .unwrap();
        let want: Vec<Vec<f32>> = p.params().mean(&xn).unwrap().to_vec2().unwrap();
        let mut out = [0f32; 3];
        let mut worst = 0f32;
        for (r, w) in want.iter().enumerate() {
            inf.mean(&obs[r * 11..(r + 1) * 11], &mut out);
            for (o, w) in out.iter().zip(w) {
                worst = worst.max((o - w).abs());
            }
        }
        assert!(worst < 1e-6, "max deviation {worst}");
    }

    #[test]
    fn sampling_records_noise_and_log_prob() {
        let p = policy();
        let mut inf = PolicyInference::new(&p.snapshot(0).unwrap()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let obs = [0.3f32; 11];
        let (mut a, mut eps, mut mu) = ([0f32; 3], [0f32; 3], [0f32; 3]);
        let lp = inf.sample(&obs, &mut rng, &mut a, &mut eps);
        inf.mean(&obs, &mut mu);
        for i in 0..3 {
            assert!((a[i] - (mu[i] + (-0.3f32).exp() * eps[i])).abs() < 1e-6);
        }
        assert!((inf.log_prob(&obs, &a) - lp).abs() < 1e-5);
        let at = Tensor::from_slice(&a, (1, 3), &DEVICE).unwrap();
        let mt = Tensor::from_slice(&mu, (1, 3), &DEVICE).unwrap();
        let lt: Vec<f32> = log_prob(&mt, p.log_std().as_tensor(), &at)
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!((lt[0] - lp).abs() < 1e-5);
    }

    #[test]
    fn flat_parameters_round_trip() {
        let p = policy();
        let mut theta = p.flat().unwrap();
        assert_eq!(theta.len(), 11 * 64 + 64 + 64 * 64 + 64 + 64 * 3 + 3 + 3);
        theta.iter_mut().for_each(|t| *t += 0.5);
        p.set_flat(&theta).unwrap();
        let back = p.flat().unwrap();
        assert!(theta.iter().zip(&back).all(|(a, b)| (a - b).abs() < 1e-6));
        assert!(p.set_flat(&theta[1..]).is_err());
    }
}
