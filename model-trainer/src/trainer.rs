//! The training thread: the model and value fits of ALGORITHM.md ("Model training", "Value
//! function"), the update gate, publication and checkpoints. Runs on its own OS thread, never on
//! the async runtime; its only waits are for the next prefetched batch, a policy, or stop.
//!
//! What one update is, pretraining and the gate are [`crate::fit::Fit`]'s, shared with the
//! in-process wiring; this module feeds it prefetched samples and publishes, checkpoints and
//! logs. Updates are counted by the model trainer's `updates`, which checkpoints carry, so a
//! resumed trainer continues the count.
//!
//! Pretraining (Algorithm 1: "initialize f to pretrained model") comes first, done as the
//! in-process wiring does it: once replay holds
//! `min_replay_steps` (the initial policy's batch), `algorithm.model.pretrain_steps` model-only
//! steps on windows sampled from it, then a checkpoint. Nothing is published before it is
//! done, and batch v's count of updates restarts after it, so the first snapshot the learner
//! uses has its value function trained as in process.

use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use candle_core::DType;
use mscv_algo::AlgoConfig;
use mscv_algo::model::ModelTrainer;
use mscv_algo::policy::PolicySnapshot;
use mscv_algo::update::ValueSums;
use mscv_algo::value::ValueTrainer;
use mscv_proto::Error as WireError;
use mscv_proto::v1;
use mscv_types::{TransitionBatch, WindowBatch};
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;
use tracing::{debug, error, info, warn};

use crate::checkpoint::{CheckpointDir, State};
use crate::config::Config;
use crate::error::Error;
use crate::fit::Fit;
use crate::service::{Networks, RollBack, SnapshotStore};
use crate::sources::{BatchIn, Sampled};

/// Networks train in f32: the precision snapshots ship in, and twice the speed of f64.
pub(crate) const DTYPE: DType = DType::F32;

/// Keeps the value net's initialisation independent of the model's under the same seed.
const VALUE_SEED: u64 = 0x7a1e_5eed;

/// What the training thread reads.
pub(crate) struct Inputs {
    /// The runtime the channels belong to; the thread blocks on it, never runs on it.
    pub handle: tokio::runtime::Handle,
    pub windows: mpsc::Receiver<Sampled>,
    /// `None` when the value is not trained.
    pub transitions: Option<mpsc::Receiver<Sampled>>,
    pub policies: watch::Receiver<Option<Arc<PolicySnapshot>>>,
    /// The newest learner batch in replay ([`crate::sources::watch_batches`]).
    pub batches: watch::Receiver<Option<BatchIn>>,
    /// Networks to train on from, sent by `RollBack`.
    pub rollbacks: mpsc::Receiver<RollBack>,
    /// With a budget that follows the need: each batch's held-out windows
    /// ([`crate::sources::holdouts`]).
    pub holdouts: mpsc::Receiver<(u64, WindowBatch)>,
    pub stop: CancellationToken,
}

/// Sums over one logging interval.
#[derive(Debug)]
struct Interval {
    start: Instant,
    updates: u64,
    model_loss: f64,
    value: ValueSums,
    refused: u64,
    waited: Duration,
}

impl Interval {
    fn new() -> Self {
        Interval {
            start: Instant::now(),
            updates: 0,
            model_loss: 0.0,
            value: ValueSums::default(),
            refused: 0,
            waited: Duration::ZERO,
        }
    }
}

pub(crate) struct Trainer {
    obs_dim: usize,
    act_dim: usize,
    /// For the trainers a rollback builds around the networks it is given.
    algo: AlgoConfig,
    seed: u64,
    /// Windows sampled from replay to pretrain on.
    pretrain_windows: usize,
    model_minibatch: usize,
    publish_every: u64,
    checkpoint_every: u64,
    log_every: Duration,
    fit: Fit,
    /// The newest learner batch in replay: the gate counts its updates.
    batch: Option<BatchIn>,
    store: Arc<SnapshotStore>,
    checkpoints: Option<CheckpointDir>,
    /// Model updates at this process's last publication.
    published_at: Option<u64>,
    /// The policy version a gate-open snapshot was published for.
    ready_published_for: Option<u64>,
    checkpointed_at: u64,
    /// After a failed checkpoint (a full disk, say): when the next may be tried, and the wait
    /// after that one.
    checkpoint_retry: Option<(Instant, Duration)>,
    interval: Interval,
}

/// A failed checkpoint is tried again after 1 s, then after twice the wait each time it fails
/// again, at most this long apart; training goes on meanwhile.
const CHECKPOINT_RETRY_MAX: Duration = Duration::from_secs(300);

/// The trainers as configured, or as the checkpoint directory left them.
pub(crate) struct Built {
    pub model: ModelTrainer,
    pub value: Option<ValueTrainer>,
    pub checkpoints: Option<CheckpointDir>,
    /// The newest snapshot version an earlier run published.
    pub published_version: u64,
    /// The checkpoint state's, or drawn now for a trainer without one.
    pub incarnation: u64,
}

/// Builds the trainers, resuming from the checkpoint directory when it holds a checkpoint.
/// Reads files and initialises networks: call it off the async threads.
pub(crate) fn build(config: &Config) -> Result<Built, Error> {
    let (n, m) = config.dims()?;
    let algo = &config.algorithm;
    let checkpoints = config
        .checkpoint_dir
        .as_deref()
        .map(CheckpointDir::open)
        .transpose()?;
    let resumed = match &checkpoints {
        Some(dir) => dir.load(algo, DTYPE)?,
        None => Default::default(),
    };
    let dim_check = |what, got_obs, got_act| {
        if (got_obs, got_act) == (n, m) {
            Ok(())
        } else {
            Err(Error::DimMismatch {
                what,
                got_obs,
                got_act,
                obs_dim: n,
                act_dim: m,
            })
        }
    };
    let model = match resumed.model {
        Some(t) => {
            dim_check("model checkpoint", t.model().obs_dim(), t.model().act_dim())?;
            let mut expected = vec![n + m];
            expected.extend(&algo.model.hidden);
            expected.push(n);
            if t.model().delta_net().sizes() != expected.as_slice() {
                warn!(
                    checkpoint = ?t.model().delta_net().sizes(),
                    config = ?expected,
                    "model checkpoint has other layer sizes than configured, keeping the checkpoint's"
                );
            }
            info!(updates = t.updates, "model resumed from checkpoint");
            t
        }
        None => ModelTrainer::new(algo, n, m, DTYPE, config.seed)?,
    };
    let value = if config.train_value {
        Some(match resumed.value {
            Some(t) => {
                dim_check("value checkpoint", t.value().obs_dim(), m)?;
                info!(updates = t.updates, "value resumed from checkpoint");
                t
            }
            None => ValueTrainer::new(algo, n, DTYPE, config.seed ^ VALUE_SEED)?,
        })
    } else {
        None
    };
    let incarnation = match resumed.state.incarnation {
        0 => {
            // never 0: that means "not known" on the wire
            let drawn = rand::random::<u64>().max(1);
            info!(
                incarnation = drawn,
                "a new incarnation: followers take its versions even below an earlier trainer's"
            );
            drawn
        }
        kept => kept,
    };
    Ok(Built {
        model,
        value,
        checkpoints,
        published_version: resumed.state.snapshot_version,
        incarnation,
    })
}

fn now_unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// The next batch, or `None` once stopped (or the prefetcher is gone, which happens only then).
fn next_batch(
    handle: &tokio::runtime::Handle,
    rx: &mut mpsc::Receiver<Sampled>,
    stop: &CancellationToken,
) -> Option<Sampled> {
    handle.block_on(async {
        tokio::select! {
            biased;
            () = stop.cancelled() => None,
            b = rx.recv() => b,
        }
    })
}

/// The first step of each window, as transitions: the steps snapshots from outside are judged
/// against where the trainer fits no value function.
fn first_steps(w: &WindowBatch) -> TransitionBatch {
    let (k, n, m) = (w.k, w.obs_dim, w.act_dim);
    let count = w.count();
    let mut t = TransitionBatch {
        obs_dim: n,
        act_dim: m,
        ..Default::default()
    };
    for i in 0..count {
        t.obs.extend_from_slice(&w.obs[i * (k + 1) * n..][..n]);
        t.actions.extend_from_slice(&w.actions[i * k * m..][..m]);
        t.rewards.push(w.rewards[i * k]);
    }
    t
}

/// Answers rollbacks that arrive before pretraining is done.
fn refuse_rollbacks(rx: &mut mpsc::Receiver<RollBack>) {
    while let Ok(r) = rx.try_recv() {
        let _ = r
            .reply
            .send(Err(WireError::Precondition("still pretraining".into())));
    }
}

impl Trainer {
    pub fn new(config: &Config, built: Built, store: Arc<SnapshotStore>) -> Result<Self, Error> {
        let (obs_dim, act_dim) = config.dims()?;
        let checkpointed_at = built.model.updates;
        let fit = Fit::new(
            built.model,
            built.value,
            config.algorithm.value.minibatch,
            config.algorithm.model.pretrain_steps as u64,
            config.min_model_updates,
            config.min_model_updates * config.value_steps_per_model_step as u64,
            config.until_converged,
        )?;
        Ok(Trainer {
            obs_dim,
            act_dim,
            algo: config.algorithm.clone(),
            seed: config.seed,
            pretrain_windows: (config.min_replay_steps as usize)
                .max(config.algorithm.model.minibatch),
            model_minibatch: config.algorithm.model.minibatch,
            publish_every: config.publish_every,
            checkpoint_every: config.checkpoint_every,
            log_every: Duration::from_secs_f64(config.log_every_secs),
            checkpointed_at,
            fit,
            batch: None,
            store,
            checkpoints: built.checkpoints,
            published_at: None,
            ready_published_for: None,
            checkpoint_retry: None,
            interval: Interval::new(),
        })
    }

    /// Trains until stopped or a fatal error, then writes a final checkpoint.
    pub fn run(mut self, mut inputs: Inputs) -> Result<(), Error> {
        let result = self.train(&mut inputs);
        if let Err(e) = &result {
            error!(error = %e, "training stopped");
        }
        let saved = self.checkpoint("shutdown");
        result.and(saved)
    }

    fn train(&mut self, inputs: &mut Inputs) -> Result<(), Error> {
        // the value fit needs a policy, and every snapshot names one: wait for the first
        let first = inputs.handle.block_on(async {
            tokio::select! {
                biased;
                () = inputs.stop.cancelled() => None,
                p = inputs.policies.wait_for(|p| p.is_some()) => p.ok().and_then(|p| p.clone()),
            }
        });
        let Some(first) = first else {
            return Ok(());
        };
        inputs.policies.mark_unchanged();
        self.set_policy(&first)?;
        if self.fit.pretrained() {
            info!(
                updates = self.fit.updates(),
                "training (pretraining already done)"
            );
        } else if !self.pretrain(inputs)? {
            return Ok(());
        }
        self.interval = Interval::new();
        loop {
            while let Ok(r) = inputs.rollbacks.try_recv() {
                let answer = self.roll_back(r.networks, &r.reason);
                let _ = r.reply.send(answer);
            }
            if inputs.policies.has_changed().unwrap_or(false) {
                let p = inputs.policies.borrow_and_update().clone();
                if let Some(p) = p {
                    self.set_policy(&p)?;
                }
            }
            if inputs.batches.has_changed().unwrap_or(false) {
                let b = *inputs.batches.borrow_and_update();
                if let Some(b) = b {
                    self.set_batch(b)?;
                }
            }
            while let Ok((v, windows)) = inputs.holdouts.try_recv() {
                self.fit.set_holdout(v, windows)?;
            }
            let waiting = Instant::now();
            let Some(Sampled::Windows(windows, windows_after)) =
                next_batch(&inputs.handle, &mut inputs.windows, &inputs.stop)
            else {
                return Ok(());
            };
            let (transitions, transitions_after) = match &mut inputs.transitions {
                Some(rx) => match next_batch(&inputs.handle, rx, &inputs.stop) {
                    Some(Sampled::Transitions(t, after)) => (Some(t), after),
                    _ => return Ok(()),
                },
                None => (None, windows_after),
            };
            self.interval.waited += waiting.elapsed();
            // prefetched before the batch was in replay: it trains, but does not count for it
            let counts = self
                .batch
                .is_some_and(|b| windows_after.min(transitions_after) >= Some(b.version));
            self.update(&windows, transitions.as_ref(), counts)?;
            self.store.set_data(Arc::new(match transitions {
                Some(t) => t,
                None => first_steps(&windows),
            }));
            self.after_update()?;
        }
    }

    /// Pretraining, as the in-process wiring does it ([`Fit::pretrain`]): the model
    /// alone, on `pretrain_windows` windows sampled from replay once it holds the initial
    /// policy's batch, statistics from all of them, then `pretrain_steps` minibatch steps
    /// drawn from them. A resumed trainer finishes the steps its checkpoint had not done.
    /// Then a checkpoint, so that a restarted trainer never pretrains again, and batch v's
    /// count of updates starts afresh: the value function has not trained yet. False if
    /// stopped first.
    fn pretrain(&mut self, inputs: &mut Inputs) -> Result<bool, Error> {
        let left = self.fit.pretrain_left();
        info!(
            steps = left,
            windows = self.pretrain_windows,
            "pretraining: gathering windows"
        );
        let mut data: Option<WindowBatch> = None;
        while data.as_ref().map_or(0, |d| d.count()) < self.pretrain_windows {
            let Some(Sampled::Windows(w, _)) =
                next_batch(&inputs.handle, &mut inputs.windows, &inputs.stop)
            else {
                return Ok(false);
            };
            match &mut data {
                None => data = Some(w),
                Some(d) => {
                    d.obs.extend_from_slice(&w.obs);
                    d.actions.extend_from_slice(&w.actions);
                    d.rewards.extend_from_slice(&w.rewards);
                }
            }
        }
        let data = data.expect("gathered above");
        self.fit.begin_pretraining(&data)?;
        info!(steps = left, windows = data.count(), "pretraining");
        let started = Instant::now();
        let mut interval = (Instant::now(), 0.0f64, 0u64);
        while !self.fit.pretrained() {
            if inputs.stop.is_cancelled() {
                return Ok(false);
            }
            refuse_rollbacks(&mut inputs.rollbacks);
            // in chunks, so that stop stays responsive
            let losses = self.fit.pretrain(&data, 50, self.model_minibatch)?;
            interval.1 += losses.iter().sum::<f64>();
            interval.2 += losses.len() as u64;
            if interval.0.elapsed() >= self.log_every {
                let secs = interval.0.elapsed().as_secs_f64();
                info!(
                    updates = self.fit.updates(),
                    steps_per_s = (interval.2 as f64 / secs * 10.0).round() / 10.0,
                    model_loss = interval.1 / interval.2.max(1) as f64,
                    "pretraining"
                );
                interval = (Instant::now(), 0.0, 0);
            }
        }
        info!(
            updates = self.fit.updates(),
            secs = (started.elapsed().as_secs_f64() * 10.0).round() / 10.0,
            "pretraining done"
        );
        // the value function has not trained yet: the newest batch's count starts now
        if let Some(b) = *inputs.batches.borrow_and_update() {
            self.set_batch(b)?;
        }
        self.try_checkpoint("pretrained");
        self.maybe_publish()?;
        Ok(true)
    }

    /// Trains on from `networks` (a learner's last healthy snapshot after a collapse, sent by
    /// `RollBack`) with fresh optimizer moments, publishes them as the next version and
    /// checkpoints, so that a restarted trainer does not resume the collapsed networks.
    fn roll_back(&mut self, networks: Networks, reason: &str) -> Result<u64, WireError> {
        if !self.fit.pretrained() {
            return Err(WireError::Precondition("still pretraining".into()));
        }
        let invalid = |field: &'static str| {
            move |e: mscv_algo::AlgoError| WireError::Invalid {
                field,
                reason: e.to_string(),
            }
        };
        // decoded, checked and judged against the replayed data by the store's check_external
        // in the rpc, which also refuses a snapshot without the value function this trainer fits
        let model = ModelTrainer::from_model(&self.algo, networks.model, self.seed)
            .map_err(invalid("model"))?;
        let value = networks
            .value
            .filter(|_| self.fit.value().is_some())
            .map(|f| ValueTrainer::from_value(&self.algo, f, self.seed ^ VALUE_SEED))
            .transpose()
            .map_err(invalid("value"))?;
        self.fit.replace_networks(model, value);
        // the gate's count restarted: the restored networks earn their own gate publication
        self.ready_published_for = None;
        let Some(v) = self.batch.map(|b| b.version).or(self.fit.policy_version()) else {
            return Err(WireError::Precondition("no policy known yet".into()));
        };
        let ready = self.fit.ready();
        self.publish(v, ready, "rollback")
            .map_err(|e| WireError::Precondition(e.to_string()))?;
        let version = self.store.newest_version();
        warn!(
            version,
            updates = self.fit.updates(),
            reason,
            "networks rolled back by request"
        );
        self.try_checkpoint("rollback");
        Ok(version)
    }

    fn set_policy(&mut self, snapshot: &PolicySnapshot) -> Result<(), Error> {
        if self.fit.set_policy(snapshot)? {
            debug!(
                version = snapshot.version,
                updates = self.fit.updates(),
                "new policy"
            );
        }
        Ok(())
    }

    /// Batch v is in replay: its count of updates starts at zero now, and only updates on data
    /// sampled from here on count toward it.
    fn set_batch(&mut self, b: BatchIn) -> Result<(), Error> {
        if !self.fit.set_batch(b.version) {
            return Ok(());
        }
        self.batch = Some(b);
        info!(
            version = b.version,
            steps = b.steps,
            updates = self.fit.updates(),
            "batch in replay, gate reset"
        );
        self.maybe_publish()
    }

    /// One update ([`Fit::update`]); refused steps are logged and skipped, any other failure
    /// is fatal.
    fn update(
        &mut self,
        windows: &WindowBatch,
        transitions: Option<&TransitionBatch>,
        counts: bool,
    ) -> Result<(), Error> {
        let out = self.fit.update(Some(windows), transitions, counts)?;
        if let Some(s) = &out.model {
            self.interval.updates += 1;
            self.interval.model_loss += s.loss;
            metrics::counter!("mscv_model_trainer_model_updates_total").increment(1);
            metrics::gauge!("mscv_model_trainer_model_loss").set(s.loss);
        }
        if out.value.steps > 0 {
            metrics::counter!("mscv_model_trainer_value_updates_total").increment(out.value.steps);
            metrics::gauge!("mscv_model_trainer_value_loss")
                .set(out.value.loss / out.value.steps as f64);
        }
        for what in &out.refused {
            warn!(what, "update refused");
            metrics::counter!("mscv_model_trainer_updates_refused_total", "what" => *what)
                .increment(1);
        }
        let i = &mut self.interval;
        i.refused += out.refused.len() as u64;
        i.value.merge(&out.value);
        Ok(())
    }

    fn after_update(&mut self) -> Result<(), Error> {
        let updates = self.fit.updates();
        self.maybe_publish()?;
        let retry_due = self
            .checkpoint_retry
            .is_none_or(|(at, _)| Instant::now() >= at);
        if self.checkpoint_every > 0
            && updates >= self.checkpointed_at + self.checkpoint_every
            && retry_due
        {
            self.try_checkpoint("periodic");
        }
        if self.interval.start.elapsed() >= self.log_every {
            self.log_progress();
        }
        Ok(())
    }

    /// Publishes after pretraining: the first time, when the gate opens for the newest policy,
    /// and every `publish_every` updates.
    fn maybe_publish(&mut self) -> Result<(), Error> {
        if !self.fit.pretrained() {
            return Ok(());
        }
        // the batch the count is for; before any batch is in replay, the newest policy (the
        // snapshot then says it has seen none of its steps)
        let Some(v) = self.batch.map(|b| b.version).or(self.fit.policy_version()) else {
            return Ok(());
        };
        let updates = self.fit.updates();
        let ready = self.fit.ready();
        let reason = match self.published_at {
            None => "first",
            Some(_) if ready && self.ready_published_for != Some(v) => "gate",
            Some(at) if updates >= at + self.publish_every => "periodic",
            Some(_) => return Ok(()),
        };
        self.publish(v, ready, reason)?;
        if reason == "gate" {
            // once per batch, after the learner has its snapshot: a killed trainer loses at
            // most one batch's training, its value function included
            self.try_checkpoint("batch");
        }
        Ok(())
    }

    fn publish(
        &mut self,
        policy_version: u64,
        ready: bool,
        reason: &'static str,
    ) -> Result<(), Error> {
        let model = self.fit.model();
        let model = model.model().snapshot(model.updates)?.to_bytes();
        let value = match self.fit.value() {
            Some(vt) => vt.value().snapshot(vt.updates)?.to_bytes(),
            None => Vec::new(),
        };
        let since = self.fit.updates_since(policy_version).unwrap_or(0);
        // the losses behind the count, or none when the count is not this batch's
        let losses = match self.fit.batch() {
            Some(b) if b == policy_version => self.fit.batch_losses(),
            _ => Default::default(),
        };
        let batch_steps_in_replay = self
            .batch
            .filter(|b| b.version == policy_version)
            .map_or(0, |b| b.steps);
        let version = self.store.publish_next(v1::ModelSnapshot {
            version: 0,
            policy_version_trained_against: policy_version,
            updates_since_batch: since,
            model: model.into(),
            value: value.into(),
            obs_dim: self.obs_dim as u32,
            act_dim: self.act_dim as u32,
            created_unix_ms: now_unix_ms(),
            model_loss: losses.model_loss(),
            value_loss: losses.value_loss(),
            value_ess_fraction: losses.value_ess_fraction(),
            batch_steps_in_replay,
            converged: ready && self.fit.batch() == Some(policy_version) && self.fit.converged(),
            // the store's
            incarnation: 0,
        });
        self.published_at = Some(self.fit.updates());
        metrics::counter!("mscv_model_trainer_snapshots_published_total", "reason" => reason)
            .increment(1);
        metrics::gauge!("mscv_model_trainer_snapshot_version").set(version as f64);
        if ready {
            self.ready_published_for = Some(policy_version);
        }
        if reason == "periodic" {
            debug!(version, policy_version, since, reason, "published");
        } else {
            info!(version, policy_version, since, reason, "published");
        }
        if let Some(dir) = &self.checkpoints
            && let Err(e) = dir.save_state(State {
                snapshot_version: version,
                incarnation: self.store.incarnation(),
            })
        {
            // the next checkpoint writes the state too; a trainer restarted before that would
            // reuse this version, which its learner then skips as seen
            metrics::counter!("mscv_model_trainer_checkpoint_failures_total", "what" => "state")
                .increment(1);
            warn!(version, error = %e, "cannot record the published version; training goes on");
        }
        Ok(())
    }

    /// A checkpoint that does not stop training when it cannot be written: logged, counted, and
    /// tried again with backoff (the periodic one waits for it); the files on disk stay the
    /// previous checkpoint's, each replaced only by a complete one.
    fn try_checkpoint(&mut self, reason: &'static str) {
        match self.checkpoint(reason) {
            Ok(()) => {
                if self.checkpoint_retry.take().is_some() {
                    info!(reason, "checkpoint written again");
                }
            }
            Err(e) => {
                let wait = self
                    .checkpoint_retry
                    .map_or(Duration::from_secs(1), |(_, w)| w);
                self.checkpoint_retry =
                    Some((Instant::now() + wait, (wait * 2).min(CHECKPOINT_RETRY_MAX)));
                metrics::counter!("mscv_model_trainer_checkpoint_failures_total", "what" => "checkpoint")
                    .increment(1);
                warn!(
                    reason,
                    error = %e,
                    retry_in_s = wait.as_secs(),
                    "checkpoint failed; training goes on and it is tried again"
                );
            }
        }
    }

    fn checkpoint(&mut self, reason: &'static str) -> Result<(), Error> {
        let Some(dir) = &self.checkpoints else {
            return Ok(());
        };
        if reason == "shutdown" && self.fit.updates() == self.checkpointed_at {
            // nothing new since the last checkpoint (or since start)
            return Ok(());
        }
        let state = State {
            snapshot_version: self.store.newest_version(),
            incarnation: self.store.incarnation(),
        };
        dir.save(self.fit.model(), self.fit.value(), state)?;
        self.checkpointed_at = self.fit.updates();
        info!(updates = self.fit.updates(), reason, dir = %dir.path().display(), "checkpoint written");
        Ok(())
    }

    fn log_progress(&mut self) {
        let i = std::mem::replace(&mut self.interval, Interval::new());
        let secs = i.start.elapsed().as_secs_f64().max(1e-9);
        // means over the interval, rounded to what a reader compares; absent without steps
        let per = |sum: f64, n: u64, digits: i32| {
            let scale = 10f64.powi(digits);
            (n > 0).then(|| (sum / n as f64 * scale).round() / scale)
        };
        let policy = self.fit.policy_version();
        info!(
            updates = self.fit.updates(),
            updates_per_s = per(i.updates as f64 / secs, 1, 1),
            model_loss = per(i.model_loss, i.updates, 5),
            value_loss = per(i.value.loss, i.value.steps, 5),
            mean_weight = per(i.value.mean_weight, i.value.steps, 3),
            ess_fraction = per(i.value.ess_fraction, i.value.steps, 3),
            truncated = per(i.value.truncated, i.value.steps, 3),
            refused = i.refused,
            // fraction of the interval spent waiting for sampled batches
            waiting = per(i.waited.as_secs_f64() / secs, 1, 2),
            snapshot = self.store.newest_version(),
            policy,
            batch = self.batch.map(|b| b.version),
            since_batch = self.batch.and_then(|b| self.fit.updates_since(b.version)),
            "training"
        );
    }
}
