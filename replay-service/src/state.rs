//! What the ingest thread, the learner watcher and the rpc handlers share: the replay table and
//! its rate limiter behind one mutex, and the signals that let waiting handlers sleep.
//!
//! The mutex is a `std::sync::Mutex`, locked only for the table operation itself and never
//! across an `.await`: inserts, batch assembly and sampling are memory copies of well under a
//! millisecond, so a blocking lock costs less than an async one.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use mscv_replay::{RateLimiter, RateLimiterConfig, Reject, RejectReason, Replay};
use mscv_types::Segment;
use tokio::sync::{Notify, watch};
use tokio_util::sync::CancellationToken;
use tracing::info;

/// The table and the limiter that counts what goes in and out of it.
#[derive(Debug)]
pub(crate) struct Table {
    pub replay: Replay,
    pub limiter: RateLimiter,
    /// Sampling requests answered UNAVAILABLE since start (too little stored, rate limited).
    pub samples_refused: u64,
    /// Segments the ingest holds back for a version replay has not heard of yet.
    pub held_segments: u64,
    /// What each actor delivered, by the transport it came over.
    pub actors: BTreeMap<u32, ActorCounts>,
}

/// How a segment reached replay.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Via {
    /// iceoryx2 shared memory: a co-located actor.
    Shm,
    /// gRPC `Insert`: a remote actor (or a co-located one told to use it).
    Grpc,
}

impl Via {
    pub fn as_str(self) -> &'static str {
        match self {
            Via::Shm => "shm",
            Via::Grpc => "grpc",
        }
    }
}

/// What replay did with one actor's segments: accepted (segments and steps), or refused, by
/// why. Every segment an actor makes ends up in exactly one of `segments`, `stale` and
/// `refused`; `echoes` are copies of segments replay already had (a retried `Insert`), so an
/// actor's own count of segments made checks that nothing was lost or stored twice.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct ActorCounts {
    /// The transport of its latest segment.
    pub via: Via,
    pub segments: u64,
    pub steps: u64,
    /// Acted by a policy older than the staleness bound (late deliveries: a slow or cut link).
    pub stale: u64,
    /// Already held: the same or a lower sequence number than the stream's last.
    pub echoes: u64,
    /// Refused for anything else (malformed, wrong sizes, a future version, too long).
    pub refused: u64,
    pub last_unix_ms: u64,
}

impl Table {
    /// Inserts and keeps the limiter's size equal to the table's (evictions included); an
    /// accepted segment counts for its actor under `via`.
    pub fn insert(&mut self, segment: Segment, via: Via) -> Result<(), Reject> {
        let len = segment.len();
        let actor = segment.header.actor_id;
        let before = self.replay.len();
        let result = self.replay.insert(segment);
        let c = self.actors.entry(actor).or_insert(ActorCounts {
            via,
            segments: 0,
            steps: 0,
            stale: 0,
            echoes: 0,
            refused: 0,
            last_unix_ms: 0,
        });
        c.via = via;
        if let Err(r) = result {
            match r.reason {
                RejectReason::StaleVersion => c.stale += 1,
                RejectReason::Duplicate | RejectReason::OutOfOrder => c.echoes += 1,
                _ => c.refused += 1,
            }
            return Err(r);
        }
        c.segments += 1;
        c.steps += len as u64;
        c.last_unix_ms = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_millis() as u64);
        let removed = (before + len).saturating_sub(self.replay.len());
        self.limiter.record_insert(len as u64);
        self.limiter.record_removal(removed as u64);
        Ok(())
    }

    /// Why `count` items may not be sampled now, or `None` when they may.
    /// Counted in `samples_refused` when refused.
    pub fn sample_refusal(&mut self, count: u64) -> Option<String> {
        if self.limiter.can_sample(count) {
            return None;
        }
        self.samples_refused += 1;
        let min = match self.limiter.config() {
            RateLimiterConfig::MinSize { min_size } => min_size,
            RateLimiterConfig::SampleToInsertRatio {
                min_size_to_sample, ..
            } => min_size_to_sample,
        };
        let size = self.limiter.size();
        Some(if size < min {
            format!("replay holds {size} steps, sampling starts at {min}")
        } else {
            format!(
                "rate limited: {} samples drawn for {} steps inserted",
                self.limiter.samples(),
                self.limiter.inserts()
            )
        })
    }
}

#[derive(Debug)]
pub(crate) struct Shared {
    table: Mutex<Table>,
    /// Signalled after every accepted insert; `GetBatch` waits on it.
    pub inserted: Notify,
    /// The newest announced policy version.
    pub version: watch::Sender<u64>,
    /// Cancelled once shutdown begins; waiting handlers return.
    pub closing: CancellationToken,
    /// Tells the ingest thread to stop.
    pub stop: AtomicBool,
    pub started: Instant,
    pub max_staleness: u64,
    pub future_hold: Duration,
    /// Most segments the ingest holds back for an unannounced version.
    pub max_held: usize,
    /// Times a GetBatch call found too few steps and went to wait for more.
    pub batch_waits: std::sync::atomic::AtomicU64,
}

impl Shared {
    pub fn new(table: Table, max_staleness: u64, future_hold: Duration, max_held: usize) -> Self {
        let version = table.replay.latest_version();
        Shared {
            table: Mutex::new(table),
            inserted: Notify::new(),
            version: watch::Sender::new(version),
            closing: CancellationToken::new(),
            stop: AtomicBool::new(false),
            started: Instant::now(),
            max_staleness,
            future_hold,
            max_held,
            batch_waits: std::sync::atomic::AtomicU64::new(0),
        }
    }

    /// The table. A handler that panicked while holding it left it consistent enough to serve
    /// (every table operation either completes or does not start), so poisoning is ignored.
    pub fn table(&self) -> MutexGuard<'_, Table> {
        self.table.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The learner published `version`.
    pub fn announce(&self, version: u64) {
        let latest = {
            let mut t = self.table();
            t.replay.set_latest_version(version);
            t.replay.latest_version()
        };
        if self.version.send_replace(latest) != latest {
            info!(version = latest, "policy version announced");
        }
    }

    /// Inserts one segment (gRPC path) and wakes batch waiters if it was stored.
    pub fn insert(&self, segment: Segment) -> Result<(), Reject> {
        let r = self.table().insert(segment, Via::Grpc);
        if r.is_ok() {
            self.inserted.notify_waiters();
        }
        r
    }

    pub fn begin_close(&self) {
        self.closing.cancel();
        self.stop.store(true, Ordering::Relaxed);
    }

    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
}
