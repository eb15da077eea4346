//! Property tests over every proto-to-domain conversion: any bytes that decode as a message,
//! and messages with any dimensions and array sizes, convert to a domain value or an error,
//! never a panic.

use mscv_proto::v1;
use mscv_types::{Batch, Segment, TransitionBatch, WindowBatch};
use proptest::prelude::*;
use prost::Message;

fn floats(max: usize) -> impl Strategy<Value = Vec<f32>> {
    prop::collection::vec(
        prop_oneof![-10.0f32..10.0, Just(f32::NAN), Just(f32::INFINITY)],
        0..max,
    )
}

fn dim() -> impl Strategy<Value = u32> {
    prop_oneof![0u32..6, Just(u32::MAX), any::<u32>()]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn any_bytes_decode_and_convert_or_fail_cleanly(bytes in prop::collection::vec(any::<u8>(), 0..300)) {
        if let Ok(m) = v1::Segment::decode(bytes.as_slice()) {
            let _ = Segment::try_from(m);
        }
        if let Ok(m) = v1::Batch::decode(bytes.as_slice()) {
            let _ = Batch::try_from(m);
        }
        if let Ok(m) = v1::WindowBatch::decode(bytes.as_slice()) {
            let _ = WindowBatch::try_from(m);
        }
        if let Ok(m) = v1::TransitionBatch::decode(bytes.as_slice()) {
            let _ = TransitionBatch::try_from(m);
        }
    }

    #[test]
    fn window_batches_of_any_shape_convert_or_fail_cleanly(
        k in dim(), n in dim(), a in dim(), obs in floats(40), actions in floats(20), rewards in floats(12),
    ) {
        let m = v1::WindowBatch { k, obs_dim: n, act_dim: a, obs, actions, rewards };
        if let Ok(w) = WindowBatch::try_from(m) {
            prop_assert!(w.k >= 1);
        }
    }

    #[test]
    fn batches_and_transitions_of_any_shape_convert_or_fail_cleanly(
        n in dim(), a in dim(), obs in floats(30), acts in floats(12), r in floats(8),
        flags in prop::collection::vec(any::<bool>(), 0..8), boot in floats(10),
    ) {
        let b = v1::Batch {
            policy_version: 1,
            obs_dim: n,
            act_dim: a,
            obs: obs.clone(),
            noise: acts.clone(),
            actions: acts.clone(),
            logp: r.clone(),
            rewards: r.clone(),
            boundary: flags.clone(),
            terminated: flags.iter().map(|f| !f).collect(),
            bootstrap_obs: boot,
            episode_returns: vec![1.0],
            episode_lengths: vec![3],
        };
        let _ = Batch::try_from(b);
        let t = v1::TransitionBatch {
            obs_dim: n,
            act_dim: a,
            obs: obs.clone(),
            actions: acts,
            rewards: r.clone(),
            next_obs: obs,
            terminated: flags,
            logp: r.clone(),
            policy_version: r.iter().map(|_| 1).collect(),
        };
        let _ = TransitionBatch::try_from(t);
    }
}
