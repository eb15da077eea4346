//! What the ingest thread, the learner watcher and the rpc handlers share: the replay table and
//! its rate limiter behind one mutex, and the signals that let waiting handlers sleep.
//!
//! The mutex is a `std::sync::Mutex`, locked only for the table operation itself and never
//! across an `.await`: inserts, batch assembly and sampling are memory copies of well under a
//! millisecond, so a blocking lock costs less than an async one.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use mscv_replay::{RateLimiter, RateLimiterConfig, Reject, Replay};
use mscv_types::Segment;
use tokio::sync::{Notify, watch};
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
}

impl Table {
    /// Inserts and keeps the limiter's size equal to the table's (evictions included).
    pub fn insert(&mut self, segment: Segment) -> Result<(), Reject> {
        let len = segment.len();
        let before = self.replay.len();
        self.replay.insert(segment)?;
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
    /// Set once shutdown begins; waiting handlers return.
    pub closing: watch::Sender<bool>,
    /// Tells the ingest thread to stop.
    pub stop: AtomicBool,
    pub started: Instant,
    pub max_staleness: u64,
    pub future_hold: Duration,
    /// Times a GetBatch call found too few steps and went to wait for more.
    pub batch_waits: std::sync::atomic::AtomicU64,
}

impl Shared {
    pub fn new(table: Table, max_staleness: u64, future_hold: Duration) -> Self {
        let version = table.replay.latest_version();
        Shared {
            table: Mutex::new(table),
            inserted: Notify::new(),
            version: watch::Sender::new(version),
            closing: watch::Sender::new(false),
            stop: AtomicBool::new(false),
            started: Instant::now(),
            max_staleness,
            future_hold,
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
        let r = self.table().insert(segment);
        if r.is_ok() {
            self.inserted.notify_waiters();
        }
        r
    }

    pub fn begin_close(&self) {
        self.closing.send_replace(true);
        self.stop.store(true, Ordering::Relaxed);
    }

    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
}
