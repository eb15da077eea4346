//! The model trainer: fits MSCV's residual multi-step dynamics model and the importance-weighted
//! off-policy value function continuously from replay (ALGORITHM.md, "Model training" and
//! "Value function"), and serves their snapshots to the learner over `ModelService`.
//!
//! # Layout
//! - [`run`]: the process, given its config, a bound listener and a shutdown future.
//! - [`config`]: [`Config`], every setting with its default, and [`Args`], the flags that
//!   override a TOML file.
//! - [`fit`]: [`fit::Fit`], Algorithm 1's inner loop (pretraining, model and value updates, the
//!   update gate), shared with the in-process wiring.
//! - `trainer` (private): the training thread: feeds [`fit::Fit`] prefetched samples, publishes,
//!   checkpoints, logs progress.
//! - `sources` (private): the async side that feeds it: the learner's policy stream, replay
//!   readiness, and prefetching of sampled batches, all with reconnects and backoff.
//! - [`service`]: [`service::SnapshotStore`] and the `ModelService` implementation (WatchModel,
//!   GetModel, PublishModel, RollBack).
//! - [`checkpoint`]: the checkpoint directory, written atomically, resumed from at start.
//! - [`Error`]: the crate's one error type.
//!
//! Data flow: learner --WatchPolicy--> `sources` --watch--> trainer thread;
//! replay --SampleWindows / SampleTransitions--> `sources` --bounded channels--> trainer thread
//! --> [`service::SnapshotStore`] --WatchModel / GetModel--> learner.

pub mod checkpoint;
pub mod config;
mod error;
pub mod fit;
pub mod service;
mod sources;
mod trainer;

use std::future::Future;
use std::sync::Arc;

use mscv_proto::server::{self, Services};
use tokio::net::TcpListener;
use tokio::sync::{mpsc, oneshot, watch};
use tokio::task::JoinSet;
use tokio_util::sync::CancellationToken;
use tracing::{error, info, warn};

pub use config::{Args, Config};
pub use error::Error;

use service::{ModelServer, SnapshotStore};
use sources::{Expected, Kind, Seeds};

fn joined(r: Result<Result<(), Error>, tokio::task::JoinError>) -> Result<(), Error> {
    r.unwrap_or(Err(Error::Panicked { what: "a task" }))
}

/// Runs the model trainer until `shutdown` resolves or a fatal error: serves `ModelService` on
/// `listener`, follows the learner's policies, trains from replay, publishes snapshots, and
/// checkpoints. On shutdown it stops training, writes a final checkpoint, ends the watch streams
/// and returns once the server has drained.
///
/// Waiting for the learner or for replay (unreachable, or not enough data yet) is not an error:
/// it retries with backoff. Fatal: a bad config, a checkpoint that does not decode, policies or
/// replay data of other dimensions (or another task) than configured, and failed steps other
/// than refused non-finite ones.
pub async fn run(
    config: Config,
    listener: TcpListener,
    shutdown: impl Future<Output = ()>,
) -> Result<(), Error> {
    config.validate()?;
    let (obs_dim, act_dim) = config.dims()?;
    info!(
        config = %config.to_log_string(),
        token = config.token.is_some() || config.access.token_file.is_some(),
        "model trainer starting"
    );
    let credentials = config.credentials()?;
    // the trainer's own credential on replay's sampling; reads of the learner's policy with
    // the read token where the learner has one
    let token = credentials.bearer();
    let read_token = credentials.read_bearer();
    let auth = config.auth()?;
    let stop = CancellationToken::new();
    // dropping `run`'s future stops its tasks and the training thread too
    let _stop_on_drop = stop.clone().drop_guard();
    let config = Arc::new(config);

    let built = {
        let c = config.clone();
        tokio::task::spawn_blocking(move || trainer::build(&c))
            .await
            .map_err(|_| Error::Panicked { what: "loading" })??
    };
    let store = Arc::new(
        SnapshotStore::new(
            obs_dim,
            act_dim,
            config.retain_snapshots,
            built.published_version,
        )
        .of_incarnation(built.incarnation)
        .requiring_value(config.train_value)
        .judging_with(config.algorithm.gamma),
    );
    let trainer = trainer::Trainer::new(&config, built, store.clone())?;
    let expected = Expected {
        env: config.env.clone(),
        obs_dim,
        act_dim,
    };

    let mut tasks: JoinSet<Result<(), Error>> = JoinSet::new();
    let (rollbacks_tx, rollbacks_rx) = mpsc::channel(1);
    // NOT_SERVING until there is a model to serve (after pretraining, or one resumed)
    let mut first = store.subscribe();
    let services = Services::new()
        .auth(auth)
        .add_service(server::model_service(
            ModelServer::new(store.clone(), stop.clone()).rolling_back_to(rollbacks_tx),
        ))
        .ready_after(async move {
            let _ = first.wait_for(|s| s.is_some()).await;
        });
    let server_stop = stop.clone();
    tasks.spawn(async move {
        server::serve(services, listener, server_stop.cancelled_owned())
            .await
            .map_err(Error::from)
    });

    let (policy_tx, policy_rx) = watch::channel(None);
    let (batches_tx, batches_rx) = watch::channel(None);
    tasks.spawn(sources::watch_policies(
        config.learner.clone(),
        read_token,
        expected.clone(),
        policy_tx,
        stop.clone(),
    ));

    let (holdouts_tx, holdouts_rx) = mpsc::channel(1);
    let (windows_tx, windows_rx) = mpsc::channel(config.prefetch);
    let (transitions_tx, transitions_rx) = mpsc::channel(config.prefetch);
    {
        let c = config.clone();
        let s = stop.clone();
        let policies = policy_rx.clone();
        let batches = batches_rx.clone();
        tasks.spawn(async move {
            let Some(mut client) = sources::replay_client(&c.replay, &token, &s).await else {
                return Ok(());
            };
            if !sources::wait_for_replay(&mut client, c.min_replay_steps, &s).await {
                return Ok(());
            }
            let model = &c.algorithm.model;
            let mut fetchers = JoinSet::new();
            fetchers.spawn(sources::watch_batches(
                client.clone(),
                c.batch_steps,
                policies,
                batches_tx,
                s.clone(),
            ));
            if let Some(need) = &c.until_converged {
                fetchers.spawn(sources::holdouts(
                    client.clone(),
                    (need.holdout_windows as u32, model.window as u32),
                    Seeds::new(c.seed, 3),
                    expected.clone(),
                    batches.clone(),
                    holdouts_tx,
                    s.clone(),
                ));
            }
            fetchers.spawn(sources::prefetch(
                client.clone(),
                Kind::Windows {
                    count: model.minibatch as u32,
                    k: model.window as u32,
                },
                Seeds::new(c.seed, 1),
                expected.clone(),
                batches.clone(),
                windows_tx,
                s.clone(),
            ));
            if c.train_value {
                fetchers.spawn(sources::prefetch(
                    client,
                    // one call for all of an update's value minibatches
                    Kind::Transitions {
                        count: (c.algorithm.value.minibatch * c.value_steps_per_model_step as usize)
                            as u32,
                    },
                    Seeds::new(c.seed, 2),
                    expected,
                    batches,
                    transitions_tx,
                    s,
                ));
            }
            while let Some(r) = fetchers.join_next().await {
                joined(r)?;
            }
            Ok(())
        });
    }

    let inputs = trainer::Inputs {
        handle: tokio::runtime::Handle::current(),
        windows: windows_rx,
        transitions: config.train_value.then_some(transitions_rx),
        policies: policy_rx,
        batches: batches_rx,
        rollbacks: rollbacks_rx,
        holdouts: holdouts_rx,
        stop: stop.clone(),
    };
    let (done_tx, done_rx) = oneshot::channel();
    std::thread::Builder::new()
        .name("model-trainer".into())
        .spawn(move || {
            let _ = done_tx.send(trainer.run(inputs));
        })
        .map_err(|e| Error::io("training thread", e))?;
    tasks.spawn(async move {
        done_rx.await.unwrap_or(Err(Error::Panicked {
            what: "training thread",
        }))
    });

    // until shutdown, or the first failure
    let mut failure = None;
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            () = &mut shutdown => {
                info!("shutdown requested");
                break;
            }
            r = tasks.join_next() => match r {
                Some(r) => if let Err(e) = joined(r) {
                    error!(error = %e, "stopping");
                    failure = Some(e);
                    break;
                },
                None => break,
            },
        }
    }
    stop.cancel();
    while let Some(r) = tasks.join_next().await {
        if let Err(e) = joined(r) {
            if failure.is_none() {
                failure = Some(e);
            } else {
                warn!(error = %e, "also failed");
            }
        }
    }
    info!("model trainer stopped");
    failure.map_or(Ok(()), Err)
}
