//! The data that moves between components: what an actor records, what a learner consumes.
//!
//! # Layout
//! - [`Segment`]: a contiguous run of steps of one episode of one environment, all acted by one
//!   policy version. Actors write segments; replay stores them.
//! - [`Batch`]: segments of one policy version laid end to end in trajectory order, the input of
//!   one policy update (ALGORITHM.md, "The policy update, one iteration").
//!
//! - [`durable`]: the one atomic, durable file write every component uses.
//!
//! Every step records what ALGORITHM.md asks for: s_t, eps_t, a_t, log pi_old(a_t|s_t), r_t, the
//! flags, the acting policy version, and the observation after the segment's last step (the true
//! final observation on termination or truncation, needed to bootstrap).
//!
//! Observations here are raw (unnormalized) and `f32`: the environments compute in `f64`, the
//! networks in `f32`, and the conversion happens once, in the actor.

pub mod durable;

use serde::{Deserialize, Serialize};

/// Why a segment or batch was refused. Each variant is a reason replay counts separately.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DataError {
    #[error("bad shape: {field} has {got} values, expected {expected}")]
    BadShape {
        field: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("empty segment")]
    Empty,
    #[error("non-finite value in {field} at index {index}")]
    NonFinite { field: &'static str, index: usize },
    #[error("bad flags {0:#x}")]
    BadFlags(u32),
    #[error(
        "dimension mismatch: segment has obs {obs_dim}/act {act_dim}, expected {expected_obs}/{expected_act}"
    )]
    DimMismatch {
        obs_dim: u32,
        act_dim: u32,
        expected_obs: u32,
        expected_act: u32,
    },
    #[error("segment of policy version {got} in a batch of version {expected}")]
    WrongVersion { got: u64, expected: u64 },
}

/// Flags of a segment header.
pub mod flags {
    /// The segment's first step is the first step of an episode.
    pub const EPISODE_START: u32 = 1;
    /// The episode terminated (a true terminal state) after the last step: no bootstrap.
    pub const TERMINATED: u32 = 2;
    /// The episode was truncated by the time limit after the last step: bootstrap from `next_obs`.
    pub const TRUNCATED: u32 = 4;
    pub const ALL: u32 = EPISODE_START | TERMINATED | TRUNCATED;
}

/// Fixed-size description of a segment. `#[repr(C)]` so that it can travel as a shared-memory
/// user header unchanged.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct SegmentHeader {
    /// Which actor process wrote it.
    pub actor_id: u32,
    /// Which of the actor's environments.
    pub env_index: u32,
    /// The environment's episode counter, from 0.
    pub episode: u64,
    /// Per (actor, environment) sequence number, from 0, without gaps: a gap means loss.
    pub seq: u64,
    /// The policy version that chose every action in the segment.
    pub policy_version: u64,
    /// Index within the episode of the segment's first step.
    pub start_step: u32,
    /// Number of steps.
    pub len: u32,
    pub obs_dim: u32,
    pub act_dim: u32,
    /// See [`flags`].
    pub flags: u32,
    /// On episode end: the undiscounted return and the length of the whole episode (all its
    /// segments, whatever version acted). Zero otherwise.
    pub episode_len: u32,
    pub episode_return: f64,
}

impl SegmentHeader {
    pub fn terminated(&self) -> bool {
        self.flags & flags::TERMINATED != 0
    }
    pub fn truncated(&self) -> bool {
        self.flags & flags::TRUNCATED != 0
    }
    /// The episode ended (terminated or truncated) after the segment's last step.
    pub fn episode_end(&self) -> bool {
        self.flags & (flags::TERMINATED | flags::TRUNCATED) != 0
    }
    /// Number of `f32` values of the payload that goes with this header.
    pub fn payload_len(&self) -> usize {
        Segment::payload_len_for(
            self.len as usize,
            self.obs_dim as usize,
            self.act_dim as usize,
        )
    }
}

/// A contiguous run of steps of one episode, acted by one policy version.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    pub header: SegmentHeader,
    /// s_t, `len * obs_dim`.
    pub obs: Vec<f32>,
    /// eps_t, the policy's standard normal noise: a_t = mu(s_t) + exp(log_std) * eps_t.
    pub noise: Vec<f32>,
    /// a_t as sent to the environment, `len * act_dim`.
    pub actions: Vec<f32>,
    /// log pi_old(a_t | s_t), `len`.
    pub logp: Vec<f32>,
    /// r_t, `len`.
    pub rewards: Vec<f32>,
    /// The observation after the last step, `obs_dim`.
    pub next_obs: Vec<f32>,
}

impl Segment {
    /// Payload size in `f32`s, in the order of [`Segment::to_payload`].
    ///
    /// The sizes come from headers in shared memory and on the wire: a size that does not fit
    /// a `usize` saturates to `usize::MAX`, which no payload matches, instead of overflowing.
    pub fn payload_len_for(len: usize, obs_dim: usize, act_dim: usize) -> usize {
        let per_step = obs_dim
            .saturating_add(act_dim.saturating_mul(2))
            .saturating_add(2);
        len.saturating_mul(per_step).saturating_add(obs_dim)
    }

    pub fn len(&self) -> usize {
        self.header.len as usize
    }

    pub fn is_empty(&self) -> bool {
        self.header.len == 0
    }

    /// Checks sizes, flags and finiteness. Replay runs this on every segment it receives.
    pub fn validate(&self) -> Result<(), DataError> {
        let h = &self.header;
        let (len, n, m) = (h.len as usize, h.obs_dim as usize, h.act_dim as usize);
        if len == 0 {
            return Err(DataError::Empty);
        }
        if h.flags & !flags::ALL != 0 || (h.terminated() && h.truncated()) {
            return Err(DataError::BadFlags(h.flags));
        }
        let shapes: [(&'static str, &[f32], usize); 6] = [
            ("obs", &self.obs, len.saturating_mul(n)),
            ("noise", &self.noise, len.saturating_mul(m)),
            ("actions", &self.actions, len.saturating_mul(m)),
            ("logp", &self.logp, len),
            ("rewards", &self.rewards, len),
            ("next_obs", &self.next_obs, n),
        ];
        for (field, v, expected) in shapes {
            if v.len() != expected {
                return Err(DataError::BadShape {
                    field,
                    got: v.len(),
                    expected,
                });
            }
            if let Some(index) = v.iter().position(|x| !x.is_finite()) {
                return Err(DataError::NonFinite { field, index });
            }
        }
        Ok(())
    }

    /// Flattens the arrays into one `f32` payload: obs, noise, actions, logp, rewards, next_obs.
    pub fn to_payload(&self, out: &mut Vec<f32>) {
        out.clear();
        out.reserve(self.header.payload_len());
        for part in [
            &self.obs,
            &self.noise,
            &self.actions,
            &self.logp,
            &self.rewards,
            &self.next_obs,
        ] {
            out.extend_from_slice(part);
        }
    }

    /// The inverse of [`Segment::to_payload`]; checks the payload size against the header and then
    /// validates the segment.
    pub fn from_payload(header: SegmentHeader, payload: &[f32]) -> Result<Self, DataError> {
        let expected = header.payload_len();
        if payload.len() != expected {
            return Err(DataError::BadShape {
                field: "payload",
                got: payload.len(),
                expected,
            });
        }
        let (len, n, m) = (
            header.len as usize,
            header.obs_dim as usize,
            header.act_dim as usize,
        );
        let mut rest = payload;
        let mut take = |k: usize| {
            let (a, b) = rest.split_at(k);
            rest = b;
            a.to_vec()
        };
        let segment = Segment {
            header,
            obs: take(len * n),
            noise: take(len * m),
            actions: take(len * m),
            logp: take(len),
            rewards: take(len),
            next_obs: take(n),
        };
        segment.validate()?;
        Ok(segment)
    }
}

/// Per-step flags of a [`Batch`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StepEnd {
    /// The real trajectory stops after this step (episode end or segment cut): nothing after
    /// this step in the batch belongs to the same trajectory.
    pub boundary: bool,
    /// The episode terminated after this step: its value is zero, no bootstrap.
    pub terminated: bool,
}

/// The on-policy input of one policy update: segments of one version, end to end.
///
/// A trajectory is a maximal run of steps up to a `boundary`. Where a boundary is not a
/// termination (time-limit truncation, or a segment cut by the batch size or a policy change),
/// `bootstrap_obs` holds the observation to bootstrap the value from.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Batch {
    pub policy_version: u64,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub obs: Vec<f32>,
    pub noise: Vec<f32>,
    pub actions: Vec<f32>,
    pub logp: Vec<f32>,
    pub rewards: Vec<f32>,
    pub ends: Vec<StepEnd>,
    /// One observation (`obs_dim` values) per boundary, in order: the observation after the
    /// boundary step (for a terminated step it is stored but never used to bootstrap).
    pub bootstrap_obs: Vec<f32>,
    /// Returns and lengths of the episodes that ended in this batch.
    pub episode_returns: Vec<f64>,
    pub episode_lengths: Vec<u32>,
}

impl Batch {
    pub fn new(policy_version: u64, obs_dim: usize, act_dim: usize) -> Self {
        Batch {
            policy_version,
            obs_dim,
            act_dim,
            ..Default::default()
        }
    }

    /// Number of steps.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    pub fn obs_at(&self, t: usize) -> &[f32] {
        &self.obs[t * self.obs_dim..(t + 1) * self.obs_dim]
    }

    pub fn action_at(&self, t: usize) -> &[f32] {
        &self.actions[t * self.act_dim..(t + 1) * self.act_dim]
    }

    pub fn noise_at(&self, t: usize) -> &[f32] {
        &self.noise[t * self.act_dim..(t + 1) * self.act_dim]
    }

    /// The observation after step `t`: the next row of `obs` inside a trajectory, the stored
    /// bootstrap observation at a boundary. `boundary_index` maps a step to its boundary's row in
    /// `bootstrap_obs`; see [`Batch::boundary_indices`].
    pub fn next_obs_at<'a>(&'a self, t: usize, boundary_index: &[usize]) -> &'a [f32] {
        if self.ends[t].boundary {
            let b = boundary_index[t];
            &self.bootstrap_obs[b * self.obs_dim..(b + 1) * self.obs_dim]
        } else {
            self.obs_at(t + 1)
        }
    }

    /// For each step, the index of the boundary row in `bootstrap_obs` that closes its
    /// trajectory (steps of one trajectory share it).
    pub fn boundary_indices(&self) -> Vec<usize> {
        let mut out = vec![0; self.len()];
        let mut b = self.ends.iter().filter(|e| e.boundary).count();
        for t in (0..self.len()).rev() {
            if self.ends[t].boundary {
                b -= 1;
            }
            out[t] = b;
        }
        out
    }

    /// For each step, how many steps of its trajectory remain from it (1 at a boundary).
    pub fn steps_left(&self) -> Vec<usize> {
        let mut out = vec![0; self.len()];
        let mut left = 0;
        for t in (0..self.len()).rev() {
            left = if self.ends[t].boundary { 1 } else { left + 1 };
            out[t] = left;
        }
        out
    }

    /// Appends a segment (or its first `take` steps, when the batch needs fewer: then the
    /// segment is cut and its last kept step becomes a boundary with the next real observation as
    /// bootstrap).
    pub fn push_segment(&mut self, s: &Segment, take: usize) -> Result<(), DataError> {
        let h = &s.header;
        if h.obs_dim as usize != self.obs_dim || h.act_dim as usize != self.act_dim {
            return Err(DataError::DimMismatch {
                obs_dim: h.obs_dim,
                act_dim: h.act_dim,
                expected_obs: self.obs_dim as u32,
                expected_act: self.act_dim as u32,
            });
        }
        if h.policy_version != self.policy_version {
            return Err(DataError::WrongVersion {
                got: h.policy_version,
                expected: self.policy_version,
            });
        }
        let len = s.len();
        let take = take.min(len);
        if take == 0 {
            return Ok(());
        }
        let (n, m) = (self.obs_dim, self.act_dim);
        self.obs.extend_from_slice(&s.obs[..take * n]);
        self.noise.extend_from_slice(&s.noise[..take * m]);
        self.actions.extend_from_slice(&s.actions[..take * m]);
        self.logp.extend_from_slice(&s.logp[..take]);
        self.rewards.extend_from_slice(&s.rewards[..take]);
        self.ends
            .extend(std::iter::repeat_n(StepEnd::default(), take - 1));
        if take == len {
            self.ends.push(StepEnd {
                boundary: true,
                terminated: h.terminated(),
            });
            self.bootstrap_obs.extend_from_slice(&s.next_obs);
            if h.episode_end() {
                self.episode_returns.push(h.episode_return);
                self.episode_lengths.push(h.episode_len);
            }
        } else {
            self.ends.push(StepEnd {
                boundary: true,
                terminated: false,
            });
            self.bootstrap_obs
                .extend_from_slice(&s.obs[take * n..(take + 1) * n]);
        }
        Ok(())
    }

    /// Splits the batch into at most `parts` batches of whole trajectories, in order, of about
    /// equal steps (fewer when it holds fewer trajectories). Episode returns stay with the
    /// original: the parts are for estimating, not reporting.
    pub fn split_trajectories(&self, parts: usize) -> Vec<Batch> {
        let (n, m) = (self.obs_dim, self.act_dim);
        let parts = parts.max(1);
        let mut out = Vec::new();
        let (mut start, mut boundary) = (0, 0);
        let mut part = Batch::new(self.policy_version, n, m);
        for t in 0..self.len() {
            if !self.ends[t].boundary {
                continue;
            }
            let end = t + 1;
            part.obs.extend_from_slice(&self.obs[start * n..end * n]);
            part.noise
                .extend_from_slice(&self.noise[start * m..end * m]);
            part.actions
                .extend_from_slice(&self.actions[start * m..end * m]);
            part.logp.extend_from_slice(&self.logp[start..end]);
            part.rewards.extend_from_slice(&self.rewards[start..end]);
            part.ends.extend_from_slice(&self.ends[start..end]);
            part.bootstrap_obs
                .extend_from_slice(&self.bootstrap_obs[boundary * n..(boundary + 1) * n]);
            boundary += 1;
            start = end;
            // cut where the running total passes the next 1/parts of the batch
            if end * parts >= (out.len() + 1) * self.len() && out.len() + 1 < parts {
                out.push(std::mem::replace(
                    &mut part,
                    Batch::new(self.policy_version, n, m),
                ));
            }
        }
        if !part.is_empty() {
            out.push(part);
        }
        out
    }

    /// Mean return of the episodes that ended in this batch, if any did.
    pub fn mean_episode_return(&self) -> Option<f64> {
        if self.episode_returns.is_empty() {
            None
        } else {
            Some(self.episode_returns.iter().sum::<f64>() / self.episode_returns.len() as f64)
        }
    }
}

/// A policy as it arrives from another process: the message's own fields beside its weights,
/// before anything has checked that they agree (`mscv_algo::probe::accept_policy` does).
#[derive(Debug, Clone, Copy)]
pub struct WirePolicy<'a> {
    pub version: u64,
    /// The task it was trained for; empty when the sender does not say.
    pub env_id: &'a str,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub weights: &'a [u8],
}

/// Windows of K consecutive real steps for multi-step model training (ALGORITHM.md, "Model
/// training"). A window never crosses an episode end; it may end with one.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct WindowBatch {
    /// Window length K.
    pub k: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// s_t .. s_{t+K} of each window, `count * (K + 1) * obs_dim`.
    pub obs: Vec<f32>,
    /// a_t .. a_{t+K-1}, `count * K * act_dim`.
    pub actions: Vec<f32>,
    /// r_t .. r_{t+K-1}, `count * K`.
    pub rewards: Vec<f32>,
}

impl WindowBatch {
    pub fn count(&self) -> usize {
        self.rewards.len().checked_div(self.k).unwrap_or(0)
    }
}

/// Single transitions (s, a, r, s', terminated, log pi_behaviour(a|s)) for the off-policy value
/// fit (ALGORITHM.md, "Value function").
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TransitionBatch {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub terminated: Vec<bool>,
    /// log-probability of the action under the policy version that acted.
    pub logp: Vec<f32>,
    /// The policy version that acted.
    pub policy_version: Vec<u64>,
}

impl TransitionBatch {
    pub fn count(&self) -> usize {
        self.rewards.len()
    }

    /// The batch cut into consecutive batches of `size` transitions (the last one may be
    /// shorter): one sampled batch serving several minibatch steps.
    pub fn chunks(&self, size: usize) -> impl Iterator<Item = TransitionBatch> + '_ {
        let size = size.max(1);
        let (n, m) = (self.obs_dim, self.act_dim);
        (0..self.count()).step_by(size).map(move |a| {
            let b = (a + size).min(self.count());
            TransitionBatch {
                obs_dim: n,
                act_dim: m,
                obs: self.obs[a * n..b * n].to_vec(),
                actions: self.actions[a * m..b * m].to_vec(),
                rewards: self.rewards[a..b].to_vec(),
                next_obs: self.next_obs[a * n..b * n].to_vec(),
                terminated: self.terminated[a..b].to_vec(),
                logp: self.logp[a..b].to_vec(),
                policy_version: self.policy_version[a..b].to_vec(),
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transition_chunks_cover_the_batch_in_order() {
        let (n, m, count) = (2, 1, 7);
        let t = TransitionBatch {
            obs_dim: n,
            act_dim: m,
            obs: (0..count * n).map(|i| i as f32).collect(),
            actions: (0..count * m).map(|i| -(i as f32)).collect(),
            rewards: (0..count).map(|i| i as f32 * 10.0).collect(),
            next_obs: (0..count * n).map(|i| i as f32 + 0.5).collect(),
            terminated: (0..count).map(|i| i % 3 == 0).collect(),
            logp: (0..count).map(|i| i as f32 * 0.1).collect(),
            policy_version: (0..count as u64).collect(),
        };
        let parts: Vec<_> = t.chunks(3).collect();
        assert_eq!(
            parts.iter().map(|p| p.count()).collect::<Vec<_>>(),
            [3, 3, 1]
        );
        let cat = |f: fn(&TransitionBatch) -> Vec<f32>| -> Vec<f32> {
            parts.iter().flat_map(f).collect()
        };
        assert_eq!(cat(|p| p.obs.clone()), t.obs);
        assert_eq!(cat(|p| p.actions.clone()), t.actions);
        assert_eq!(cat(|p| p.rewards.clone()), t.rewards);
        assert_eq!(cat(|p| p.next_obs.clone()), t.next_obs);
        assert_eq!(cat(|p| p.logp.clone()), t.logp);
        let flags: Vec<bool> = parts.iter().flat_map(|p| p.terminated.clone()).collect();
        assert_eq!(flags, t.terminated);
        assert_eq!(parts[2].policy_version, [6]);
        assert!(parts.iter().all(|p| p.obs_dim == n && p.act_dim == m));
    }

    fn segment(len: usize, flags: u32, version: u64) -> Segment {
        let (n, m) = (2, 1);
        Segment {
            header: SegmentHeader {
                len: len as u32,
                obs_dim: n as u32,
                act_dim: m as u32,
                flags,
                policy_version: version,
                episode_return: 3.0,
                episode_len: len as u32,
                ..Default::default()
            },
            obs: (0..len * n).map(|x| x as f32).collect(),
            noise: vec![0.5; len * m],
            actions: vec![0.25; len * m],
            logp: vec![-1.0; len],
            rewards: vec![1.0; len],
            next_obs: vec![100.0, 101.0],
        }
    }

    /// Parts hold whole trajectories, in order, and together are the batch again.
    #[test]
    fn split_trajectories_keeps_whole_trajectories() {
        let mut batch = Batch::new(7, 2, 1);
        for (i, len) in [5usize, 3, 8, 2, 6, 4].into_iter().enumerate() {
            let flags = if i % 2 == 0 {
                flags::TERMINATED
            } else {
                flags::TRUNCATED
            };
            batch.push_segment(&segment(len, flags, 7), len).unwrap();
        }
        for parts in [1, 2, 3, 4, 6, 10] {
            let split = batch.split_trajectories(parts);
            assert!(split.len() <= parts.min(6), "{parts}: {}", split.len());
            let mut joined = Batch::new(7, 2, 1);
            for p in &split {
                assert!(p.ends.last().unwrap().boundary);
                let boundaries = p.ends.iter().filter(|e| e.boundary).count();
                assert_eq!(p.bootstrap_obs.len(), boundaries * 2);
                joined.obs.extend_from_slice(&p.obs);
                joined.noise.extend_from_slice(&p.noise);
                joined.actions.extend_from_slice(&p.actions);
                joined.logp.extend_from_slice(&p.logp);
                joined.rewards.extend_from_slice(&p.rewards);
                joined.ends.extend_from_slice(&p.ends);
                joined.bootstrap_obs.extend_from_slice(&p.bootstrap_obs);
            }
            joined.episode_returns = batch.episode_returns.clone();
            joined.episode_lengths = batch.episode_lengths.clone();
            assert_eq!(joined, batch, "{parts}");
        }
        assert_eq!(batch.split_trajectories(3).len(), 3);
    }

    #[test]
    fn payload_round_trip_restores_the_segment() {
        let s = segment(3, flags::EPISODE_START | flags::TRUNCATED, 7);
        let mut p = Vec::new();
        s.to_payload(&mut p);
        assert_eq!(p.len(), s.header.payload_len());
        assert_eq!(Segment::from_payload(s.header, &p).unwrap(), s);
    }

    #[test]
    fn validation_rejects_bad_segments_with_a_reason() {
        let mut s = segment(3, 0, 0);
        s.rewards[1] = f32::NAN;
        assert_eq!(
            s.validate(),
            Err(DataError::NonFinite {
                field: "rewards",
                index: 1
            })
        );
        let mut s = segment(3, 0, 0);
        s.logp.pop();
        assert!(matches!(
            s.validate(),
            Err(DataError::BadShape { field: "logp", .. })
        ));
        let s = segment(3, flags::TERMINATED | flags::TRUNCATED, 0);
        assert!(matches!(s.validate(), Err(DataError::BadFlags(_))));
        let s = segment(0, 0, 0);
        assert_eq!(s.validate(), Err(DataError::Empty));
        let s = segment(2, 0, 0);
        let mut p = Vec::new();
        s.to_payload(&mut p);
        p.pop();
        assert!(Segment::from_payload(s.header, &p).is_err());
    }

    #[test]
    fn batch_marks_boundaries_and_bootstraps() {
        let mut b = Batch::new(1, 2, 1);
        b.push_segment(&segment(3, flags::TERMINATED, 1), usize::MAX)
            .unwrap();
        b.push_segment(&segment(4, 0, 1), 2).unwrap();
        assert_eq!(b.len(), 5);
        let ends: Vec<(bool, bool)> = b.ends.iter().map(|e| (e.boundary, e.terminated)).collect();
        assert_eq!(
            ends,
            vec![
                (false, false),
                (false, false),
                (true, true),
                (false, false),
                (true, false)
            ]
        );
        assert_eq!(b.steps_left(), vec![3, 2, 1, 2, 1]);
        let bi = b.boundary_indices();
        assert_eq!(bi, vec![0, 0, 0, 1, 1]);
        // the cut segment bootstraps from its third observation, the real next state
        assert_eq!(b.next_obs_at(4, &bi), &[4.0, 5.0]);
        assert_eq!(b.next_obs_at(2, &bi), &[100.0, 101.0]);
        assert_eq!(b.next_obs_at(0, &bi), &[2.0, 3.0]);
        assert_eq!(b.episode_returns, vec![3.0]);
        assert!(matches!(
            b.push_segment(&segment(1, 0, 2), 1),
            Err(DataError::WrongVersion { .. })
        ));
    }
}
