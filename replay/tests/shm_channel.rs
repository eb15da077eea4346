//! The segment channel over real shared memory, publishers and subscriber on threads of one
//! process. Every test uses its own run name and resource prefix, and checks that it left
//! nothing behind.

mod common;

use std::collections::BTreeMap;
use std::mem::MaybeUninit;
use std::time::{Duration, Instant};

use common::{assert_clean, segment, unique_config};
use iceoryx2::prelude::*;
use mscv_replay::ReplayError;
use mscv_replay::shm::{
    ChannelConfig, LAYOUT_VERSION, SEGMENT_MAGIC, SegmentPublisher, SegmentSubscriber, WireHeader,
};
use mscv_types::{DataError, Segment};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Receives until `n` segments (or errors) arrived or `timeout` passed.
fn receive_n(
    subscriber: &SegmentSubscriber,
    n: usize,
    timeout: Duration,
) -> Vec<Result<Segment, ReplayError>> {
    let start = Instant::now();
    let mut out = Vec::new();
    while out.len() < n && start.elapsed() < timeout {
        match subscriber.receive_timeout(Duration::from_millis(50)) {
            Ok(Some(s)) => out.push(Ok(s)),
            Ok(None) => {}
            Err(e) => out.push(Err(e)),
        }
    }
    out
}

#[test]
fn delivers_many_segments_of_varying_lengths_in_order_without_loss() {
    let mut config = unique_config("roundtrip");
    // a small buffer makes publishers wait on the subscriber, a small initial payload makes them
    // grow their memory several times
    config.subscriber_buffer = 4;
    config.initial_payload_len = 64;
    let (actors, per_actor) = (2u32, 300u64);
    let lengths = move |actor: u32| -> Vec<usize> {
        let mut rng = ChaCha8Rng::seed_from_u64(actor as u64);
        (0..per_actor).map(|_| rng.random_range(1..=1500)).collect()
    };
    let subscriber = SegmentSubscriber::new(&config).unwrap();
    let senders: Vec<_> = (0..actors)
        .map(|actor| {
            let config = config.clone();
            std::thread::spawn(move || {
                let publisher = SegmentPublisher::new(&config).unwrap();
                for (seq, len) in lengths(actor).into_iter().enumerate() {
                    publisher
                        .send(&segment(actor, seq as u64, len, 11, 3))
                        .unwrap();
                }
            })
        })
        .collect();
    let received = receive_n(
        &subscriber,
        (actors as u64 * per_actor) as usize,
        Duration::from_secs(120),
    );
    for s in senders {
        s.join().unwrap();
    }
    let mut next: BTreeMap<u32, u64> = BTreeMap::new();
    for r in received.iter() {
        let s = r.as_ref().unwrap();
        let seq = next.entry(s.header.actor_id).or_default();
        assert_eq!(
            s.header.seq, *seq,
            "actor {} out of order",
            s.header.actor_id
        );
        let len = lengths(s.header.actor_id)[*seq as usize];
        assert_eq!(*s, segment(s.header.actor_id, *seq, len, 11, 3));
        *seq += 1;
    }
    assert_eq!(next, (0..actors).map(|a| (a, per_actor)).collect());
    assert_eq!(subscriber.receive().unwrap(), None);
    drop(subscriber);
    assert_clean(&config);
}

/// The raw ports of a peer; kept alive until the samples were received.
type RawPeer = (
    iceoryx2::port::publisher::Publisher<ipc_threadsafe::Service, [f32], WireHeader>,
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        ipc_threadsafe::Service,
        [f32],
        WireHeader,
    >,
    Node<ipc_threadsafe::Service>,
);

/// Publishes the raw wire format, as a peer from another build would write it.
fn send_raw(
    config: &ChannelConfig,
    samples: &[(WireHeader, Vec<f32>)],
) -> Result<RawPeer, Box<dyn std::error::Error>> {
    let node = NodeBuilder::new()
        .config(&config.iceoryx_config()?)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc_threadsafe::Service>()?;
    let service = node
        .service_builder(&ServiceName::new(&config.service_name())?)
        .publish_subscribe::<[f32]>()
        .user_header::<WireHeader>()
        .open()?;
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(1024)
        .create()?;
    for (header, payload) in samples {
        let mut sample = publisher.loan_slice_uninit(payload.len())?;
        *sample.user_header_mut() = *header;
        for (d, &s) in sample.payload_mut().iter_mut().zip(payload) {
            *d = MaybeUninit::new(s);
        }
        // SAFETY: every element was written above
        let sample = unsafe { sample.assume_init() };
        sample.send()?;
    }
    Ok((publisher, service, node))
}

#[test]
fn rejects_a_header_of_another_layout_and_goes_on_with_the_next_sample() {
    let config = unique_config("layout");
    let subscriber = SegmentSubscriber::new(&config).unwrap();
    let good = segment(0, 0, 5, 11, 3);
    let mut payload = Vec::new();
    good.to_payload(&mut payload);
    let mut newer = WireHeader::new(&good.header);
    newer.layout_version = LAYOUT_VERSION + 1;
    let mut foreign = WireHeader::new(&good.header);
    foreign.magic = 0xdead_beef;
    let mut short = payload.clone();
    short.pop();
    let peer = send_raw(
        &config,
        &[
            (newer, payload.clone()),
            (foreign, payload.clone()),
            (WireHeader::new(&good.header), short),
            (WireHeader::new(&good.header), payload.clone()),
        ],
    )
    .unwrap();
    let received = receive_n(&subscriber, 4, Duration::from_secs(10));
    assert_eq!(received.len(), 4);
    assert!(matches!(
        &received[0],
        Err(ReplayError::HeaderMismatch { layout, expected_layout, .. })
            if *layout == LAYOUT_VERSION + 1 && *expected_layout == LAYOUT_VERSION
    ));
    assert!(matches!(
        &received[1],
        Err(ReplayError::HeaderMismatch { magic: 0xdead_beef, expected_magic, .. })
            if *expected_magic == SEGMENT_MAGIC
    ));
    assert!(matches!(
        &received[2],
        Err(ReplayError::Data(DataError::BadShape {
            field: "payload",
            ..
        }))
    ));
    assert!(
        received[..3]
            .iter()
            .all(|r| r.as_ref().unwrap_err().is_sample_error())
    );
    assert_eq!(received[3].as_ref().unwrap(), &good);
    drop((peer, subscriber));
    assert_clean(&config);
}

/// The header of an older build: same type name, another size.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("MscvSegmentHeader")]
struct OldHeader {
    magic: u32,
    layout_version: u32,
    actor_id: u32,
}

#[test]
fn refuses_to_open_a_service_whose_header_type_has_another_size() {
    let config = unique_config("oldheader");
    let node = NodeBuilder::new()
        .config(&config.iceoryx_config().unwrap())
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc_threadsafe::Service>()
        .unwrap();
    let service = node
        .service_builder(&ServiceName::new(&config.service_name()).unwrap())
        .publish_subscribe::<[f32]>()
        .user_header::<OldHeader>()
        .enable_safe_overflow(false)
        .create()
        .unwrap();
    let e = SegmentSubscriber::new(&config).unwrap_err();
    assert!(matches!(e, ReplayError::IncompatibleService { .. }), "{e}");
    let e = SegmentPublisher::new(&config).unwrap_err();
    assert!(matches!(e, ReplayError::IncompatibleService { .. }), "{e}");
    assert!(e.to_string().contains("another version"), "{e}");
    drop(service);
    drop(node);
    assert_clean(&config);
}

#[test]
fn a_publisher_without_subscriber_says_so_instead_of_dropping_silently() {
    let config = unique_config("nosub");
    let publisher = SegmentPublisher::new(&config).unwrap();
    assert_eq!(publisher.subscriber_count(), 0);
    let e = publisher.send(&segment(0, 0, 3, 11, 3)).unwrap_err();
    assert!(matches!(e, ReplayError::NoSubscriber { .. }), "{e}");
    let e = publisher
        .wait_for_subscriber(Duration::from_millis(20))
        .unwrap_err();
    assert!(matches!(e, ReplayError::NoSubscriber { .. }));
    // a subscriber that comes and goes leaves the publisher without one again
    let subscriber = SegmentSubscriber::new(&config).unwrap();
    publisher
        .wait_for_subscriber(Duration::from_secs(5))
        .unwrap();
    publisher.send(&segment(0, 0, 3, 11, 3)).unwrap();
    drop(subscriber);
    let e = publisher.send(&segment(0, 1, 3, 11, 3)).unwrap_err();
    assert!(matches!(e, ReplayError::NoSubscriber { .. }), "{e}");
    drop(publisher);
    assert_clean(&config);
}

#[test]
fn a_subscriber_that_stops_draining_makes_sends_time_out_instead_of_blocking() {
    let mut config = unique_config("stuck");
    config.subscriber_buffer = 2;
    config.send_timeout_ms = 200;
    let subscriber = SegmentSubscriber::new(&config).unwrap();
    let publisher = SegmentPublisher::new(&config).unwrap();
    let mut seq = 0;
    let timed_out = loop {
        let start = Instant::now();
        match publisher.send(&segment(0, seq, 10, 11, 3)) {
            Ok(()) => seq += 1,
            Err(e) => break (e, start.elapsed()),
        }
        assert!(seq < 100, "the buffer never filled");
    };
    assert!(
        matches!(timed_out.0, ReplayError::DeliveryTimeout(d) if d == Duration::from_millis(200)),
        "{}",
        timed_out.0
    );
    assert!(
        timed_out.1 >= Duration::from_millis(200),
        "{:?}",
        timed_out.1
    );
    assert!(timed_out.1 < Duration::from_secs(5), "{:?}", timed_out.1);
    // once the subscriber drains, delivery resumes; the timed-out segment was not delivered
    let drained = receive_n(&subscriber, seq as usize, Duration::from_secs(5));
    assert_eq!(drained.len(), seq as usize);
    publisher.send(&segment(0, seq, 10, 11, 3)).unwrap();
    let next = subscriber
        .receive_timeout(Duration::from_secs(5))
        .unwrap()
        .unwrap();
    assert_eq!(next.header.seq, seq);
    drop((publisher, subscriber));
    assert_clean(&config);
}

#[test]
fn a_broken_segment_is_refused_at_the_publisher() {
    let config = unique_config("broken");
    let subscriber = SegmentSubscriber::new(&config).unwrap();
    let publisher = SegmentPublisher::new(&config).unwrap();
    let mut s = segment(0, 0, 4, 11, 3);
    s.rewards[2] = f32::NAN;
    assert!(matches!(
        publisher.send(&s),
        Err(ReplayError::Data(DataError::NonFinite { .. }))
    ));
    let mut s = segment(0, 0, 4, 11, 3);
    s.actions.pop();
    assert!(matches!(
        publisher.send(&s),
        Err(ReplayError::Data(DataError::BadShape { .. }))
    ));
    assert_eq!(subscriber.receive().unwrap(), None);
    drop((publisher, subscriber));
    assert_clean(&config);
}

#[test]
fn two_runs_on_one_machine_do_not_mix() {
    let a = unique_config("runa");
    let mut b = a.clone();
    b.run = format!("{}-other", a.run);
    let sub_a = SegmentSubscriber::new(&a).unwrap();
    let sub_b = SegmentSubscriber::new(&b).unwrap();
    let pub_a = SegmentPublisher::new(&a).unwrap();
    assert_ne!(pub_a.service_name(), b.service_name());
    pub_a.send(&segment(0, 0, 3, 11, 3)).unwrap();
    assert!(
        sub_a
            .receive_timeout(Duration::from_secs(5))
            .unwrap()
            .is_some()
    );
    assert_eq!(
        sub_b.receive_timeout(Duration::from_millis(100)).unwrap(),
        None
    );
    drop((pub_a, sub_a, sub_b));
    assert_clean(&a);
}

#[test]
fn a_dropped_publisher_leaves_its_sent_segments_readable() {
    let config = unique_config("dropped");
    let subscriber = SegmentSubscriber::new(&config).unwrap();
    // replay polls on its own thread while the publisher comes and goes
    let receiver = std::thread::spawn(move || {
        let received = receive_n(&subscriber, 4, Duration::from_secs(20));
        (subscriber, received)
    });
    for seq in 0..3 {
        let publisher = SegmentPublisher::new(&config).unwrap();
        publisher.send(&segment(0, seq, 7, 11, 3)).unwrap();
        // dropped right after its one send: it lingers until the subscriber could map it
    }
    let publisher = SegmentPublisher::new(&config).unwrap();
    publisher.send(&segment(0, 3, 700, 11, 3)).unwrap();
    drop(publisher);
    let (subscriber, received) = receiver.join().unwrap();
    let segments: Vec<Segment> = received.into_iter().map(|r| r.unwrap()).collect();
    assert_eq!(
        segments,
        vec![
            segment(0, 0, 7, 11, 3),
            segment(0, 1, 7, 11, 3),
            segment(0, 2, 7, 11, 3),
            segment(0, 3, 700, 11, 3)
        ]
    );
    drop(subscriber);
    assert_clean(&config);
}

#[test]
fn reads_a_segment_in_place_as_its_payload() {
    let config = unique_config("inplace");
    let subscriber = SegmentSubscriber::new(&config).unwrap();
    let publisher = SegmentPublisher::new(&config).unwrap();
    let sent = segment(3, 0, 40, 11, 3);
    publisher.send(&sent).unwrap();
    let start = Instant::now();
    let view = loop {
        if let Some(v) = subscriber
            .receive_with(|header, payload| (*header, payload.to_vec()))
            .unwrap()
        {
            break v;
        }
        assert!(start.elapsed() < Duration::from_secs(5), "nothing arrived");
    };
    let mut payload = Vec::new();
    sent.to_payload(&mut payload);
    assert_eq!(view, (sent.header, payload));
    drop((publisher, subscriber));
    assert_clean(&config);
}
