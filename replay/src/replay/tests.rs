//! The replay table's unit tests: admission, streams, sampling and batches, on the private
//! state they check.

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
fn refused_segments_in_order_are_not_counted_as_loss_and_move_nothing() {
    let mut r = replay(100);
    r.set_latest_version(9);
    r.insert(seg(0, 0, 9, 2, flags::EPISODE_START, 0)).unwrap();
    assert!(r.insert(seg(0, 1, 1, 2, 0, 0)).is_err());
    assert!(r.insert(seg(0, 2, 10, 2, 0, 0)).is_err());
    // the refused one, sent again once its version is announced, is still taken
    r.set_latest_version(10);
    r.insert(seg(0, 2, 10, 2, 0, 0)).unwrap();
    r.insert(seg(0, 3, 9, 2, 0, 0)).unwrap();
    let s = r.stats();
    assert_eq!((s.sequence_gaps, s.lost_segments, s.segments), (0, 0, 3));
}

#[test]
fn a_restart_refused_for_its_version_still_forgets_the_old_numbering() {
    let mut r = replay(100);
    r.set_latest_version(3);
    for seq in 0..5 {
        let fl = if seq == 0 { flags::EPISODE_START } else { 0 };
        r.insert(seg(0, seq, 3, 2, fl, 0)).unwrap();
    }
    // restarted with a version replay has not heard of yet
    assert_eq!(
        reason(r.insert(seg(0, 0, 4, 2, flags::EPISODE_START, 1))),
        RejectReason::FutureVersion
    );
    r.set_latest_version(4);
    // its next segments are not out of order behind seq 4, nor is anything counted lost
    r.insert(seg(0, 1, 4, 2, 0, 1)).unwrap();
    r.insert(seg(0, 2, 4, 2, 0, 1)).unwrap();
    let s = r.stats();
    assert_eq!(s.rejected(RejectReason::OutOfOrder), 0);
    assert_eq!((s.restarts, s.lost_segments, s.segments), (1, 0, 7));
}

#[test]
fn a_forged_jump_of_the_sequence_is_refused_and_the_real_stream_goes_on() {
    let mut r = replay(1000);
    r.insert(seg(0, 0, 0, 2, flags::EPISODE_START, 0)).unwrap();
    r.insert(seg(0, 1, 0, 2, 0, 0)).unwrap();
    let e = r.insert(seg(0, u64::MAX, 0, 2, 0, 0)).unwrap_err();
    assert_eq!(e.reason, RejectReason::SeqJump);
    assert!(e.detail.contains("max_seq_gap 4096"), "{}", e.detail);
    // a forged segment refused for its content does not move the stream either
    let mut bad = seg(0, 2, 0, 2, 0, 0);
    bad.rewards[0] = 1e9;
    assert_eq!(reason(r.insert(bad)), RejectReason::OutOfBounds);
    for seq in 2..50 {
        r.insert(seg(0, seq, 0, 2, 0, 0)).unwrap();
    }
    // the largest gap that is still loss: 4096 segments
    r.insert(seg(0, 49 + 4097, 0, 2, 0, 0)).unwrap();
    let s = r.stats();
    assert_eq!(s.rejected(RejectReason::SeqJump), 1);
    assert_eq!(s.rejected(RejectReason::OutOfOrder), 0);
    assert_eq!((s.sequence_gaps, s.lost_segments), (1, 4096));
}

#[test]
fn streams_are_bounded_by_forgetting_the_least_recent() {
    let mut config = ReplayConfig::new(N, M);
    config.max_streams = 3;
    let mut r = Replay::new(config).unwrap();
    for actor in 0..3 {
        r.insert(seg(actor, 0, 0, 2, flags::EPISODE_START, 0))
            .unwrap();
    }
    r.insert(seg(0, 1, 0, 2, 0, 0)).unwrap();
    // a fourth forgets actor 1, the least recently accepted
    r.insert(seg(3, 0, 0, 2, flags::EPISODE_START, 0)).unwrap();
    let s = r.stats();
    assert_eq!((s.streams, s.evicted_streams), (3, 1));
    // actor 1 comes back as first seen: any seq, nothing lost
    r.insert(seg(1, 7, 0, 2, 0, 0)).unwrap();
    // and actor 0 was kept: its next seq follows on
    r.insert(seg(0, 2, 0, 2, 0, 0)).unwrap();
    let s = r.stats();
    assert_eq!(
        (s.evicted_streams, s.lost_segments, s.sequence_gaps),
        (2, 0, 0)
    );
    // refused segments never create a stream
    let mut bad = seg(9, 0, 0, 2, flags::EPISODE_START, 0);
    bad.header.obs_dim = 5;
    assert!(r.insert(bad).is_err());
    assert_eq!(r.stats().streams, 3);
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
