//! The replay process: takes the run's segments in over shared memory (actors on this machine)
//! and gRPC `Insert` (remote actors), keeps them in a [`mscv_replay::Replay`], and serves
//! on-policy batches to the learner and windows and transitions to the model trainer.
//!
//! # Layout
//! - [`run`]: the whole process on a listener until a shutdown future resolves; `main.rs` only
//!   parses flags ([`ServiceArgs`]) and sets up tracing.
//! - [`config`]: [`ServiceConfig`], defaults, TOML, flags, validation.
//! - `state` (private): the table (replay + rate limiter) behind one mutex, and the signals
//!   waiting handlers sleep on.
//! - `ingest` (private): the shared-memory subscriber thread; holds back segments of a version
//!   not announced yet.
//! - `learner` (private): follows the learner's `WatchPolicy` stream for its versions.
//! - `service` (private): the `ReplayService` handlers.
//! - [`backoff`]: exponential backoff with jitter.
//! - [`ServiceError`]: the crate's one error type, and its one mapping to `tonic::Status`.
//!
//! The transport benchmark (iceoryx2 against gRPC `Insert` into this service) is the harness
//! crate's `transport-bench`.

pub use mscv_runtime::backoff;
pub mod config;
mod error;
mod ingest;
mod learner;
mod service;
mod state;

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use mscv_proto::server::{self, Services};
use mscv_replay::shm::SegmentSubscriber;
use mscv_replay::{RateLimiter, Replay};
use tokio::net::TcpListener;
use tracing::{info, warn};

pub use config::{ServiceArgs, ServiceConfig};
pub use error::ServiceError;
pub use service::version_steps;

use crate::service::ReplayServer;
use crate::state::{Shared, Table};

/// Runs the replay service on `listener` until `shutdown` resolves.
///
/// At start it removes the shared-memory leftovers of dead nodes (logging each) and subscribes to
/// the run's segment channel, then serves `ReplayService` (with health and reflection) while a
/// thread inserts the segments actors publish and a task follows the learner's versions.
/// Returns after the server and the ingest thread have stopped.
pub async fn run(
    config: ServiceConfig,
    listener: TcpListener,
    shutdown: impl Future<Output = ()>,
) -> Result<(), ServiceError> {
    config.validate()?;
    info!(config = ?config.redacted(), addr = ?listener.local_addr().ok(), "replay starting");
    let table = Table {
        replay: Replay::new(config.replay_config())?,
        limiter: RateLimiter::new(config.rate_limiter)?,
        samples_refused: 0,
        held_segments: 0,
        actors: Default::default(),
    };
    let shared = Arc::new(Shared::new(
        table,
        config.max_staleness,
        config.future_hold(),
        config.max_held_segments,
    ));
    let credentials = config.credentials()?;
    let auth = config.auth()?;

    let channel = config.channel_config();
    let subscriber = {
        let channel = channel.clone();
        tokio::task::spawn_blocking(move || SegmentSubscriber::new(&channel))
            .await
            .map_err(|e| ServiceError::Ingest(e.to_string()))??
    };
    let cleanup = subscriber.startup_cleanup();
    info!(
        cleaned = cleanup.cleaned.len(),
        failed = cleanup.failed.len(),
        service = %channel.service_name(),
        "shared memory of dead nodes cleaned"
    );
    let ingest = {
        let shared = shared.clone();
        std::thread::Builder::new()
            .name("replay-ingest".into())
            .spawn(move || ingest::run(subscriber, channel, shared))
            .map_err(|e| ServiceError::Ingest(e.to_string()))?
    };

    let watcher = (!config.learner_addr.is_empty()).then(|| {
        // a read: the read token when the learner closes its reads
        let token = credentials.read_bearer();
        tokio::spawn(learner::watch(
            config.learner_addr.clone(),
            token,
            config.reconnect,
            shared.clone(),
        ))
    });
    let stats = tokio::spawn(log_stats(
        shared.clone(),
        Duration::from_secs(config.stats_interval_secs),
    ));
    let exported = tokio::spawn(export_stats(shared.clone()));

    // a sampling answer is held until the client has read it: bound the calls until then
    let sampling = server::InFlight::new(
        "sampling",
        ("sampling.max_calls", "sampling.max_calls_per_client"),
        config.sampling.max_calls,
        config.sampling.max_calls_per_client,
    );
    let services = Services::new()
        .auth(auth)
        .limit_in_flight(
            &[
                "/mscv.v1.ReplayService/SampleWindows",
                "/mscv.v1.ReplayService/SampleTransitions",
            ],
            sampling,
        )
        .add_service(server::replay_service(ReplayServer::new(
            shared.clone(),
            config.sampling.max_answer_bytes,
        )));
    let closing = shared.clone();
    let served = server::serve(services, listener, async move {
        shutdown.await;
        // waiting GetBatch calls answer now instead of holding the server for its grace period
        closing.begin_close();
    })
    .await;

    shared.begin_close();
    if let Some(w) = watcher {
        w.abort();
    }
    stats.abort();
    exported.abort();
    match tokio::task::spawn_blocking(move || ingest.join()).await {
        Ok(Ok(())) => {}
        _ => warn!("segment ingest thread panicked"),
    }
    let s = shared.table().replay.stats();
    info!(
        steps = s.steps,
        segments = s.segments,
        inserted = s.inserts,
        rejected = s.total_rejects(),
        lost = s.lost_segments,
        "replay stopped"
    );
    served.map_err(ServiceError::from)
}

/// One line per interval: what replay holds and what it received, a warning when segments were
/// refused or lost since the last line.
/// The table's counters as Prometheus metrics, refreshed every second (a no-op unless the
/// process serves metrics).
async fn export_stats(shared: Arc<Shared>) {
    let mut ticks = tokio::time::interval(Duration::from_secs(1));
    loop {
        ticks.tick().await;
        let (s, refused, held, actors) = {
            let table = shared.table();
            (
                table.replay.stats(),
                table.samples_refused,
                table.held_segments,
                table.actors.clone(),
            )
        };
        for (actor, c) in &actors {
            let labels = [
                ("actor", actor.to_string()),
                ("transport", c.via.as_str().to_string()),
            ];
            metrics::counter!("mscv_replay_actor_segments_total", &labels).absolute(c.segments);
            metrics::counter!("mscv_replay_actor_steps_total", &labels).absolute(c.steps);
            for (why, n) in [("stale", c.stale), ("echo", c.echoes), ("other", c.refused)] {
                let mut labels = labels.to_vec();
                labels.push(("reason", why.to_string()));
                metrics::counter!("mscv_replay_actor_segments_refused_total", &labels).absolute(n);
            }
        }
        metrics::gauge!("mscv_replay_stored_steps").set(s.steps as f64);
        metrics::gauge!("mscv_replay_stored_segments").set(s.segments as f64);
        metrics::gauge!("mscv_replay_stored_versions").set(s.versions.len() as f64);
        metrics::gauge!("mscv_replay_latest_policy_version").set(s.latest_version as f64);
        metrics::gauge!("mscv_replay_held_segments").set(held as f64);
        metrics::counter!("mscv_replay_segments_accepted_total").absolute(s.inserts);
        metrics::counter!("mscv_replay_segments_lost_total").absolute(s.lost_segments);
        metrics::counter!("mscv_replay_batches_total").absolute(s.batches);
        metrics::counter!("mscv_replay_samples_refused_total").absolute(refused);
        for (reason, &n) in &s.rejects {
            metrics::counter!("mscv_replay_segments_rejected_total", "reason" => reason.as_str())
                .absolute(n);
        }
    }
}

async fn log_stats(shared: Arc<Shared>, every: Duration) {
    let mut ticks = tokio::time::interval(every);
    ticks.tick().await;
    let (mut rejected, mut lost) = (0, 0);
    loop {
        ticks.tick().await;
        let s = shared.table().replay.stats();
        info!(
            steps = s.steps,
            segments = s.segments,
            inserted = s.inserts,
            rejected = s.total_rejects(),
            lost = s.lost_segments,
            batches = s.batches,
            latest_version = s.latest_version,
            versions = s.versions.len(),
            "replay stats"
        );
        if s.total_rejects() > rejected || s.lost_segments > lost {
            let by_reason: Vec<String> = s
                .rejects
                .iter()
                .filter(|(_, n)| **n > 0)
                .map(|(r, n)| format!("{r}={n}"))
                .collect();
            warn!(
                new_rejects = s.total_rejects() - rejected,
                new_lost = s.lost_segments - lost,
                by_reason = %by_reason.join(","),
                "segments refused or lost"
            );
        }
        rejected = s.total_rejects();
        lost = s.lost_segments;
    }
}
