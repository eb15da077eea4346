//! One iteration's work, written once for both wirings: opening the run directory and
//! resuming from its newest usable checkpoint, the policy update, evaluation, the metrics row,
//! the report and checkpoints. The loop over iterations is [`crate::driver`]'s; the wirings
//! (`mscv_cluster::local`, [`crate::distributed`]) differ only in where a batch and the model
//! trainer's networks come from and hand both to [`RunCore`] through it.

use std::path::Path;
use std::time::Instant;

use candle_core::DType;
use mscv_algo::{
    Algo, DynamicsModel, IterationStats, Learner, ModelSnapshot, PolicySnapshot, ValueFunction,
    ValueSnapshot, ValueTrainer,
};
use mscv_envs::{EnvBuilder, EnvId};
use mscv_metrics::MetricsLog;
use mscv_types::Batch;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tracing::{debug, info, warn};

use crate::checkpoint::{Checkpoints, RunDirMode, RunState, prepare_run_dir};
use crate::config::TrainConfig;
use crate::error::Error;
use crate::eval::evaluate;
use crate::report::{IterationRow, RunReport};
use crate::service::CheckpointHealth;

/// Everything of the run that blocks: networks, files, evaluation.
pub struct RunCore {
    pub cfg: TrainConfig,
    pub algo: Algo,
    pub env: EnvId,
    pub builder: EnvBuilder,
    pub learner: Learner,
    /// TRPO's on-policy value function.
    onpolicy_value: Option<ValueTrainer>,
    /// The update takes a model even when TRPO ignores it.
    unused_model: Option<DynamicsModel>,
    pub state: RunState,
    checkpoints: Checkpoints,
    metrics: MetricsLog,
    report: RunReport,
    /// Iteration of the newest checkpoint written by this process.
    saved: Option<u64>,
    /// Files the wiring adds to every checkpoint (the in-process model trainer's networks).
    pub extra_files: Vec<(&'static str, Vec<u8>)>,
    /// How the checkpoints fare: a failed one is tried again with backoff, never ending the run.
    checkpoint_health: CheckpointHealth,
    /// The iteration at which a failed checkpoint is tried again, and the gap after that one.
    checkpoint_retry: Option<(u64, u64)>,
}

/// After a checkpoint fails (a full disk, say), it is tried again the next iteration, then 2, 4,
/// ... iterations later, at most this many apart, until one is written.
pub const CHECKPOINT_RETRY_MAX_GAP: u64 = 16;

/// The model trainer's networks as the update reads them, and what their training measured.
pub struct ModelInputs {
    pub model: DynamicsModel,
    pub value: ValueFunction,
    pub fit: FitReport,
}

/// What the model trainer says of the updates behind a snapshot: those counted toward the
/// batch it is used for (since that batch was in replay), the same in both wirings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitReport {
    /// Updates counted since the batch was in replay: the model's age at the update.
    pub updates_since_batch: u64,
    /// Mean losses of those updates' model and value steps (NaN: none).
    pub model_loss: f64,
    pub value_loss: f64,
    /// Mean effective sample size of their value steps' importance weights, as a fraction of
    /// the rows (NaN: none).
    pub value_ess_fraction: f64,
}

/// Why a model snapshot is not used.
pub type Refusal = String;

impl ModelInputs {
    /// The one acceptance check for the model trainer's networks, in both wirings: a value
    /// function is there, the networks fit the task (`n` observations, `k` actions), and both
    /// pass validation by effect. Each caller decides what a refusal means (the in-process
    /// wiring stops, the distributed one skips the snapshot and keeps the previous one).
    pub fn check(
        model: &ModelSnapshot,
        value: Option<&ValueSnapshot>,
        (n, k): (usize, usize),
    ) -> Result<(), Refusal> {
        let value = value.ok_or_else(|| {
            "no value function (a model trainer with train_value = false cannot serve MSCV)"
                .to_string()
        })?;
        if model.delta.input_dim() != n + k || model.delta.output_dim() != n {
            return Err(format!(
                "model network maps {} inputs to {}, this run has {n} observations and {k} \
                 actions",
                model.delta.input_dim(),
                model.delta.output_dim()
            ));
        }
        if value.net.input_dim() != n {
            return Err(format!(
                "value network reads {} inputs, this run has {n} observations",
                value.net.input_dim()
            ));
        }
        model.validate()?;
        value.validate()
    }

    /// The networks of snapshots that passed [`ModelInputs::check`], as the update reads them.
    pub fn build(
        model: &ModelSnapshot,
        value: &ValueSnapshot,
        fit: FitReport,
    ) -> Result<ModelInputs, Error> {
        Ok(ModelInputs {
            model: DynamicsModel::from_snapshot(model, DType::F32)?,
            value: ValueFunction::from_snapshot(value, DType::F32)?,
            fit,
        })
    }
}

/// The result of one update, before its bookkeeping.
pub struct Updated {
    pub stats: IterationStats,
    /// The model trainer's report on the networks used; `None` for TRPO.
    fit: Option<FitReport>,
    /// Explained variance of the model trainer's value function on the fresh batch, before
    /// the learner refines its copy (NaN for TRPO): what collapses when bad data got in.
    trainer_value_ev: f64,
    /// The value function's loss: the model trainer's (MSCV) or the on-policy fit's (TRPO).
    value_loss: f64,
    /// TRPO's on-policy value fit.
    value_fit_s: f64,
    pub snapshot: PolicySnapshot,
}

/// How long the wiring took to get the iteration's batch and model.
pub struct Gathered {
    pub collect_s: f64,
    pub replay_s: f64,
    pub model_s: f64,
    pub started: Instant,
}

/// What the wiring needs from one finished iteration.
pub struct Recorded {
    pub iteration: u64,
    pub message: String,
    pub reached: bool,
    /// What collapsed on this iteration's fresh batch ([`crate::health::collapse`]).
    pub collapse: Option<String>,
}

impl RunCore {
    /// Prepares the run directory (`mode`), writes the resolved config, and builds the learner
    /// with the run's seeds; on a resume, from the newest checkpoint that loads, where
    /// `load_extra` loads the wiring's own files from a checkpoint directory (a failure skips
    /// that checkpoint as broken) and its result comes back with the core.
    pub fn open<E>(
        cfg: TrainConfig,
        mode: RunDirMode,
        load_extra: impl Fn(&Path) -> Result<E, Error>,
    ) -> Result<(RunCore, Option<E>), Error> {
        cfg.validate()?;
        let env: EnvId = cfg.env.parse()?;
        let mut cfg = cfg;
        crate::config::fill_task_continuation(&mut cfg.algorithm, env);
        let builder = EnvBuilder::new(env);
        let (n, m) = (env.obs_dim(), env.act_dim());
        let algo: Algo = cfg.algo.into();
        let a = &cfg.algorithm;
        let run_dir = cfg.run_dir();
        prepare_run_dir(&run_dir, mode)?;
        let config_toml =
            toml::to_string_pretty(&cfg).map_err(|e| Error::Internal(e.to_string()))?;
        let config_path = run_dir.join("config.toml");
        mscv_types::durable::write_atomic(&config_path, config_toml.as_bytes())
            .map_err(Error::io(&config_path))?;
        let checkpoints = Checkpoints::new(&run_dir);
        let seed = cfg.seed;
        let mut learner = Learner::new(a.clone(), n, m, seed)?;
        let mut onpolicy_value = (algo == Algo::Trpo)
            .then(|| ValueTrainer::new(a, n, DType::F32, seed.wrapping_add(1)))
            .transpose()?;
        let mut state = RunState {
            iteration: 0,
            env_steps: 0,
            episodes: 0,
            seed,
            env: cfg.env.clone(),
            algo: algo.name().into(),
            rngs: vec![],
            config_toml,
        };
        let mut resumed = None;
        if mode == RunDirMode::Resume {
            let loaded = checkpoints.newest_usable(Some((&cfg.env, algo.name())), |_, dir| {
                let learner = Learner::from_checkpoint(
                    a.clone(),
                    &Checkpoints::read(dir, "learner.safetensors")?,
                    DType::F32,
                )?;
                let value = match onpolicy_value {
                    Some(_) => Some(ValueTrainer::from_checkpoint(
                        a,
                        &Checkpoints::read(dir, "value.safetensors")?,
                        DType::F32,
                    )?),
                    None => None,
                };
                Ok::<_, Error>((learner, value, load_extra(dir)?))
            })?;
            match loaded {
                Some((saved, dir, (l, v, extra))) => {
                    learner = l;
                    if v.is_some() {
                        onpolicy_value = v;
                    }
                    info!(
                        iteration = saved.iteration,
                        version = learner.version(),
                        dir = %dir.display(),
                        "resumed from checkpoint"
                    );
                    checkpoints.set_aside_newer(saved.iteration);
                    state = RunState {
                        config_toml: state.config_toml,
                        ..saved
                    };
                    resumed = Some(extra);
                }
                None => info!("no checkpoint to resume from; starting fresh"),
            }
        }
        if algo == Algo::Mscv && a.mscv.model == mscv_algo::config::ModelSource::Exact {
            let sim = crate::simulator::Simulator::new(&builder, cfg.collect.threads)?;
            learner.set_exact_model(std::sync::Arc::new(sim));
            info!("mscv.model = exact: the imagined rollouts step the task's own simulator");
        }
        // a resume, from a checkpoint or from zero, keeps each logged step once
        let metrics = if mode == RunDirMode::Resume {
            MetricsLog::resume(&run_dir, state.iteration)?
        } else {
            MetricsLog::create(&run_dir, false)?
        };
        let unused_model = (algo == Algo::Trpo)
            .then(|| {
                DynamicsModel::new(
                    &a.model,
                    n,
                    m,
                    DType::F32,
                    &mut ChaCha8Rng::seed_from_u64(seed),
                )
            })
            .transpose()?;
        let report = RunReport::new(&cfg, &run_dir);
        let core = RunCore {
            algo,
            env,
            builder,
            learner,
            onpolicy_value,
            unused_model,
            state,
            checkpoints,
            metrics,
            report,
            saved: None,
            extra_files: Vec::new(),
            checkpoint_health: CheckpointHealth::default(),
            checkpoint_retry: None,
            cfg,
        };
        Ok((core, resumed))
    }

    /// The model trainer's networks against the batch they are to be used on: imagined states
    /// and rewards, and values, within orders of magnitude of the data
    /// ([`mscv_algo::probe::judge_against_batch`]). Why not, otherwise.
    pub fn judge(&self, m: &ModelInputs, batch: &Batch) -> Result<(), Refusal> {
        mscv_algo::probe::judge_against_batch(&m.model, &m.value, batch, self.cfg.algorithm.gamma)
    }

    /// For a learner whose policies leave the process: when an earlier learner on this run
    /// directory published versions past the checkpoint this one resumed from (it was killed
    /// between checkpoints), the policy is renamed to the version after the newest of them.
    /// Those numbers named weights that are lost, and followers skip every version they have
    /// seen, so reusing them would leave actors acting with a policy the learner no longer has
    /// and the learner waiting for a batch nobody collects. The iterations count on from the
    /// checkpoint; only the version skips.
    pub fn skip_published_versions(&mut self) -> Result<(), Error> {
        let have = self.learner.version();
        match self.checkpoints.published()? {
            Some(p) if p > have => {
                warn!(
                    iteration = self.state.iteration,
                    checkpoint_version = have,
                    published = p,
                    version = p + 1,
                    "versions {} to {p} were published after the checkpoint resumed from and are \
                     lost with the learner that published them: its policy goes out as version {}",
                    have + 1,
                    p + 1
                );
                self.learner.renumber(p + 1);
            }
            _ => {}
        }
        Ok(())
    }

    /// The run's incarnation, drawn at its first start and kept by resumes
    /// ([`Checkpoints::incarnation`]).
    pub fn incarnation(&self) -> Result<u64, Error> {
        Ok(self.checkpoints.incarnation()?)
    }

    /// Records that `version` is about to be published ([`Checkpoints::record_published`]).
    pub fn record_published(&self, version: u64) -> Result<(), Error> {
        Ok(self.checkpoints.record_published(version)?)
    }

    pub fn done(&self) -> bool {
        self.state.iteration as usize >= self.cfg.iterations
    }

    /// The MSCV step with the model trainer's networks, or the TRPO step (then TRPO's value
    /// function is fitted on the batch, on-policy).
    pub fn update(&mut self, batch: &Batch, model: Option<&ModelInputs>) -> Result<Updated, Error> {
        let (net, value) = match (model, &self.onpolicy_value, &self.unused_model) {
            (Some(d), _, _) => (&d.model, &d.value),
            (None, Some(v), Some(unused)) => (unused, v.value()),
            _ => {
                return Err(Error::Internal(
                    "no model snapshot for an mscv update".into(),
                ));
            }
        };
        let trainer_value_ev = match model {
            Some(d) => d
                .value
                .explained_variance(batch, self.cfg.algorithm.gamma)
                .unwrap_or(f64::NAN),
            None => f64::NAN,
        };
        let stats = self.learner.update(batch, net, value, self.algo)?;
        let fit_start = Instant::now();
        let value_loss = match &mut self.onpolicy_value {
            Some(t) => t.fit_on_policy(batch)?.loss,
            // MSCV's value function is the model trainer's off-policy fit
            None => model.map_or(f64::NAN, |d| d.fit.value_loss),
        };
        Ok(Updated {
            stats,
            fit: model.map(|d| d.fit),
            trainer_value_ev,
            value_loss,
            value_fit_s: fit_start.elapsed().as_secs_f64(),
            snapshot: self.learner.snapshot()?,
        })
    }

    /// Evaluation, metrics, report and checkpoint of the iteration just done.
    pub fn record(&mut self, batch: &Batch, u: &Updated, g: Gathered) -> Result<Recorded, Error> {
        let state = &mut self.state;
        state.iteration += 1;
        // the batches' steps, in both wirings: what the updates consumed
        state.env_steps += batch.len() as u64;
        state.episodes += batch.episode_returns.len() as u64;
        let iteration = state.iteration;
        let eval_start = Instant::now();
        let eval = (self.cfg.eval_every > 0
            && (iteration as usize).is_multiple_of(self.cfg.eval_every))
        .then(|| {
            evaluate(
                &self.builder,
                &u.snapshot,
                self.cfg.eval_episodes,
                self.cfg.seed ^ iteration,
            )
        })
        .transpose()?;
        let eval_s = eval_start.elapsed().as_secs_f64();
        let mean_return = batch.mean_episode_return();
        let row = IterationRow {
            batch,
            stats: &u.stats,
            env_steps: state.env_steps,
            eval,
            model_loss: u.fit.map_or(f64::NAN, |f| f.model_loss),
            value_loss: u.value_loss,
            value_ess: u.fit.map_or(f64::NAN, |f| f.value_ess_fraction),
            model_age: u.fit.map_or(f64::NAN, |f| f.updates_since_batch as f64),
            collect_s: g.collect_s,
            replay_s: g.replay_s,
            model_value_s: g.model_s,
            value_fit_s: u.value_fit_s,
            eval_s,
            iteration_s: g.started.elapsed().as_secs_f64(),
            k_max: self.cfg.algorithm.mscv.k_max,
        };
        let message = row.message();
        let collapse = crate::health::collapse(&u.stats, u.trainer_value_ev);
        let mut row = row.metrics();
        row.push(("health/trainer_value_ev".into(), u.trainer_value_ev));
        row.push((
            "health/collapsed".into(),
            if collapse.is_some() { 1.0 } else { 0.0 },
        ));
        let refs: Vec<(&str, f64)> = row.iter().map(|(k, v)| (k.as_str(), *v)).collect();
        // a record the disk cannot take is lost, not the run: the policy and Status go on
        if let Err(e) = self.metrics.log(iteration, &refs) {
            metrics::counter!("mscv_run_dir_write_failures_total", "file" => "metrics")
                .increment(1);
            warn!(iteration, error = %e, "cannot write this iteration's metrics; training goes on");
        }
        export_gauges(iteration, state.env_steps, &refs);
        self.report
            .record(iteration, mean_return, eval, state.env_steps);
        let reached = self.cfg.target_reached(
            self.report.iterations_to_threshold.is_some(),
            self.report.eval_iterations_to_threshold.is_some(),
        );
        let every = self.cfg.checkpoint_every;
        let retry = self.checkpoint_retry.is_some_and(|(at, _)| iteration >= at);
        if self.done()
            || reached
            || retry
            || (every > 0 && (iteration as usize).is_multiple_of(every))
        {
            self.try_save();
        }
        if let Some(t) = self.checkpoint_health.last_written {
            metrics::gauge!("mscv_checkpoint_age_seconds").set(t.elapsed().as_secs_f64());
        }
        Ok(Recorded {
            iteration,
            message,
            reached,
            collapse,
        })
    }

    /// How the checkpoints fare, for Status.
    pub fn checkpoint_health(&self) -> CheckpointHealth {
        self.checkpoint_health.clone()
    }

    /// A checkpoint, or, when it cannot be written, a warning and a retry later: the last good
    /// checkpoint stays as it was ([`Checkpoints::save`] renames a complete one into place), and
    /// training and serving go on.
    fn try_save(&mut self) {
        let iteration = self.state.iteration;
        match self.save() {
            Ok(()) => {
                if self.checkpoint_health.failures > 0 {
                    info!(
                        iteration,
                        failed = self.checkpoint_health.failures,
                        "checkpoint written again"
                    );
                }
                self.checkpoint_health = CheckpointHealth {
                    failures: 0,
                    error: String::new(),
                    last_written: Some(Instant::now()),
                };
                let now = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0.0, |d| d.as_secs_f64());
                metrics::gauge!("mscv_checkpoint_last_success_timestamp_seconds").set(now);
                self.checkpoint_retry = None;
            }
            Err(e) => {
                let gap = self.checkpoint_retry.map_or(1, |(_, gap)| gap);
                self.checkpoint_retry =
                    Some((iteration + gap, (gap * 2).min(CHECKPOINT_RETRY_MAX_GAP)));
                let h = &mut self.checkpoint_health;
                h.failures += 1;
                h.error = e.to_string();
                metrics::counter!("mscv_checkpoint_failures_total").increment(1);
                warn!(
                    iteration,
                    failures = h.failures,
                    retry_at = iteration + gap,
                    last_good = ?self.saved,
                    error = %e,
                    "checkpoint failed; training and serving go on, the last good checkpoint \
                     stays, and this one is tried again"
                );
            }
        }
    }

    fn save(&mut self) -> Result<(), Error> {
        let mut files = vec![("learner.safetensors", self.learner.checkpoint_bytes()?)];
        if let Some(t) = &self.onpolicy_value {
            files.push(("value.safetensors", t.checkpoint_bytes()?));
        }
        files.extend(self.extra_files.iter().cloned());
        let dir = self.checkpoints.save(&self.state, &files)?;
        self.saved = Some(self.state.iteration);
        debug!(iteration = self.state.iteration, dir = %dir.display(), "checkpoint written");
        Ok(())
    }

    /// The final checkpoint (unless this iteration's is written) and the report files.
    pub fn finish(&mut self) -> Result<RunReport, Error> {
        if self.saved != Some(self.state.iteration) && self.state.iteration > 0 {
            // the run ends here: a checkpoint that cannot be written now is this run's error
            self.save()?;
        }
        self.report.finish(&self.metrics)?;
        Ok(self.report.clone())
    }
}

/// Every column of the iteration's metrics.csv row as a Prometheus gauge
/// `mscv_learner_<column>` (`charts/episode_return` -> `mscv_learner_charts_episode_return`,
/// `time/collect_s` -> `mscv_learner_time_collect_seconds`), plus the iteration and the
/// environment steps. A no-op unless the process serves metrics.
fn export_gauges(iteration: u64, env_steps: u64, row: &[(&str, f64)]) {
    metrics::gauge!("mscv_learner_iteration").set(iteration as f64);
    metrics::counter!("mscv_learner_env_steps_total").absolute(env_steps);
    for (key, value) in row {
        metrics::gauge!(prometheus_name(key)).set(*value);
    }
}

fn prometheus_name(key: &str) -> String {
    let key = match key.strip_suffix("_s") {
        Some(stem) if key.starts_with("time/") => format!("{stem}_seconds"),
        _ => key.to_string(),
    };
    let body: String = key
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect();
    format!("mscv_learner_{body}")
}

#[cfg(test)]
mod prometheus_tests {
    use super::prometheus_name;

    #[test]
    fn columns_become_prometheus_names() {
        assert_eq!(
            prometheus_name("charts/episode_return"),
            "mscv_learner_charts_episode_return"
        );
        assert_eq!(
            prometheus_name("time/collect_s"),
            "mscv_learner_time_collect_seconds"
        );
        assert_eq!(prometheus_name("mscv/k"), "mscv_learner_mscv_k");
        assert_eq!(
            prometheus_name("losses/value_s"),
            "mscv_learner_losses_value_s"
        );
    }
}
