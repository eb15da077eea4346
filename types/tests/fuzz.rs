//! Property tests over the segment decoder: whatever header and payload shared memory holds,
//! decoding answers with a segment or an error, never a panic.

use mscv_types::{Segment, SegmentHeader};
use proptest::prelude::*;

fn header() -> impl Strategy<Value = SegmentHeader> {
    (
        any::<u32>(),
        any::<u64>(),
        prop_oneof![0u32..40, any::<u32>()],
        prop_oneof![0u32..12, any::<u32>()],
        prop_oneof![0u32..6, any::<u32>()],
        any::<u32>(),
        any::<f64>(),
    )
        .prop_map(
            |(actor, seq, len, obs_dim, act_dim, flags, ret)| SegmentHeader {
                actor_id: actor,
                env_index: actor % 7,
                episode: seq / 3,
                seq,
                policy_version: seq % 11,
                start_step: actor / 5,
                len,
                obs_dim,
                act_dim,
                flags,
                episode_return: ret,
                ..SegmentHeader::default()
            },
        )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn any_header_and_payload_decode_or_fail_cleanly(
        h in header(),
        payload in prop::collection::vec(any::<f32>(), 0..600),
    ) {
        if let Ok(s) = Segment::from_payload(h, &payload) {
            prop_assert!(s.validate().is_ok());
            let mut out = Vec::new();
            s.to_payload(&mut out);
            prop_assert_eq!(out.len(), payload.len());
        }
    }

    #[test]
    fn a_payload_of_the_headers_size_decodes_when_finite(
        len in 1u32..20, n in 1u32..8, m in 1u32..4, seed in any::<u64>(),
    ) {
        let h = SegmentHeader { len, obs_dim: n, act_dim: m, ..SegmentHeader::default() };
        let k = Segment::payload_len_for(len as usize, n as usize, m as usize);
        let payload: Vec<f32> = (0..k).map(|i| ((i as u64 ^ seed) % 97) as f32 * 0.01).collect();
        let s = Segment::from_payload(h, &payload).unwrap();
        prop_assert_eq!(s.len(), len as usize);
    }
}
