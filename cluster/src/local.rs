//! The in-process trainer: the components of the distributed system on threads of one process,
//! connected by channels, with an in-memory replay. It is the single-process topology the
//! distributed one mirrors, and the deterministic one: each iteration runs its phases in a fixed
//! order (Algorithm 1), so a seed gives the same learning curve every time.
//!
//! One iteration v:
//! 1. the actor thread collects `batch_steps` steps with policy v (segments over a channel),
//!    and `collect.surplus_steps` more if set (for the model trainer only);
//! 2. they go into replay;
//! 3. MSCV only: the model-trainer thread trains the dynamics model and the off-policy value
//!    function (pretraining the model first, once, on the initial policy's data);
//! 4. replay assembles the on-policy batch of version v; the learner takes the MSCV or TRPO step
//!    (TRPO then fits its value function on-policy, as standard TRPO does);
//! 5. metrics, evaluation, checkpoint; policy v + 1 goes to the actor.
//!
//! The loop itself is `mscv_learner::driver`'s, the same as the distributed wiring's; this
//! module is its [`Wiring`]: it brings the batch and the model trainer's networks. Like the
//! distributed learner, it waits for the update gate: a round of model training whose model
//! steps were refused (non-finite) is followed by more rounds until the configured count is
//! reached, or `cluster.stall_timeout_secs` passes.

use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use candle_core::DType;
use mscv_actor::RolloutWorker;
use mscv_algo::{
    Algo, ModelSnapshot, ModelTrainer, PolicyInference, PolicySnapshot, ValueSnapshot, ValueTrainer,
};
use mscv_envs::{EnvBuilder, EnvId};
use mscv_model_trainer::fit::{BatchLosses, Fit};
use mscv_replay::{Replay, ReplayConfig};
use mscv_types::{Batch, Segment};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio_util::sync::CancellationToken;
use tracing::{debug, info, warn};

use mscv_learner::checkpoint::{Checkpoints, RunDirMode, restore_rng, rng_state};
use mscv_learner::config::TrainConfig;
use mscv_learner::driver::{BatchIn, Display, Wiring};
use mscv_learner::iteration::{FitReport, ModelInputs, RunCore};
use mscv_learner::report::RunReport;

use crate::error::Error;

/// Mixed into the seed of the held-out windows' draws (an odd constant, so batch versions map
/// to distinct streams).
const HOLDOUT_STREAM: u64 = 0x9e37_79b9_7f4a_7c15;

type Result<T, E = Error> = std::result::Result<T, E>;

fn poisoned<T>(_: T) -> Error {
    Error::InProcess(
        "the in-process replay's lock is poisoned (a thread panicked holding it)".into(),
    )
}

/// What the actor thread sends back for one batch.
struct Collected {
    segments: Vec<Segment>,
}

/// The actor thread: collects `steps_per_env` steps per environment with each policy it gets.
fn spawn_actor(
    mut worker: RolloutWorker,
    steps_per_env: usize,
) -> (Sender<PolicySnapshot>, Receiver<Result<Collected>>) {
    let (tx_policy, rx_policy) = channel::<PolicySnapshot>();
    let (tx_out, rx_out) = channel();
    std::thread::Builder::new()
        .name("actor".into())
        .spawn(move || {
            for snapshot in rx_policy {
                let result = (|| -> Result<Collected> {
                    let mut policy = PolicyInference::new(&snapshot)?;
                    let mut segments = Vec::new();
                    for _ in 0..steps_per_env {
                        worker.step(&mut policy, &mut |s| segments.push(s))?;
                    }
                    // the batch ends here: cut open segments so that they carry this version
                    worker.flush(&mut |s| segments.push(s));
                    Ok(Collected { segments })
                })();
                if tx_out.send(result).is_err() {
                    break;
                }
            }
        })
        .expect("spawn actor thread");
    (tx_policy, rx_out)
}

/// Where a round of model training stands to the batch of its policy.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Phase {
    /// Before the batch is collected (`model_trainer.updates_before_batch`): its updates do
    /// not count for the batch.
    BeforeBatch,
    /// The batch has just gone into replay: the gate's count starts.
    Batch,
    /// More updates toward the same batch, after a round fell short of the gate.
    More,
    /// The trainers restored from checkpoint bytes (value, model), after a collapse: the
    /// networks of the last healthy iteration.
    Restore(Vec<u8>, Vec<u8>),
}

/// A request to the model-trainer thread.
struct TrainRequest {
    policy: PolicySnapshot,
    model_updates: usize,
    value_updates: usize,
    phase: Phase,
}

/// Snapshots and what the fit measured after a round of model and value training.
struct Trained {
    model: ModelSnapshot,
    value: ValueSnapshot,
    /// The gate is open for the batch: enough updates counted since it was in replay.
    ready: bool,
    updates_since_batch: u64,
    losses: BatchLosses,
    /// Checkpoint bytes of the two trainers, to save with the learner's.
    model_ckpt: Vec<u8>,
    value_ckpt: Vec<u8>,
}

/// The model-trainer thread: Algorithm 1's inner loop ([`Fit`], as the model-trainer process
/// runs it), on windows and transitions sampled from the shared replay with its own random
/// stream, a fixed number of updates per batch.
fn spawn_model_trainer(
    cfg: TrainConfig,
    mut fit: Fit,
    replay: Arc<Mutex<Replay>>,
    mut rng: ChaCha8Rng,
) -> (
    Sender<TrainRequest>,
    Receiver<Result<(Trained, ChaCha8Rng)>>,
) {
    let (tx_req, rx_req) = channel::<TrainRequest>();
    let (tx_out, rx_out) = channel();
    std::thread::Builder::new()
        .name("model-trainer".into())
        .spawn(move || {
            let a = &cfg.algorithm;
            for req in rx_req {
                let result = (|| -> Result<Trained> {
                    if let Phase::Restore(value, model) = &req.phase {
                        fit = Fit::new(
                            ModelTrainer::from_checkpoint(a, model, DType::F32)?,
                            Some(ValueTrainer::from_checkpoint(a, value, DType::F32)?),
                            a.value.minibatch,
                            a.model.pretrain_steps as u64,
                            cfg.min_model_updates(),
                            cfg.model_trainer.value_updates(cfg.batch_steps) as u64,
                            cfg.model_trainer.until_converged,
                        )?;
                    }
                    let k = a.model.window;
                    let before_batch = req.phase == Phase::BeforeBatch;
                    if req.phase != Phase::Batch && !fit.pretrained() {
                        return Err(Error::Internal(
                            "training before a batch was asked before pretraining".into(),
                        ));
                    }
                    if !fit.pretrained() {
                        // as many windows as the initial policy's batch has steps, once, to set
                        // statistics (the model-trainer process's `min_replay_steps`)
                        let data = {
                            let mut r = replay.lock().map_err(poisoned)?;
                            r.sample_windows(k, cfg.batch_steps, &mut rng)
                        }
                        .ok_or_else(|| {
                            Error::InProcess("no model windows in replay for pretraining".into())
                        })?;
                        fit.begin_pretraining(&data)?;
                        let losses = fit.pretrain(&data, fit.pretrain_left(), a.model.minibatch)?;
                        info!(
                            steps = losses.len(),
                            first = losses.first().copied().unwrap_or(f64::NAN),
                            last = losses.last().copied().unwrap_or(f64::NAN),
                            "model pretrained"
                        );
                    }
                    fit.set_policy(&req.policy)?;
                    if req.phase == Phase::Batch {
                        // the batch is in replay (the caller inserted it first): its count starts
                        let v = req.policy.version;
                        fit.set_batch(v);
                        if let Some((v, count)) = fit.holdout_wanted() {
                            // a stream of its own, so that the training draws are the same
                            // with the budget fixed or following the need
                            let mut held = ChaCha8Rng::seed_from_u64(
                                cfg.seed ^ v.wrapping_mul(HOLDOUT_STREAM),
                            );
                            let w = replay
                                .lock()
                                .map_err(poisoned)?
                                .sample_windows_since(k, count, v, &mut held);
                            if let Some(w) = w {
                                fit.set_holdout(v, w)?;
                            }
                        }
                    }
                    // as the model-trainer process does it: updates of one model step and
                    // its share of the value steps, the two on two threads
                    let per = req.value_updates.div_ceil(req.model_updates.max(1));
                    let rounds = req
                        .model_updates
                        .max(req.value_updates.div_ceil(per.max(1)));
                    let mut value_left = req.value_updates;
                    for u in 0..rounds {
                        let (w, t) = {
                            let mut r = replay.lock().map_err(poisoned)?;
                            let w = (u < req.model_updates)
                                .then(|| r.sample_windows(k, a.model.minibatch, &mut rng))
                                .flatten();
                            let steps = per.min(value_left);
                            value_left -= steps;
                            let t = (steps > 0)
                                .then(|| r.sample_transitions(steps * a.value.minibatch, &mut rng))
                                .flatten();
                            (w, t)
                        };
                        let out = fit.update(w.as_ref(), t.as_ref(), !before_batch)?;
                        for what in &out.refused {
                            warn!(what, "update refused");
                        }
                    }
                    let (model, value_trainer) = (
                        fit.model(),
                        fit.value().ok_or_else(|| {
                            Error::Internal(
                                "the in-process MSCV model trainer has no value function".into(),
                            )
                        })?,
                    );
                    Ok(Trained {
                        model: model.model().snapshot(req.policy.version)?,
                        value: value_trainer.value().snapshot(req.policy.version)?,
                        ready: fit.ready(),
                        updates_since_batch: fit.updates_since(req.policy.version).unwrap_or(0),
                        losses: fit.batch_losses(),
                        model_ckpt: model.checkpoint_bytes()?,
                        value_ckpt: value_trainer.checkpoint_bytes()?,
                    })
                })();
                if tx_out.send(result.map(|t| (t, rng.clone()))).is_err() {
                    break;
                }
            }
        })
        .expect("spawn model-trainer thread");
    (tx_req, rx_out)
}

/// One round on the model-trainer thread; the state of its random stream goes into the
/// checkpoint state, so that a resumed run draws on where this one was.
fn train_round(
    tx: &Sender<TrainRequest>,
    rx: &Receiver<Result<(Trained, ChaCha8Rng)>>,
    core: &mut RunCore,
    req: TrainRequest,
) -> Result<Trained> {
    tx.send(req)
        .map_err(|_| Error::ThreadEnded("model-trainer"))?;
    round_done(rx, core)
}

/// The answer to a round already asked for.
fn round_done(rx: &Receiver<Result<(Trained, ChaCha8Rng)>>, core: &mut RunCore) -> Result<Trained> {
    let (t, rng) = rx
        .recv()
        .map_err(|_| Error::ThreadEnded("model-trainer"))??;
    core.state.rngs.retain(|r| r.0 != "trainer");
    core.state.rngs.push(rng_state("trainer", &rng));
    Ok(t)
}

/// The in-process [`Wiring`]: the actor and model-trainer threads and the in-memory replay.
struct InProcess {
    cfg: TrainConfig,
    dims: (usize, usize),
    replay: Arc<Mutex<Replay>>,
    to_actor: Sender<PolicySnapshot>,
    from_actor: Receiver<Result<Collected>>,
    trainer: Option<TrainerChannels>,
    /// Checkpoint bytes (value, model) of the networks this iteration used, and of those of
    /// the last iteration that was healthy: what a collapse rolls back to.
    used: Option<(Vec<u8>, Vec<u8>)>,
    good: Option<(Vec<u8>, Vec<u8>)>,
}

/// Requests to the model-trainer thread, and its answers with its random stream's state.
type TrainerChannels = (
    Sender<TrainRequest>,
    Receiver<Result<(Trained, ChaCha8Rng)>>,
);

impl InProcess {
    fn trainer(&self) -> Result<&TrainerChannels> {
        self.trainer
            .as_ref()
            .ok_or_else(|| Error::Internal("an mscv update without the model trainer".into()))
    }
}

impl Wiring for InProcess {
    type Error = Error;

    fn batch(&mut self, core: &mut RunCore, policy: &PolicySnapshot) -> Result<Option<BatchIn>> {
        let cfg = &self.cfg;
        let v = policy.version;
        let before_batch = cfg.model_trainer.updates_before_batch;
        let mut training = None;
        if let Some((tx, _)) = &self.trainer
            && before_batch > 0
            && core.state.iteration > 0
        {
            // what the distributed model trainer does while the actors collect batch v: it
            // trains on with policy v's importance weights on the data already in replay, on
            // its own thread while the actor's collect
            let per = cfg.model_trainer.value_steps_per_model_step() as usize;
            tx.send(TrainRequest {
                policy: policy.clone(),
                model_updates: before_batch,
                value_updates: before_batch * per,
                phase: Phase::BeforeBatch,
            })
            .map_err(|_| Error::ThreadEnded("model-trainer"))?;
            training = Some(Instant::now());
        }
        self.replay.lock().map_err(poisoned)?.set_latest_version(v);
        self.to_actor
            .send(policy.clone())
            .map_err(|_| Error::ThreadEnded("actor"))?;
        let collected = self
            .from_actor
            .recv()
            .map_err(|_| Error::ThreadEnded("actor"))??;
        // the round ends before batch v goes in, so that what it sampled never depends on
        // which thread was faster; the time it adds beyond the collection is the fit's
        let mut model_s = 0.0;
        if let Some(started) = training {
            let waited = Instant::now();
            round_done(&self.trainer()?.1, core)?;
            model_s = waited.elapsed().as_secs_f64();
            debug!(
                overlapped_s = (waited - started).as_secs_f64(),
                "training before the batch"
            );
        }
        let replay_start = Instant::now();
        let batch: Batch = {
            let mut r = self.replay.lock().map_err(poisoned)?;
            for s in collected.segments {
                if let Err(rej) = r.insert(s) {
                    return Err(Error::InProcess(format!(
                        "replay refused a segment from the in-process actor: {rej}"
                    )));
                }
            }
            r.take_batch(v, cfg.batch_steps).ok_or_else(|| {
                Error::InProcess(format!("replay could not assemble a batch of version {v}"))
            })?
        };
        Ok(Some(BatchIn {
            batch,
            replay_s: replay_start.elapsed().as_secs_f64(),
            model_s,
        }))
    }

    fn model(
        &mut self,
        core: &mut RunCore,
        policy: &PolicySnapshot,
    ) -> Result<Option<ModelInputs>> {
        let cfg = &self.cfg;
        let (tx, rx) = self.trainer()?;
        let mut t = train_round(
            tx,
            rx,
            core,
            TrainRequest {
                policy: policy.clone(),
                model_updates: cfg.model_trainer.model_updates(cfg.batch_steps),
                value_updates: cfg.model_trainer.value_updates(cfg.batch_steps),
                phase: Phase::Batch,
            },
        )?;
        // the gate, as the distributed learner waits for it: refused model steps do not count,
        // so more updates follow until enough have
        let stall = cfg.cluster.stall_timeout_secs;
        let started = Instant::now();
        let mut warned = false;
        while !t.ready {
            if !warned {
                warn!(
                    version = policy.version,
                    updates = t.updates_since_batch,
                    needed = cfg.min_model_updates(),
                    "model steps were refused: training on until the gate opens"
                );
                warned = true;
            }
            if stall > 0 && started.elapsed() >= Duration::from_secs(stall) {
                return Err(mscv_learner::Error::Stalled {
                    what: "model snapshot",
                    secs: stall,
                    detail: format!(
                        "{} of {} model updates counted for policy {}",
                        t.updates_since_batch,
                        cfg.min_model_updates(),
                        policy.version
                    ),
                }
                .into());
            }
            t = train_round(
                tx,
                rx,
                core,
                TrainRequest {
                    policy: policy.clone(),
                    model_updates: 1,
                    value_updates: cfg.model_trainer.value_steps_per_model_step() as usize,
                    phase: Phase::More,
                },
            )?;
        }
        core.extra_files = vec![
            ("value.safetensors", t.value_ckpt.clone()),
            ("model.safetensors", t.model_ckpt.clone()),
        ];
        self.used = Some((
            std::mem::take(&mut t.value_ckpt),
            std::mem::take(&mut t.model_ckpt),
        ));
        let fit = FitReport {
            updates_since_batch: t.updates_since_batch,
            model_loss: t.losses.model_loss().unwrap_or(f64::NAN),
            value_loss: t.losses.value_loss().unwrap_or(f64::NAN),
            value_ess_fraction: t.losses.value_ess_fraction().unwrap_or(f64::NAN),
        };
        // the one acceptance path of model snapshots; a refusal here is the run's own
        // trainer's, and fatal
        ModelInputs::check(&t.model, Some(&t.value), self.dims).map_err(|reason| {
            mscv_learner::Error::Unusable {
                service: "in-process model trainer",
                what: "model snapshot",
                reason,
            }
        })?;
        Ok(Some(ModelInputs::build(&t.model, &t.value, fit)?))
    }

    fn health(&mut self, core: &mut RunCore, collapse: Option<&str>) -> Result<()> {
        let Some(why) = collapse else {
            if self.used.is_some() {
                self.good = self.used.take();
            }
            return Ok(());
        };
        let Some((value, model)) = self.good.clone() else {
            warn!("{why}; no healthy iteration yet to roll the model trainer back to");
            return Ok(());
        };
        let (tx, rx) = self.trainer()?;
        let policy = core.learner.snapshot()?;
        train_round(
            tx,
            rx,
            core,
            TrainRequest {
                policy,
                model_updates: 0,
                value_updates: 0,
                phase: Phase::Restore(value.clone(), model.clone()),
            },
        )?;
        // the next checkpoint holds the networks rolled back to, never the collapsed ones
        core.extra_files = vec![("value.safetensors", value), ("model.safetensors", model)];
        warn!(
            iteration = core.state.iteration,
            "{why}: the model and value function are rolled back to the last healthy iteration's"
        );
        Ok(())
    }

    fn refuse_model(&mut self, why: String) -> Result<()> {
        Err(Error::InProcess(format!(
            "the in-process model trainer's networks left the range of the data: {why}"
        )))
    }

    fn publish(&mut self, _: &RunCore, _: &PolicySnapshot, _: &Batch) -> Result<()> {
        // the actor thread gets policy v + 1 with the next batch's request
        Ok(())
    }
}

/// Runs a training job in process until `cfg.iterations`, the target return, or `stop`.
pub fn run(
    cfg: &TrainConfig,
    mode: RunDirMode,
    stop: &CancellationToken,
    progress: bool,
) -> Result<RunReport> {
    let (mut core, mut wiring) = open(cfg, mode)?;
    let display = Display::new(progress, cfg.iterations as u64, core.state.iteration, None);
    let outcome = mscv_learner::driver::drive(&mut core, &mut wiring, &display, stop);
    display.finish();
    if let Err(e) = &outcome {
        tracing::error!(error = %e, "training stopped");
    }
    // the report and the final checkpoint, also after an error
    let finished = core.finish();
    outcome?;
    Ok(finished?)
}

/// The run's core (resumed as `mode` says) and its in-process wiring, threads started.
fn open(cfg: &TrainConfig, mode: RunDirMode) -> Result<(RunCore, InProcess)> {
    let env_id: EnvId = cfg.env.parse()?;
    let builder = EnvBuilder::new(env_id);
    let (n, m) = (env_id.obs_dim(), env_id.act_dim());
    let a = &cfg.algorithm;
    let seed = cfg.seed;
    let mscv = Algo::from(cfg.algo) == Algo::Mscv;
    // MSCV: the model-trainer thread's networks are part of every checkpoint, and a resume
    // loads them with the learner's (an MSCV checkpoint without them is broken)
    let (core, resumed) = RunCore::open(cfg.clone(), mode, |dir| {
        if !mscv {
            return Ok(None);
        }
        let value = ValueTrainer::from_checkpoint(
            a,
            &Checkpoints::read(dir, "value.safetensors")?,
            DType::F32,
        )?;
        let model = ModelTrainer::from_checkpoint(
            a,
            &Checkpoints::read(dir, "model.safetensors")?,
            DType::F32,
        )?;
        Ok(Some((value, model)))
    })?;
    let trainers = match resumed.flatten() {
        Some(resumed) => Some(resumed),
        None if mscv => Some((
            ValueTrainer::new(a, n, DType::F32, seed.wrapping_add(1))?,
            ModelTrainer::new(a, n, m, DType::F32, seed.wrapping_add(2))?,
        )),
        None => None,
    };

    let mut rcfg = ReplayConfig::new(n, m);
    rcfg.capacity_steps = cfg.model_trainer.replay_capacity_steps(cfg.batch_steps);
    rcfg.max_staleness = cfg.model_trainer.max_staleness;
    let replay = Arc::new(Mutex::new(Replay::new(rcfg)?));

    // envs restart from fresh resets on resume; their stream is offset by the iteration so that a
    // resumed run does not replay the episodes it has already seen
    let worker = RolloutWorker::new(
        &builder,
        cfg.collect.num_envs,
        cfg.collect.threads,
        seed.wrapping_add(core.state.iteration.wrapping_mul(1_000_003)),
        0,
        cfg.collect.segment_len,
    )?;
    let steps_per_env =
        (cfg.batch_steps + cfg.collect.surplus_steps).div_ceil(cfg.collect.num_envs);
    let (to_actor, from_actor) = spawn_actor(worker, steps_per_env);
    // MSCV: the value function is trained off-policy on the model-trainer thread, which owns
    // its trainer; TRPO: fitted on-policy by the core, after each update
    let trainer = trainers.map(|(value, model)| {
        let rng = restore_rng(&core.state, "trainer")
            .unwrap_or_else(|| ChaCha8Rng::seed_from_u64(seed.wrapping_add(3)));
        let fit = Fit::new(
            model,
            Some(value),
            a.value.minibatch,
            a.model.pretrain_steps as u64,
            cfg.min_model_updates(),
            cfg.model_trainer.value_updates(cfg.batch_steps) as u64,
            cfg.model_trainer.until_converged,
        )?;
        Ok::<_, Error>(spawn_model_trainer(cfg.clone(), fit, replay.clone(), rng))
    });
    let trainer = trainer.transpose()?;
    let wiring = InProcess {
        cfg: cfg.clone(),
        dims: (n, m),
        replay,
        to_actor,
        from_actor,
        trainer,
        used: None,
        good: None,
    };
    Ok((core, wiring))
}

#[cfg(test)]
mod tests {
    use super::*;
    use mscv_learner::AlgoKind;

    fn tiny(dir: &std::path::Path) -> TrainConfig {
        let mut c = TrainConfig {
            env: "Hopper-v5".into(),
            algo: AlgoKind::Mscv,
            seed: 5,
            iterations: 10,
            batch_steps: 300,
            run_dir: Some(dir.to_path_buf()),
            checkpoint_every: 0,
            eval_every: 0,
            ..TrainConfig::default()
        };
        c.collect.num_envs = 3;
        c.collect.segment_len = 50;
        c.algorithm.model.hidden = vec![16, 16];
        c.algorithm.model.pretrain_steps = 10;
        c.algorithm.model.minibatch = 32;
        c.algorithm.value.minibatch = 32;
        c
    }

    /// One iteration's batch and model, as the loop gets them.
    fn gather(core: &mut RunCore, w: &mut InProcess) -> ModelInputs {
        let policy = core.learner.snapshot().unwrap();
        w.batch(core, &policy).unwrap().unwrap();
        w.model(core, &policy).unwrap().unwrap()
    }

    #[test]
    fn a_collapse_rolls_the_model_trainer_back_to_the_last_healthy_iterations_networks() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("run");
        let (mut core, mut w) = open(&tiny(&dir), RunDirMode::Fresh).unwrap();
        gather(&mut core, &mut w);
        w.health(&mut core, None).unwrap();
        let healthy = w
            .good
            .clone()
            .expect("the healthy iteration's networks are kept");
        gather(&mut core, &mut w);
        let trained_on = w.used.clone().unwrap();
        assert_ne!(trained_on, healthy, "a second round trains the networks on");
        w.health(&mut core, Some("value function collapsed (a test)"))
            .unwrap();
        // the next checkpoint holds the healthy networks, and so does the trainer: a round of
        // no updates hands back exactly them
        let files: Vec<&Vec<u8>> = core.extra_files.iter().map(|(_, b)| b).collect();
        assert!(
            files == [&healthy.0, &healthy.1],
            "the checkpoint files are not the healthy ones"
        );
        let (tx, rx) = w.trainer().unwrap();
        let policy = core.learner.snapshot().unwrap();
        let v = policy.version;
        let t = train_round(
            tx,
            rx,
            &mut core,
            TrainRequest {
                policy,
                model_updates: 0,
                value_updates: 0,
                phase: Phase::More,
            },
        )
        .unwrap();
        let a = &core.cfg.algorithm;
        let model = ModelTrainer::from_checkpoint(a, &healthy.1, DType::F32).unwrap();
        let value = ValueTrainer::from_checkpoint(a, &healthy.0, DType::F32).unwrap();
        assert!(
            t.model == model.model().snapshot(v).unwrap(),
            "the trainer's model is not the healthy one"
        );
        assert!(
            t.value == value.value().snapshot(v).unwrap(),
            "the trainer's value function is not the healthy one"
        );
        let collapsed = ModelTrainer::from_checkpoint(a, &trained_on.1, DType::F32).unwrap();
        assert!(t.model != collapsed.model().snapshot(v).unwrap());
    }
}
