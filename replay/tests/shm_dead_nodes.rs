//! Processes killed with SIGKILL in the middle of a stream. A dead publisher's stale
//! shared-memory resources are found and removed by the next subscriber, and a new pair on the
//! same run works as if nothing happened. A dead subscriber makes its publisher's sends time out
//! instead of blocking, and a new subscriber takes over.
//!
//! The child process is this test binary itself, started again with `--exact` on the test at
//! hand and environment variables that turn that test into the child's main loop.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::{assert_clean, leftovers, segment, unique_config};
use iceoryx2::prelude::*;
use mscv_replay::ReplayError;
use mscv_replay::shm::{ChannelConfig, SegmentPublisher, SegmentSubscriber};

const CHILD_RUN: &str = "MSCV_REPLAY_TEST_CHILD_RUN";
const CHILD_PREFIX: &str = "MSCV_REPLAY_TEST_CHILD_PREFIX";
const CHILD_BUFFER: &str = "MSCV_REPLAY_TEST_CHILD_BUFFER";
const CHILD_TIMEOUT: &str = "MSCV_REPLAY_TEST_CHILD_TIMEOUT_MS";

/// The config the parent handed to this process, if this process is a child.
fn child_config() -> Option<ChannelConfig> {
    let (run, prefix) = (
        std::env::var(CHILD_RUN).ok()?,
        std::env::var(CHILD_PREFIX).ok()?,
    );
    let mut config = ChannelConfig::new(run);
    config.resource_prefix = Some(prefix);
    config.subscriber_buffer = std::env::var(CHILD_BUFFER).ok()?.parse().ok()?;
    config.send_timeout_ms = std::env::var(CHILD_TIMEOUT).ok()?.parse().ok()?;
    Some(config)
}

/// Starts this binary again, running only `test` as the child for `config`.
fn spawn_child(test: &str, config: &ChannelConfig) -> (KillOnDrop, impl Iterator<Item = String>) {
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args([test, "--exact", "--nocapture", "--test-threads=1"])
        .env(CHILD_RUN, &config.run)
        .env(CHILD_PREFIX, config.resource_prefix.as_deref().unwrap())
        .env(CHILD_BUFFER, config.subscriber_buffer.to_string())
        .env(CHILD_TIMEOUT, config.send_timeout_ms.to_string())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    (
        KillOnDrop(child),
        BufReader::new(stdout).lines().map_while(Result::ok),
    )
}

/// The publishing child: publishes segments until killed (or, should the parent die first, for
/// 60 s).
fn publisher_child(config: ChannelConfig) {
    let publisher = SegmentPublisher::new(&config).unwrap();
    println!("node {:x} pid {}", publisher.node_id(), std::process::id());
    let start = Instant::now();
    let (mut seq, mut failures) = (0, 0);
    while start.elapsed() < Duration::from_secs(60) {
        match publisher.send(&segment(7, seq, 50 + (seq as usize % 13) * 40, 11, 3)) {
            Ok(()) => seq += 1,
            Err(e) => {
                if failures == 0 {
                    eprintln!("child send failed: {e}");
                }
                failures += 1;
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// Kills the child if the test fails before it does.
struct KillOnDrop(Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn node_is_listed(config: &ChannelConfig, id: u128) -> Option<&'static str> {
    let mut found = None;
    Node::<ipc_threadsafe::Service>::list(&config.iceoryx_config().unwrap(), |state| {
        if state.node_id().value() == id {
            found = Some(match state {
                NodeState::Alive(_) => "alive",
                NodeState::Dead(_) => "dead",
                NodeState::Inaccessible(_) => "inaccessible",
                NodeState::Undefined(_) => "undefined",
            });
        }
        CallbackProgression::Continue
    })
    .unwrap();
    found
}

#[test]
fn a_publisher_killed_mid_stream_is_cleaned_up_and_breaks_nothing() {
    if let Some(config) = child_config() {
        publisher_child(config);
        return;
    }
    let config = unique_config("killed");
    let old_subscriber = SegmentSubscriber::new(&config).unwrap();

    let (mut child, mut lines) = spawn_child(
        "a_publisher_killed_mid_stream_is_cleaned_up_and_breaks_nothing",
        &config,
    );
    let (node_id, pid) = lines
        .find_map(|line| {
            // the harness prints "test <name> ... " on the same line first
            let rest = &line[line.find("node ")? + "node ".len()..];
            let (id, pid) = rest.split_once(" pid ")?;
            Some((u128::from_str_radix(id, 16).ok()?, pid.parse::<i64>().ok()?))
        })
        .expect("the child never announced its node");

    // receive a good part of the stream, gapless and in order, then kill the child mid-stream
    let mut next = 0;
    let start = Instant::now();
    while next < 40 {
        assert!(start.elapsed() < Duration::from_secs(30), "stream stalled");
        if let Some(s) = old_subscriber
            .receive_timeout(Duration::from_millis(100))
            .unwrap()
        {
            assert_eq!(s, segment(7, next, 50 + (next as usize % 13) * 40, 11, 3));
            next += 1;
        }
    }
    child.0.kill().unwrap();
    child.0.wait().unwrap();
    // what was delivered before the kill is still readable, still in order
    while let Some(s) = old_subscriber
        .receive_timeout(Duration::from_millis(100))
        .unwrap()
    {
        assert_eq!(s.header.seq, next);
        next += 1;
    }
    assert_eq!(node_is_listed(&config, node_id), Some("dead"));
    drop(old_subscriber);
    // the dead node's files are still there (iceoryx2 names them by the node id)
    let prefix = config.resource_prefix.as_deref().unwrap();
    let stale: Vec<_> = leftovers(prefix)
        .into_iter()
        .chain(
            std::fs::read_dir("/tmp/iceoryx2/nodes")
                .unwrap()
                .flatten()
                .map(|e| e.path()),
        )
        .filter(|p| p.to_string_lossy().contains(&node_id.to_string()))
        .collect();
    assert!(!stale.is_empty());

    // the next subscriber finds the dead node and removes what it left
    let subscriber = SegmentSubscriber::new(&config).unwrap();
    let cleaned = &subscriber.startup_cleanup().cleaned;
    assert_eq!(cleaned.len(), 1, "{:?}", subscriber.startup_cleanup());
    assert_eq!(cleaned[0].id, node_id);
    assert_eq!(cleaned[0].pid, Some(pid));
    assert!(subscriber.startup_cleanup().failed.is_empty());
    assert_eq!(node_is_listed(&config, node_id), None);
    assert!(stale.iter().all(|p| !p.exists()), "{stale:?}");
    assert_eq!(subscriber.publisher_count(), 0);

    // and a new publisher on the same run delivers everything, as the first one did
    let publisher = SegmentPublisher::new(&config).unwrap();
    for seq in 0..50 {
        publisher.send(&segment(8, seq, 1000, 11, 3)).unwrap();
        let s = subscriber
            .receive_timeout(Duration::from_secs(5))
            .unwrap()
            .unwrap();
        assert_eq!(s, segment(8, seq, 1000, 11, 3));
    }
    assert!(subscriber.cleanup_dead_nodes().cleaned.is_empty());
    drop((publisher, subscriber));
    assert_clean(&config);
}

/// The subscribing child: receives five segments, says so, and then stops receiving, until
/// killed (or for 60 s).
fn subscriber_child(config: ChannelConfig) {
    let subscriber = SegmentSubscriber::new(&config).unwrap();
    println!("subscribed");
    let mut got = 0;
    let start = Instant::now();
    while got < 5 && start.elapsed() < Duration::from_secs(60) {
        if let Some(s) = subscriber
            .receive_timeout(Duration::from_millis(100))
            .unwrap()
        {
            assert_eq!(s.header.seq, got);
            got += 1;
        }
    }
    println!("received {got}");
    std::thread::sleep(Duration::from_secs(60).saturating_sub(start.elapsed()));
}

#[test]
fn a_killed_subscriber_makes_sends_time_out_and_a_new_one_takes_over() {
    if let Some(config) = child_config() {
        subscriber_child(config);
        return;
    }
    let mut config = unique_config("deadsub");
    config.subscriber_buffer = 4;
    config.send_timeout_ms = 300;
    let publisher = SegmentPublisher::new(&config).unwrap();
    let (mut child, mut lines) = spawn_child(
        "a_killed_subscriber_makes_sends_time_out_and_a_new_one_takes_over",
        &config,
    );
    assert!(lines.any(|l| l.contains("subscribed")));
    publisher
        .wait_for_subscriber(Duration::from_secs(10))
        .unwrap();
    for seq in 0..5 {
        publisher.send(&segment(1, seq, 100, 11, 3)).unwrap();
    }
    assert!(lines.any(|l| l.contains("received 5")));
    child.0.kill().unwrap();
    child.0.wait().unwrap();

    // the dead subscriber still counts, its buffer fills, and then sends fail in bounded time
    let mut seq = 5;
    let start = Instant::now();
    let e = loop {
        match publisher.send(&segment(1, seq, 100, 11, 3)) {
            Ok(()) => seq += 1,
            Err(e) => break e,
        }
        assert!(seq < 100, "the dead subscriber's buffer never filled");
    };
    assert!(matches!(e, ReplayError::DeliveryTimeout(_)), "{e}");
    assert!(
        start.elapsed() < Duration::from_secs(5),
        "{:?}",
        start.elapsed()
    );

    // a new subscriber removes the dead one, and the same publisher delivers to it
    let subscriber = SegmentSubscriber::new(&config).unwrap();
    assert_eq!(subscriber.startup_cleanup().cleaned.len(), 1);
    publisher.send(&segment(1, seq, 100, 11, 3)).unwrap();
    let s = subscriber
        .receive_timeout(Duration::from_secs(5))
        .unwrap()
        .unwrap();
    assert_eq!(s, segment(1, seq, 100, 11, 3));
    assert_eq!(publisher.subscriber_count(), 1);
    drop((publisher, subscriber));
    assert_clean(&config);
}
