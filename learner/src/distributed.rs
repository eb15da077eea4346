//! The distributed wiring of the learner's loop ([`crate::driver`], the same loop as the
//! in-process wiring `mscv_cluster::local`), with the actors, replay and the model trainer in
//! other processes.
//!
//! One iteration v (Algorithm 1, one pass of the outer loop):
//! 1. policy v is published on this process's `PolicyService`; actors switch to it and their
//!    segments of version v flow into replay;
//! 2. `GetBatch(v, batch_steps)` from replay: it blocks until replay holds that many unused steps
//!    of version v (or answers UNAVAILABLE after `cluster.batch_poll_ms`, and the learner asks
//!    again, with backoff when replay is not reachable);
//! 3. MSCV only: the newest model snapshot is awaited until one has
//!    `policy_version_trained_against == v`, `batch_steps_in_replay >= batch_steps` and
//!    `updates_since_batch >= min_model_updates`, i.e. the model trainer has done n model and
//!    value updates, on data sampled after batch v was in replay (Algorithm 1's "for n
//!    iterations" after adding the batch), or, with `model_trainer.until_converged`, one that
//!    says `converged` past that config's floor; a snapshot that has not seen batch v is not
//!    used for it. TRPO needs no model trainer: it fits its value function on the batch, on-policy,
//!    after the update, exactly as the in-process trainer;
//! 4. the update; the whole loop runs on a blocking thread, never on the async runtime, and
//!    blocks on the runtime for its waits;
//! 5. policy v + 1 is published; then evaluation, the metrics row, the checkpoint (module
//!    `iteration` again) and the progress bar.
//!
//! On `--resume` the learner continues from the checkpoint's iteration. Versions only grow and
//! followers skip the ones they have seen, so each version is recorded in the run directory
//! before it is published, and a learner killed between checkpoints (it published versions the
//! checkpoint does not hold) comes back with the checkpoint's policy under the version after
//! the newest it had published ([`RunCore::skip_published_versions`]): actors and the model
//! trainer that outlived it switch to that policy without a restart, and replay's segments of
//! the lost versions are never taken for a batch.

use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use mscv_algo::{Algo, ModelSnapshot, PolicySnapshot, ValueSnapshot};
use mscv_proto::client::{self, ModelClient, ReplayClient};
use mscv_proto::v1;
use mscv_runtime::backoff::{Backoff, BackoffConfig, status_chain};
use mscv_runtime::follow::{self, Follow};
use mscv_types::Batch;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;
use tokio_util::task::AbortOnDropHandle;
use tonic::transport::Channel;
use tonic::{Code, Request};
use tracing::{debug, error, info, warn};

use crate::checkpoint::RunDirMode;
use crate::config::TrainConfig;
use crate::driver::{BatchIn, Display, Wiring};
use crate::error::Error;
use crate::iteration::{FitReport, ModelInputs, RunCore};
use crate::report::RunReport;
use crate::service::{self, PolicyState, Progress};

/// How often a wait logs that it is still waiting.
const WAIT_LOG_EVERY: Duration = Duration::from_secs(10);
/// Reconnect backoff towards replay and the model trainer.
/// Retries of replay and the model trainer, both local peers the loop waits on.
const RETRY: BackoffConfig = BackoffConfig {
    initial_ms: 100,
    max_ms: 2000,
};

/// How a run starts.
#[derive(Debug, Default)]
pub struct Launch {
    /// Fresh, resume from the newest usable checkpoint (a fresh start when there is none), or
    /// restart with the previous run moved aside.
    pub mode: RunDirMode,
    /// Show a progress bar (else a log line per iteration).
    pub progress: bool,
    /// The supervisor's view of its children, for the progress bar.
    pub cluster: Option<Arc<ClusterHealth>>,
    /// Keep serving the policy after training, until told to stop.
    pub linger: Option<Linger>,
}

/// A handshake at the end of a run: training is over (final checkpoint and report written),
/// but the policy service keeps answering until `release`, so that the processes that follow
/// it can be stopped first instead of losing their learner.
#[derive(Debug)]
pub struct Linger {
    /// Fired once training is over.
    pub finished: tokio::sync::oneshot::Sender<()>,
    /// Stops the service when fired or dropped.
    pub release: tokio::sync::oneshot::Receiver<()>,
}

pub use crate::driver::ClusterHealth;

async fn blocking<T: Send + 'static>(
    what: &'static str,
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T, Error> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| Error::Internal(format!("{what}: {e}")))
}

/// A channel that connects on first use and reconnects after a failure, so that the learner
/// may start before the services it calls.
fn lazy_channel(addr: &str) -> Result<Channel, Error> {
    Ok(client::connect_lazy(addr, Duration::from_secs(5))?)
}

/// Codes after which asking again may succeed: replay not ready, not reachable, restarting.
fn retryable(code: Code) -> bool {
    matches!(
        code,
        Code::Unavailable
            | Code::DeadlineExceeded
            | Code::Cancelled
            | Code::Aborted
            | Code::Unknown
            | Code::ResourceExhausted
    )
}

/// A model trainer's snapshot, decoded once and checked ([`ModelInputs::check`]).
#[derive(Debug)]
struct AcceptedModel {
    /// As received: sent back by `RollBack` when this snapshot was the last healthy one.
    raw: v1::ModelSnapshot,
    version: u64,
    /// The model trainer's incarnation: its versions compare only within one.
    incarnation: u64,
    policy_version_trained_against: u64,
    updates_since_batch: u64,
    batch_steps_in_replay: u64,
    converged: bool,
    model: ModelSnapshot,
    value: ValueSnapshot,
    fit: FitReport,
}

/// Decodes and checks the model trainer's snapshot: the one way in for a model.
fn accept_model(m: &v1::ModelSnapshot, dims: (usize, usize)) -> Result<AcceptedModel, Error> {
    let unusable = |reason: String| Error::Unusable {
        service: "model trainer",
        what: "model snapshot",
        reason: format!("version {}: {reason}", m.version),
    };
    if (m.obs_dim as usize, m.act_dim as usize) != dims {
        return Err(unusable(format!(
            "obs {}/act {}, this run has {}/{}",
            m.obs_dim, m.act_dim, dims.0, dims.1
        )));
    }
    let model = ModelSnapshot::from_bytes(&m.model).map_err(|e| unusable(e.to_string()))?;
    let value = (!m.value.is_empty())
        .then(|| ValueSnapshot::from_bytes(&m.value))
        .transpose()
        .map_err(|e| unusable(e.to_string()))?;
    ModelInputs::check(&model, value.as_ref(), dims).map_err(&unusable)?;
    let value = value.ok_or_else(|| unusable("no value function".into()))?;
    Ok(AcceptedModel {
        raw: m.clone(),
        version: m.version,
        incarnation: m.incarnation,
        policy_version_trained_against: m.policy_version_trained_against,
        updates_since_batch: m.updates_since_batch,
        batch_steps_in_replay: m.batch_steps_in_replay,
        converged: m.converged,
        model,
        value,
        fit: FitReport {
            updates_since_batch: m.updates_since_batch,
            model_loss: m.model_loss.unwrap_or(f64::NAN),
            value_loss: m.value_loss.unwrap_or(f64::NAN),
            value_ess_fraction: m.value_ess_fraction.unwrap_or(f64::NAN),
        },
    })
}

/// Keeps the bar's clock and the cluster's state current between iterations.
fn ticker(display: &Display) -> Option<AbortOnDropHandle<()>> {
    let bar = display.bar()?;
    bar.enable_steady_tick(Duration::from_secs(1));
    let display = display.clone();
    Some(AbortOnDropHandle::new(tokio::spawn(async move {
        loop {
            tokio::time::sleep(Duration::from_secs(1)).await;
            display.refresh();
        }
    })))
}

/// Asks replay for the batch of version `v` until it has one; `None` when stopped.
async fn next_batch(
    replay: &mut ReplayClient,
    cfg: &TrainConfig,
    v: u64,
    stop: &CancellationToken,
) -> Result<Option<Batch>, Error> {
    let poll = cfg.cluster.batch_poll_ms;
    let stall = cfg.cluster.stall_timeout_secs;
    let start = Instant::now();
    let mut logged = Instant::now();
    let mut backoff = Backoff::new(RETRY);
    loop {
        if stop.is_cancelled() {
            return Ok(None);
        }
        let mut request = Request::new(v1::GetBatchRequest {
            policy_version: v,
            steps: cfg.batch_steps as u32,
            timeout_ms: Some(poll as u32),
        });
        // the deadline only bounds a replay that does not answer at all
        request.set_timeout(Duration::from_millis(poll) + Duration::from_secs(10));
        let asked = Instant::now();
        let result = tokio::select! {
            r = replay.get_batch(request) => r,
            () = stop.cancelled() => return Ok(None),
        };
        let status = match result {
            Ok(response) => {
                let batch =
                    Batch::try_from(response.into_inner()).map_err(|e| Error::Unusable {
                        service: "replay",
                        what: "batch",
                        reason: e.to_string(),
                    })?;
                if batch.policy_version != v || batch.len() != cfg.batch_steps {
                    return Err(Error::Unusable {
                        service: "replay",
                        what: "batch",
                        reason: format!(
                            "{} steps of version {}, asked for {} of version {v}",
                            batch.len(),
                            batch.policy_version,
                            cfg.batch_steps
                        ),
                    });
                }
                return Ok(Some(batch));
            }
            Err(status) if retryable(status.code()) => status,
            Err(status) => {
                return Err(Error::Refused {
                    service: "replay",
                    call: "GetBatch",
                    status,
                });
            }
        };
        if logged.elapsed() >= WAIT_LOG_EVERY {
            info!(
                version = v,
                waited_s = start.elapsed().as_secs(),
                replay = %status_chain(&status),
                "waiting for batch"
            );
            logged = Instant::now();
        }
        if stall > 0 && start.elapsed() >= Duration::from_secs(stall) {
            return Err(Error::Stalled {
                what: "batch",
                secs: stall,
                detail: status.message().to_string(),
            });
        }
        // a quick failure is an unreachable replay; a slow one was replay's own wait
        if asked.elapsed() < Duration::from_millis(200) {
            tokio::select! {
                () = tokio::time::sleep(backoff.next_delay()) => {}
                () = stop.cancelled() => return Ok(None),
            }
        } else {
            backoff.reset();
        }
    }
}

type NewestModel = watch::Receiver<Option<Arc<AcceptedModel>>>;

/// Follows the model trainer's `WatchModel` stream into `tx`, reconnecting for as long as the
/// run lasts (the model trainer may start later, or restart).
///
/// Each snapshot is decoded and checked once, here ([`accept_model`]); one that fails is
/// skipped with a warning and the previous one stays current, so a bad publication never
/// reaches an update.
async fn watch_models(
    client: ModelClient,
    dims: (usize, usize),
    tx: watch::Sender<Option<Arc<AcceptedModel>>>,
    state: Arc<PolicyState>,
) {
    let mut how = Follow::new("model", "the model trainer", RETRY);
    how.log_every = WAIT_LOG_EVERY;
    let followed = follow::follow(
        &how,
        None,
        |have| {
            let mut client = client.clone();
            async move {
                client
                    .watch_model(v1::WatchModelRequest { have_version: have })
                    .await
                    .map(|r| r.into_inner())
                    .map_err(|s| status_chain(&s))
            }
        },
        |m: v1::ModelSnapshot| {
            let (tx, state) = (&tx, &state);
            async move {
                debug!(
                    version = m.version,
                    policy_version = m.policy_version_trained_against,
                    updates_since_batch = m.updates_since_batch,
                    "model snapshot"
                );
                let version = m.version;
                let checked = tokio::task::spawn_blocking(move || accept_model(&m, dims)).await;
                match checked {
                    Ok(Ok(accepted)) => {
                        tx.send_replace(Some(Arc::new(accepted)));
                    }
                    Ok(Err(e)) => {
                        state.count_refused_model();
                        warn!(
                            version,
                            error = %e,
                            "unusable model snapshot skipped; the previous one stays"
                        )
                    }
                    Err(e) => warn!(version, error = %e, "model check failed"),
                }
                Ok::<(), std::convert::Infallible>(())
            }
        },
    )
    .await;
    // no stop and an infallible handler: it returns only if aborted
    let Ok(()) = followed;
}

/// The newest model version refused (against a batch, or replaced by a rollback), of one
/// model-trainer incarnation: a trainer that lost its checkpoints numbers from 1 again, and
/// its versions are new whatever their number.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Refused {
    incarnation: u64,
    version: u64,
}

impl Refused {
    fn of(m: &AcceptedModel) -> Self {
        Refused {
            incarnation: m.incarnation,
            version: m.version,
        }
    }

    /// Whether `m` is this version or an older one of the same incarnation.
    fn covers(&self, m: &AcceptedModel) -> bool {
        m.incarnation == self.incarnation && m.version <= self.version
    }
}

/// Waits for a model snapshot trained for batch `v`; `None` when stopped.
async fn model_for(
    models: &mut NewestModel,
    cfg: &TrainConfig,
    v: u64,
    refused: Option<Refused>,
    stop: &CancellationToken,
    state: &PolicyState,
) -> Result<Option<Arc<AcceptedModel>>, Error> {
    let min_updates = cfg.min_model_updates();
    // a budget that follows the need: the trainer's word that the model stopped improving on
    // the batch, past this learner's own floor
    let floor = cfg.model_trainer.until_converged.map(|c| c.min_updates);
    let stall = cfg.cluster.stall_timeout_secs;
    let start = Instant::now();
    loop {
        if stop.is_cancelled() {
            return Ok(None);
        }
        let newest = models.borrow_and_update().clone();
        let batch = cfg.batch_steps as u64;
        if let Some(m) = &newest
            && m.policy_version_trained_against == v
            && m.batch_steps_in_replay >= batch
            && (m.updates_since_batch >= min_updates
                || floor.is_some_and(|f| m.converged && m.updates_since_batch >= f))
            && refused.is_none_or(|r| !r.covers(m))
        {
            return Ok(Some(m.clone()));
        }
        let seen = match &newest {
            None => "no snapshot yet (pretraining, or not reachable)".to_string(),
            Some(m) if refused.is_some_and(|r| r.covers(m)) => format!(
                "newest is version {}, refused against the batch or replaced by a rollback; waiting for a newer one",
                m.version
            ),
            Some(m) if m.policy_version_trained_against == v && m.batch_steps_in_replay < batch => {
                format!(
                    "newest is version {} for policy {v}, counted from {} of its steps in replay, \
                     fewer than this learner's batch of {batch} (a model trainer with another \
                     batch_steps counts too early; give both the same)",
                    m.version, m.batch_steps_in_replay
                )
            }
            Some(m) => format!(
                "newest is version {} for policy {} after {} updates",
                m.version, m.policy_version_trained_against, m.updates_since_batch
            ),
        };
        state.set_waiting(format!(
            "a model snapshot for policy {v} after {min_updates} updates; {seen}"
        ));
        tokio::select! {
            changed = models.changed() => {
                if changed.is_err() {
                    return Err(Error::Internal("model watcher ended".into()));
                }
            }
            () = stop.cancelled() => return Ok(None),
            () = tokio::time::sleep(WAIT_LOG_EVERY) => {
                if newest.as_ref().is_some_and(|m| m.policy_version_trained_against > v) {
                    warn!(version = v, %seen, "the model trainer follows a newer policy than this learner's; restart it");
                } else {
                    info!(version = v, min_updates, waited_s = start.elapsed().as_secs(), %seen, "waiting for model");
                }
                if stall > 0 && start.elapsed() >= Duration::from_secs(stall) {
                    return Err(Error::Stalled { what: "model snapshot", secs: stall, detail: seen });
                }
            }
        }
    }
}

/// The distributed [`Wiring`]: batches from replay, model snapshots from the model trainer's
/// stream, policies out through this process's `PolicyService`. Its methods run on the loop's
/// blocking thread and block on the runtime for their waits.
struct Remote {
    handle: tokio::runtime::Handle,
    cfg: TrainConfig,
    replay: ReplayClient,
    models: NewestModel,
    state: Arc<PolicyState>,
    stop: CancellationToken,
    env_steps: u64,
    /// The snapshot last handed to the loop, and the newest one it refused: only a newer
    /// snapshot than that is used.
    handed: Option<Refused>,
    refused: Option<Refused>,
    /// The model trainer's `RollBack`, for MSCV.
    trainer: Option<ModelClient>,
    /// The snapshot handed to the loop for the current iteration, and the one of the last
    /// iteration that was healthy: what the model trainer is rolled back to.
    used: Option<Arc<AcceptedModel>>,
    good: Option<Arc<AcceptedModel>>,
}

impl Remote {
    /// Sends the last healthy snapshot back to the model trainer to train on from; the
    /// version it was published under. Only snapshots from then on are used.
    fn roll_back(&mut self, why: &str) -> Result<Option<(u64, u64)>, String> {
        let (Some(trainer), Some(good)) = (&self.trainer, &self.good) else {
            return Ok(None);
        };
        let mut trainer = trainer.clone();
        let request = v1::RollBackRequest {
            snapshot: Some(good.raw.clone()),
            reason: why.to_string(),
        };
        let answer = self.handle.block_on(async move {
            let mut request = Request::new(request);
            request.set_timeout(Duration::from_secs(60));
            trainer.roll_back(request).await
        });
        match answer {
            Ok(r) => {
                let version = r.into_inner().version;
                // the rollback's own publication is the first one used
                let below = Refused {
                    incarnation: good.incarnation,
                    version: version.saturating_sub(1),
                };
                self.refused = match self.refused {
                    Some(r) if r.incarnation == below.incarnation && r.version > below.version => {
                        Some(r)
                    }
                    _ => Some(below),
                };
                Ok(Some((good.version, version)))
            }
            Err(status) => Err(status_chain(&status)),
        }
    }
}

impl Wiring for Remote {
    type Error = Error;

    fn batch(
        &mut self,
        _: &mut RunCore,
        policy: &PolicySnapshot,
    ) -> Result<Option<BatchIn>, Error> {
        let v = policy.version;
        self.state.set_waiting(format!(
            "a batch of {} steps of policy {v} from replay",
            self.cfg.batch_steps
        ));
        let batch = self
            .handle
            .block_on(next_batch(&mut self.replay, &self.cfg, v, &self.stop))?;
        Ok(batch.map(|batch| BatchIn {
            batch,
            replay_s: 0.0,
            model_s: 0.0,
        }))
    }

    fn model(
        &mut self,
        _: &mut RunCore,
        policy: &PolicySnapshot,
    ) -> Result<Option<ModelInputs>, Error> {
        let v = policy.version;
        let m = self.handle.block_on(model_for(
            &mut self.models,
            &self.cfg,
            v,
            self.refused,
            &self.stop,
            &self.state,
        ))?;
        self.state.set_waiting("");
        let Some(m) = m else { return Ok(None) };
        self.handed = Some(Refused::of(&m));
        self.used = Some(m.clone());
        debug!(
            version = v,
            model = m.version,
            updates = m.updates_since_batch,
            "updating"
        );
        ModelInputs::build(&m.model, &m.value, m.fit).map(Some)
    }

    fn health(&mut self, core: &mut RunCore, collapse: Option<&str>) -> Result<(), Error> {
        self.state.set_checkpoints(core.checkpoint_health());
        let Some(why) = collapse else {
            if let Some(used) = self.used.take() {
                self.good = Some(used);
            }
            self.state.set_health("");
            return Ok(());
        };
        // the model trainer is another process with its own checkpoints: it is sent the last
        // healthy snapshot to train on from, and what it publishes next is judged again
        let said = match self.roll_back(why) {
            Ok(Some((good, published))) => {
                warn!(
                    iteration = core.state.iteration,
                    good,
                    published,
                    "{why}: the model trainer was rolled back to the networks of model version \
                     {good}, published again as version {published}"
                );
                format!(
                    "{why}; the model trainer was rolled back to model version {good}'s networks (now version {published})"
                )
            }
            Ok(None) => {
                warn!("{why}; no healthy iteration yet to roll the model trainer back to");
                format!("{why}; no healthy iteration yet to roll back to")
            }
            Err(e) => {
                error!(error = %e, "{why}; the model trainer could not be rolled back");
                format!("{why}; rolling the model trainer back failed: {e}")
            }
        };
        self.used = None;
        self.state.set_health(said);
        Ok(())
    }

    fn refuse_model(&mut self, why: String) -> Result<(), Error> {
        self.state.count_refused_model();
        warn!(
            version = self.handed.map(|h| h.version),
            reason = %why,
            "model snapshot refused against the batch; waiting for a newer one"
        );
        self.refused = self.handed;
        Ok(())
    }

    fn publish(
        &mut self,
        core: &RunCore,
        snapshot: &PolicySnapshot,
        batch: &Batch,
    ) -> Result<(), Error> {
        self.state.set_waiting("");
        if let Err(e) = core.record_published(snapshot.version) {
            // publishing anyway keeps the run going; the record is behind only until a later
            // one is written, and matters only to a resume in between
            metrics::counter!("mscv_run_dir_write_failures_total", "file" => "published")
                .increment(1);
            warn!(
                version = snapshot.version,
                error = %e,
                "cannot record the published version (a resume before the next record would \
                 reuse it); publishing anyway"
            );
        }
        match self.state.publish(snapshot) {
            Ok(_) => {}
            // someone published over PublishPolicy meanwhile: this learner's versions
            // would no longer name one policy each
            Err(Error::Wire(
                mscv_proto::Error::VersionExists { version, .. }
                | mscv_proto::Error::Stale {
                    newest: version, ..
                },
            )) => {
                return Err(Error::Superseded {
                    version,
                    ours: snapshot.version,
                });
            }
            Err(e) => return Err(e),
        }
        // Status agrees with the version it reports
        self.env_steps += batch.len() as u64;
        self.state.set_progress(Progress {
            // the iteration this publication ends (recorded right after); the version may be
            // ahead of it after a resume that skipped versions
            iteration: core.state.iteration + 1,
            env_steps: self.env_steps,
            recent_return: batch.mean_episode_return(),
            recent_episodes: batch.episode_returns.len() as u32,
        });
        Ok(())
    }
}

/// Trains until `cfg.iterations`, the target return, `shutdown`, or an error, serving the
/// policy on `listener` meanwhile. Ends with a final checkpoint, `summary.json` and
/// `learning_curve.png` (also after an error, when the state is still consistent), then stops
/// the service, which ends every watch stream.
pub async fn run(
    cfg: TrainConfig,
    launch: Launch,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<RunReport, Error> {
    let mut core = {
        let cfg = cfg.clone();
        blocking("opening the run", move || {
            let (mut core, _) = RunCore::open(cfg, launch.mode, |_| Ok(()))?;
            core.skip_published_versions()?;
            // the policy served from the start leaves the learner too
            core.record_published(core.learner.version())?;
            Ok::<_, Error>(core)
        })
        .await??
    };
    let incarnation = core.incarnation()?;
    let credentials = cfg.cluster.credentials()?;
    let token = credentials.bearer();
    let auth = cfg.cluster.auth()?;
    let state = PolicyState::new(
        &cfg.env,
        core.algo.name(),
        &core.learner.snapshot()?,
        cfg.cluster.retain_versions,
    )?;
    state.set_incarnation(incarnation);
    state.set_act_limits(service::ActLimits::new(
        cfg.cluster.act_concurrency,
        cfg.cluster.act_queue,
    ));
    state.set_progress(Progress {
        iteration: core.state.iteration,
        env_steps: core.state.env_steps,
        ..Progress::default()
    });
    let addr = listener
        .local_addr()
        .map_err(Error::io("policy listener"))?;
    let (server_stop, server_stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(service::serve(state.clone(), auth, listener, async move {
        let _ = server_stopped.await;
    }));
    info!(
        addr = %addr,
        version = state.version(),
        env = %cfg.env,
        algo = %core.algo.name(),
        replay = %cfg.cluster.replay_addr(),
        "policy service listening"
    );

    let stop = CancellationToken::new();
    let _progress = (cfg.cluster.progress_timeout_secs > 0).then(|| {
        AbortOnDropHandle::new(tokio::spawn(service::watch_progress(
            state.clone(),
            Duration::from_secs(cfg.cluster.progress_timeout_secs),
            stop.child_token(),
        )))
    });
    let _signal = {
        let stop = stop.clone();
        AbortOnDropHandle::new(tokio::spawn(async move {
            shutdown.await;
            info!("stopping at the next iteration boundary");
            stop.cancel();
        }))
    };
    let replay = client::replay_client(lazy_channel(&cfg.cluster.replay_addr())?, token.clone());
    let (models_tx, models) = watch::channel(None);
    let trainer = (core.algo == Algo::Mscv)
        .then(|| lazy_channel(&cfg.cluster.model_addr()))
        .transpose()?
        .map(|channel| client::model_client(channel, token));
    let _watcher = trainer.clone().map(|model| {
        let dims = (core.env.obs_dim(), core.env.act_dim());
        AbortOnDropHandle::new(tokio::spawn(watch_models(
            model,
            dims,
            models_tx,
            state.clone(),
        )))
    });

    let display = Display::new(
        launch.progress,
        cfg.iterations as u64,
        core.state.iteration,
        launch.cluster.clone(),
    );
    let ticker = ticker(&display);
    let mut wiring = Remote {
        handle: tokio::runtime::Handle::current(),
        cfg: cfg.clone(),
        replay,
        models,
        state: state.clone(),
        stop: stop.clone(),
        env_steps: core.state.env_steps,
        handed: None,
        refused: None,
        trainer,
        used: None,
        good: None,
    };
    state.set_training(true);
    let (finished, outcome) = {
        let display = display.clone();
        blocking("training", move || {
            let outcome = crate::driver::drive(&mut core, &mut wiring, &display, &stop);
            // from here on this learner only serves: external publishers may take over
            wiring.state.set_training(false);
            wiring.state.set_waiting("");
            if let Err(e) = &outcome {
                error!(error = %e, "training stopped");
            }
            let finished = core.finish();
            (finished, outcome)
        })
        .await?
    };
    drop(ticker);
    display.finish();
    if let Some(linger) = launch.linger {
        let _ = linger.finished.send(());
        let _ = linger.release.await;
    }
    let _ = server_stop.send(());
    match server.await {
        Ok(Ok(())) => {}
        Ok(Err(e)) => warn!(error = %e, "policy service ended with an error"),
        Err(e) => warn!(error = %e, "policy service task failed"),
    }
    outcome?;
    finished
}
