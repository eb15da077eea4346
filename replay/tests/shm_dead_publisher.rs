//! A publisher process killed with SIGKILL in the middle of a stream: its stale shared-memory
//! resources are found and removed by the next subscriber, and a new publisher/subscriber pair on
//! the same run works as if nothing happened.
//!
//! The publisher is this test binary itself, started again with `--exact` on this test and an
//! environment variable that turns the test into the child's main loop.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::{assert_clean, leftovers, segment, unique_config};
use iceoryx2::prelude::*;
use mscv_replay::shm::{ChannelConfig, SegmentPublisher, SegmentSubscriber};

const CHILD_RUN: &str = "MSCV_REPLAY_TEST_CHILD_RUN";
const CHILD_PREFIX: &str = "MSCV_REPLAY_TEST_CHILD_PREFIX";
const TEST_NAME: &str = "a_publisher_killed_mid_stream_is_cleaned_up_and_breaks_nothing";

/// The child: publishes segments until killed (or, should the parent die first, for 60 s).
fn child_main(run: String, prefix: String) {
    let mut config = ChannelConfig::new(run);
    config.resource_prefix = Some(prefix);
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
    if let (Ok(run), Ok(prefix)) = (std::env::var(CHILD_RUN), std::env::var(CHILD_PREFIX)) {
        child_main(run, prefix);
        return;
    }
    let config = unique_config("killed");
    let old_subscriber = SegmentSubscriber::new(&config).unwrap();

    let mut child = Command::new(std::env::current_exe().unwrap())
        .args([TEST_NAME, "--exact", "--nocapture", "--test-threads=1"])
        .env(CHILD_RUN, &config.run)
        .env(CHILD_PREFIX, config.resource_prefix.as_deref().unwrap())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let mut child = KillOnDrop(child);
    let (node_id, pid) = BufReader::new(stdout)
        .lines()
        .map_while(Result::ok)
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
