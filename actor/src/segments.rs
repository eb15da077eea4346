//! Turning a stream of steps into [`Segment`]s: one open segment per environment, closed at an
//! episode end, when it reaches its maximum length, or when the acting policy changes (a segment
//! holds one policy version only, so that replay can assemble on-policy batches).

use mscv_types::{Segment, SegmentHeader, flags};

/// Accumulates the steps of one environment.
#[derive(Debug)]
pub struct SegmentBuilder {
    actor_id: u32,
    env_index: u32,
    obs_dim: usize,
    act_dim: usize,
    max_len: usize,
    episode: u64,
    seq: u64,
    /// Steps of the current episode before the open segment.
    episode_step: u32,
    episode_return: f64,
    open: Option<Segment>,
}

impl SegmentBuilder {
    pub fn new(
        actor_id: u32,
        env_index: u32,
        obs_dim: usize,
        act_dim: usize,
        max_len: usize,
    ) -> Self {
        SegmentBuilder {
            actor_id,
            env_index,
            obs_dim,
            act_dim,
            max_len: max_len.max(1),
            episode: 0,
            seq: 0,
            episode_step: 0,
            episode_return: 0.0,
            open: None,
        }
    }

    /// The next sequence number this builder will assign.
    pub fn next_seq(&self) -> u64 {
        self.seq
    }

    pub fn episode(&self) -> u64 {
        self.episode
    }

    fn open_segment(&mut self, version: u64) -> &mut Segment {
        if self.open.is_none() {
            let start_step = self.episode_step;
            self.open = Some(Segment {
                header: SegmentHeader {
                    actor_id: self.actor_id,
                    env_index: self.env_index,
                    episode: self.episode,
                    seq: 0,
                    policy_version: version,
                    start_step,
                    len: 0,
                    obs_dim: self.obs_dim as u32,
                    act_dim: self.act_dim as u32,
                    flags: if start_step == 0 {
                        flags::EPISODE_START
                    } else {
                        0
                    },
                    episode_len: 0,
                    episode_return: 0.0,
                },
                obs: Vec::with_capacity(self.max_len * self.obs_dim),
                noise: Vec::with_capacity(self.max_len * self.act_dim),
                actions: Vec::with_capacity(self.max_len * self.act_dim),
                logp: Vec::with_capacity(self.max_len),
                rewards: Vec::with_capacity(self.max_len),
                next_obs: Vec::new(),
            });
        }
        self.open.as_mut().expect("opened above")
    }

    fn close(&mut self, next_obs: &[f32], end_flags: u32) -> Option<Segment> {
        let mut s = self.open.take()?;
        s.header.seq = self.seq;
        self.seq += 1;
        s.header.flags |= end_flags;
        s.next_obs = next_obs.to_vec();
        self.episode_step += s.header.len;
        if end_flags != 0 {
            s.header.episode_len = self.episode_step;
            s.header.episode_return = self.episode_return;
            self.episode += 1;
            self.episode_step = 0;
            self.episode_return = 0.0;
        }
        Some(s)
    }

    /// Records one step acted by `version`. If the open segment belongs to another version it is
    /// closed first and returned (cut at `obs`, the state this step starts from).
    #[allow(clippy::too_many_arguments)]
    pub fn push(
        &mut self,
        version: u64,
        obs: &[f32],
        noise: &[f32],
        action: &[f32],
        logp: f32,
        reward: f32,
    ) -> Option<Segment> {
        let cut = match &self.open {
            Some(s) if s.header.policy_version != version => self.close(obs, 0),
            _ => None,
        };
        self.episode_return += reward as f64;
        let s = self.open_segment(version);
        s.obs.extend_from_slice(obs);
        s.noise.extend_from_slice(noise);
        s.actions.extend_from_slice(action);
        s.logp.push(logp);
        s.rewards.push(reward);
        s.header.len += 1;
        cut
    }

    /// Called after a step: closes the segment when the episode ended (with the true final
    /// observation) or when it is full (with the next observation). `terminated` wins over
    /// `truncated` when both hold, since a terminal state must not be bootstrapped.
    pub fn after_step(
        &mut self,
        next_obs: &[f32],
        terminated: bool,
        truncated: bool,
    ) -> Option<Segment> {
        if terminated {
            return self.close(next_obs, flags::TERMINATED);
        }
        if truncated {
            return self.close(next_obs, flags::TRUNCATED);
        }
        let full = self
            .open
            .as_ref()
            .is_some_and(|s| s.header.len as usize >= self.max_len);
        if full { self.close(next_obs, 0) } else { None }
    }

    /// Closes the open segment mid-episode (policy change, batch boundary, shutdown), with
    /// `next_obs` the state the episode continues from.
    pub fn cut(&mut self, next_obs: &[f32]) -> Option<Segment> {
        self.close(next_obs, 0)
    }

    /// Steps in the open segment.
    pub fn open_len(&self) -> usize {
        self.open.as_ref().map_or(0, |s| s.header.len as usize)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(b: &mut SegmentBuilder, v: u64, x: f32) -> Option<Segment> {
        b.push(v, &[x, x], &[0.1], &[0.2], -1.0, 1.0)
    }

    #[test]
    fn an_episode_end_closes_the_segment_with_its_return() {
        let mut b = SegmentBuilder::new(3, 1, 2, 1, 100);
        for i in 0..4 {
            assert!(step(&mut b, 0, i as f32).is_none());
            if i < 3 {
                assert!(b.after_step(&[i as f32 + 1.0; 2], false, false).is_none());
            }
        }
        let s = b.after_step(&[9.0, 9.0], true, true).unwrap();
        s.validate().unwrap();
        assert_eq!(s.header.len, 4);
        assert!(s.header.terminated() && !s.header.truncated());
        assert_eq!(s.header.flags & flags::EPISODE_START, flags::EPISODE_START);
        assert_eq!((s.header.episode_len, s.header.episode_return), (4, 4.0));
        assert_eq!(s.next_obs, vec![9.0, 9.0]);
        assert_eq!(
            (s.header.actor_id, s.header.env_index, s.header.seq),
            (3, 1, 0)
        );
        assert_eq!(b.episode(), 1);
    }

    #[test]
    fn a_policy_change_cuts_the_segment_and_the_episode_continues() {
        let mut b = SegmentBuilder::new(0, 0, 2, 1, 100);
        step(&mut b, 0, 0.0);
        b.after_step(&[1.0; 2], false, false);
        let cut = step(&mut b, 1, 1.0).unwrap();
        assert_eq!(cut.header.policy_version, 0);
        assert_eq!(cut.next_obs, vec![1.0, 1.0]);
        assert!(!cut.header.episode_end());
        let end = b.after_step(&[2.0; 2], false, true).unwrap();
        assert_eq!(end.header.policy_version, 1);
        assert_eq!((end.header.start_step, end.header.seq), (1, 1));
        assert_eq!(end.header.flags, flags::TRUNCATED, "not an episode start");
        assert_eq!(
            (end.header.episode_len, end.header.episode_return),
            (2, 2.0)
        );
    }

    #[test]
    fn a_full_segment_is_closed_with_the_next_observation() {
        let mut b = SegmentBuilder::new(0, 0, 2, 1, 2);
        step(&mut b, 0, 0.0);
        assert!(b.after_step(&[1.0; 2], false, false).is_none());
        step(&mut b, 0, 1.0);
        let s = b.after_step(&[2.0; 2], false, false).unwrap();
        assert_eq!((s.header.len, s.next_obs.clone()), (2, vec![2.0, 2.0]));
        assert!(b.cut(&[3.0; 2]).is_none(), "nothing open");
    }
}
