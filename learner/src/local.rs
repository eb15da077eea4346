//! The in-process trainer: the components of the distributed system on threads of one process,
//! connected by channels, with an in-memory replay. It is the single-process topology the
//! distributed one mirrors, and the deterministic one: each iteration runs its phases in a fixed
//! order (Algorithm 1), so a seed gives the same learning curve every time.
//!
//! One iteration v:
//! 1. the actor thread collects `batch_steps` steps with policy v (segments over a channel);
//! 2. they go into replay;
//! 3. MSCV only: the model-trainer thread trains the dynamics model and the off-policy value
//!    function (pretraining the model first, once, on the initial policy's data);
//! 4. replay assembles the on-policy batch of version v; the learner takes the MSCV or TRPO step
//!    (TRPO then fits its value function on-policy, as standard TRPO does);
//! 5. metrics, evaluation, checkpoint; policy v + 1 goes to the actor.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::{Result, anyhow, bail};
use candle_core::DType;
use mscv_actor::{ActingPolicy, RolloutWorker};
use mscv_algo::policy::PolicyDensity;
use mscv_algo::update::ValueWork;
use mscv_algo::{
    Algo, DynamicsModel, IterationStats, Learner, ModelSnapshot, ModelTrainer, PolicyInference,
    PolicySnapshot, ValueFunction, ValueSnapshot, ValueTrainer,
};
use mscv_envs::{EnvBuilder, EnvId};
use mscv_replay::{Replay, ReplayConfig};
use mscv_types::Segment;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tracing::info;

use crate::checkpoint::{
    Checkpoints, RunDirMode, RunState, prepare_run_dir, restore_rng, rng_state,
};
use crate::config::TrainConfig;
use crate::eval::evaluate;
use crate::report::{IterationRow, RunReport};

/// [`PolicyInference`] as the rollout worker's policy.
pub struct InferencePolicy(pub PolicyInference);

impl ActingPolicy for InferencePolicy {
    fn version(&self) -> u64 {
        self.0.version()
    }

    fn act(
        &mut self,
        obs: &[f32],
        rng: &mut ChaCha8Rng,
        actions: &mut [f32],
        noise: &mut [f32],
        logp: &mut [f32],
    ) {
        let (n, m) = (self.0.obs_dim(), self.0.act_dim());
        for (i, lp) in logp.iter_mut().enumerate() {
            *lp = self.0.sample(
                &obs[i * n..(i + 1) * n],
                rng,
                &mut actions[i * m..(i + 1) * m],
                &mut noise[i * m..(i + 1) * m],
            );
        }
    }
}

/// What the actor thread sends back for one batch.
struct Collected {
    segments: Vec<Segment>,
    secs: f64,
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
                let start = Instant::now();
                let result = (|| -> Result<Collected> {
                    let mut policy = InferencePolicy(PolicyInference::new(&snapshot)?);
                    let mut segments = Vec::new();
                    for _ in 0..steps_per_env {
                        worker.step(&mut policy, &mut |s| segments.push(s))?;
                    }
                    // the batch ends here: cut open segments so that they carry this version
                    worker.flush(&mut |s| segments.push(s));
                    Ok(Collected {
                        segments,
                        secs: start.elapsed().as_secs_f64(),
                    })
                })();
                if tx_out.send(result).is_err() {
                    break;
                }
            }
        })
        .expect("spawn actor thread");
    (tx_policy, rx_out)
}

/// A request to the model-trainer thread.
struct TrainRequest {
    policy: PolicySnapshot,
    model_updates: usize,
    value_updates: usize,
}

/// Snapshots and losses after a round of model and value training.
struct Trained {
    model: ModelSnapshot,
    value: ValueSnapshot,
    model_loss: f64,
    value_loss: f64,
    ess: f64,
    secs: f64,
    /// Checkpoint bytes of the two trainers, to save with the learner's.
    model_ckpt: Vec<u8>,
    value_ckpt: Vec<u8>,
}

/// The model-trainer thread: Algorithm 1's inner loop, sampling windows and transitions from the
/// shared replay with its own random stream.
fn spawn_model_trainer(
    cfg: TrainConfig,
    mut model: ModelTrainer,
    mut value_trainer: ValueTrainer,
    mut pretrained: bool,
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
                let start = Instant::now();
                let result = (|| -> Result<Trained> {
                    let k = a.model.window;
                    if !pretrained {
                        // every window the initial policy produced, once, to set statistics
                        let data = {
                            let mut r = replay.lock().map_err(|_| anyhow!("replay poisoned"))?;
                            let windows = r.stats().steps;
                            r.sample_windows(k, windows, &mut rng)
                        }
                        .ok_or_else(|| anyhow!("no model windows in replay for pretraining"))?;
                        let losses =
                            model.pretrain(&data, a.model.pretrain_steps, a.model.minibatch)?;
                        info!(
                            steps = losses.len(),
                            first = losses.first().copied().unwrap_or(f64::NAN),
                            last = losses.last().copied().unwrap_or(f64::NAN),
                            "model pretrained"
                        );
                        pretrained = true;
                    }
                    let policy = PolicyDensity::new(&req.policy)?;
                    let mut model_loss = f64::NAN;
                    let mut value = mscv_algo::update::ValueSums::default();
                    // as the model-trainer process does it: updates of one model step and
                    // its share of the value steps, the two on two threads
                    let per = req.value_updates.div_ceil(req.model_updates.max(1));
                    let rounds = req
                        .model_updates
                        .max(req.value_updates.div_ceil(per.max(1)));
                    let mut value_left = req.value_updates;
                    for u in 0..rounds {
                        let (w, t) = {
                            let mut r = replay.lock().map_err(|_| anyhow!("replay poisoned"))?;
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
                        let work = t.as_ref().map(|t| ValueWork {
                            trainer: &mut value_trainer,
                            transitions: t,
                            minibatch: a.value.minibatch,
                            policy: &policy,
                        });
                        let out = match &w {
                            Some(w) => mscv_algo::update::update(&mut model, w, work)?,
                            None => mscv_algo::update::update_value(work)?,
                        };
                        if let Some(s) = out.model {
                            model_loss = s.loss;
                        }
                        for what in &out.refused {
                            tracing::warn!(what, "update refused");
                        }
                        value.merge(&out.value);
                    }
                    let (value_loss, ess) = if value.steps > 0 {
                        (
                            value.loss / value.steps as f64,
                            value.ess / value.steps as f64,
                        )
                    } else {
                        (f64::NAN, f64::NAN)
                    };
                    Ok(Trained {
                        model: model.model().snapshot(req.policy.version)?,
                        value: value_trainer.value().snapshot(req.policy.version)?,
                        model_loss,
                        value_loss,
                        ess,
                        secs: start.elapsed().as_secs_f64(),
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

/// Runs a training job in process until `cfg.iterations`, the target return, or `stop`.
pub fn run(
    cfg: &TrainConfig,
    mode: RunDirMode,
    stop: &AtomicBool,
    progress: bool,
) -> Result<RunReport> {
    cfg.validate()?;
    let env_id: EnvId = cfg.env.parse()?;
    let builder = EnvBuilder::new(env_id);
    let spec = builder.build()?.spec().clone();
    let (n, m) = (spec.obs_dim, spec.act_dim);
    let algo: Algo = cfg.algo.into();
    let a = &cfg.algorithm;
    let run_dir = cfg.run_dir();
    prepare_run_dir(&run_dir, mode)?;
    let config_toml = toml::to_string_pretty(cfg)?;
    std::fs::write(run_dir.join("config.toml"), &config_toml)?;
    let checkpoints = Checkpoints::new(&run_dir);

    let seed = cfg.seed;
    let mut learner = Learner::new(a.clone(), n, m, seed)?;
    let mut value_trainer = ValueTrainer::new(a, n, DType::F32, seed.wrapping_add(1))?;
    let mut model_trainer = ModelTrainer::new(a, n, m, DType::F32, seed.wrapping_add(2))?;
    let mut state = RunState {
        iteration: 0,
        env_steps: 0,
        episodes: 0,
        seed,
        env: cfg.env.clone(),
        algo: algo.name().into(),
        rngs: vec![],
        config_toml: config_toml.clone(),
    };
    let mut pretrained = false;
    let mut trainer_rng = None;
    if mode == RunDirMode::Resume {
        let loaded = checkpoints.newest_usable(Some((&cfg.env, algo.name())), |_, dir| {
            let learner = Learner::from_checkpoint(
                a.clone(),
                &Checkpoints::read(dir, "learner.safetensors")?,
                DType::F32,
            )?;
            let value = ValueTrainer::from_checkpoint(
                a,
                &Checkpoints::read(dir, "value.safetensors")?,
                DType::F32,
            )?;
            // TRPO checkpoints have no model; an MSCV one without its model is broken
            let model = match Checkpoints::read(dir, "model.safetensors") {
                Ok(bytes) => Some(ModelTrainer::from_checkpoint(a, &bytes, DType::F32)?),
                Err(_) if algo == Algo::Trpo => None,
                Err(e) => return Err(anyhow::Error::from(e)),
            };
            anyhow::Ok((learner, value, model))
        })?;
        match loaded {
            Some((saved, dir, (l, v, m))) => {
                learner = l;
                value_trainer = v;
                if let Some(m) = m {
                    model_trainer = m;
                    pretrained = true;
                }
                trainer_rng = restore_rng(&saved, "trainer");
                info!(iteration = saved.iteration, dir = %dir.display(), "resumed from checkpoint");
                checkpoints.set_aside_newer(saved.iteration);
                state = saved;
            }
            None => info!("no checkpoint to resume from; starting fresh"),
        }
    }
    // a resume, from a checkpoint or from zero, keeps each logged step once
    let mut metrics = if mode == RunDirMode::Resume {
        mscv_metrics::MetricsLog::resume(&run_dir, state.iteration)?
    } else {
        mscv_metrics::MetricsLog::create(&run_dir, false)?
    };

    let mut rcfg = ReplayConfig::new(n, m);
    rcfg.capacity_steps = cfg.model_trainer.replay_capacity;
    rcfg.max_staleness = cfg.model_trainer.max_staleness;
    let replay = Arc::new(Mutex::new(Replay::new(rcfg)?));

    // envs restart from fresh resets on resume; their stream is offset by the iteration so that a
    // resumed run does not replay the episodes it has already seen
    let worker = RolloutWorker::new(
        &builder,
        cfg.collect.num_envs,
        cfg.collect.threads,
        seed.wrapping_add(state.iteration.wrapping_mul(1_000_003)),
        0,
        cfg.collect.segment_len,
    )?;
    let steps_per_env = cfg.batch_steps.div_ceil(cfg.collect.num_envs);
    let (to_actor, from_actor) = spawn_actor(worker, steps_per_env);
    let trainer_rng =
        trainer_rng.unwrap_or_else(|| ChaCha8Rng::seed_from_u64(seed.wrapping_add(3)));
    // MSCV: the value function is trained off-policy on the model-trainer thread, which owns
    // its trainer; TRPO: fitted on-policy here, after each update
    let (to_trainer, from_trainer, mut onpolicy_value) = if algo == Algo::Mscv {
        let (tx, rx) = spawn_model_trainer(
            cfg.clone(),
            model_trainer,
            value_trainer,
            pretrained,
            replay.clone(),
            trainer_rng,
        );
        (Some(tx), Some(rx), None)
    } else {
        (None, None, Some(value_trainer))
    };
    // TRPO never uses the model, but the update takes one
    let mut model = DynamicsModel::new(
        &a.model,
        n,
        m,
        DType::F32,
        &mut ChaCha8Rng::seed_from_u64(seed),
    )?;
    let mut value: Option<ValueFunction> = None;
    let mut report = RunReport::new(cfg, &run_dir);
    let bar = progress.then(|| crate::report::progress_bar(cfg.iterations as u64, state.iteration));

    let mut last_trained: Option<Trained> = None;
    while (state.iteration as usize) < cfg.iterations && !stop.load(Ordering::SeqCst) {
        let v = learner.version();
        let iter_start = Instant::now();
        let snapshot = learner.snapshot()?;
        replay
            .lock()
            .map_err(|_| anyhow!("replay poisoned"))?
            .set_latest_version(v);
        to_actor
            .send(snapshot.clone())
            .map_err(|_| anyhow!("actor thread ended"))?;
        let collected = from_actor
            .recv()
            .map_err(|_| anyhow!("actor thread ended"))??;
        let mut steps = 0usize;
        let replay_start = Instant::now();
        {
            let mut r = replay.lock().map_err(|_| anyhow!("replay poisoned"))?;
            for s in collected.segments {
                steps += s.len();
                if let Err(rej) = r.insert(s) {
                    bail!("replay refused a segment from the in-process actor: {rej}");
                }
            }
        }
        state.env_steps += steps as u64;
        let mut replay_s = replay_start.elapsed().as_secs_f64();

        let trained_secs = match (&to_trainer, &from_trainer) {
            (Some(tx), Some(rx)) => {
                tx.send(TrainRequest {
                    policy: snapshot.clone(),
                    model_updates: cfg.model_trainer.model_updates_per_batch,
                    value_updates: cfg.model_trainer.value_updates_per_batch,
                })
                .map_err(|_| anyhow!("model-trainer thread ended"))?;
                let (t, rng) = rx
                    .recv()
                    .map_err(|_| anyhow!("model-trainer thread ended"))??;
                state.rngs.retain(|r| r.0 != "trainer");
                state.rngs.push(rng_state("trainer", &rng));
                model = DynamicsModel::from_snapshot(&t.model, DType::F32)?;
                value = Some(ValueFunction::from_snapshot(&t.value, DType::F32)?);
                let secs = t.secs;
                last_trained = Some(t);
                secs
            }
            _ => 0.0,
        };

        let take_start = Instant::now();
        let batch = replay
            .lock()
            .map_err(|_| anyhow!("replay poisoned"))?
            .take_batch(v, cfg.batch_steps)
            .ok_or_else(|| anyhow!("replay could not assemble a batch of version {v}"))?;
        replay_s += take_start.elapsed().as_secs_f64();
        let value_fn = match (&value, &onpolicy_value) {
            (Some(v), _) => v,
            (None, Some(t)) => t.value(),
            (None, None) => bail!("no value function"),
        };
        let stats: IterationStats = learner.update(&batch, &model, value_fn, algo)?;
        let mut value_loss = last_trained.as_ref().map_or(f64::NAN, |t| t.value_loss);
        let fit_start = Instant::now();
        if let Some(t) = onpolicy_value.as_mut() {
            value_loss = t.fit_on_policy(&batch)?.loss;
        }
        let value_fit_s = fit_start.elapsed().as_secs_f64();
        state.iteration += 1;
        state.episodes += batch.episode_returns.len() as u64;

        let eval_start = Instant::now();
        let eval = (cfg.eval_every > 0
            && (state.iteration as usize).is_multiple_of(cfg.eval_every))
        .then(|| {
            evaluate(
                &builder,
                &learner.snapshot()?,
                cfg.eval_episodes,
                seed ^ state.iteration,
            )
        })
        .transpose()?;
        let eval_s = eval_start.elapsed().as_secs_f64();
        let mean_return = batch.mean_episode_return();
        let row = IterationRow {
            batch: &batch,
            stats: &stats,
            env_steps: state.env_steps,
            eval,
            model_loss: last_trained.as_ref().map_or(f64::NAN, |t| t.model_loss),
            value_loss,
            value_ess: last_trained.as_ref().map_or(f64::NAN, |t| t.ess),
            collect_s: collected.secs,
            replay_s,
            model_value_s: trained_secs,
            value_fit_s,
            eval_s,
            iteration_s: iter_start.elapsed().as_secs_f64(),
            k_max: a.mscv.k_max,
        };
        let msg = row.message();
        let row = row.metrics();
        let refs: Vec<(&str, f64)> = row.iter().map(|(k, v)| (k.as_str(), *v)).collect();
        metrics.log(state.iteration, &refs)?;
        report.record(state.iteration, mean_return, eval, state.env_steps);

        match &bar {
            Some(b) => {
                b.set_position(state.iteration);
                b.set_message(msg);
            }
            None => info!(iteration = state.iteration, "{msg}"),
        }

        let reached = cfg.target_reached(
            report.iterations_to_threshold.is_some(),
            report.eval_iterations_to_threshold.is_some(),
        );
        let last = state.iteration as usize >= cfg.iterations || reached;
        if last
            || (cfg.checkpoint_every > 0
                && (state.iteration as usize).is_multiple_of(cfg.checkpoint_every))
        {
            let mut files = vec![("learner.safetensors", learner.checkpoint_bytes()?)];
            if let Some(t) = &last_trained {
                files.push(("value.safetensors", t.value_ckpt.clone()));
                files.push(("model.safetensors", t.model_ckpt.clone()));
            }
            if let Some(t) = &onpolicy_value {
                files.push(("value.safetensors", t.checkpoint_bytes()?));
            }
            checkpoints.save(&state, &files)?;
        }
        if reached {
            info!(iteration = state.iteration, "target return reached");
            break;
        }
    }
    if let Some(b) = &bar {
        b.finish();
    }
    report.finish(&metrics)?;
    Ok(report)
}
