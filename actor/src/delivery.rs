//! Getting closed segments to replay without losing any: over shared memory from the stepping
//! thread, or through a bounded queue to a task that streams them into gRPC `Insert` calls.
//!
//! Both ways retry with backoff while replay does not take segments, and the stepping waits
//! meanwhile (a full queue blocks it), so nothing is dropped while the actor runs. Only at
//! shutdown, once [`Stop`]'s drain time is over, do undelivered segments count as lost, and they
//! are reported.

use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use mscv_proto::client::{self, BearerToken, ReplayClient};
use mscv_proto::v1::{self, InsertResponse};
use mscv_replay::ReplayError;
use mscv_replay::shm::{ChannelConfig, SegmentPublisher};
use mscv_types::Segment;
use tokio::sync::mpsc;
use tonic::{Code, Status};
use tracing::{debug, error, info, warn};

use crate::ActorError;
use crate::backoff::{Backoff, BackoffConfig, error_chain, status_chain};

/// Shutdown as the stepping thread and the delivery side see it.
#[derive(Debug)]
pub(crate) struct Stop {
    requested: AtomicBool,
    at: OnceLock<Instant>,
    drain: Duration,
}

impl Stop {
    pub fn new(drain: Duration) -> Self {
        Stop {
            requested: AtomicBool::new(false),
            at: OnceLock::new(),
            drain,
        }
    }

    pub fn request(&self) {
        let _ = self.at.set(Instant::now());
        self.requested.store(true, Ordering::Release);
    }

    pub fn requested(&self) -> bool {
        self.requested.load(Ordering::Acquire)
    }

    /// Shutdown was requested longer than the drain time ago: stop retrying.
    pub fn drain_over(&self) -> bool {
        self.at.get().is_some_and(|t| t.elapsed() >= self.drain)
    }

    /// How long a retry may still wait: `d`, or less when the drain time ends sooner.
    fn clamp(&self, d: Duration) -> Duration {
        match self.at.get() {
            Some(t) => d.min(self.drain.saturating_sub(t.elapsed())),
            None => d,
        }
    }
}

/// Whether a segment reached replay.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Delivery {
    Delivered,
    /// Given up at shutdown (or the delivery task is gone).
    Lost,
}

/// Where the stepping thread puts closed segments. One per process, so the publisher's size
/// does not matter.
#[allow(clippy::large_enum_variant)]
pub(crate) enum Sink {
    Shm(ShmSink),
    Grpc(mpsc::Sender<Segment>),
}

impl Sink {
    /// Delivers `segment`, waiting as long as replay does not take it (until the drain time at
    /// shutdown). Errors only on conditions retrying cannot fix.
    pub fn deliver(&mut self, segment: Segment, stop: &Stop) -> Result<Delivery, ActorError> {
        match self {
            Sink::Shm(s) => s.deliver(&segment, stop),
            // a full queue blocks the stepping here: backpressure instead of loss
            Sink::Grpc(tx) => Ok(match tx.blocking_send(segment) {
                Ok(()) => Delivery::Delivered,
                Err(_) => Delivery::Lost,
            }),
        }
    }
}

/// The shared-memory publisher and its retry schedule.
pub(crate) struct ShmSink {
    publisher: SegmentPublisher,
    channel: ChannelConfig,
    backoff: Backoff,
}

impl ShmSink {
    /// Opens (or creates) the run's segment service; replay need not be up.
    pub fn new(channel: ChannelConfig, reconnect: BackoffConfig) -> Result<Self, ActorError> {
        let publisher = SegmentPublisher::new(&channel)?;
        info!(service = %publisher.service_name(), subscribers = publisher.subscriber_count(), "segment publisher ready");
        Ok(ShmSink {
            publisher,
            channel,
            backoff: Backoff::new(reconnect),
        })
    }

    fn deliver(&mut self, segment: &Segment, stop: &Stop) -> Result<Delivery, ActorError> {
        loop {
            // a send to a subscriber that stopped draining waits the whole send timeout: once the
            // drain time is over, do not start another
            if stop.drain_over() {
                return Ok(Delivery::Lost);
            }
            let e = match self.publisher.send(segment) {
                Ok(()) => {
                    if self.backoff.attempt() > 0 {
                        info!("replay receiving segments again");
                    }
                    self.backoff.reset();
                    return Ok(Delivery::Delivered);
                }
                Err(e) => e,
            };
            match &e {
                // replay not up, restarting, or not draining: wait for it
                ReplayError::NoSubscriber { .. } | ReplayError::DeliveryTimeout(_) => {}
                // the channel broke; a new publisher may work (it also cleans dead peers)
                ReplayError::Transport { .. } => {
                    if let Ok(p) = SegmentPublisher::new(&self.channel) {
                        self.publisher = p;
                    }
                }
                // a segment we built is invalid, or the peer is another build: retrying cannot help
                _ => return Err(e.into()),
            }
            let delay = stop.clamp(self.backoff.next_delay());
            warn!(
                attempt = self.backoff.attempt(),
                retry_in_ms = delay.as_millis() as u64,
                error = %e,
                "replay not receiving segments, retrying"
            );
            std::thread::sleep(delay);
        }
    }
}

/// The gRPC side's settings.
#[derive(Debug, Clone)]
pub(crate) struct InsertSettings {
    pub addr: String,
    pub token: BearerToken,
    pub batch: usize,
    pub compression: client::Compression,
    pub reconnect: BackoffConfig,
    /// Notified when replay refuses segments as stale: the policy this actor follows is behind
    /// the learner's, most likely because its `WatchPolicy` stream stalled in a network outage
    /// that the insert path has already recovered from (the stream breaks only once TCP's
    /// retransmissions or the keepalive give up, seconds later).
    pub policy_redial: std::sync::Arc<tokio::sync::Notify>,
}

/// At most one re-dial of the policy stream per this long, however many stale refusals come.
const REDIAL_EVERY: Duration = Duration::from_secs(2);

/// What the insert task did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct InsertReport {
    pub accepted: u64,
    pub rejected: u64,
    pub lost: u64,
}

/// A call that has not answered in this long is given up and retried.
const INSERT_TIMEOUT: Duration = Duration::from_secs(30);

/// Streams the queued segments into `Insert` calls of up to `batch` segments, retrying a call
/// that failed with the same segments (replay drops the ones it already has as duplicates).
/// Ends when the queue is closed and empty, or at shutdown once the drain time is over.
pub(crate) async fn insert_loop(
    settings: InsertSettings,
    mut rx: mpsc::Receiver<Segment>,
    stop: std::sync::Arc<Stop>,
) -> Result<InsertReport, ActorError> {
    let mut client: Option<ReplayClient> = None;
    let mut pending: Vec<Segment> = Vec::with_capacity(settings.batch);
    let mut backoff = Backoff::new(settings.reconnect);
    let mut report = InsertReport::default();
    let mut redialed: Option<Instant> = None;
    loop {
        if pending.is_empty() {
            match rx.recv().await {
                Some(s) => pending.push(s),
                None => return Ok(report),
            }
            while pending.len() < settings.batch {
                match rx.try_recv() {
                    Ok(s) => pending.push(s),
                    Err(_) => break,
                }
            }
        }
        let retried = backoff.attempt() > 0;
        let status = match insert(&mut client, &settings, &pending).await {
            Ok(r) => {
                if retried {
                    info!(addr = %settings.addr, "replay taking segments again");
                }
                backoff.reset();
                report.accepted += r.accepted as u64;
                report.rejected += r.rejected as u64;
                let stale = log_rejections(&r, retried);
                if stale > 0 && redialed.is_none_or(|t| t.elapsed() >= REDIAL_EVERY) {
                    info!(
                        stale,
                        "replay refuses segments as stale: asking the learner for its newest policy again"
                    );
                    settings.policy_redial.notify_waiters();
                    redialed = Some(Instant::now());
                }
                pending.clear();
                continue;
            }
            Err(status) => status,
        };
        // a token replay does not know, or one that may not insert under this actor's id:
        // retrying cannot help
        if matches!(
            status.code(),
            Code::Unauthenticated | Code::PermissionDenied
        ) {
            return Err(ActorError::Unauthenticated(status.message().to_string()));
        }
        client = None;
        if stop.drain_over() {
            rx.close();
            let mut lost = pending.len() as u64;
            while rx.try_recv().is_ok() {
                lost += 1;
            }
            error!(lost, addr = %settings.addr, "replay unreachable at shutdown, segments lost");
            report.lost = lost;
            return Ok(report);
        }
        let delay = backoff.next_delay();
        warn!(
            addr = %settings.addr,
            attempt = backoff.attempt(),
            retry_in_ms = delay.as_millis() as u64,
            segments = pending.len(),
            error = %status_chain(&status),
            "insert failed, retrying"
        );
        // short naps, so that the drain time at shutdown is kept to
        let until = Instant::now() + delay;
        while Instant::now() < until && !stop.drain_over() {
            tokio::time::sleep(
                stop.clamp(until - Instant::now())
                    .min(Duration::from_millis(100)),
            )
            .await;
        }
    }
}

async fn insert(
    client: &mut Option<ReplayClient>,
    settings: &InsertSettings,
    segments: &[Segment],
) -> Result<InsertResponse, Status> {
    let c = match client {
        Some(c) => c,
        None => {
            let channel = client::connect(&settings.addr)
                .await
                .map_err(|e| Status::unavailable(error_chain(&e)))?;
            let c = client::replay_client(channel, settings.token.clone());
            client.insert(match settings.compression.encoding() {
                Some(e) => c.send_compressed(e),
                None => c,
            })
        }
    };
    let messages: Vec<v1::Segment> = segments.iter().map(v1::Segment::from).collect();
    match tokio::time::timeout(INSERT_TIMEOUT, c.insert(tokio_stream::iter(messages))).await {
        Ok(r) => r.map(|r| r.into_inner()),
        Err(_) => Err(Status::deadline_exceeded("insert did not answer")),
    }
}

/// Refusals are a bug or a misconfiguration on one side; duplicates and out-of-order segments
/// after a retried call are the expected echo of segments the failed call had already delivered;
/// stale ones are what an actor cut off from the learner made meanwhile, one line per call.
/// Returns how many were stale.
fn log_rejections(r: &InsertResponse, retried: bool) -> usize {
    use mscv_proto::v1::RejectCode;
    let mut stale = 0usize;
    for j in &r.rejections {
        let echo = matches!(j.code(), RejectCode::Duplicate | RejectCode::OutOfOrder);
        if retried && echo {
            debug!(seq = j.seq, env = j.env_index, "segment already delivered");
        } else if j.code() == RejectCode::StaleVersion {
            stale += 1;
            debug!(seq = j.seq, env = j.env_index, reason = %j.reason, "segment refused as stale");
        } else {
            warn!(
                actor = j.actor_id,
                env = j.env_index,
                seq = j.seq,
                reason = %j.reason,
                "replay refused segment"
            );
        }
    }
    if stale > 0 {
        warn!(
            stale,
            "replay refused segments as stale: acted by a policy the learner has left behind by \
             more than replay's staleness bound (a slow or cut link to the learner)"
        );
    }
    stale
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_drain_time_counts_from_the_stop_request() {
        let stop = Stop::new(Duration::from_millis(30));
        assert!(!stop.requested() && !stop.drain_over());
        assert_eq!(stop.clamp(Duration::from_secs(5)), Duration::from_secs(5));
        stop.request();
        assert!(stop.requested());
        assert!(stop.clamp(Duration::from_secs(5)) <= Duration::from_millis(30));
        std::thread::sleep(Duration::from_millis(40));
        assert!(stop.drain_over());
        assert_eq!(stop.clamp(Duration::from_secs(5)), Duration::ZERO);
    }
}
