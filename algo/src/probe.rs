//! Validation by effect: a snapshot that arrives from another process (a publisher over gRPC,
//! the model trainer, the learner) is used only if every number in it is finite and it computes
//! finite outputs on probe inputs spread across its own normalizer's range. A well-formed
//! snapshot can still end a run downstream (a `log_std` of 1e30 makes every action infinite; a
//! model with 1e30 weights imagines infinities), so checking shapes and checksums is not
//! enough: the check runs the networks.
//!
//! Each check returns the first thing that failed, phrased for an INVALID_ARGUMENT status or a
//! warning: "log_std[1] = 1e30 is outside [-20, 2]", "imagined reward is NaN at probe 3".

use candle_core::{DType, Tensor};

use crate::DynamicsModel;
use crate::model::ModelSnapshot;
use crate::nets::DEVICE;
use crate::nets::MlpWeights;
use crate::normalizer::RunningNorm;
use crate::policy::{PolicyInference, PolicySnapshot};
use crate::value::{ValueFunction, ValueSnapshot};

/// The range a policy's `log_std` must lie in: exp(-20) ~ 2e-9 is far below any useful
/// exploration noise and exp(2) ~ 7.4 far above a unit action range, while both keep the
/// Gaussian's density and its gradients finite in f32.
pub const LOG_STD_MIN: f32 = -20.0;
pub const LOG_STD_MAX: f32 = 2.0;

/// The first non-finite entry of an MLP, as "weights[l][i]" or "biases[l][i]".
fn non_finite(net: &MlpWeights, name: &str) -> Result<(), String> {
    for (kind, arrays) in [("weights", &net.weights), ("biases", &net.biases)] {
        for (l, a) in arrays.iter().enumerate() {
            if let Some(i) = a.iter().position(|x| !x.is_finite()) {
                return Err(format!("{name} {kind}[{l}][{i}] = {} is not finite", a[i]));
            }
        }
    }
    Ok(())
}

fn norm_finite(norm: &RunningNorm, name: &str) -> Result<(), String> {
    if let Some(i) = norm.mean().iter().position(|x| !x.is_finite()) {
        return Err(format!("{name} mean[{i}] is not finite"));
    }
    if let Some(i) = norm.var().iter().position(|x| !x.is_finite() || *x < 0.0) {
        return Err(format!(
            "{name} var[{i}] = {} is not a variance",
            norm.var()[i]
        ));
    }
    Ok(())
}

/// Observations across the normalizer's range: the mean, the mean +- 1 and +- clip standard
/// deviations in every dimension at once, and an alternating-sign corner, so that a network
/// fine at the mean but overflowing at the edge of what it will be fed is caught. A disabled
/// normalizer is the identity: then +- 1 and +- 10 in raw units.
pub fn probe_observations(norm: &RunningNorm, dim: usize) -> Vec<Vec<f32>> {
    let (mean, std): (Vec<f64>, Vec<f64>) = if norm.enabled && norm.dim() == dim {
        (norm.mean().to_vec(), norm.std())
    } else {
        (vec![0.0; dim], vec![1.0; dim])
    };
    let edge = if norm.enabled {
        norm.clip.max(1.0)
    } else {
        10.0
    };
    let mut rows = Vec::new();
    for k in [0.0, 1.0, -1.0, edge, -edge] {
        rows.push((0..dim).map(|i| (mean[i] + k * std[i]) as f32).collect());
    }
    rows.push(
        (0..dim)
            .map(|i| {
                let sign = if i % 2 == 0 { 1.0 } else { -1.0 };
                (mean[i] + sign * edge * std[i]) as f32
            })
            .collect(),
    );
    rows
}

/// Actions a model is probed with: 0, +-1 (a unit action range) and +-3 (exploration noise).
fn probe_actions(dim: usize) -> Vec<Vec<f32>> {
    [0.0f32, 1.0, -1.0, 3.0, -3.0]
        .iter()
        .map(|&a| (0..dim).map(|i| if i % 2 == 0 { a } else { -a }).collect())
        .collect()
}

impl PolicySnapshot {
    /// Finite weights and normalizer, `log_std` within [`LOG_STD_MIN`, `LOG_STD_MAX`], and
    /// finite actions and log-densities on the probe observations.
    pub fn validate(&self) -> Result<(), String> {
        self.check().map_err(|e| e.to_string())?;
        non_finite(&self.mu, "policy")?;
        norm_finite(&self.obs_norm, "policy normalizer")?;
        if let Some((i, x)) = self
            .log_std
            .iter()
            .enumerate()
            .find(|(_, x)| !(LOG_STD_MIN..=LOG_STD_MAX).contains(*x))
        {
            return Err(format!(
                "log_std[{i}] = {x} is outside [{LOG_STD_MIN}, {LOG_STD_MAX}]"
            ));
        }
        let mut inference = PolicyInference::new(self).map_err(|e| e.to_string())?;
        let mut mean = vec![0.0; self.act_dim()];
        for (p, obs) in probe_observations(&self.obs_norm, self.obs_dim())
            .iter()
            .enumerate()
        {
            inference.mean(obs, &mut mean);
            if let Some(i) = mean.iter().position(|x| !x.is_finite()) {
                return Err(format!("action[{i}] is {} at probe {p}", mean[i]));
            }
            // a draw one standard deviation out: the density an actor records
            let a: Vec<f32> = mean
                .iter()
                .zip(&self.log_std)
                .map(|(m, l)| m + l.exp())
                .collect();
            let lp = inference.log_prob(obs, &a);
            if !lp.is_finite() {
                return Err(format!("log-probability is {lp} at probe {p}"));
            }
        }
        Ok(())
    }
}

impl ValueSnapshot {
    /// Finite weights and normalizers, and finite values on the probe observations.
    pub fn validate(&self) -> Result<(), String> {
        self.check().map_err(|e| e.to_string())?;
        non_finite(&self.net, "value")?;
        non_finite(&self.target, "value target")?;
        norm_finite(&self.obs_norm, "value normalizer")?;
        norm_finite(&self.ret_norm, "value return normalizer")?;
        let n = self.net.input_dim();
        let v = ValueFunction::from_snapshot(self, DType::F32).map_err(|e| e.to_string())?;
        let rows: Vec<f32> = probe_observations(&self.obs_norm, n)
            .into_iter()
            .flatten()
            .collect();
        let values = v.predict(&rows).map_err(|e| e.to_string())?;
        if let Some(p) = values.iter().position(|x| !x.is_finite()) {
            return Err(format!("value is {} at probe {p}", values[p]));
        }
        Ok(())
    }
}

impl ModelSnapshot {
    /// Finite weights and normalizers, and finite imagined next states and rewards on every
    /// pair of probe observation and probe action.
    pub fn validate(&self) -> Result<(), String> {
        self.check().map_err(|e| e.to_string())?;
        non_finite(&self.delta, "model")?;
        non_finite(&self.reward, "model reward")?;
        norm_finite(&self.obs_norm, "model normalizer")?;
        norm_finite(&self.delta_norm, "model delta normalizer")?;
        let n = self.delta.output_dim();
        let m = self.delta.input_dim() - n;
        let model = DynamicsModel::from_snapshot(self, DType::F32).map_err(|e| e.to_string())?;
        let graph = model.frozen().map_err(|e| e.to_string())?;
        let (mut s, mut a) = (Vec::new(), Vec::new());
        let obs = probe_observations(&self.obs_norm, n);
        let acts = probe_actions(m);
        for o in &obs {
            for u in &acts {
                s.extend_from_slice(o);
                a.extend_from_slice(u);
            }
        }
        let rows = obs.len() * acts.len();
        let run = || -> candle_core::Result<(Vec<f32>, Vec<f32>)> {
            let s = Tensor::from_vec(s, (rows, n), &DEVICE)?;
            let a = Tensor::from_vec(a, (rows, m), &DEVICE)?;
            let (next, r) = graph.step(&s, &a)?;
            Ok((
                next.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?,
                r.to_dtype(DType::F32)?.to_vec1()?,
            ))
        };
        let (next, r) = run().map_err(|e| e.to_string())?;
        if let Some(i) = next.iter().position(|x| !x.is_finite()) {
            return Err(format!(
                "imagined state is {} at probe {}",
                next[i],
                i / n.max(1)
            ));
        }
        if let Some(p) = r.iter().position(|x| !x.is_finite()) {
            return Err(format!("imagined reward is {} at probe {p}", r[p]));
        }
        Ok(())
    }
}

/// How many times the data's own scale an imagined state, reward or value may reach before the
/// networks are judged to have left the data: three orders of magnitude, so that a model or
/// value function that merely generalizes badly passes, and one whose outputs are absurd (a
/// reward-head bias of 1e38, a value bias of 1e15) does not.
pub const PLAUSIBLE_FACTOR: f64 = 1000.0;

/// `|x|` over `bound`, or not a number.
fn beyond(x: f64, bound: f64) -> bool {
    x.is_nan() || x.abs() > bound
}

/// Real steps to judge networks against: states, the actions taken in them and the rewards
/// received, row by row.
#[derive(Debug, Clone, Copy)]
pub struct Steps<'a> {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub obs: &'a [f32],
    pub actions: &'a [f32],
    pub rewards: &'a [f32],
}

impl<'a> Steps<'a> {
    /// A batch's steps.
    pub fn of_batch(b: &'a mscv_types::Batch) -> Self {
        Steps {
            obs_dim: b.obs_dim,
            act_dim: b.act_dim,
            obs: &b.obs,
            actions: &b.actions,
            rewards: &b.rewards,
        }
    }

    /// Sampled transitions' steps.
    pub fn of_transitions(t: &'a mscv_types::TransitionBatch) -> Self {
        Steps {
            obs_dim: t.obs_dim,
            act_dim: t.act_dim,
            obs: &t.obs,
            actions: &t.actions,
            rewards: &t.rewards,
        }
    }

    fn len(&self) -> usize {
        self.rewards.len()
    }
}

/// The model's one-step predictions on a batch's real steps and the value function's values of
/// its states, against the batch itself ([`judge_against_steps`]).
pub fn judge_against_batch(
    model: &DynamicsModel,
    value: &ValueFunction,
    batch: &mscv_types::Batch,
    gamma: f64,
) -> Result<(), String> {
    judge_against_steps(model, Some(value), Steps::of_batch(batch), gamma, "batch")
}

/// The model's one-step predictions on real steps and the value function's values of their
/// states (when there is one), against those steps (`what` names them in the message): every
/// imagined state component within [`PLAUSIBLE_FACTOR`] times the largest |value| of that
/// component in the steps (at least 1), every imagined reward within that factor of the largest
/// |reward| (at least 1), and every value within that factor of the largest |reward| times the
/// horizon `1 / (1 - gamma)`. The first output that is not, with by how much; validation by
/// effect (finite outputs) comes first, elsewhere.
pub fn judge_against_steps(
    model: &DynamicsModel,
    value: Option<&ValueFunction>,
    steps: Steps<'_>,
    gamma: f64,
    what: &str,
) -> Result<(), String> {
    let (n, m, rows) = (steps.obs_dim, steps.act_dim, steps.len());
    if rows == 0 {
        return Ok(());
    }
    let fail = |e: candle_core::Error| format!("judging the model on the {what}: {e}");
    let s = Tensor::from_slice(steps.obs, (rows, n), &DEVICE).map_err(fail)?;
    let a = Tensor::from_slice(steps.actions, (rows, m), &DEVICE).map_err(fail)?;
    let graph = model.frozen().map_err(|e| e.to_string())?;
    let dt = model.dtype();
    let (s2, r) = graph
        .step(
            &s.to_dtype(dt).map_err(fail)?,
            &a.to_dtype(dt).map_err(fail)?,
        )
        .map_err(fail)?;
    let s2: Vec<f32> = s2
        .to_dtype(DType::F32)
        .and_then(|t| t.flatten_all())
        .and_then(|t| t.to_vec1())
        .map_err(fail)?;
    let r: Vec<f32> = r
        .to_dtype(DType::F32)
        .and_then(|t| t.to_vec1())
        .map_err(fail)?;
    let largest = |xs: &mut dyn Iterator<Item = f32>| {
        xs.fold(0f64, |w, x| w.max(f64::from(x).abs())).max(1.0)
    };
    let most = |xs: &mut dyn Iterator<Item = f32>| {
        xs.enumerate()
            .map(|(t, x)| (t, f64::from(x)))
            .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
            .unwrap_or((0, 0.0))
    };
    for i in 0..n {
        let scale = largest(&mut steps.obs.iter().skip(i).step_by(n).copied());
        let (t, x) = most(&mut s2.iter().skip(i).step_by(n).copied());
        if beyond(x, PLAUSIBLE_FACTOR * scale) {
            return Err(format!(
                "the model imagines state component {i} = {x:.3e} at step {t}, {:.1e} times the \
                 {what}'s largest |s_{i}| of {scale:.3}",
                x.abs() / scale
            ));
        }
    }
    let reward_scale = largest(&mut steps.rewards.iter().copied());
    let (t, x) = most(&mut r.iter().copied());
    if beyond(x, PLAUSIBLE_FACTOR * reward_scale) {
        return Err(format!(
            "the model imagines reward {x:.3e} at step {t}, {:.1e} times the {what}'s largest \
             |reward| of {reward_scale:.3}",
            x.abs() / reward_scale
        ));
    }
    let Some(value) = value else {
        return Ok(());
    };
    let horizon = 1.0 / (1.0 - gamma).max(1e-6);
    let value_scale = reward_scale * horizon;
    let v = value.predict(steps.obs).map_err(|e| e.to_string())?;
    let (t, x) = most(&mut v.iter().copied());
    if beyond(x, PLAUSIBLE_FACTOR * value_scale) {
        return Err(format!(
            "the value function says V = {x:.3e} at step {t}, {:.1e} times the largest return \
             the {what}'s rewards allow ({value_scale:.1} = largest |reward| {reward_scale:.3} x \
             horizon {horizon:.0})",
            x.abs() / value_scale
        ));
    }
    Ok(())
}

pub use mscv_types::WirePolicy;

/// Why an incoming policy is not used, by kind, so that each receiver can choose what a kind
/// means to it (skip it and keep the current policy, answer INVALID_ARGUMENT, or stop).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PolicyRefusal {
    /// Labelled for another task than the receiver's.
    OtherTask { got: String, expected: String },
    /// Dimensions, in the message or in the weights, other than the receiver's.
    OtherDims {
        what: &'static str,
        got: (usize, usize),
        expected: (usize, usize),
    },
    /// The weights do not decode.
    Undecodable(String),
    /// The message and its weights disagree (version, dimensions).
    Inconsistent(String),
    /// Decodes and agrees, but fails validation by effect.
    Invalid(String),
}

impl std::fmt::Display for PolicyRefusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PolicyRefusal::OtherTask { got, expected } => {
                write!(f, "policy is for {got}, this receiver runs {expected}")
            }
            PolicyRefusal::OtherDims {
                what,
                got,
                expected,
            } => write!(
                f,
                "{what} have obs {}/act {}, expected {}/{}",
                got.0, got.1, expected.0, expected.1
            ),
            PolicyRefusal::Undecodable(e) => write!(f, "weights do not decode: {e}"),
            PolicyRefusal::Inconsistent(e) | PolicyRefusal::Invalid(e) => f.write_str(e),
        }
    }
}

impl PolicyRefusal {
    /// The message field a status names for it.
    pub fn field(&self) -> &'static str {
        match self {
            PolicyRefusal::OtherTask { .. } => "env_id",
            PolicyRefusal::OtherDims { what, .. } if *what == "message dims" => "obs_dim",
            _ => "weights",
        }
    }
}

/// The one acceptance path for a policy from another process, in every receiver (actor, model
/// trainer, learner service, serve-only replica): the task label when both sides have one, the
/// message's and the weights' dimensions against `dims` (when the receiver has its own), the
/// weights' version against the message's, and validation by effect.
pub fn accept_policy(
    wire: WirePolicy<'_>,
    env: Option<&str>,
    dims: Option<(usize, usize)>,
) -> Result<PolicySnapshot, PolicyRefusal> {
    if let Some(expected) = env
        && !wire.env_id.is_empty()
        && wire.env_id != expected
    {
        return Err(PolicyRefusal::OtherTask {
            got: wire.env_id.to_string(),
            expected: expected.to_string(),
        });
    }
    let said = (wire.obs_dim, wire.act_dim);
    if let Some(expected) = dims
        && said != expected
    {
        return Err(PolicyRefusal::OtherDims {
            what: "message dims",
            got: said,
            expected,
        });
    }
    let s = PolicySnapshot::from_bytes(wire.weights)
        .map_err(|e| PolicyRefusal::Undecodable(e.to_string()))?;
    let have = (s.obs_dim(), s.act_dim());
    if have != said {
        return Err(PolicyRefusal::Inconsistent(format!(
            "the weights (obs {}, act {}) do not match the message (obs {}, act {})",
            have.0, have.1, said.0, said.1
        )));
    }
    if s.version != wire.version {
        return Err(PolicyRefusal::Inconsistent(format!(
            "weights carry version {}, the message {}",
            s.version, wire.version
        )));
    }
    // finite but absurd numbers (log_std 1e30) would end a receiver at its first action
    s.validate().map_err(PolicyRefusal::Invalid)?;
    Ok(s)
}
