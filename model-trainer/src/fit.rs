//! Algorithm 1's inner loop, once for both wirings: the model and value fits, pretraining first,
//! and the update gate that says when a snapshot may be used for the newest batch. The
//! model-trainer process drives it from prefetched samples on its training thread
//! (`trainer`); the in-process wiring drives it from its in-memory replay on a thread of its
//! own. Where the data comes from, when snapshots are published and how they are checkpointed
//! are the drivers' business; what one update does, and what counts toward a batch, is this.

use mscv_algo::model::ModelTrainer;
use mscv_algo::policy::{PolicyDensity, PolicySnapshot};
use mscv_algo::update::{UpdateOutcome, ValueSums, ValueWork};
use mscv_algo::value::ValueTrainer;
use mscv_replay::{Convergence, UpdateGate, UpdateGateConfig};
use mscv_types::{TransitionBatch, WindowBatch};

use crate::error::Error;

/// The fits and their gate. One *update* is one model step on a window batch together with
/// the value steps on a transition batch that goes with it (each `value_minibatch` rows of it
/// one step, importance-weighted with the newest policy), on two threads
/// ([`mscv_algo::update`]).
pub struct Fit {
    model: ModelTrainer,
    value: Option<ValueTrainer>,
    value_minibatch: usize,
    /// Value steps a batch gets, whatever the model's budget: once the model stopped improving
    /// on the batch, updates go on with the value steps alone until these are done.
    value_steps_per_batch: u64,
    pretrain_steps: u64,
    gate: UpdateGate,
    policy: Option<(u64, PolicyDensity)>,
    /// The newest learner batch in replay.
    batch: Option<u64>,
    /// What the updates counted toward that batch measured.
    since_batch: BatchLosses,
    /// With a budget that follows the need: windows of the newest batch the gate's checks
    /// measure the model on.
    holdout: Option<WindowBatch>,
}

/// Means over the updates counted toward the newest batch (those since it was in replay):
/// what a snapshot used for that batch reports, the same in both wirings. `None` where there
/// was no such step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BatchLosses {
    model_loss_sum: f64,
    model_steps: u64,
    value: ValueSums,
}

impl BatchLosses {
    /// Mean multi-step prediction loss of the counted model steps.
    pub fn model_loss(&self) -> Option<f64> {
        (self.model_steps > 0).then(|| self.model_loss_sum / self.model_steps as f64)
    }

    /// Mean importance-weighted loss of the counted value steps.
    pub fn value_loss(&self) -> Option<f64> {
        (self.value.steps > 0).then(|| self.value.loss / self.value.steps as f64)
    }

    /// Mean effective sample size of the value steps' importance weights, as a fraction of
    /// their rows (1: on-policy data).
    pub fn value_ess_fraction(&self) -> Option<f64> {
        (self.value.steps > 0).then(|| self.value.ess_fraction / self.value.steps as f64)
    }
}

impl Fit {
    /// `min_model_updates`: updates after a batch is in replay before a snapshot may be used
    /// for it; with `until_converged`, at most that many model steps (the model stops once it
    /// stops improving on the batch's held-out windows, see [`Fit::holdout_wanted`]), while
    /// the value function still gets its `value_steps_per_batch`. A resumed model trainer's
    /// updates count as done: pretraining is not repeated.
    pub fn new(
        model: ModelTrainer,
        value: Option<ValueTrainer>,
        value_minibatch: usize,
        pretrain_steps: u64,
        min_model_updates: u64,
        value_steps_per_batch: u64,
        until_converged: Option<Convergence>,
    ) -> Result<Self, Error> {
        let mut gate = UpdateGate::new(UpdateGateConfig {
            min_model_updates,
            min_pretrain_updates: pretrain_steps,
            until_converged,
        })
        .map_err(|e| Error::config("until_converged", e.to_string()))?;
        gate.record_updates(model.updates);
        Ok(Fit {
            model,
            value,
            value_minibatch: value_minibatch.max(1),
            value_steps_per_batch,
            pretrain_steps,
            gate,
            policy: None,
            batch: None,
            since_batch: BatchLosses::default(),
            holdout: None,
        })
    }

    pub fn model(&self) -> &ModelTrainer {
        &self.model
    }

    /// Trains on from other networks (a rollback after a collapse). The update counts go on,
    /// so versions never go back; the newest batch's count restarts, since the updates it
    /// counted were the replaced networks'. `value` replaces the value trainer only where one
    /// is fitted.
    pub fn replace_networks(&mut self, mut model: ModelTrainer, value: Option<ValueTrainer>) {
        model.updates = self.model.updates;
        self.model = model;
        if let (Some(have), Some(mut new)) = (&mut self.value, value) {
            new.updates = have.updates;
            *have = new;
        }
        if let Some(b) = self.batch {
            let holdout = self.holdout.take();
            self.set_batch(b);
            // the new networks measure themselves on the same windows
            if let Some(windows) = holdout {
                let _ = self.set_holdout(b, windows);
            }
        }
    }

    pub fn value(&self) -> Option<&ValueTrainer> {
        self.value.as_ref()
    }

    /// Model updates so far, pretraining included (checkpoints carry the count).
    pub fn updates(&self) -> u64 {
        self.model.updates
    }

    pub fn pretrained(&self) -> bool {
        self.model.updates >= self.pretrain_steps
    }

    /// Pretraining steps not yet done.
    pub fn pretrain_left(&self) -> u64 {
        self.pretrain_steps.saturating_sub(self.model.updates)
    }

    /// Checks the pretraining windows (the initial policy's data) and sets the model's
    /// statistics from all of them.
    pub fn begin_pretraining(&mut self, data: &WindowBatch) -> Result<(), Error> {
        Ok(self.model.begin_pretraining(data)?)
    }

    /// Up to `steps` model-only pretraining steps on minibatches drawn from `data` (never past
    /// the configured total); their losses.
    pub fn pretrain(
        &mut self,
        data: &WindowBatch,
        steps: u64,
        minibatch: usize,
    ) -> Result<Vec<f64>, Error> {
        let n = steps.min(self.pretrain_left()) as usize;
        let before = self.model.updates;
        let losses = self.model.pretrain_steps(data, n, minibatch)?;
        self.gate.record_updates(self.model.updates - before);
        Ok(losses)
    }

    /// The value fit's importance weights follow the newest policy; an older one is ignored.
    /// True if it was taken.
    pub fn set_policy(&mut self, snapshot: &PolicySnapshot) -> Result<bool, Error> {
        let v = snapshot.version;
        if self.policy.as_ref().is_some_and(|(have, _)| *have >= v) {
            return Ok(false);
        }
        self.policy = Some((v, PolicyDensity::new(snapshot)?));
        Ok(true)
    }

    pub fn policy_version(&self) -> Option<u64> {
        self.policy.as_ref().map(|(v, _)| *v)
    }

    /// Batch `version` is in replay: its count of updates starts at zero now. An older batch
    /// than the newest is ignored; true if it was taken.
    pub fn set_batch(&mut self, version: u64) -> bool {
        if self.batch.is_some_and(|have| have > version) {
            return false;
        }
        // the gate's count restarts here, so do the losses behind it
        self.since_batch = BatchLosses::default();
        self.batch = Some(version);
        self.gate.record_batch(version);
        self.holdout = None;
        true
    }

    /// How many windows of the newest batch the budget's checks want, while they are still
    /// missing (`None`: a fixed budget, or they are in).
    pub fn holdout_wanted(&self) -> Option<(u64, usize)> {
        let c = self.gate.config().until_converged?;
        let v = self.batch?;
        (self.holdout.is_none() && self.pretrained()).then_some((v, c.holdout_windows))
    }

    /// Windows drawn from batch `version`'s own steps for the budget's checks; the model's
    /// loss on them now is the baseline the checks compare against. Ignored for any other
    /// batch than the newest.
    pub fn set_holdout(&mut self, version: u64, windows: WindowBatch) -> Result<(), Error> {
        if self.batch != Some(version) || self.gate.config().until_converged.is_none() {
            return Ok(());
        }
        let loss = self.model.loss(&windows)?.loss;
        self.gate.record_holdout_loss(version, loss);
        self.holdout = Some(windows);
        Ok(())
    }

    /// Whether the model stopped improving on the newest batch before its fixed budget was
    /// spent: its steps for the batch are over.
    pub fn converged(&self) -> bool {
        self.batch.is_some_and(|v| self.gate.converged(v))
    }

    /// The losses of the updates counted toward the newest batch.
    pub fn batch_losses(&self) -> BatchLosses {
        self.since_batch
    }

    pub fn batch(&self) -> Option<u64> {
        self.batch
    }

    /// Updates counted toward `version` since its batch was in replay.
    pub fn updates_since(&self, version: u64) -> Option<u64> {
        self.gate.updates_since(version)
    }

    /// Pretrained, and enough updates since the newest batch was in replay: the model's
    /// budget (or its need), and the value function's steps where the model stopped early.
    pub fn ready(&self) -> bool {
        let Some(v) = self.batch else {
            return false;
        };
        self.gate.snapshot_ready(v)
            && (!self.gate.converged(v)
                || self.value.is_none()
                || self.since_batch.value.steps >= self.value_steps_per_batch)
    }

    /// One update: the model step on `windows` (none: the value steps alone) and the value
    /// steps on `transitions` (when the value is trained and a policy is known). `counts`:
    /// the data was sampled after the newest batch was in replay, so the update counts toward
    /// it. A step refused for a non-finite loss or gradient leaves its net unchanged and is
    /// reported in the outcome; any other failure is an error.
    pub fn update(
        &mut self,
        windows: Option<&WindowBatch>,
        transitions: Option<&TransitionBatch>,
        counts: bool,
    ) -> Result<UpdateOutcome, Error> {
        // the model's need for this batch is met: the value steps go on alone
        let windows = windows.filter(|_| !(counts && self.converged()));
        let value = match (&mut self.value, transitions, &self.policy) {
            (Some(trainer), Some(t), Some((_, policy))) => Some(ValueWork {
                trainer,
                transitions: t,
                minibatch: self.value_minibatch,
                policy,
            }),
            _ => None,
        };
        let out = match windows {
            Some(w) => mscv_algo::update::update(&mut self.model, w, value)?,
            None => mscv_algo::update::update_value(value)?,
        };
        if counts {
            if let Some(m) = &out.model {
                self.gate.record_update();
                self.since_batch.model_loss_sum += m.loss;
                self.since_batch.model_steps += 1;
            }
            self.since_batch.value.merge(&out.value);
            // the held-out windows are the newest batch's (set_batch drops them)
            if let (Some(v), Some(windows)) = (self.batch, &self.holdout)
                && self.gate.check_due(v)
            {
                let loss = self.model.loss(windows)?.loss;
                self.gate.record_holdout_loss(v, loss);
            }
        }
        Ok(out)
    }
}
