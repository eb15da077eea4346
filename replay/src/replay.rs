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
//!   actor kept going): nothing is counted lost.
//!
//! Segments that arrive intact and in order but are refused for their size or policy version
//! still advance their stream, so that a gap always means loss on the way.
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
use serde::{Deserialize, Serialize};
use tracing::{debug, info, warn};

use crate::ReplayError;
use crate::config::ReplayConfig;
use crate::index::PrefixIndex;

/// Why [`Replay::insert`] refused a segment. Each reason has its own counter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RejectReason {
    /// [`Segment::validate`] failed: sizes, flags or non-finite values.
    Malformed,
    /// Observation or action size differs from the config.
    DimMismatch,
    /// More steps than the whole capacity.
    TooLong,
    /// Acted by a policy version newer than the latest announced one.
    FutureVersion,
    /// Acted by a policy version older than the staleness bound.
    StaleVersion,
    /// Same sequence number as the stream's last segment.
    Duplicate,
    /// Lower sequence number than the stream's last segment.
    OutOfOrder,
    /// Never reached [`Replay::insert`]: the transport could not decode it (counted with
    /// [`Replay::count_undecodable`]).
    Undecodable,
    /// A reward, observation or action beyond [`crate::DataBounds`]: finite, but not data a
    /// task and a policy can make.
    OutOfBounds,
}

impl RejectReason {
    pub const ALL: [RejectReason; 9] = [
        RejectReason::Malformed,
        RejectReason::DimMismatch,
        RejectReason::TooLong,
        RejectReason::FutureVersion,
        RejectReason::StaleVersion,
        RejectReason::Duplicate,
        RejectReason::OutOfOrder,
        RejectReason::Undecodable,
        RejectReason::OutOfBounds,
    ];

    /// Short snake-case name, for metric labels.
    pub fn as_str(self) -> &'static str {
        match self {
            RejectReason::Malformed => "malformed",
            RejectReason::DimMismatch => "dim_mismatch",
            RejectReason::TooLong => "too_long",
            RejectReason::FutureVersion => "future_version",
            RejectReason::StaleVersion => "stale_version",
            RejectReason::Duplicate => "duplicate",
            RejectReason::OutOfOrder => "out_of_order",
            RejectReason::Undecodable => "undecodable",
            RejectReason::OutOfBounds => "out_of_bounds",
        }
    }
}

impl std::fmt::Display for RejectReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A refused segment: the counted reason and a message naming the segment.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("segment rejected ({reason}): {detail}")]
pub struct Reject {
    pub reason: RejectReason,
    pub detail: String,
}

impl Reject {
    fn new(reason: RejectReason, detail: impl Into<String>) -> Self {
        Reject {
            reason,
            detail: detail.into(),
        }
    }
}

/// Stored data of one policy version.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct VersionStats {
    pub segments: usize,
    pub steps: usize,
    /// Steps not yet handed out in an on-policy batch.
    pub unused_steps: usize,
}

/// Counters and sizes, see [`Replay::stats`].
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ReplayStats {
    /// Steps stored now.
    pub steps: usize,
    /// Segments stored now.
    pub segments: usize,
    pub capacity_steps: usize,
    /// Segments accepted since creation.
    pub inserts: u64,
    /// Steps accepted since creation.
    pub inserted_steps: u64,
    /// Refusals by reason; every reason is present, zeros included.
    pub rejects: BTreeMap<RejectReason, u64>,
    /// Number of forward jumps in a stream's sequence.
    pub sequence_gaps: u64,
    /// Segments missing in those jumps.
    pub lost_segments: u64,
    /// Streams that started over at sequence 0 (restarted actors).
    pub restarts: u64,
    /// `(actor_id, env_index)` streams seen.
    pub streams: usize,
    pub evicted_segments: u64,
    pub evicted_steps: u64,
    /// Evicted steps that no on-policy batch had used: capacity too small for the batch size,
    /// or a version the learner never asked for.
    pub evicted_unused_steps: u64,
    /// On-policy batches handed out, and their steps.
    pub batches: u64,
    pub batch_steps: u64,
    pub latest_version: u64,
    /// Stored data per policy version (versions with nothing stored are absent).
    pub versions: BTreeMap<u64, VersionStats>,
}

impl ReplayStats {
    pub fn rejected(&self, reason: RejectReason) -> u64 {
        self.rejects.get(&reason).copied().unwrap_or(0)
    }

    pub fn total_rejects(&self) -> u64 {
        self.rejects.values().sum()
    }
}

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
    /// Last accepted sequence number per `(actor_id, env_index)`.
    streams: HashMap<(u32, u32), u64>,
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
            Some(&last) if h.seq == last => {
                return Err(Reject::new(
                    RejectReason::Duplicate,
                    format!("{}: already seen", name(h)),
                ));
            }
            Some(&last) if h.seq < last => {
                return Err(Reject::new(
                    RejectReason::OutOfOrder,
                    format!("{}: after seq {last}", name(h)),
                ));
            }
            Some(&last) if h.seq - last == 1 => SeqOutcome::Next,
            Some(&last) => SeqOutcome::Gap(h.seq - last - 1),
        };
        // the segment arrived intact and in order: advance the stream before the size and
        // version checks, so that a later gap means loss on the way only
        self.streams.insert(key, h.seq);
        match outcome {
            SeqOutcome::First | SeqOutcome::Next => {}
            SeqOutcome::Gap(missing) => {
                self.stats.sequence_gaps += 1;
                self.stats.lost_segments = self.stats.lost_segments.saturating_add(missing);
                warn!(
                    actor = h.actor_id,
                    env = h.env_index,
                    seq = h.seq,
                    missing,
                    "sequence gap"
                );
            }
            SeqOutcome::Restart => {
                self.stats.restarts += 1;
                info!(actor = h.actor_id, env = h.env_index, "stream restarted");
            }
        }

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
mod tests {
    use super::*;
    use mscv_types::DataError;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    const N: usize = 2;
    const M: usize = 1;

    /// A segment whose observation rows are `(tag * 1000 + t, -1)`, whose actions are
    /// `tag * 1000 + t`, rewards `t`, and whose `next_obs` is `(tag * 1000 + len, -2)`, so that
    /// every drawn row names its segment and step.
    fn seg(actor: u32, seq: u64, version: u64, len: usize, fl: u32, tag: u32) -> Segment {
        let base = tag as f32 * 1000.0;
        Segment {
            header: SegmentHeader {
                actor_id: actor,
                env_index: 0,
                episode: 0,
                seq,
                policy_version: version,
                start_step: 0,
                len: len as u32,
                obs_dim: N as u32,
                act_dim: M as u32,
                flags: fl,
                episode_len: if fl & (flags::TERMINATED | flags::TRUNCATED) != 0 {
                    len as u32
                } else {
                    0
                },
                episode_return: 0.0,
            },
            obs: (0..len).flat_map(|t| [base + t as f32, -1.0]).collect(),
            noise: vec![0.5; len * M],
            actions: (0..len).map(|t| base + t as f32).collect(),
            logp: vec![-1.5; len],
            rewards: (0..len).map(|t| t as f32).collect(),
            next_obs: vec![base + len as f32, -2.0],
        }
    }

    fn replay(capacity: usize) -> Replay {
        let mut config = ReplayConfig::new(N, M);
        config.capacity_steps = capacity;
        config.max_staleness = 2;
        Replay::new(config).unwrap()
    }

    fn reason(r: Result<(), Reject>) -> RejectReason {
        r.unwrap_err().reason
    }

    #[test]
    fn accepts_valid_segments_and_counts_them() {
        let mut r = replay(100);
        r.insert(seg(0, 0, 0, 5, flags::EPISODE_START, 0)).unwrap();
        r.insert(seg(0, 1, 0, 3, 0, 1)).unwrap();
        let s = r.stats();
        assert_eq!(
            (s.steps, s.segments, s.inserts, s.inserted_steps),
            (8, 2, 2, 8)
        );
        assert_eq!(s.total_rejects(), 0);
        assert_eq!(s.rejects.len(), RejectReason::ALL.len());
        assert_eq!(
            s.versions[&0],
            VersionStats {
                segments: 2,
                steps: 8,
                unused_steps: 8
            }
        );
    }

    #[test]
    fn rejects_malformed_segments_with_a_counted_reason() {
        let mut r = replay(100);
        let mut s = seg(0, 0, 0, 3, 0, 0);
        s.rewards[1] = f32::NAN;
        assert_eq!(reason(r.insert(s)), RejectReason::Malformed);
        let mut s = seg(0, 0, 0, 3, 0, 0);
        s.logp.pop();
        assert_eq!(reason(r.insert(s)), RejectReason::Malformed);
        let s = seg(0, 0, 0, 3, flags::TERMINATED | flags::TRUNCATED, 0);
        assert_eq!(reason(r.insert(s)), RejectReason::Malformed);
        let s = seg(0, 0, 0, 0, 0, 0);
        assert_eq!(reason(r.insert(s)), RejectReason::Malformed);
        let stats = r.stats();
        assert_eq!(stats.rejected(RejectReason::Malformed), 4);
        assert_eq!((stats.steps, stats.streams), (0, 0));
    }

    #[test]
    fn rejects_segments_of_other_dimensions() {
        let mut r = replay(100);
        let mut s = seg(0, 0, 0, 2, 0, 0);
        s.header.obs_dim = 1;
        s.obs.truncate(2);
        s.next_obs.truncate(1);
        assert_eq!(s.validate(), Ok(()));
        assert_eq!(reason(r.insert(s)), RejectReason::DimMismatch);
        assert_eq!(r.stats().rejected(RejectReason::DimMismatch), 1);
    }

    #[test]
    fn rejects_versions_newer_than_announced() {
        let mut r = replay(100);
        assert_eq!(
            reason(r.insert(seg(0, 0, 1, 2, 0, 0))),
            RejectReason::FutureVersion
        );
        r.set_latest_version(1);
        r.insert(seg(0, 1, 1, 2, 0, 0)).unwrap();
        // announcements never go back
        r.set_latest_version(0);
        assert_eq!(r.latest_version(), 1);
    }

    #[test]
    fn rejects_versions_older_than_the_staleness_bound() {
        let mut r = replay(100);
        r.set_latest_version(5);
        // max_staleness 2: versions 3..=5 are accepted
        assert_eq!(
            reason(r.insert(seg(0, 0, 2, 2, 0, 0))),
            RejectReason::StaleVersion
        );
        r.insert(seg(0, 1, 3, 2, 0, 0)).unwrap();
        r.insert(seg(0, 2, 5, 2, 0, 0)).unwrap();
        assert_eq!(r.stats().rejected(RejectReason::StaleVersion), 1);
    }

    #[test]
    fn refuses_finite_but_absurd_values_naming_which_and_by_how_much() {
        let mut r = replay(100_000);
        let mut poisoned = seg(0, 0, 0, 8, flags::EPISODE_START, 0);
        poisoned.rewards[3] = 1e30;
        let e = r.insert(poisoned).unwrap_err();
        assert_eq!(e.reason, RejectReason::OutOfBounds);
        assert!(e.detail.contains("reward 1.000e30"), "{}", e.detail);
        for (seq, field, value) in [(1, "action", 2e4f32), (2, "observation", -3e6)] {
            let mut s = seg(0, seq, 0, 8, 0, 0);
            match field {
                "action" => s.actions[5] = value,
                _ => s.obs[2] = value,
            }
            let e = r.insert(s).unwrap_err();
            assert_eq!(e.reason, RejectReason::OutOfBounds);
            assert!(e.detail.contains(field), "{}", e.detail);
        }
        // a refused segment still advances its stream: the next one is no loss
        r.insert(seg(0, 3, 0, 8, 0, 0)).unwrap();
        let st = r.stats();
        assert_eq!(
            (st.lost_segments, st.rejected(RejectReason::OutOfBounds)),
            (0, 3)
        );
        assert_eq!(st.steps, 8);
    }

    #[test]
    fn refuses_values_far_outside_what_was_accepted_once_there_is_enough() {
        let mut r = replay(100_000);
        // rewards 0..8 (std ~2.3), observations t and -1: a reward of 5000 is finite and within
        // the absolute bound, but thousands of standard deviations out
        let far = |seq| {
            let mut s = seg(1, seq, 0, 8, 0, 0);
            s.rewards[0] = 5000.0;
            s
        };
        // too few steps accepted yet to judge by their spread
        let mut young = replay(100_000);
        young
            .insert(seg(1, 0, 0, 8, flags::EPISODE_START, 0))
            .unwrap();
        young.insert(far(1)).unwrap();
        r.insert(seg(1, 0, 0, 8, flags::EPISODE_START, 0)).unwrap();
        for seq in 1..200 {
            r.insert(seg(1, seq, 0, 8, 0, 0)).unwrap();
        }
        let e = r.insert(far(200)).unwrap_err();
        assert_eq!(e.reason, RejectReason::OutOfBounds);
        assert!(e.detail.contains("standard deviations"), "{}", e.detail);
        // a reward the data has room for passes
        let mut near = seg(1, 201, 0, 8, 0, 0);
        near.rewards[0] = 40.0;
        r.insert(near).unwrap();
        // and so does a component that has not moved yet, moving within the floor of 1
        let mut moved = seg(1, 202, 0, 8, 0, 0);
        moved.obs[1] = 500.0;
        r.insert(moved).unwrap();
    }

    #[test]
    fn rejects_duplicates_and_out_of_order_segments() {
        let mut r = replay(100);
        r.insert(seg(0, 0, 0, 2, flags::EPISODE_START, 0)).unwrap();
        r.insert(seg(0, 1, 0, 2, 0, 0)).unwrap();
        r.insert(seg(0, 2, 0, 2, 0, 0)).unwrap();
        assert_eq!(
            reason(r.insert(seg(0, 2, 0, 2, 0, 0))),
            RejectReason::Duplicate
        );
        assert_eq!(
            reason(r.insert(seg(0, 1, 0, 2, 0, 0))),
            RejectReason::OutOfOrder
        );
        // another stream is independent
        r.insert(seg(1, 1, 0, 2, 0, 0)).unwrap();
        let s = r.stats();
        assert_eq!(s.rejected(RejectReason::Duplicate), 1);
        assert_eq!(s.rejected(RejectReason::OutOfOrder), 1);
        assert_eq!((s.segments, s.streams, s.sequence_gaps), (4, 2, 0));
    }

    #[test]
    fn accepts_a_sequence_gap_but_counts_it_as_loss() {
        let mut r = replay(100);
        r.insert(seg(0, 0, 0, 2, flags::EPISODE_START, 0)).unwrap();
        r.insert(seg(0, 4, 0, 2, 0, 0)).unwrap();
        r.insert(seg(0, 5, 0, 2, 0, 0)).unwrap();
        let s = r.stats();
        assert_eq!((s.segments, s.sequence_gaps, s.lost_segments), (3, 1, 3));
    }

    #[test]
    fn the_first_segment_of_a_stream_may_start_anywhere() {
        let mut r = replay(100);
        r.insert(seg(0, 17, 0, 2, 0, 0)).unwrap();
        assert_eq!(r.stats().lost_segments, 0);
    }

    #[test]
    fn treats_seq_zero_with_episode_start_as_a_restart() {
        let mut r = replay(100);
        r.insert(seg(0, 0, 0, 2, flags::EPISODE_START, 0)).unwrap();
        r.insert(seg(0, 1, 0, 2, 0, 0)).unwrap();
        r.insert(seg(0, 2, 0, 2, 0, 0)).unwrap();
        // the actor restarts: seq 0 again, with a new episode
        r.insert(seg(0, 0, 0, 2, flags::EPISODE_START, 1)).unwrap();
        r.insert(seg(0, 1, 0, 2, 0, 1)).unwrap();
        // seq 0 without an episode start is not a restart
        assert_eq!(
            reason(r.insert(seg(0, 0, 0, 2, 0, 1))),
            RejectReason::OutOfOrder
        );
        let s = r.stats();
        assert_eq!((s.restarts, s.segments, s.sequence_gaps), (1, 5, 0));
    }

    #[test]
    fn refused_versions_still_advance_the_sequence() {
        let mut r = replay(100);
        r.set_latest_version(9);
        r.insert(seg(0, 0, 9, 2, flags::EPISODE_START, 0)).unwrap();
        assert!(r.insert(seg(0, 1, 1, 2, 0, 0)).is_err());
        assert!(r.insert(seg(0, 2, 10, 2, 0, 0)).is_err());
        r.insert(seg(0, 3, 9, 2, 0, 0)).unwrap();
        assert_eq!(r.stats().sequence_gaps, 0);
    }

    #[test]
    fn evicts_whole_oldest_segments_when_capacity_is_exceeded() {
        let mut r = replay(10);
        r.insert(seg(0, 0, 0, 4, 0, 0)).unwrap();
        r.insert(seg(1, 0, 0, 4, 0, 1)).unwrap();
        r.insert(seg(2, 0, 0, 4, 0, 2)).unwrap();
        let s = r.stats();
        assert_eq!((s.steps, s.segments), (8, 2));
        assert_eq!((s.evicted_segments, s.evicted_steps), (1, 4));
        assert_eq!(s.evicted_unused_steps, 4);
        // only segments 1 and 2 remain
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let t = r.sample_transitions(200, &mut rng).unwrap();
        assert!(t.actions.iter().all(|&a| a >= 1000.0));
    }

    #[test]
    fn rejects_a_segment_longer_than_the_capacity() {
        let mut r = replay(10);
        r.insert(seg(0, 0, 0, 4, 0, 0)).unwrap();
        assert_eq!(
            reason(r.insert(seg(0, 1, 0, 11, 0, 0))),
            RejectReason::TooLong
        );
        assert_eq!(r.len(), 4);
        r.insert(seg(0, 2, 0, 10, 0, 0)).unwrap();
        assert_eq!(r.stats().segments, 1);
    }

    #[test]
    fn never_panics_on_arbitrary_segments() {
        let mut r = replay(50);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let pick = |rng: &mut ChaCha8Rng, n: usize| rng.random_range(0..n.max(1) * 2 + 2);
        for _ in 0..3000 {
            let header = SegmentHeader {
                actor_id: rng.random_range(0..3),
                env_index: rng.random_range(0..2),
                episode: rng.random(),
                seq: if rng.random_bool(0.1) {
                    rng.random()
                } else {
                    rng.random_range(0..8)
                },
                policy_version: if rng.random_bool(0.1) {
                    u64::MAX - rng.random_range(0..2)
                } else {
                    rng.random_range(0..4)
                },
                start_step: rng.random(),
                len: if rng.random_bool(0.1) {
                    rng.random()
                } else {
                    rng.random_range(0..12)
                },
                obs_dim: rng.random_range(0..4),
                act_dim: rng.random_range(0..3),
                flags: rng.random_range(0..16),
                episode_len: rng.random(),
                episode_return: rng.random(),
            };
            let l = (header.len as usize).min(20);
            let (n, m) = (header.obs_dim as usize, header.act_dim as usize);
            let mut v = |k: usize| -> Vec<f32> {
                let k = if rng.random_bool(0.9) {
                    k
                } else {
                    pick(&mut rng, k)
                };
                (0..k)
                    .map(|_| {
                        if rng.random_bool(0.01) {
                            f32::INFINITY
                        } else {
                            rng.random()
                        }
                    })
                    .collect()
            };
            let s = Segment {
                header,
                obs: v(l * n),
                noise: v(l * m),
                actions: v(l * m),
                logp: v(l),
                rewards: v(l),
                next_obs: v(n),
            };
            let _ = r.insert(s);
            if rng.random_bool(0.05) {
                r.set_latest_version(rng.random_range(0..4));
            }
            let _ = r.take_batch(rng.random_range(0..4), rng.random_range(0..30));
            let _ = r.sample_windows(rng.random_range(0..6), 3, &mut rng);
            let _ = r.sample_transitions(3, &mut rng);
        }
        let s = r.stats();
        assert!(s.inserts > 0 && s.total_rejects() > 0);
        assert!(s.steps <= 50);
        assert_eq!(s.versions.values().map(|v| v.steps).sum::<usize>(), s.steps);
    }

    #[test]
    fn take_batch_returns_none_until_enough_steps_of_the_version() {
        let mut r = replay(100);
        r.insert(seg(0, 0, 0, 3, flags::EPISODE_START, 0)).unwrap();
        assert_eq!(r.take_batch(0, 5), None);
        assert_eq!(r.take_batch(1, 1), None);
        assert_eq!(r.take_batch(0, 0), None);
        r.insert(seg(0, 1, 0, 3, 0, 1)).unwrap();
        assert_eq!(r.unused_steps(0), 6);
        assert_eq!(r.take_batch(0, 5).map(|b| b.len()), Some(5));
    }

    #[test]
    fn take_batch_assembles_segments_in_arrival_order_and_cuts_the_last() {
        let mut r = replay(100);
        r.set_latest_version(1);
        let a = seg(0, 0, 1, 3, flags::EPISODE_START | flags::TERMINATED, 0);
        let other = seg(1, 0, 0, 4, flags::EPISODE_START, 9);
        let b = seg(1, 1, 1, 4, 0, 1);
        let c = seg(0, 1, 1, 5, flags::EPISODE_START, 2);
        for s in [&a, &other, &b, &c] {
            r.insert(s.clone()).unwrap();
        }
        let batch = r.take_batch(1, 9).unwrap();
        // the reference: the same segments pushed by hand
        let mut expected = Batch::new(1, N, M);
        expected.push_segment(&a, usize::MAX).unwrap();
        expected.push_segment(&b, usize::MAX).unwrap();
        expected.push_segment(&c, 2).unwrap();
        assert_eq!(batch, expected);
        assert_eq!(batch.len(), 9);
        // the cut step bootstraps from the real next observation, not from next_obs
        let bi = batch.boundary_indices();
        assert_eq!(batch.next_obs_at(8, &bi), &[2002.0, -1.0]);
        assert!(batch.ends[2].terminated && !batch.ends[8].terminated);
    }

    #[test]
    fn take_batch_uses_each_step_at_most_once() {
        let mut r = replay(100);
        let a = seg(0, 0, 0, 5, flags::EPISODE_START, 0);
        let b = seg(0, 1, 0, 5, flags::TRUNCATED, 0);
        r.insert(a.clone()).unwrap();
        r.insert(b.clone()).unwrap();
        let first = r.take_batch(0, 7).unwrap();
        assert_eq!(r.unused_steps(0), 3);
        assert_eq!(r.take_batch(0, 4), None);
        let second = r.take_batch(0, 3).unwrap();
        assert_eq!(r.take_batch(0, 1), None);
        // together the two batches hold every step exactly once, in order
        let rows: Vec<f32> = first
            .actions
            .iter()
            .chain(&second.actions)
            .copied()
            .collect();
        let all: Vec<f32> = a.actions.iter().chain(&b.actions).copied().collect();
        assert_eq!(rows, all);
        // the remainder keeps its episode end and bootstrap observation
        assert_eq!(second.episode_lengths, vec![5]);
        let bi = second.boundary_indices();
        assert_eq!(second.next_obs_at(2, &bi), &[5.0, -2.0]);
        // used steps are still there for off-policy sampling
        assert_eq!(r.len(), 10);
        let stats = r.stats();
        assert_eq!((stats.batches, stats.batch_steps), (2, 10));
        assert_eq!(stats.versions[&0].unused_steps, 0);
    }

    #[test]
    fn evicted_steps_are_not_offered_to_batches() {
        let mut r = replay(8);
        r.insert(seg(0, 0, 0, 4, 0, 0)).unwrap();
        let partial = r.take_batch(0, 1).unwrap();
        assert_eq!(partial.actions, vec![0.0]);
        r.insert(seg(0, 1, 0, 4, 0, 1)).unwrap();
        r.insert(seg(0, 2, 0, 4, 0, 2)).unwrap();
        // segment 0 (3 unused steps) is gone
        assert_eq!(r.unused_steps(0), 8);
        let batch = r.take_batch(0, 8).unwrap();
        assert_eq!(batch.actions[0], 1000.0);
        assert_eq!(r.stats().evicted_unused_steps, 3);
    }

    #[test]
    fn samples_windows_uniformly_over_windows_within_segments() {
        let mut r = replay(1000);
        // lengths 2..=7 hold 0, 0, 1, 2, 3, 4 windows of k = 4: 10 windows in all
        for (i, len) in (2..=7).enumerate() {
            r.insert(seg(i as u32, 0, 0, len, 0, i as u32)).unwrap();
        }
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let draws = 20_000;
        let w = r.sample_windows(4, draws, &mut rng).unwrap();
        assert_eq!(w.count(), draws);
        let mut hits: BTreeMap<u32, usize> = BTreeMap::new();
        for j in 0..draws {
            // the first action names the window's segment and start
            *hits.entry(w.actions[j * 4] as u32).or_default() += 1;
        }
        assert_eq!(hits.len(), 10);
        let expected = draws as f64 / 10.0;
        for (&start, &h) in &hits {
            // ~4.5 standard deviations of a binomial(20000, 0.1)
            assert!(
                (h as f64 - expected).abs() < 200.0,
                "window {start} drawn {h} times"
            );
        }
    }

    #[test]
    fn windows_hold_consecutive_steps_and_end_with_next_obs() {
        let mut r = replay(1000);
        r.insert(seg(0, 0, 0, 5, flags::EPISODE_START | flags::TERMINATED, 3))
            .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let w = r.sample_windows(5, 3, &mut rng).unwrap();
        let k = 5;
        for j in 0..3 {
            let obs = &w.obs[j * (k + 1) * N..(j + 1) * (k + 1) * N];
            let firsts: Vec<f32> = obs.chunks(N).map(|row| row[0]).collect();
            assert_eq!(firsts, vec![3000.0, 3001.0, 3002.0, 3003.0, 3004.0, 3005.0]);
            // the final state is next_obs
            assert_eq!(obs[k * N + 1], -2.0);
            assert_eq!(&w.rewards[j * k..(j + 1) * k], &[0.0, 1.0, 2.0, 3.0, 4.0]);
        }
        assert_eq!(r.sample_windows(6, 1, &mut rng), None);
        assert_eq!(r.sample_windows(0, 1, &mut rng), None);
    }

    #[test]
    fn window_indexes_follow_inserts_and_evictions() {
        let mut r = replay(12);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        assert_eq!(r.sample_windows(3, 1, &mut rng), None);
        r.insert(seg(0, 0, 0, 6, 0, 0)).unwrap();
        r.sample_windows(3, 1, &mut rng).unwrap();
        r.insert(seg(1, 0, 0, 6, 0, 1)).unwrap();
        r.insert(seg(2, 0, 0, 6, 0, 2)).unwrap();
        let w = r.sample_windows(3, 2000, &mut rng).unwrap();
        let mut seen: Vec<u32> = (0..2000).map(|j| w.actions[j * 3] as u32).collect();
        seen.sort();
        seen.dedup();
        // segment 0 was evicted; segments 1 and 2 hold 4 windows each
        assert_eq!(seen, vec![1000, 1001, 1002, 1003, 2000, 2001, 2002, 2003]);
    }

    #[test]
    fn samples_since_a_version_draw_only_from_that_version_or_newer() {
        let mut r = replay(1000);
        r.set_latest_version(2);
        // arrival order is not version order: an actor still on version 1 comes after one on 2
        r.insert(seg(0, 0, 2, 3, 0, 0)).unwrap();
        r.insert(seg(1, 0, 1, 5, 0, 1)).unwrap();
        r.insert(seg(2, 0, 2, 3, 0, 2)).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let tags = |actions: &[f32]| -> BTreeMap<u32, usize> {
            let mut hits = BTreeMap::new();
            for &a in actions {
                *hits.entry(a as u32 / 1000).or_default() += 1;
            }
            hits
        };
        let t = r.sample_transitions_since(2000, 2, &mut rng).unwrap();
        assert!(t.policy_version.iter().all(|&v| v == 2));
        let hits = tags(&t.actions);
        assert_eq!(hits.keys().copied().collect::<Vec<_>>(), vec![0, 2]);
        // 3 and 3 steps: uniform over the 6 eligible steps
        assert!((hits[&0] as f64 / 2000.0 - 0.5).abs() < 0.05, "{hits:?}");
        let w = r.sample_windows_since(3, 500, 2, &mut rng).unwrap();
        let hits = tags(&w.actions);
        assert_eq!(hits.keys().copied().collect::<Vec<_>>(), vec![0, 2]);
        // version 1 is the oldest stored, so "1 or newer" is everything, through the kept index
        let t = r.sample_transitions_since(2000, 1, &mut rng).unwrap();
        assert_eq!(tags(&t.actions).len(), 3);
        let t = r.sample_transitions_since(2000, 0, &mut rng).unwrap();
        assert_eq!(tags(&t.actions).len(), 3);
        assert!(r.sample_transitions_since(1, 3, &mut rng).is_none());
        assert!(r.sample_windows_since(3, 1, 3, &mut rng).is_none());
        // only the version-1 segment is long enough for a 4-step window
        assert!(r.sample_windows_since(4, 1, 0, &mut rng).is_some());
        assert!(r.sample_windows_since(4, 1, 2, &mut rng).is_none());
    }

    #[test]
    fn samples_transitions_uniformly_over_steps() {
        let mut r = replay(1000);
        r.insert(seg(0, 0, 0, 3, 0, 0)).unwrap();
        r.insert(seg(1, 0, 0, 1, 0, 1)).unwrap();
        r.insert(seg(2, 0, 0, 6, 0, 2)).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let draws = 20_000;
        let t = r.sample_transitions(draws, &mut rng).unwrap();
        assert_eq!(t.count(), draws);
        let mut hits: BTreeMap<u32, usize> = BTreeMap::new();
        for &a in &t.actions {
            *hits.entry(a as u32).or_default() += 1;
        }
        assert_eq!(hits.len(), 10);
        for (&step, &h) in &hits {
            assert!(
                (h as f64 - 2000.0).abs() < 200.0,
                "step {step} drawn {h} times"
            );
        }
    }

    #[test]
    fn transitions_mark_termination_only_on_the_last_step_of_a_terminated_segment() {
        let mut r = replay(1000);
        r.insert(seg(0, 0, 0, 3, flags::TERMINATED, 0)).unwrap();
        r.insert(seg(1, 0, 0, 2, flags::TRUNCATED, 1)).unwrap();
        r.set_latest_version(1);
        r.insert(seg(2, 0, 1, 2, 0, 2)).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let t = r.sample_transitions(500, &mut rng).unwrap();
        for j in 0..t.count() {
            let a = t.actions[j] as u32;
            let (tag, step) = (a / 1000, a % 1000);
            let len = [3, 2, 2][tag as usize];
            assert_eq!(t.terminated[j], tag == 0 && step == 2, "step {a}");
            assert_eq!(t.obs[j * N], a as f32);
            assert_eq!(t.next_obs[j * N], (a + 1) as f32);
            // after the last step s' is next_obs (second coordinate -2)
            let last = step + 1 == len;
            assert_eq!(t.next_obs[j * N + 1], if last { -2.0 } else { -1.0 });
            assert_eq!(t.logp[j], -1.5);
            assert_eq!(t.policy_version[j], u64::from(tag == 2));
        }
        assert!(t.terminated.iter().any(|&x| x));
        assert_eq!(replay(10).sample_transitions(1, &mut rng), None);
    }

    #[test]
    fn reject_messages_name_the_segment() {
        let mut r = replay(100);
        let e = r.insert(seg(3, 0, 7, 2, 0, 0)).unwrap_err();
        assert_eq!(e.reason, RejectReason::FutureVersion);
        assert!(
            e.to_string().contains("actor 3 env 0 seq 0 version 7"),
            "{e}"
        );
        let mut s = seg(0, 0, 0, 2, 0, 0);
        s.obs[0] = f32::NAN;
        let e = r.insert(s).unwrap_err();
        assert!(
            e.detail.contains(
                &DataError::NonFinite {
                    field: "obs",
                    index: 0
                }
                .to_string()
            )
        );
        r.count_undecodable();
        assert_eq!(r.stats().rejected(RejectReason::Undecodable), 1);
    }
}
