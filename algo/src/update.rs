//! One update of Algorithm 1's inner loop, as the model trainer runs it: a model step on a
//! window batch and the value steps that go with it, on two threads. The two share nothing
//! (the value fit never reads the model) and at these sizes neither can use a second core by
//! itself, so on a two-core machine an update takes as long as the slower of the two. Each
//! runs its steps in order on its own thread, so the result does not depend on scheduling.

use mscv_types::{TransitionBatch, WindowBatch};

use crate::error::{AlgoError, Result};
use crate::model::{ModelStats, ModelTrainer};
use crate::policy::PolicyDensity;
use crate::value::{ValueStats, ValueTrainer};

/// The value half of an update: steps on consecutive minibatches of `transitions`, with the
/// importance weights of `policy`.
pub struct ValueWork<'a> {
    pub trainer: &'a mut ValueTrainer,
    pub transitions: &'a TransitionBatch,
    pub minibatch: usize,
    pub policy: &'a PolicyDensity,
}

/// What an update did. A step refused for a non-finite loss or gradient changed nothing and
/// is reported, not an error.
#[derive(Debug, Clone, Default)]
pub struct UpdateOutcome {
    /// The model step, or `None` when it was refused.
    pub model: Option<ModelStats>,
    /// Sums over the value steps that were taken.
    pub value: ValueSums,
    /// What was non-finite in each refused step.
    pub refused: Vec<&'static str>,
}

/// Sums of [`ValueStats`] over value steps, for means over a logging interval.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ValueSums {
    pub steps: u64,
    pub loss: f64,
    /// Effective sample size of the self-normalized weights, and as a fraction of the rows.
    pub ess: f64,
    pub ess_fraction: f64,
    pub truncated: f64,
    pub mean_weight: f64,
}

impl ValueSums {
    pub fn add(&mut self, s: &ValueStats, rows: usize) {
        self.steps += 1;
        self.loss += s.loss;
        self.ess += s.effective_sample_size;
        self.ess_fraction += s.effective_sample_size / rows.max(1) as f64;
        self.truncated += s.truncated_fraction;
        self.mean_weight += s.mean_weight;
    }

    pub fn merge(&mut self, o: &ValueSums) {
        self.steps += o.steps;
        self.loss += o.loss;
        self.ess += o.ess;
        self.ess_fraction += o.ess_fraction;
        self.truncated += o.truncated;
        self.mean_weight += o.mean_weight;
    }
}

fn refusal<T>(r: Result<T>, refused: &mut Vec<&'static str>) -> Result<Option<T>> {
    match r {
        Ok(v) => Ok(Some(v)),
        Err(AlgoError::NonFinite { what }) => {
            refused.push(what);
            Ok(None)
        }
        Err(e) => Err(e),
    }
}

fn value_steps(v: ValueWork<'_>, refused: &mut Vec<&'static str>) -> Result<ValueSums> {
    let mut sums = ValueSums::default();
    let count = v.transitions.count();
    let mb = v.minibatch.max(1);
    for start in (0..count).step_by(mb) {
        let rows = start..(start + mb).min(count);
        let len = rows.len();
        let r = v.trainer.train_step_rows(v.transitions, rows, v.policy);
        if let Some(s) = refusal(r, refused)? {
            sums.add(&s, len);
        }
    }
    Ok(sums)
}

/// Value steps alone (a round with no model step left).
pub fn update_value(value: Option<ValueWork<'_>>) -> Result<UpdateOutcome> {
    let mut out = UpdateOutcome::default();
    if let Some(v) = value {
        out.value = value_steps(v, &mut out.refused)?;
    }
    Ok(out)
}

/// One model step on `windows` and, when given, the value steps of `value`, concurrently.
pub fn update(
    model: &mut ModelTrainer,
    windows: &WindowBatch,
    value: Option<ValueWork<'_>>,
) -> Result<UpdateOutcome> {
    let mut out = UpdateOutcome::default();
    let Some(value) = value else {
        out.model = refusal(model.train_step(windows), &mut out.refused)?;
        return Ok(out);
    };
    let (m, v) = std::thread::scope(|scope| {
        let m = scope.spawn(|| {
            let mut refused = Vec::new();
            refusal(model.train_step(windows), &mut refused).map(|s| (s, refused))
        });
        let mut refused = Vec::new();
        let v = value_steps(value, &mut refused).map(|s| (s, refused));
        let m = m.join().unwrap_or_else(|p| std::panic::resume_unwind(p));
        (m, v)
    });
    let (ms, mr) = m?;
    let (vs, vr) = v?;
    out.model = ms;
    out.value = vs;
    out.refused = mr.into_iter().chain(vr).collect();
    Ok(out)
}
