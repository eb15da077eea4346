//! Pacing, in the style of Reverb's rate limiters: when a service may insert, when it may sample,
//! and when a model snapshot is trained enough for the learner.
//!
//! [`RateLimiter`] follows `reverb/cc/rate_limiter.cc`: it tracks inserts, samples and the stored
//! size, and allows an operation only while `inserts * samples_per_insert - samples` stays within
//! `[min_diff, max_diff]`. The objects only answer and count; blocking (waiting on a condition
//! variable, holding back a subscriber loop) is the service's job. Units are the caller's: for the
//! model trainer, inserts are steps and samples are windows or transitions drawn.
//!
//! [`UpdateGate`] is the learner's side of "a configurable minimum number of updates per collected
//! batch before the learner may use a snapshot": the learner waits until the model trainer has done
//! enough updates since the batch's data arrived. A [`RateLimiter`] could express a lower bound on
//! updates per batch (samples = updates, inserts = batches, `samples_per_insert` = the minimum),
//! but it would also cap the trainer at that many updates and needs a careful error buffer; the
//! learner needs only the lower bound, per batch version, so it gets its own small object.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::ReplayError;

/// Which rate limiter, and its parameters (Reverb's `MinSize` and `SampleToInsertRatio`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "snake_case")]
pub enum RateLimiterConfig {
    /// Samples wait until `min_size` items are stored; after that nothing waits.
    MinSize { min_size: u64 },
    /// Keeps samples per insert near `samples_per_insert` once `min_size_to_sample` items are
    /// stored, allowing `error_buffer` samples of slack either way. While fewer than the minimum
    /// are stored, inserts never wait and samples always do.
    SampleToInsertRatio {
        samples_per_insert: f64,
        min_size_to_sample: u64,
        error_buffer: f64,
    },
}

/// Counts inserts and samples and says which may go ahead. See the module documentation.
#[derive(Debug, Clone, PartialEq)]
pub struct RateLimiter {
    config: RateLimiterConfig,
    samples_per_insert: f64,
    min_size_to_sample: u64,
    min_diff: f64,
    max_diff: f64,
    inserts: u64,
    samples: u64,
    size: u64,
}

impl RateLimiter {
    /// Validates the config. `SampleToInsertRatio` needs `samples_per_insert > 0`,
    /// `min_size_to_sample >= 1` and, as Reverb requires, `error_buffer >= max(1,
    /// samples_per_insert)` so that single inserts and samples can never block each other; see
    /// [`RateLimiter::never_deadlocks`] for batched inserts and samples.
    pub fn new(config: RateLimiterConfig) -> Result<Self, ReplayError> {
        let (spi, min_size, min_diff, max_diff) = match config {
            RateLimiterConfig::MinSize { min_size } => {
                if min_size == 0 {
                    return Err(ReplayError::config("min_size", "must be at least 1"));
                }
                (1.0, min_size, f64::NEG_INFINITY, f64::INFINITY)
            }
            RateLimiterConfig::SampleToInsertRatio {
                samples_per_insert,
                min_size_to_sample,
                error_buffer,
            } => {
                if !(samples_per_insert.is_finite() && samples_per_insert > 0.0) {
                    return Err(ReplayError::config(
                        "samples_per_insert",
                        format!("must be positive and finite, got {samples_per_insert}"),
                    ));
                }
                if min_size_to_sample == 0 {
                    return Err(ReplayError::config(
                        "min_size_to_sample",
                        "must be at least 1",
                    ));
                }
                let least = samples_per_insert.max(1.0);
                if !(error_buffer.is_finite() && error_buffer >= least) {
                    return Err(ReplayError::config(
                        "error_buffer",
                        format!(
                            "must be finite and at least max(1, samples_per_insert) = {least} \
                             to rule out deadlock, got {error_buffer}"
                        ),
                    ));
                }
                let offset = samples_per_insert * min_size_to_sample as f64;
                (
                    samples_per_insert,
                    min_size_to_sample,
                    offset - error_buffer,
                    offset + error_buffer,
                )
            }
        };
        Ok(RateLimiter {
            config,
            samples_per_insert: spi,
            min_size_to_sample: min_size,
            min_diff,
            max_diff,
            inserts: 0,
            samples: 0,
            size: 0,
        })
    }

    /// Shorthand for [`RateLimiterConfig::MinSize`].
    pub fn min_size(min_size: u64) -> Result<Self, ReplayError> {
        RateLimiter::new(RateLimiterConfig::MinSize { min_size })
    }

    /// Shorthand for [`RateLimiterConfig::SampleToInsertRatio`].
    pub fn sample_to_insert_ratio(
        samples_per_insert: f64,
        min_size_to_sample: u64,
        error_buffer: f64,
    ) -> Result<Self, ReplayError> {
        RateLimiter::new(RateLimiterConfig::SampleToInsertRatio {
            samples_per_insert,
            min_size_to_sample,
            error_buffer,
        })
    }

    pub fn config(&self) -> RateLimiterConfig {
        self.config
    }

    fn diff(&self) -> f64 {
        self.inserts as f64 * self.samples_per_insert - self.samples as f64
    }

    /// Whether `n` items may be inserted now.
    pub fn can_insert(&self, n: u64) -> bool {
        // below the minimum size inserts are free: sampling cannot start without them. Reverb
        // frees only inserts that stay below it (`size + n < min`), which is the same for its
        // single-item inserts; with inserts of a whole segment, an insert that crosses the
        // minimum could then wait for samples that cannot start
        if self.size < self.min_size_to_sample {
            return true;
        }
        self.diff() + n as f64 * self.samples_per_insert <= self.max_diff
    }

    /// Whether `n` items may be sampled now.
    pub fn can_sample(&self, n: u64) -> bool {
        self.size >= self.min_size_to_sample && self.diff() - n as f64 >= self.min_diff
    }

    /// `n` items were inserted (the stored size grows by `n`).
    pub fn record_insert(&mut self, n: u64) {
        self.inserts += n;
        self.size += n;
    }

    /// `n` items were sampled.
    pub fn record_sample(&mut self, n: u64) {
        self.samples += n;
    }

    /// `n` items were removed from storage (FIFO eviction): the size shrinks, the counts stay.
    pub fn record_removal(&mut self, n: u64) {
        self.size = self.size.saturating_sub(n);
    }

    pub fn inserts(&self) -> u64 {
        self.inserts
    }

    pub fn samples(&self) -> u64 {
        self.samples
    }

    pub fn size(&self) -> u64 {
        self.size
    }

    /// Whether inserts of up to `max_insert` items and samples of up to `max_sample` items can
    /// never both be blocked at once (past the minimum size). A state blocks both when
    /// `max_diff - max_insert * spi < diff < min_diff + max_sample`, which is empty exactly when
    /// `2 * error_buffer >= max_insert * spi + max_sample`. Check it at start with the service's
    /// segment length and the trainer's batch size.
    pub fn never_deadlocks(&self, max_insert: u64, max_sample: u64) -> bool {
        self.max_diff - self.min_diff
            >= max_insert as f64 * self.samples_per_insert + max_sample as f64
    }
}

/// What the learner waits for before using a model snapshot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UpdateGateConfig {
    /// Model-trainer updates required after a batch's data arrived before the learner may use a
    /// snapshot for that batch. 0 never holds the learner back.
    #[serde(default)]
    pub min_model_updates: u64,
    /// Updates required before any snapshot is usable: the pretraining on the initial policy's
    /// data (ALGORITHM.md, "Model training", Algorithm 1).
    #[serde(default)]
    pub min_pretrain_updates: u64,
    /// Opens the gate before `min_model_updates` once the model has stopped improving on
    /// held-out windows of the batch: the budget follows the need, `min_model_updates` is its
    /// cap. `None`: a fixed budget.
    #[serde(default)]
    pub until_converged: Option<Convergence>,
}

/// When a model has trained enough for a batch: its multi-step loss on windows of that batch
/// (drawn once, when the batch arrives) has not improved by more than `tolerance` (relative) in
/// `patience` checks in a row, one every `check_every` updates, and at least `min_updates`
/// updates are done. The windows come from the batch's own steps, which the updates have
/// mostly not sampled yet (replay holds tens of batches), so the loss on them measures how the
/// model does on the data the learner is about to imagine from, not how well it remembers.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Convergence {
    pub min_updates: u64,
    pub check_every: u64,
    pub patience: u32,
    pub tolerance: f64,
    /// Windows drawn from the batch for the checks.
    pub holdout_windows: usize,
}

impl Default for Convergence {
    fn default() -> Self {
        Convergence {
            min_updates: 20,
            check_every: 10,
            patience: 2,
            tolerance: 0.01,
            holdout_windows: 512,
        }
    }
}

impl Convergence {
    /// Every field in range, or the first that is not, with why.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        if self.check_every == 0 {
            return Err(("until_converged.check_every", "must be positive".into()));
        }
        if self.patience == 0 {
            return Err(("until_converged.patience", "must be positive".into()));
        }
        if !(self.tolerance.is_finite() && (0.0..1.0).contains(&self.tolerance)) {
            return Err((
                "until_converged.tolerance",
                format!(
                    "must be in [0, 1) (a relative improvement), not {}",
                    self.tolerance
                ),
            ));
        }
        if self.holdout_windows == 0 {
            return Err(("until_converged.holdout_windows", "must be positive".into()));
        }
        Ok(())
    }
}

/// A batch the gate has seen arrive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Arrival {
    version: u64,
    /// Updates done when it arrived.
    at: u64,
    /// With `until_converged`: the gate opened for it early (the model stopped improving).
    converged: bool,
}

/// The held-out checks of the newest batch.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Checks {
    best: f64,
    /// Checks in a row without an improvement beyond the tolerance.
    stale: u32,
    checked_at: u64,
}

/// Batches whose arrival the gate remembers; older ones are forgotten and never ready.
const GATE_HISTORY: usize = 64;

/// Holds the learner back until the model trainer has done enough updates since the data of the
/// batch at hand arrived. The trainer calls [`UpdateGate::record_update`] per gradient step; the
/// side that sees batches arrive calls [`UpdateGate::record_batch`]; the learner asks
/// [`UpdateGate::snapshot_ready`].
#[derive(Debug, Clone, PartialEq)]
pub struct UpdateGate {
    config: UpdateGateConfig,
    updates: u64,
    /// Oldest first.
    arrivals: VecDeque<Arrival>,
    /// With `until_converged`: the newest batch's checks, once its first held-out loss is in.
    checks: Option<Checks>,
}

impl UpdateGate {
    /// Every config is valid; the `Result` keeps construction uniform with the other objects.
    pub fn new(config: UpdateGateConfig) -> Result<Self, ReplayError> {
        if let Some(c) = &config.until_converged {
            c.validate()
                .map_err(|(field, why)| ReplayError::config(field, why))?;
        }
        Ok(UpdateGate {
            config,
            updates: 0,
            arrivals: VecDeque::new(),
            checks: None,
        })
    }

    pub fn config(&self) -> UpdateGateConfig {
        self.config
    }

    /// The on-policy batch of `version` is in replay, so updates from now on train on it.
    pub fn record_batch(&mut self, version: u64) {
        self.arrivals.retain(|a| a.version != version);
        if self.arrivals.len() == GATE_HISTORY {
            self.arrivals.pop_front();
        }
        self.arrivals.push_back(Arrival {
            version,
            at: self.updates,
            converged: false,
        });
        self.checks = None;
    }

    /// Whether `version` is the newest batch, the one held-out checks are for.
    fn newest(&self, version: u64) -> bool {
        self.arrivals.back().is_some_and(|a| a.version == version)
    }

    /// Whether a held-out loss for batch `version` is due now: its first (the baseline), or
    /// `check_every` updates after the last, while the gate is still closed for it.
    pub fn check_due(&self, version: u64) -> bool {
        let Some(c) = &self.config.until_converged else {
            return false;
        };
        if !self.newest(version) || self.snapshot_ready(version) {
            return false;
        }
        self.checks
            .is_none_or(|k| self.updates >= k.checked_at + c.check_every)
    }

    /// The model's loss on batch `version`'s held-out windows, now. The first is the baseline;
    /// after it, a loss that is not `tolerance` below the best so far is a stale check, and
    /// `patience` of them in a row (past `min_updates`) open the gate for the batch.
    pub fn record_holdout_loss(&mut self, version: u64, loss: f64) {
        let Some(c) = self.config.until_converged else {
            return;
        };
        if !self.newest(version) {
            return;
        }
        let updates = self.updates;
        let since = self.updates_since(version).unwrap_or(0);
        let Some(checks) = &mut self.checks else {
            self.checks = Some(Checks {
                best: loss,
                stale: 0,
                checked_at: updates,
            });
            return;
        };
        checks.checked_at = updates;
        // a non-finite loss is no improvement
        if loss < checks.best * (1.0 - c.tolerance) {
            checks.best = loss;
            checks.stale = 0;
        } else {
            checks.stale += 1;
        }
        if checks.stale >= c.patience
            && since >= c.min_updates
            && let Some(newest) = self.arrivals.back_mut()
        {
            newest.converged = true;
        }
    }

    /// Whether the gate opened early for batch `version` (the model stopped improving on it).
    pub fn converged(&self, version: u64) -> bool {
        self.arrivals
            .iter()
            .any(|a| a.version == version && a.converged)
    }

    /// The model trainer finished `n` updates.
    pub fn record_updates(&mut self, n: u64) {
        self.updates += n;
    }

    /// The model trainer finished one update.
    pub fn record_update(&mut self) {
        self.record_updates(1);
    }

    /// Updates done since creation.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Updates done since the batch of `version` arrived, if the gate has seen it.
    pub fn updates_since(&self, version: u64) -> Option<u64> {
        self.arrivals
            .iter()
            .find(|a| a.version == version)
            .map(|a| self.updates - a.at)
    }

    /// Updates still needed before a snapshot may be used for batch `version`; `None` if the
    /// batch has not been recorded.
    pub fn updates_missing(&self, version: u64) -> Option<u64> {
        let since = self.updates_since(version)?;
        let batch = self.config.min_model_updates.saturating_sub(since);
        let pretrain = self
            .config
            .min_pretrain_updates
            .saturating_sub(self.updates);
        Some(batch.max(pretrain))
    }

    /// Whether the current snapshot has had enough updates for the batch of `version`.
    pub fn snapshot_ready(&self, version: u64) -> bool {
        match self.updates_missing(version) {
            Some(0) => true,
            Some(_) => self.converged(version) && self.config.min_pretrain_updates <= self.updates,
            None => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ratio(spi: f64, min: u64, buffer: f64) -> RateLimiter {
        RateLimiter::sample_to_insert_ratio(spi, min, buffer).unwrap()
    }

    #[test]
    fn blocks_samples_until_min_inserts_reached() {
        let mut limiter = RateLimiter::min_size(3).unwrap();
        assert!(!limiter.can_sample(1));
        limiter.record_insert(2);
        assert!(!limiter.can_sample(1));
        limiter.record_insert(1);
        assert!(limiter.can_sample(1));
        assert!(limiter.can_sample(1_000_000));
    }

    #[test]
    fn min_size_never_blocks_inserts() {
        let mut limiter = RateLimiter::min_size(1).unwrap();
        limiter.record_insert(10);
        limiter.record_sample(1_000);
        assert!(limiter.can_insert(1_000_000));
    }

    #[test]
    fn inserts_are_free_below_the_minimum_size() {
        let mut limiter = ratio(1.0, 10, 1.0);
        for _ in 0..9 {
            assert!(limiter.can_insert(1));
            assert!(!limiter.can_sample(1));
            limiter.record_insert(1);
        }
    }

    #[test]
    fn a_large_insert_may_cross_the_minimum_size() {
        // 1000-step segments against an error buffer of 130 windows
        let mut limiter = ratio(0.25, 5000, 130.0);
        limiter.record_insert(4500);
        assert!(limiter.can_insert(1000));
        limiter.record_insert(1000);
        assert!(limiter.can_sample(10));
        assert!(!limiter.can_insert(1000));
    }

    #[test]
    fn blocks_inserts_when_samples_fall_behind_the_ratio() {
        let mut limiter = ratio(2.0, 1, 2.0);
        // offset 2: diff may range over [0, 4]
        limiter.record_insert(1);
        assert!(limiter.can_insert(1));
        limiter.record_insert(1);
        // diff 4, the ceiling
        assert!(!limiter.can_insert(1));
        limiter.record_sample(2);
        assert!(limiter.can_insert(1));
    }

    #[test]
    fn blocks_samples_when_they_run_ahead_of_the_ratio() {
        let mut limiter = ratio(2.0, 1, 2.0);
        limiter.record_insert(1);
        // diff 2: two samples bring it to 0, the floor
        assert!(limiter.can_sample(2));
        assert!(!limiter.can_sample(3));
        limiter.record_sample(2);
        assert!(!limiter.can_sample(1));
        limiter.record_insert(1);
        assert!(limiter.can_sample(2));
    }

    #[test]
    fn keeps_the_long_run_ratio_within_the_error_buffer() {
        let mut limiter = ratio(0.5, 4, 8.0);
        // a greedy inserter and a greedy sampler, taking turns
        for _ in 0..10_000 {
            if limiter.can_insert(1) {
                limiter.record_insert(1);
            }
            if limiter.can_sample(1) {
                limiter.record_sample(1);
            }
        }
        let diff = limiter.inserts() as f64 * 0.5 - limiter.samples() as f64;
        assert!((diff - 2.0).abs() <= 8.0, "diff {diff}");
        assert!(limiter.inserts() > 5_000);
    }

    #[test]
    fn removals_shrink_the_size_but_not_the_counts() {
        let mut limiter = RateLimiter::min_size(5).unwrap();
        limiter.record_insert(5);
        limiter.record_removal(2);
        assert_eq!((limiter.size(), limiter.inserts()), (3, 5));
        assert!(!limiter.can_sample(1));
    }

    #[test]
    fn refuses_configs_that_could_deadlock() {
        assert!(RateLimiter::min_size(0).is_err());
        assert!(RateLimiter::sample_to_insert_ratio(0.0, 1, 10.0).is_err());
        assert!(RateLimiter::sample_to_insert_ratio(f64::NAN, 1, 10.0).is_err());
        assert!(RateLimiter::sample_to_insert_ratio(1.0, 0, 10.0).is_err());
        assert!(RateLimiter::sample_to_insert_ratio(4.0, 1, 3.9).is_err());
        assert!(RateLimiter::sample_to_insert_ratio(0.25, 1, 0.5).is_err());
        assert!(RateLimiter::sample_to_insert_ratio(4.0, 1, 4.0).is_ok());
    }

    #[test]
    fn never_deadlocks_checks_batched_inserts_and_samples() {
        // 1000-step segments, 256-window batches, 0.25 windows per step
        let limiter = ratio(0.25, 5000, 300.0);
        assert!(limiter.never_deadlocks(1000, 256));
        assert!(!limiter.never_deadlocks(1000, 400));
        // when the check fails there is a state that blocks both sides
        let mut limiter = ratio(0.5, 1, 1.0);
        assert!(!limiter.never_deadlocks(4, 1));
        limiter.record_insert(2);
        limiter.record_sample(1);
        assert!(!limiter.can_insert(4));
        assert!(!limiter.can_sample(1));
    }

    #[test]
    fn holds_the_learner_until_enough_updates_since_the_batch() {
        let mut gate = UpdateGate::new(UpdateGateConfig {
            min_model_updates: 3,
            min_pretrain_updates: 0,
            until_converged: None,
        })
        .unwrap();
        assert!(!gate.snapshot_ready(0));
        gate.record_updates(10);
        gate.record_batch(0);
        assert_eq!(gate.updates_missing(0), Some(3));
        gate.record_update();
        gate.record_update();
        assert!(!gate.snapshot_ready(0));
        gate.record_update();
        assert!(gate.snapshot_ready(0));
        gate.record_batch(1);
        assert!(!gate.snapshot_ready(1));
        assert!(gate.snapshot_ready(0));
        assert_eq!(gate.updates_since(1), Some(0));
    }

    #[test]
    fn holds_every_snapshot_until_pretraining_is_done() {
        let mut gate = UpdateGate::new(UpdateGateConfig {
            min_model_updates: 1,
            min_pretrain_updates: 5,
            until_converged: None,
        })
        .unwrap();
        gate.record_batch(0);
        gate.record_updates(4);
        assert_eq!(gate.updates_missing(0), Some(1));
        gate.record_update();
        assert!(gate.snapshot_ready(0));
    }

    #[test]
    fn a_zero_minimum_never_holds_the_learner() {
        let mut gate = UpdateGate::new(UpdateGateConfig {
            min_model_updates: 0,
            min_pretrain_updates: 0,
            until_converged: None,
        })
        .unwrap();
        gate.record_batch(7);
        assert!(gate.snapshot_ready(7));
    }

    #[test]
    fn forgets_the_oldest_batches_beyond_its_history() {
        let mut gate = UpdateGate::new(UpdateGateConfig {
            min_model_updates: 1,
            min_pretrain_updates: 0,
            until_converged: None,
        })
        .unwrap();
        for v in 0..(GATE_HISTORY as u64 + 1) {
            gate.record_batch(v);
        }
        assert_eq!(gate.updates_since(0), None);
        assert_eq!(gate.updates_since(1), Some(0));
    }

    fn converging(min_model_updates: u64) -> UpdateGate {
        UpdateGate::new(UpdateGateConfig {
            min_model_updates,
            min_pretrain_updates: 0,
            until_converged: Some(Convergence {
                min_updates: 4,
                check_every: 2,
                patience: 2,
                tolerance: 0.1,
                holdout_windows: 8,
            }),
        })
        .unwrap()
    }

    #[test]
    fn opens_early_once_the_held_out_loss_stops_improving() {
        let mut gate = converging(100);
        gate.record_batch(3);
        assert!(gate.check_due(3), "the baseline is due at once");
        gate.record_holdout_loss(3, 1.0);
        assert!(!gate.check_due(3));
        for loss in [0.8, 0.6] {
            gate.record_updates(2);
            assert!(gate.check_due(3));
            gate.record_holdout_loss(3, loss);
        }
        // two checks within 10% of the best: stale twice
        for loss in [0.58, 0.59] {
            assert!(!gate.snapshot_ready(3));
            gate.record_updates(2);
            gate.record_holdout_loss(3, loss);
        }
        assert_eq!(gate.updates_since(3), Some(8));
        assert!(gate.snapshot_ready(3) && gate.converged(3));
        assert!(!gate.check_due(3), "no checks once open");
        // a new batch starts over
        gate.record_batch(4);
        assert!(!gate.snapshot_ready(4) && gate.check_due(4));
        assert!(gate.snapshot_ready(3), "an open batch stays open");
    }

    #[test]
    fn an_early_gate_waits_for_its_floor_and_for_pretraining() {
        let mut gate = converging(100);
        gate.record_batch(0);
        gate.record_holdout_loss(0, 1.0);
        for _ in 0..2 {
            gate.record_updates(1);
            gate.record_holdout_loss(0, 1.0);
        }
        assert!(
            !gate.snapshot_ready(0),
            "stale, but 2 updates are under the floor of 4"
        );
        gate.record_updates(2);
        gate.record_holdout_loss(0, f64::NAN);
        assert!(gate.snapshot_ready(0), "a NaN is no improvement");

        let mut gate = UpdateGate::new(UpdateGateConfig {
            min_pretrain_updates: 50,
            ..converging(100).config()
        })
        .unwrap();
        gate.record_batch(0);
        gate.record_holdout_loss(0, 1.0);
        for _ in 0..3 {
            gate.record_updates(2);
            gate.record_holdout_loss(0, 1.0);
        }
        assert!(
            gate.converged(0) && !gate.snapshot_ready(0),
            "pretraining first"
        );
    }

    #[test]
    fn the_fixed_budget_caps_an_early_gate_and_a_bad_rule_is_refused() {
        let mut gate = converging(5);
        gate.record_batch(0);
        gate.record_holdout_loss(0, 1.0);
        for loss in [0.5, 0.25] {
            gate.record_updates(2);
            gate.record_holdout_loss(0, loss);
        }
        assert!(!gate.snapshot_ready(0), "still improving");
        gate.record_update();
        assert!(
            gate.snapshot_ready(0) && !gate.converged(0),
            "the cap opens it"
        );

        for (c, field) in [
            (
                Convergence {
                    check_every: 0,
                    ..Convergence::default()
                },
                "check_every",
            ),
            (
                Convergence {
                    patience: 0,
                    ..Convergence::default()
                },
                "patience",
            ),
            (
                Convergence {
                    tolerance: 1.0,
                    ..Convergence::default()
                },
                "tolerance",
            ),
            (
                Convergence {
                    tolerance: f64::NAN,
                    ..Convergence::default()
                },
                "tolerance",
            ),
            (
                Convergence {
                    holdout_windows: 0,
                    ..Convergence::default()
                },
                "holdout_windows",
            ),
        ] {
            let e = UpdateGate::new(UpdateGateConfig {
                min_model_updates: 1,
                min_pretrain_updates: 0,
                until_converged: Some(c),
            })
            .unwrap_err()
            .to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
    }
}
