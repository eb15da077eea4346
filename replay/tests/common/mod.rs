//! What the shared-memory tests share: unique names, deterministic segments, leftover checks.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use iceoryx2::prelude::ipc_threadsafe;
use mscv_replay::shm::ChannelConfig;
use mscv_types::{Segment, SegmentHeader, flags};

static COUNTER: AtomicUsize = AtomicUsize::new(0);

/// A channel config whose run name and iceoryx2 resource prefix no other test, test process or
/// run on this machine uses, so that parallel tests neither collide nor clean each other's nodes.
pub fn unique_config(tag: &str) -> ChannelConfig {
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let pid = std::process::id();
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    let mut config = ChannelConfig::new(format!("test-{tag}-{pid}-{n}"));
    config.resource_prefix = Some(format!("iox2_mt{pid}x{n}x{nanos:x}_"));
    config
}

/// A segment whose every value is a function of (actor, seq, position), so a receiver can check
/// it bit for bit.
pub fn segment(actor: u32, seq: u64, len: usize, obs_dim: usize, act_dim: usize) -> Segment {
    let base = actor as f32 * 1.0e4 + seq as f32;
    let values = |k: usize, salt: f32| -> Vec<f32> {
        (0..k).map(|i| base + salt + i as f32 * 0.25).collect()
    };
    let first = seq == 0;
    let last = seq % 5 == 4;
    Segment {
        header: SegmentHeader {
            actor_id: actor,
            env_index: (seq % 3) as u32,
            episode: seq / 5,
            seq,
            policy_version: seq / 7,
            start_step: (seq % 5) as u32 * 100,
            len: len as u32,
            obs_dim: obs_dim as u32,
            act_dim: act_dim as u32,
            flags: if first { flags::EPISODE_START } else { 0 }
                | if last { flags::TERMINATED } else { 0 },
            episode_len: if last { 500 } else { 0 },
            episode_return: if last { 123.5 + seq as f64 } else { 0.0 },
        },
        obs: values(len * obs_dim, 0.1),
        noise: values(len * act_dim, 0.2),
        actions: values(len * act_dim, 0.3),
        logp: values(len, 0.4),
        rewards: values(len, 0.5),
        next_obs: values(obs_dim, 0.6),
    }
}

/// Asserts that the test left nothing of its own in shared memory. iceoryx2 keeps one 16-byte
/// node counter per resource prefix on purpose, across processes; a test's prefix dies with the
/// test, so that counter is removed first.
pub fn assert_clean(config: &ChannelConfig) {
    let iox = config.iceoryx_config().unwrap();
    // SAFETY: the prefix is this test's own: no other process uses the domain
    unsafe {
        iceoryx2::testing::remove_global_mgmt_segment::<ipc_threadsafe::Service>(&iox).unwrap();
    }
    let prefix = config.resource_prefix.as_deref().unwrap();
    let left = leftovers(prefix);
    assert!(left.is_empty(), "left behind: {left:?}");
}

/// Files and folders iceoryx2 left under `prefix` in /dev/shm and /tmp/iceoryx2.
pub fn leftovers(prefix: &str) -> Vec<PathBuf> {
    let mut found = Vec::new();
    for root in ["/dev/shm", "/tmp/iceoryx2"] {
        walk(Path::new(root), prefix, &mut found);
    }
    found
}

fn walk(dir: &Path, prefix: &str, found: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        if entry.file_name().to_string_lossy().starts_with(prefix) {
            found.push(path.clone());
        }
        if path.is_dir() {
            walk(&path, prefix, found);
        }
    }
}
