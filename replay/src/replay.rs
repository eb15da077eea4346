//! The replay table: bounded FIFO segment storage, on-policy batches, model windows and value
//! transitions.
//!
//! # What is stored
//!
//! Whole [`Segment`]s, in arrival order. When an insert would exceed
//! [`ReplayConfig::capacity_steps`], whole segments are removed, oldest first.
//!
//! # Admission
//!
//! [`Replay::insert`] checks, in this order: [`Segment::validate`], the dimensions, the stream's
//! sequence number, the size against the capacity, the policy version (not newer than the latest
//! announced with [`Replay::set_latest_version`], not older than it by more than
//! [`ReplayConfig::max_staleness`]). A refusal is a [`Reject`] with a [`RejectReason`], counted in
//! [`ReplayStats::rejects`].
//!
//! # Streams, gaps and restarts
//!
//! Each `(actor_id, env_index)` is a stream whose `seq` grows by one per segment:
//! - the next number is accepted; a jump forward is accepted and counted as a sequence gap
//!   (the missing segments were lost on the way);
//! - a repeat of the last number is a [`RejectReason::Duplicate`], a lower one
//!   [`RejectReason::OutOfOrder`];
//! - **a restarted actor** starts again at `seq` 0 with a new episode, so a segment with `seq` 0
//!   and [`flags::EPISODE_START`] on a known stream is taken as a restart: the stream starts over
//!   and [`ReplayStats::restarts`] counts it. This needs nothing from the header beyond what
//!   actors already write. The one thing it cannot tell apart is a redelivered first segment of a
//!   stream, which the lossless, in-order shared-memory channel never produces;
//! - the first segment seen of a stream may have any `seq` (replay may have restarted while the
//!   actor kept going): nothing is counted lost;
//! - a jump forward by more than [`ReplayConfig::max_seq_gap`] segments is refused
//!   ([`RejectReason::SeqJump`]): one forged or corrupted header must not lock the real stream
//!   out as "out of order" or count 2^64 segments lost.
//!
//! **A refused segment changes no stream state**: only an accepted one moves the stream's last
//! number. The one exception is a restart (`seq` 0 with an episode start) refused for what it
//! holds: the stream's old numbering is forgotten, and its next segment is taken as first seen. A segment that came in order but is refused for its size, policy version or values is
//! counted against its stream, so that the gap before the next accepted segment is not taken for
//! loss on the way. At most [`ReplayConfig::max_streams`] streams are tracked; a new one beyond
//! that forgets the stream accepted from least recently.
//!
//! # Sampling
//!
//! Windows ([`Replay::sample_windows`]) and transitions ([`Replay::sample_transitions`]) are drawn
//! uniformly, with replacement, through prefix sums over the stored segments (O(log n) per draw).
//! **A window stays within one segment**: a segment of `L` steps holds `L - K + 1` windows of `K`
//! steps, the last one ending at the segment's last step with `next_obs` as its final state. A
//! segment never spans an episode end except after its last step, so no window crosses one.
//! Windows spanning two consecutive segments of one episode are not drawn: with segments of
//! hundreds of steps and K = 4 that leaves out under 2 % of the windows (the ones straddling a
//! segment cut), so the last K - 1 steps before a cut are slightly under-represented as window
//! steps. In exchange a segment's window count never changes once it is stored, which keeps the
//! prefix sums append-only. Linking segments would need a successor lookup per stream and
//! window counts that change when the successor arrives or the predecessor is evicted.
//!
//! # On-policy batches
//!
//! [`Replay::take_batch`] hands out each stored step of a version at most once, segments in
//! arrival order, the last one cut to the batch size. Steps handed out stay stored for sampling.

use std::collections::{BTreeMap, HashMap, VecDeque};

use mscv_types::{Batch, Segment, SegmentHeader, TransitionBatch, WindowBatch, flags};
use rand::Rng;
use tracing::{debug, info, warn};

use crate::ReplayError;
use crate::config::ReplayConfig;
use crate::index::PrefixIndex;
pub use crate::stats::{Reject, RejectReason, ReplayStats, VersionStats};

#[derive(Debug)]
struct Stored {
    segment: Segment,
    /// Leading steps already handed out in on-policy batches.
    consumed: usize,
}

#[derive(Debug, Default)]
struct VersionState {
    /// Ids of the segments of this version with unused steps, in arrival order; only the front
    /// one can be partly used.
    pending: VecDeque<u64>,
    segments: usize,
    steps: usize,
    unused_steps: usize,
}

#[derive(Debug)]
struct WindowIndex {
    k: usize,
    index: PrefixIndex,
}

#[derive(Debug, Clone, Copy)]
struct StreamState {
    /// Sequence number of the last accepted segment.
    last: u64,
    /// Segments refused since then for what they held (size, version, values) though they
    /// came in order: not lost on the way.
    refused_since: u64,
    accepted_at: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SeqOutcome {
    First,
    Next,
    Gap(u64),
    Restart,
}

/// At most this many window lengths keep an index; asking for another drops the oldest.
const MAX_WINDOW_INDEXES: usize = 8;

/// Bounded segment storage: the one replay object that the replay service and the in-process
/// wiring both wrap. See the module documentation for what it admits and how it samples.
#[derive(Debug)]
pub struct Replay {
    config: ReplayConfig,
    segments: VecDeque<Stored>,
    /// Id of `segments[0]`; ids count every segment ever stored.
    first_id: u64,
    stored_steps: usize,
    steps: PrefixIndex,
    /// Built on the first draw of each window length, then kept up to date.
    windows: Vec<WindowIndex>,
    versions: BTreeMap<u64, VersionState>,
    /// Per `(actor_id, env_index)`: its last accepted sequence number; at most
    /// [`ReplayConfig::max_streams`] of them.
    streams: HashMap<(u32, u32), StreamState>,
    /// Counts accepted segments; orders the streams by when they were last accepted.
    stream_clock: u64,
    latest_version: u64,
    rejects: [u64; RejectReason::ALL.len()],
    stats: ReplayStats,
    /// Running statistics of the accepted rewards and observations, for the outlier bound.
    accepted: RunningStats,
}

/// Welford's running mean and variance, per observation component and of the reward.
#[derive(Debug, Clone)]
struct RunningStats {
    steps: u64,
    reward: (f64, f64),
    obs: Vec<(f64, f64)>,
}

impl RunningStats {
    fn new(obs_dim: usize) -> Self {
        RunningStats {
            steps: 0,
            reward: (0.0, 0.0),
            obs: vec![(0.0, 0.0); obs_dim],
        }
    }

    fn push(mean_m2: &mut (f64, f64), n: u64, x: f64) {
        let d = x - mean_m2.0;
        mean_m2.0 += d / n as f64;
        mean_m2.1 += d * (x - mean_m2.0);
    }

    fn add(&mut self, s: &Segment) {
        let n = self.obs.len();
        for (t, &r) in s.rewards.iter().enumerate() {
            self.steps += 1;
            Self::push(&mut self.reward, self.steps, f64::from(r));
            for (i, &x) in s.obs[t * n..(t + 1) * n].iter().enumerate() {
                Self::push(&mut self.obs[i], self.steps, f64::from(x));
            }
        }
    }

    /// How far `x` is from the mean, in standard deviations of at least 1.
    fn sigmas(&self, mean_m2: (f64, f64), x: f64) -> f64 {
        let std = (mean_m2.1 / self.steps.max(1) as f64).sqrt();
        (x - mean_m2.0).abs() / std.max(1.0)
    }
}

impl Replay {
    /// Empty replay. The latest announced policy version starts at 0, the initial policy.
    pub fn new(config: ReplayConfig) -> Result<Self, ReplayError> {
        config.validate()?;
        let accepted = RunningStats::new(config.obs_dim);
        Ok(Replay {
            stats: ReplayStats {
                capacity_steps: config.capacity_steps,
                ..Default::default()
            },
            config,
            segments: VecDeque::new(),
            first_id: 0,
            stored_steps: 0,
            steps: PrefixIndex::default(),
            windows: Vec::new(),
            versions: BTreeMap::new(),
            streams: HashMap::new(),
            stream_clock: 0,
            latest_version: 0,
            rejects: [0; RejectReason::ALL.len()],
            accepted,
        })
    }

    pub fn config(&self) -> &ReplayConfig {
        &self.config
    }

    /// Steps stored.
    pub fn len(&self) -> usize {
        self.stored_steps
    }

    pub fn is_empty(&self) -> bool {
        self.stored_steps == 0
    }

    pub fn latest_version(&self) -> u64 {
        self.latest_version
    }

    /// Announces that policy `version` exists (actors may act with it). Versions only move
    /// forward; an older announcement is ignored. Announce a version before any actor can act
    /// with it, or its first segments are refused as [`RejectReason::FutureVersion`].
    pub fn set_latest_version(&mut self, version: u64) {
        if version < self.latest_version {
            debug!(
                version,
                latest = self.latest_version,
                "ignoring older version announcement"
            );
            return;
        }
        self.latest_version = version;
    }

    /// Steps of `version` not yet handed out by [`Replay::take_batch`].
    pub fn unused_steps(&self, version: u64) -> usize {
        self.versions.get(&version).map_or(0, |v| v.unused_steps)
    }

    /// Validates and stores a segment, removing the oldest segments if needed to make room.
    /// Never panics; every refusal is counted by reason.
    pub fn insert(&mut self, segment: Segment) -> Result<(), Reject> {
        if let Err(reject) = self.admit(&segment.header, &segment) {
            self.rejects[reject.reason as usize] += 1;
            debug!(reason = reject.reason.as_str(), detail = %reject.detail, "segment rejected");
            return Err(reject);
        }
        self.store(segment);
        Ok(())
    }

    /// Counts a segment that the transport could not decode, so that every loss shows up in
    /// [`Replay::stats`] under one roof.
    pub fn count_undecodable(&mut self) {
        self.rejects[RejectReason::Undecodable as usize] += 1;
    }

    fn admit(&mut self, h: &SegmentHeader, segment: &Segment) -> Result<(), Reject> {
        let name = |h: &SegmentHeader| {
            format!(
                "actor {} env {} seq {} version {}",
                h.actor_id, h.env_index, h.seq, h.policy_version
            )
        };
        if let Err(e) = segment.validate() {
            return Err(Reject::new(
                RejectReason::Malformed,
                format!("{}: {e}", name(h)),
            ));
        }
        if h.obs_dim as usize != self.config.obs_dim || h.act_dim as usize != self.config.act_dim {
            return Err(Reject::new(
                RejectReason::DimMismatch,
                format!(
                    "{}: obs {}/act {}, expected {}/{}",
                    name(h),
                    h.obs_dim,
                    h.act_dim,
                    self.config.obs_dim,
                    self.config.act_dim
                ),
            ));
        }

        let key = (h.actor_id, h.env_index);
        let outcome = match self.streams.get(&key) {
            None => SeqOutcome::First,
            Some(_) if h.seq == 0 && h.flags & flags::EPISODE_START != 0 => SeqOutcome::Restart,
            Some(st) if h.seq == st.last => {
                return Err(Reject::new(
                    RejectReason::Duplicate,
                    format!("{}: already seen", name(h)),
                ));
            }
            Some(st) if h.seq < st.last => {
                return Err(Reject::new(
                    RejectReason::OutOfOrder,
                    format!("{}: after seq {}", name(h), st.last),
                ));
            }
            Some(st) if h.seq - st.last - 1 > self.config.max_seq_gap => {
                return Err(Reject::new(
                    RejectReason::SeqJump,
                    format!(
                        "{}: {} segments after seq {}, beyond max_seq_gap {} (a restarted actor \
                         starts again at seq 0 with an episode start)",
                        name(h),
                        h.seq - st.last - 1,
                        st.last,
                        self.config.max_seq_gap
                    ),
                ));
            }
            Some(st) if h.seq - st.last == 1 => SeqOutcome::Next,
            Some(st) => SeqOutcome::Gap(h.seq - st.last - 1),
        };
        // nothing of the stream changes unless the segment is accepted; a segment that came in
        // order and is refused for what it holds is only counted, so that the gap before the
        // next accepted one is not taken for segments lost on the way
        if let Err(reject) = self.content_checks(h, segment, &name) {
            match outcome {
                SeqOutcome::Next | SeqOutcome::Gap(_) => {
                    if let Some(st) = self.streams.get_mut(&key) {
                        st.refused_since = st.refused_since.saturating_add(1);
                    }
                }
                // the actor said it started over: its old numbering is gone whether or not
                // this first segment is taken, or the rest of the new run would be refused as
                // out of order behind the old count
                SeqOutcome::Restart => {
                    self.streams.remove(&key);
                    self.stats.restarts += 1;
                }
                SeqOutcome::First => {}
            }
            return Err(reject);
        }
        let refused_since = self.streams.get(&key).map_or(0, |st| st.refused_since);
        self.stream_accepted(key, h.seq);
        match outcome {
            SeqOutcome::First | SeqOutcome::Next => {}
            SeqOutcome::Gap(missing) => {
                let lost = missing.saturating_sub(refused_since);
                if lost > 0 {
                    self.stats.sequence_gaps += 1;
                    self.stats.lost_segments = self.stats.lost_segments.saturating_add(lost);
                    warn!(
                        actor = h.actor_id,
                        env = h.env_index,
                        seq = h.seq,
                        missing = lost,
                        "sequence gap"
                    );
                }
            }
            SeqOutcome::Restart => {
                self.stats.restarts += 1;
                info!(actor = h.actor_id, env = h.env_index, "stream restarted");
            }
        }
        Ok(())
    }

    /// Records `seq` as the stream's last accepted number, making room for a new stream by
    /// forgetting the one accepted from least recently.
    fn stream_accepted(&mut self, key: (u32, u32), seq: u64) {
        self.stream_clock += 1;
        let at = self.stream_clock;
        if !self.streams.contains_key(&key) && self.streams.len() >= self.config.max_streams {
            // a scan, but only when a new stream arrives with the table full
            if let Some(oldest) = self
                .streams
                .iter()
                .min_by_key(|(_, st)| st.accepted_at)
                .map(|(k, _)| *k)
            {
                self.streams.remove(&oldest);
                self.stats.evicted_streams += 1;
                debug!(
                    actor = oldest.0,
                    env = oldest.1,
                    "forgetting the least recent stream"
                );
            }
        }
        self.streams.insert(
            key,
            StreamState {
                last: seq,
                refused_since: 0,
                accepted_at: at,
            },
        );
    }

    /// What the segment holds: its size against the capacity, its policy version against the
    /// latest announced one, its values against the bounds.
    fn content_checks(
        &self,
        h: &SegmentHeader,
        segment: &Segment,
        name: &dyn Fn(&SegmentHeader) -> String,
    ) -> Result<(), Reject> {
        if h.len as usize > self.config.capacity_steps {
            return Err(Reject::new(
                RejectReason::TooLong,
                format!(
                    "{}: {} steps, capacity {}",
                    name(h),
                    h.len,
                    self.config.capacity_steps
                ),
            ));
        }
        if h.policy_version > self.latest_version {
            return Err(Reject::new(
                RejectReason::FutureVersion,
                format!("{}: latest announced is {}", name(h), self.latest_version),
            ));
        }
        if h.policy_version.saturating_add(self.config.max_staleness) < self.latest_version {
            return Err(Reject::new(
                RejectReason::StaleVersion,
                format!(
                    "{}: latest {}, max staleness {}",
                    name(h),
                    self.latest_version,
                    self.config.max_staleness
                ),
            ));
        }
        self.within_bounds(segment)
            .map_err(|why| Reject::new(RejectReason::OutOfBounds, format!("{}: {why}", name(h))))
    }

    /// The segment's values against [`crate::DataBounds`]: the absolute bounds, then the
    /// outlier bound against what was accepted so far. Says which value and by how much.
    fn within_bounds(&self, s: &Segment) -> Result<(), String> {
        let b = &self.config.bounds;
        let n = self.config.obs_dim;
        let worst = |xs: &[f32]| {
            xs.iter()
                .enumerate()
                .map(|(i, x)| (i, f64::from(*x)))
                .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
        };
        for (what, values, bound) in [
            ("reward", &s.rewards[..], b.max_abs_reward),
            ("action component", &s.actions[..], b.max_abs_action),
            ("observation component", &s.obs[..], b.max_abs_obs),
            (
                "final observation component",
                &s.next_obs[..],
                b.max_abs_obs,
            ),
        ] {
            if let Some((i, x)) = worst(values)
                && x.abs() > bound
            {
                return Err(format!(
                    "{what} {x:.3e} at index {i} is beyond the bound {bound:e} by a factor of \
                     {:.1e}",
                    x.abs() / bound
                ));
            }
        }
        let st = &self.accepted;
        if b.outlier_sigmas == 0.0 || st.steps < b.outlier_min_steps {
            return Ok(());
        }
        for (t, &r) in s.rewards.iter().enumerate() {
            let z = st.sigmas(st.reward, f64::from(r));
            if z > b.outlier_sigmas {
                return Err(format!(
                    "reward {r:.3e} at step {t} is {z:.0} standard deviations from the mean {:.3} \
                     of the {} steps accepted so far (bound {})",
                    st.reward.0, st.steps, b.outlier_sigmas
                ));
            }
            for i in 0..n {
                let x = f64::from(s.obs[t * n + i]);
                let z = st.sigmas(st.obs[i], x);
                if z > b.outlier_sigmas {
                    return Err(format!(
                        "observation component {i} = {x:.3e} at step {t} is {z:.0} standard \
                         deviations from the mean {:.3} of the {} steps accepted so far \
                         (bound {})",
                        st.obs[i].0, st.steps, b.outlier_sigmas
                    ));
                }
            }
        }
        Ok(())
    }

    fn store(&mut self, segment: Segment) {
        let len = segment.len();
        while self.stored_steps + len > self.config.capacity_steps && !self.segments.is_empty() {
            self.evict_front();
        }
        let id = self.first_id + self.segments.len() as u64;
        self.steps.push(len as u64);
        for w in &mut self.windows {
            w.index.push(window_count(len, w.k));
        }
        let v = self
            .versions
            .entry(segment.header.policy_version)
            .or_default();
        v.pending.push_back(id);
        v.segments += 1;
        v.steps += len;
        v.unused_steps += len;
        self.segments.push_back(Stored {
            segment,
            consumed: 0,
        });
        self.stored_steps += len;
        self.accepted
            .add(&self.segments.back().expect("just pushed").segment);
        self.stats.inserts += 1;
        self.stats.inserted_steps += len as u64;
    }

    fn evict_front(&mut self) {
        let Some(stored) = self.segments.pop_front() else {
            return;
        };
        let id = self.first_id;
        self.first_id += 1;
        self.steps.pop_front();
        for w in &mut self.windows {
            w.index.pop_front();
        }
        let len = stored.segment.len();
        let unused = len - stored.consumed;
        let version = stored.segment.header.policy_version;
        if let Some(v) = self.versions.get_mut(&version) {
            // evictions go in arrival order, so a pending evicted segment is its version's first
            if v.pending.front() == Some(&id) {
                v.pending.pop_front();
            }
            v.segments -= 1;
            v.steps -= len;
            v.unused_steps -= unused;
            if v.segments == 0 {
                self.versions.remove(&version);
            }
        }
        self.stored_steps -= len;
        self.stats.evicted_segments += 1;
        self.stats.evicted_steps += len as u64;
        self.stats.evicted_unused_steps += unused as u64;
    }

    /// An on-policy batch of exactly `n_steps` steps, all acted by policy `version`: its unused
    /// segments in arrival order, the last one cut with [`Batch::push_segment`] (the cut step
    /// bootstraps from the next real observation). `None` until that many unused steps of
    /// `version` are stored, and for `n_steps == 0`.
    ///
    /// Each step goes into at most one batch; a cut segment's remaining steps open the next batch
    /// of the same version. Used steps stay stored for [`Replay::sample_windows`] and
    /// [`Replay::sample_transitions`].
    pub fn take_batch(&mut self, version: u64, n_steps: usize) -> Option<Batch> {
        let v = self.versions.get_mut(&version)?;
        if n_steps == 0 || v.unused_steps < n_steps {
            return None;
        }
        let mut batch = Batch::new(version, self.config.obs_dim, self.config.act_dim);
        let mut need = n_steps;
        while need > 0 {
            // unused_steps counts exactly the unused steps of the pending segments
            let &id = v.pending.front()?;
            let stored = &mut self.segments[(id - self.first_id) as usize];
            let len = stored.segment.len();
            let take = need.min(len - stored.consumed);
            // dims and version were checked at insert, so pushing cannot fail
            let pushed = if stored.consumed == 0 {
                batch.push_segment(&stored.segment, take)
            } else {
                batch.push_segment(&tail(&stored.segment, stored.consumed), take)
            };
            debug_assert!(pushed.is_ok(), "stored segment does not fit its batch");
            stored.consumed += take;
            need -= take;
            v.unused_steps -= take;
            if stored.consumed == len {
                v.pending.pop_front();
            }
        }
        self.stats.batches += 1;
        self.stats.batch_steps += n_steps as u64;
        Some(batch)
    }

    /// `count` windows of `k` consecutive real steps, drawn uniformly with replacement from all
    /// stored windows (within one segment each: see the module documentation). `None` for
    /// `k == 0` or when no stored segment has `k` steps.
    ///
    /// Takes `&mut self` because the first draw of a window length builds its index (O(n) once;
    /// later inserts keep it current).
    pub fn sample_windows<R: Rng + ?Sized>(
        &mut self,
        k: usize,
        count: usize,
        rng: &mut R,
    ) -> Option<WindowBatch> {
        self.sample_windows_since(k, count, 0, rng)
    }

    /// As [`Replay::sample_windows`], from the segments acted by policy `min_version` or newer
    /// only; `None` when none of them has `k` steps.
    ///
    /// While an older version is still stored, each call builds a filtered index over the
    /// stored segments (O(segments), microseconds for a million steps in 1000-step segments):
    /// arrival order is only roughly version order, so no prefix of the FIFO can stand in for
    /// the filter.
    pub fn sample_windows_since<R: Rng + ?Sized>(
        &mut self,
        k: usize,
        count: usize,
        min_version: u64,
        rng: &mut R,
    ) -> Option<WindowBatch> {
        if k == 0 {
            return None;
        }
        let w = self.window_index(k);
        let filtered = self.filtered_index(min_version, |len| window_count(len, k));
        let index = filtered.as_ref().unwrap_or(&self.windows[w].index);
        let total = index.total();
        if total == 0 {
            return None;
        }
        let (n, m) = (self.config.obs_dim, self.config.act_dim);
        let mut out = WindowBatch {
            k,
            obs_dim: n,
            act_dim: m,
            obs: Vec::with_capacity(count * (k + 1) * n),
            actions: Vec::with_capacity(count * k * m),
            rewards: Vec::with_capacity(count * k),
        };
        for _ in 0..count {
            let (i, t) = index.locate(rng.random_range(0..total))?;
            let s = &self.segments[i].segment;
            let t = t as usize;
            out.obs.extend_from_slice(&s.obs[t * n..(t + k) * n]);
            if t + k < s.len() {
                out.obs
                    .extend_from_slice(&s.obs[(t + k) * n..(t + k + 1) * n]);
            } else {
                out.obs.extend_from_slice(&s.next_obs);
            }
            out.actions
                .extend_from_slice(&s.actions[t * m..(t + k) * m]);
            out.rewards.extend_from_slice(&s.rewards[t..t + k]);
        }
        Some(out)
    }

    /// `count` transitions drawn uniformly with replacement from all stored steps. s' is the next
    /// row, or `next_obs` after a segment's last step; `terminated` is set only on the last step of
    /// a terminated segment. `None` when replay is empty.
    pub fn sample_transitions<R: Rng + ?Sized>(
        &self,
        count: usize,
        rng: &mut R,
    ) -> Option<TransitionBatch> {
        self.sample_transitions_since(count, 0, rng)
    }

    /// As [`Replay::sample_transitions`], from the steps acted by policy `min_version` or newer
    /// only (cost as in [`Replay::sample_windows_since`]); `None` when there are none.
    pub fn sample_transitions_since<R: Rng + ?Sized>(
        &self,
        count: usize,
        min_version: u64,
        rng: &mut R,
    ) -> Option<TransitionBatch> {
        let filtered = self.filtered_index(min_version, |len| len as u64);
        let index = filtered.as_ref().unwrap_or(&self.steps);
        let total = index.total();
        if total == 0 {
            return None;
        }
        let (n, m) = (self.config.obs_dim, self.config.act_dim);
        let mut out = TransitionBatch {
            obs_dim: n,
            act_dim: m,
            obs: Vec::with_capacity(count * n),
            actions: Vec::with_capacity(count * m),
            rewards: Vec::with_capacity(count),
            next_obs: Vec::with_capacity(count * n),
            terminated: Vec::with_capacity(count),
            logp: Vec::with_capacity(count),
            policy_version: Vec::with_capacity(count),
        };
        for _ in 0..count {
            let (i, t) = index.locate(rng.random_range(0..total))?;
            let s = &self.segments[i].segment;
            let t = t as usize;
            let last = t + 1 == s.len();
            out.obs.extend_from_slice(&s.obs[t * n..(t + 1) * n]);
            out.actions
                .extend_from_slice(&s.actions[t * m..(t + 1) * m]);
            out.rewards.push(s.rewards[t]);
            if last {
                out.next_obs.extend_from_slice(&s.next_obs);
            } else {
                out.next_obs
                    .extend_from_slice(&s.obs[(t + 1) * n..(t + 2) * n]);
            }
            out.terminated.push(last && s.header.terminated());
            out.logp.push(s.logp[t]);
            out.policy_version.push(s.header.policy_version);
        }
        Some(out)
    }

    /// The index of the stored segments weighted by `weight(len)`, with the segments older than
    /// `min_version` weighted zero; `None` when no stored segment is older, so the maintained
    /// index serves as it is.
    fn filtered_index(
        &self,
        min_version: u64,
        weight: impl Fn(usize) -> u64,
    ) -> Option<PrefixIndex> {
        let oldest = self.versions.keys().next().copied().unwrap_or(0);
        if min_version <= oldest {
            return None;
        }
        Some(PrefixIndex::from_weights(self.segments.iter().map(|s| {
            if s.segment.header.policy_version >= min_version {
                weight(s.segment.len())
            } else {
                0
            }
        })))
    }

    fn window_index(&mut self, k: usize) -> usize {
        if let Some(i) = self.windows.iter().position(|w| w.k == k) {
            return i;
        }
        if self.windows.len() == MAX_WINDOW_INDEXES {
            self.windows.remove(0);
        }
        let index = PrefixIndex::from_weights(
            self.segments
                .iter()
                .map(|s| window_count(s.segment.len(), k)),
        );
        self.windows.push(WindowIndex { k, index });
        self.windows.len() - 1
    }

    /// Sizes and counters since creation.
    pub fn stats(&self) -> ReplayStats {
        let mut stats = self.stats.clone();
        stats.steps = self.stored_steps;
        stats.segments = self.segments.len();
        stats.rejects = RejectReason::ALL
            .iter()
            .map(|&r| (r, self.rejects[r as usize]))
            .collect();
        stats.streams = self.streams.len();
        stats.latest_version = self.latest_version;
        stats.versions = self
            .versions
            .iter()
            .map(|(&version, v)| {
                (
                    version,
                    VersionStats {
                        segments: v.segments,
                        steps: v.steps,
                        unused_steps: v.unused_steps,
                    },
                )
            })
            .collect();
        stats
    }
}

/// Windows of `k` steps that fit in a segment of `len` steps.
fn window_count(len: usize, k: usize) -> u64 {
    (len + 1).saturating_sub(k) as u64
}

/// The steps of `s` from `from` on, as a segment of their own (same episode, no episode start).
fn tail(s: &Segment, from: usize) -> Segment {
    let (n, m) = (s.header.obs_dim as usize, s.header.act_dim as usize);
    let mut header = s.header;
    header.start_step = header.start_step.saturating_add(from as u32);
    header.len -= from as u32;
    header.flags &= !flags::EPISODE_START;
    Segment {
        header,
        obs: s.obs[from * n..].to_vec(),
        noise: s.noise[from * m..].to_vec(),
        actions: s.actions[from * m..].to_vec(),
        logp: s.logp[from..].to_vec(),
        rewards: s.rewards[from..].to_vec(),
        next_obs: s.next_obs.clone(),
    }
}

#[cfg(test)]
mod tests;
