//! The actor process: wait for the learner's first policy, then step the environments on a
//! blocking thread, switching policy between steps as new versions arrive, and deliver every
//! closed segment to replay.

use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use mscv_algo::policy::PolicyInference;
use mscv_envs::EnvBuilder;
use mscv_types::Segment;
use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;
use tracing::{debug, error, info, warn};

use crate::config::{ActorConfig, Transport};
use crate::delivery::{self, Delivery, InsertReport, InsertSettings, ShmSink, Sink, Stop};
use crate::worker::RolloutWorker;
use crate::{ActorError, policy_watch};

/// Waits for the task if there is one, forever if not.
async fn join_some<T>(task: &mut Option<JoinHandle<T>>) -> Result<T, tokio::task::JoinError> {
    match task {
        Some(t) => t.await,
        None => std::future::pending().await,
    }
}

fn joined<T>(r: Result<T, tokio::task::JoinError>) -> Result<T, ActorError> {
    r.map_err(|e| ActorError::Panicked(e.to_string()))
}

/// Runs the actor until `shutdown` resolves or `max_steps` are done, then flushes the open
/// segments, delivers them and returns.
///
/// Never fails because the learner or replay is not up: it waits for them, retrying with
/// backoff. Fails on a bad config, an environment that cannot be built, a token replay refuses,
/// a policy that acts non-finite, or a shared-memory peer of another build.
pub async fn run(
    config: ActorConfig,
    shutdown: impl Future<Output = ()>,
) -> Result<(), ActorError> {
    config.validate()?;
    info!(config = ?config.redacted(), "actor starting");
    let credentials = config.credentials()?;
    let token = credentials.bearer();

    // the model loads and the stepping pool starts before anything waits, so that a broken
    // install fails at once rather than when the learner comes up
    let worker = {
        let c = config.clone();
        joined(
            tokio::task::spawn_blocking(move || {
                RolloutWorker::new(
                    &EnvBuilder::new(c.env),
                    c.num_envs,
                    c.threads,
                    c.seed,
                    c.actor_id,
                    c.segment_len,
                )
            })
            .await,
        )??
    };

    let (policy_tx, mut policy_rx) = watch::channel(None);
    // the insert side asks the watcher to re-dial when replay refuses segments as stale
    let redial = Arc::new(tokio::sync::Notify::new());
    // aborted on every return path, so that none leaves the watcher running
    let _watcher = tokio_util::task::AbortOnDropHandle::new(tokio::spawn(policy_watch::watch(
        config.learner_addr.clone(),
        credentials.read_bearer(),
        config.reconnect,
        config.env,
        policy_tx,
        redial.clone(),
    )));

    let mut shutdown = std::pin::pin!(shutdown);
    info!(learner = %config.learner_addr, "waiting for the first policy");
    let first: PolicyInference = tokio::select! {
        () = &mut shutdown => {
            info!("shutdown before the first policy");
            return Ok(());
        }
        p = policy_rx.wait_for(Option::is_some) => match p.ok().and_then(|p| p.clone()) {
            Some(p) => p,
            None => return Err(ActorError::Panicked("policy watcher ended".into())),
        },
    };
    info!(version = first.version(), "first policy received, acting");

    let stop = Arc::new(Stop::new(config.drain_timeout()));
    let (sink, mut inserter) = match config.transport {
        Transport::Shm => {
            let (channel, reconnect) = (config.channel_config(), config.reconnect);
            let sink = joined(
                tokio::task::spawn_blocking(move || ShmSink::new(channel, reconnect)).await,
            )??;
            (Sink::Shm(sink), None)
        }
        Transport::Grpc => {
            let (tx, rx) = mpsc::channel(config.insert_buffer);
            let settings = InsertSettings {
                addr: config.replay_addr.clone(),
                token,
                batch: config.insert_batch,
                compression: config.insert_compression,
                policy_redial: redial.clone(),
                reconnect: config.reconnect,
            };
            let task = tokio::spawn(delivery::insert_loop(settings, rx, stop.clone()));
            (Sink::Grpc(tx), Some(task))
        }
    };

    let stepping = {
        let stop = stop.clone();
        let settings = StepSettings {
            max_steps: config.max_steps,
            max_steps_per_version: config.max_steps_per_version,
            log_every: Duration::from_secs(config.log_interval_secs),
        };
        tokio::task::spawn_blocking(move || {
            step_loop(worker, first, policy_rx, sink, &stop, settings)
        })
    };
    let mut stepping = std::pin::pin!(stepping);
    let mut inserted: Option<Result<InsertReport, ActorError>> = None;
    let stepped = loop {
        tokio::select! {
            () = &mut shutdown, if !stop.requested() => {
                info!("shutting down, flushing segments");
                stop.request();
            }
            r = &mut stepping => break joined(r)?,
            r = join_some(&mut inserter), if inserted.is_none() => {
                // the insert task ends early only on an error: stop stepping into a dead queue
                inserted = Some(joined(r).and_then(|r| r));
                inserter = None;
                stop.request();
            }
        }
    };
    if let Some(task) = inserter.take() {
        inserted = Some(joined(task.await).and_then(|r| r));
    }
    let report = stepped?;
    let insert = inserted.transpose()?;
    let lost = report.lost + insert.map_or(0, |r| r.lost);
    if lost > 0 {
        error!(lost, "segments not delivered");
    }
    info!(
        steps = report.steps,
        segments = report.segments,
        episodes = report.episodes,
        policy_version = report.version,
        "actor stopped"
    );
    Ok(())
}

#[derive(Debug, Clone, Copy)]
struct StepSettings {
    max_steps: u64,
    max_steps_per_version: u64,
    log_every: Duration,
}

/// What the stepping thread did.
#[derive(Debug, Clone, Copy, Default)]
struct StepReport {
    steps: u64,
    segments: u64,
    lost: u64,
    episodes: u64,
    version: u64,
}

/// Counts for the progress line.
struct Progress {
    since: Instant,
    steps_then: u64,
    returns: f64,
    ended: u64,
}

impl Progress {
    fn new() -> Self {
        Progress {
            since: Instant::now(),
            steps_then: 0,
            returns: 0.0,
            ended: 0,
        }
    }

    fn record(&mut self, s: &Segment, report: &mut StepReport) {
        report.segments += 1;
        metrics::counter!("mscv_actor_segments_total").increment(1);
        metrics::counter!("mscv_actor_env_steps_total").increment(s.len() as u64);
        if s.header.episode_end() {
            report.episodes += 1;
            self.ended += 1;
            self.returns += s.header.episode_return;
            metrics::counter!("mscv_actor_episodes_total").increment(1);
            metrics::gauge!("mscv_actor_last_episode_return").set(s.header.episode_return);
        }
    }

    fn log(&mut self, steps: u64, report: &StepReport) {
        let secs = self.since.elapsed().as_secs_f64().max(1e-9);
        let mean_return = if self.ended > 0 {
            format!("{:.2}", self.returns / self.ended as f64)
        } else {
            "-".into()
        };
        info!(
            steps,
            steps_per_s = ((steps - self.steps_then) as f64 / secs).round() as u64,
            episodes = report.episodes,
            mean_return = %mean_return,
            policy_version = report.version,
            segments = report.segments,
            "acting"
        );
        *self = Progress {
            steps_then: steps,
            ..Progress::new()
        };
    }
}

/// Hands the segments closed by a step to the sink, in order.
fn deliver(
    closed: &mut Vec<Segment>,
    report: &mut StepReport,
    progress: &mut Progress,
    sink: &mut Sink,
    stop: &Stop,
) -> Result<(), ActorError> {
    for s in closed.drain(..) {
        progress.record(&s, report);
        if sink.deliver(s, stop)? == Delivery::Lost {
            report.lost += 1;
        }
    }
    Ok(())
}

/// How long an actor at its `max_steps_per_version` waits for the next version before it steps
/// another share of the current one: longer than an update and the model trainer's gate take
/// at the default sizes here, so that it steps on only when data was lost.
const VERSION_WAIT: Duration = Duration::from_secs(10);

/// The stepping thread: physics and policy forward passes, never on the async runtime.
fn step_loop(
    mut worker: RolloutWorker,
    mut policy: PolicyInference,
    mut updates: watch::Receiver<Option<PolicyInference>>,
    mut sink: Sink,
    stop: &Stop,
    settings: StepSettings,
) -> Result<StepReport, ActorError> {
    let mut report = StepReport {
        version: policy.version(),
        ..Default::default()
    };
    let mut progress = Progress::new();
    let mut closed: Vec<Segment> = Vec::new();
    let mut version_from = worker.total_steps();
    let handle = tokio::runtime::Handle::current();
    while !stop.requested()
        && (settings.max_steps == 0 || worker.total_steps() < settings.max_steps)
    {
        let cap = settings.max_steps_per_version;
        let mut woken = false;
        if cap > 0 && worker.total_steps() - version_from >= cap {
            // this version's share is done: deliver its open segments, then idle (the cores
            // go to the learner and the model trainer) until the next version
            worker.flush(&mut |s| closed.push(s));
            deliver(&mut closed, &mut report, &mut progress, &mut sink, stop)?;
            debug!(
                version = policy.version(),
                steps = cap,
                "version's steps done, waiting"
            );
            let waiting = Instant::now();
            while !stop.requested() && !woken {
                if waiting.elapsed() >= VERSION_WAIT {
                    // the learner still waits for this version's batch: its steps were lost
                    // (a restarted replay loses what it held), and only more of them help
                    warn!(
                        version = policy.version(),
                        waited_s = VERSION_WAIT.as_secs(),
                        "no next version yet, stepping another share of this one"
                    );
                    version_from = worker.total_steps();
                    break;
                }
                match handle.block_on(tokio::time::timeout(
                    Duration::from_millis(100),
                    updates.changed(),
                )) {
                    Ok(Ok(())) => woken = true,
                    // the watcher is gone: nothing more will come, step another share
                    Ok(Err(_)) => {
                        version_from = worker.total_steps();
                        break;
                    }
                    Err(_) => {}
                }
            }
            if stop.requested() {
                break;
            }
        }
        // between steps only: a step is acted by one version, and the segment builders cut
        // every open segment at the change
        if woken || updates.has_changed().unwrap_or(false) {
            let next = updates.borrow_and_update().clone();
            if let Some(next) = next
                && next.version() != policy.version()
            {
                info!(
                    from = policy.version(),
                    to = next.version(),
                    "switching policy"
                );
                policy = next;
                report.version = policy.version();
                metrics::gauge!("mscv_actor_policy_version").set(policy.version() as f64);
                version_from = worker.total_steps();
            }
        }
        worker.step(&mut policy, &mut |s| closed.push(s))?;
        deliver(&mut closed, &mut report, &mut progress, &mut sink, stop)?;
        if progress.since.elapsed() >= settings.log_every {
            progress.log(worker.total_steps(), &report);
        }
    }
    worker.flush(&mut |s| closed.push(s));
    deliver(&mut closed, &mut report, &mut progress, &mut sink, stop)?;
    report.steps = worker.total_steps();
    if report.lost > 0 {
        warn!(
            lost = report.lost,
            "gave up delivering segments at shutdown"
        );
    }
    // dropping the sink closes the insert queue, which ends the insert task once it is empty
    drop(sink);
    Ok(report)
}
