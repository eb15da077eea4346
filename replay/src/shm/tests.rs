//! The shared-memory channel's unit tests.

use super::*;

#[test]
fn wire_header_round_trips_a_segment_header() {
    let h = SegmentHeader {
        actor_id: 1,
        env_index: 2,
        episode: 3,
        seq: 4,
        policy_version: 5,
        start_step: 6,
        len: 7,
        obs_dim: 8,
        act_dim: 9,
        flags: 10,
        episode_len: 11,
        episode_return: 12.5,
    };
    assert_eq!(WireHeader::new(&h).to_segment_header(), Ok(h));
}

#[test]
fn wire_header_of_another_layout_is_refused() {
    let mut w = WireHeader::new(&SegmentHeader::default());
    w.layout_version = LAYOUT_VERSION + 1;
    assert!(matches!(
        w.to_segment_header(),
        Err(ReplayError::HeaderMismatch { layout, .. }) if layout == LAYOUT_VERSION + 1
    ));
    // a zeroed header (iceoryx2's default before the publisher writes one) is refused too
    assert!(WireHeader::default().to_segment_header().is_err());
}

#[test]
fn run_names_are_validated() {
    assert_eq!(ChannelConfig::new("hopper-seed.1_a").validate(), Ok(()));
    assert_eq!(
        ChannelConfig::new("a").service_name(),
        "mscv/a/segments".to_string()
    );
    for bad in ["", "a/b", "a b", &"x".repeat(65)] {
        assert!(matches!(
            ChannelConfig::new(bad).validate(),
            Err(ReplayError::BadRunName { .. })
        ));
    }
    let mut c = ChannelConfig::new("a");
    c.subscriber_buffer = 0;
    assert!(c.validate().is_err());
    let mut c = ChannelConfig::new("a");
    c.resource_prefix = Some("bad/prefix".into());
    assert!(c.validate().is_err());
}

#[test]
fn ports_can_move_between_threads() {
    fn send_sync<T: Send + Sync>() {}
    send_sync::<SegmentPublisher>();
    send_sync::<SegmentSubscriber>();
}
