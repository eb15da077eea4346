//! The shared-memory side: a dedicated thread that receives segments from the run's actors and
//! inserts them, a few at a time, under one short lock.
//!
//! Segments of a policy version the learner has not announced to replay yet are held back, in
//! arrival order, for up to [`Shared::future_hold`]: the actors and replay hear of a new version
//! through separate streams, and inserting such a segment early would refuse it, and the rest of
//! its stream after it would be counted as following a refused one. Later segments of the same
//! (actor, environment) stream queue behind a held one, so every stream still goes in in order;
//! other streams go on.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};

use mscv_replay::RejectReason;
use mscv_replay::shm::{ChannelConfig, SegmentSubscriber};
use mscv_types::Segment;
use tracing::{debug, error, info, warn};

use crate::state::Shared;

/// How long one receive waits before the loop looks at the stop flag and the held segments.
const POLL: Duration = Duration::from_millis(20);
/// Most segments taken from the channel per lock.
const BATCH: usize = 256;
/// Between two sweeps for dead publishers (crashed actors hold a publisher slot until then).
const CLEANUP_EVERY: Duration = Duration::from_secs(10);

/// Runs until [`Shared::stopping`]. A broken channel is logged and reopened.
pub(crate) fn run(mut subscriber: SegmentSubscriber, channel: ChannelConfig, shared: Arc<Shared>) {
    let mut held: VecDeque<(Instant, Segment)> = VecDeque::new();
    let mut received = Vec::with_capacity(BATCH);
    let mut last_cleanup = Instant::now();
    let mut publishers = 0;
    while !shared.stopping() {
        let mut undecodable = 0u64;
        let mut broken = None;
        match subscriber.receive_timeout(POLL) {
            Ok(Some(s)) => received.push(s),
            Ok(None) => {}
            Err(e) if e.is_sample_error() => {
                warn!(error = %e, "dropping undecodable segment");
                undecodable += 1;
            }
            Err(e) => broken = Some(e),
        }
        while broken.is_none() && received.len() < BATCH {
            match subscriber.receive() {
                Ok(Some(s)) => received.push(s),
                Ok(None) => break,
                Err(e) if e.is_sample_error() => {
                    warn!(error = %e, "dropping undecodable segment");
                    undecodable += 1;
                }
                Err(e) => broken = Some(e),
            }
        }
        if !received.is_empty() || !held.is_empty() || undecodable > 0 {
            insert(&shared, &mut held, &mut received, undecodable);
        }
        if let Some(e) = broken {
            error!(error = %e, "segment channel broken, reopening");
            subscriber = match reopen(&channel, &shared) {
                Some(s) => s,
                None => break,
            };
        }
        let now_publishers = subscriber.publisher_count();
        if now_publishers != publishers {
            info!(publishers = now_publishers, "segment publishers changed");
            publishers = now_publishers;
        }
        if last_cleanup.elapsed() >= CLEANUP_EVERY {
            // logs each node it cleans
            subscriber.cleanup_dead_nodes();
            last_cleanup = Instant::now();
        }
    }
    if !held.is_empty() {
        warn!(
            segments = held.len(),
            "shutting down with segments of unannounced versions"
        );
    }
    debug!("segment ingest stopped");
}

/// Moves `received` behind `held`, then inserts, in arrival order, every held segment that is
/// no longer waiting for its version and has no waiting segment of its own stream before it; all
/// under one lock, the refusals logged after unlocking.
fn insert(
    shared: &Shared,
    held: &mut VecDeque<(Instant, Segment)>,
    received: &mut Vec<Segment>,
    undecodable: u64,
) {
    let now = Instant::now();
    held.extend(received.drain(..).map(|s| (now, s)));
    let mut accepted = 0usize;
    let mut rejected: Vec<(RejectReason, String)> = Vec::new();
    {
        let mut table = shared.table();
        for _ in 0..undecodable {
            table.replay.count_undecodable();
        }
        let latest = table.replay.latest_version();
        // streams with a segment still waiting: their later segments wait behind it
        let mut blocked: Vec<(u32, u32)> = Vec::new();
        // beyond the bound the oldest go in now, waiting or not: a flood of segments of a
        // version that never comes must not grow the queue without end
        let mut over = held.len().saturating_sub(shared.max_held);
        if over > 0 {
            metrics::counter!("mscv_replay_held_overflow_total").increment(over as u64);
            warn!(
                held = held.len(),
                max = shared.max_held,
                "too many segments held for unannounced versions: the oldest go in now"
            );
        }
        for _ in 0..held.len() {
            let Some((at, s)) = held.pop_front() else {
                break;
            };
            let stream = (s.header.actor_id, s.header.env_index);
            let forced = over > 0;
            over = over.saturating_sub(1);
            let waits =
                !forced && s.header.policy_version > latest && at.elapsed() < shared.future_hold;
            if waits || blocked.contains(&stream) {
                if !blocked.contains(&stream) {
                    blocked.push(stream);
                }
                held.push_back((at, s));
                continue;
            }
            match table.insert(s, crate::state::Via::Shm) {
                Ok(()) => accepted += 1,
                Err(r) => rejected.push((r.reason, r.detail)),
            }
        }
        table.held_segments = held.len() as u64;
    }
    if accepted > 0 {
        shared.inserted.notify_waiters();
    }
    for (reason, detail) in rejected {
        debug!(reason = reason.as_str(), %detail, "segment rejected");
    }
}

/// A new subscriber, retried every second until it opens or the service stops.
fn reopen(channel: &ChannelConfig, shared: &Shared) -> Option<SegmentSubscriber> {
    while !shared.stopping() {
        match SegmentSubscriber::new(channel) {
            Ok(s) => return Some(s),
            Err(e) => {
                error!(error = %e, "cannot reopen segment channel, retrying in 1 s");
                std::thread::sleep(Duration::from_secs(1));
            }
        }
    }
    None
}
