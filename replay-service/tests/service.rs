//! The replay service in-process on 127.0.0.1:0, fed over real iceoryx2 shared memory and real
//! gRPC. Every test uses its own run name and resource prefix.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use mscv_proto::client::{self, BearerToken, ReplayClient};
use mscv_proto::server;
use mscv_proto::v1::{self, PolicySnapshot};
use mscv_replay::shm::{ChannelConfig, SegmentPublisher};
use mscv_replay_service::ServiceConfig;
use mscv_test_kit::learner::RunningLearner;
use mscv_test_kit::replay::stats;
use mscv_types::{Segment, SegmentHeader, flags};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tonic::{Code, Request, Status};

const OBS: usize = 11;
const ACT: usize = 3;
const TOKEN: &str = "s3cret-token";

static COUNTER: AtomicUsize = AtomicUsize::new(0);

/// Log lines of the code under test, shown for failing tests (`RUST_LOG` filters, default info).
fn logs() {
    mscv_test_kit::logs::init_logs("info");
}

/// A config of its own: run name and iceoryx2 prefix no other test (or test process) uses; no
/// learner; a small sampling minimum.
fn test_config(tag: &str) -> ServiceConfig {
    // what earlier test processes of this file left in /dev/shm (killed, or ended before
    // their services' files could go)
    mscv_replay::shm::remove_dead_prefix_files("rs");
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let pid = std::process::id();
    ServiceConfig {
        run: format!("test-{tag}-{pid}-{n}"),
        shm_prefix: Some(format!("iox2_rs{pid}x{n}_")),
        learner_addr: String::new(),
        rate_limiter: mscv_replay::RateLimiterConfig::MinSize { min_size: 100 },
        stats_interval_secs: 1,
        ..Default::default()
    }
}

fn channel_of(config: &ServiceConfig) -> ChannelConfig {
    config.channel_config()
}

struct Running {
    addr: String,
    stop: Option<oneshot::Sender<()>>,
    task: JoinHandle<Result<(), mscv_replay_service::ServiceError>>,
    /// The test's iceoryx2 files go with it, also when it fails.
    _shm: Option<mscv_replay::shm::PrefixCleanup>,
}

impl Running {
    async fn start(config: ServiceConfig) -> Running {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap().to_string();
        let (tx, rx) = oneshot::channel();
        let shm = config
            .shm_prefix
            .clone()
            .map(mscv_replay::shm::PrefixCleanup);
        let task = tokio::spawn(mscv_replay_service::run(config, listener, async {
            let _ = rx.await;
        }));
        Running {
            addr,
            stop: Some(tx),
            task,
            _shm: shm,
        }
    }

    async fn client(&self, token: Option<&str>) -> ReplayClient {
        let channel = client::connect(&self.addr).await.unwrap();
        client::replay_client(channel, BearerToken::new(token).unwrap())
    }

    /// Shuts down and checks that it stops promptly and cleanly.
    async fn stop(mut self) {
        let _ = self.stop.take().unwrap().send(());
        let r = tokio::time::timeout(Duration::from_secs(5), self.task)
            .await
            .expect("stops within 5 s");
        r.unwrap().unwrap();
    }
}

/// A valid Hopper segment whose values encode (env, seq, step) so that batches can be checked.
fn segment(env: u32, seq: u64, len: usize, version: u64) -> Segment {
    let v = |k: usize, salt: f32| -> Vec<f32> {
        (0..k)
            .map(|i| env as f32 * 1000.0 + seq as f32 + salt + i as f32 * 0.001)
            .collect()
    };
    let last = seq % 3 == 2;
    Segment {
        header: SegmentHeader {
            actor_id: 1,
            env_index: env,
            episode: seq / 3,
            seq,
            policy_version: version,
            start_step: 0,
            len: len as u32,
            obs_dim: OBS as u32,
            act_dim: ACT as u32,
            flags: if seq.is_multiple_of(3) {
                flags::EPISODE_START
            } else {
                0
            } | if last { flags::TERMINATED } else { 0 },
            episode_len: if last { 3 * len as u32 } else { 0 },
            episode_return: if last { 42.0 } else { 0.0 },
        },
        obs: v(len * OBS, 0.1),
        noise: v(len * ACT, 0.2),
        actions: v(len * ACT, 0.3),
        logp: v(len, 0.4),
        rewards: v(len, 0.5),
        next_obs: v(OBS, 0.6),
    }
}

/// Polls Stats until `cond` holds, failing after 10 s with `what` and the last stats.
async fn wait_until_stats(
    c: &mut ReplayClient,
    what: &str,
    cond: impl Fn(&v1::ReplayStats) -> bool,
) -> v1::ReplayStats {
    mscv_test_kit::replay::wait_until_stats(c, what, Duration::from_secs(10), cond).await
}

async fn wait_for_steps(c: &mut ReplayClient, steps: u64) -> v1::ReplayStats {
    wait_until_stats(c, &format!("{steps} steps"), |s| s.steps >= steps).await
}

fn get_batch(version: u64, steps: u32, timeout_ms: Option<u32>) -> v1::GetBatchRequest {
    v1::GetBatchRequest {
        policy_version: version,
        steps,
        timeout_ms,
    }
}

async fn insert(
    c: &mut ReplayClient,
    messages: Vec<v1::Segment>,
) -> Result<v1::InsertResponse, Status> {
    c.insert(tokio_stream::iter(messages))
        .await
        .map(|r| r.into_inner())
}

#[tokio::test]
async fn shm_segments_arrive_and_batches_hold_exactly_the_steps_asked_for() {
    logs();
    let config = test_config("shm");
    let channel = channel_of(&config);
    let service = Running::start(config).await;
    let publisher = tokio::task::spawn_blocking(move || {
        let p = SegmentPublisher::new(&channel).unwrap();
        p.wait_for_subscriber(Duration::from_secs(10)).unwrap();
        p
    })
    .await
    .unwrap();
    let sent: Vec<Segment> = (0..5)
        .map(|seq| segment(0, seq, 40, 0))
        .chain((0..3).map(|seq| segment(1, seq, 40, 0)))
        .collect();
    for s in &sent {
        publisher.send(s).unwrap();
    }
    let mut c = service.client(None).await;
    let s = wait_for_steps(&mut c, 320).await;
    assert_eq!((s.segments, s.accepted_segments), (8, 8));
    assert_eq!((s.rejected_segments, s.lost_segments), (0, 0));
    assert_eq!(s.versions.len(), 1);
    assert_eq!(
        (s.versions[0].policy_version, s.versions[0].steps),
        (0, 320)
    );

    // 100 steps: two and a half segments, in arrival order, the last one cut
    let b = c
        .get_batch(get_batch(0, 100, Some(1000)))
        .await
        .unwrap()
        .into_inner();
    let b = mscv_types::Batch::try_from(b).unwrap();
    assert_eq!((b.len(), b.policy_version), (100, 0));
    assert_eq!(b.rewards[..40], sent[0].rewards[..]);
    assert_eq!(b.rewards[80..], sent[2].rewards[..20]);
    assert!(b.ends[99].boundary && !b.ends[99].terminated);
    assert!(b.ends[39].boundary && b.ends[79].boundary && !b.ends[79].terminated);
    // the rest, then nothing: every step goes into one batch only
    let b = c
        .get_batch(get_batch(0, 220, Some(1000)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(b.rewards.len(), 220);
    assert_eq!(b.rewards[..20], sent[2].rewards[20..]);
    assert!(b.terminated[19], "seq 2 terminated");
    let e = c.get_batch(get_batch(0, 1, Some(100))).await.unwrap_err();
    assert_eq!(e.code(), Code::Unavailable);

    // a remote actor over Insert beside the co-located one over shared memory: each counted
    // under its own id and transport
    let mut remote = segment(0, 0, 25, 0);
    remote.header.actor_id = 7;
    let r = insert(&mut c, vec![v1::Segment::from(&remote)])
        .await
        .unwrap();
    assert_eq!(r.accepted, 1, "{r:?}");
    let actors: Vec<(u32, String, u64, u64)> = stats(&mut c)
        .await
        .actors
        .into_iter()
        .map(|a| (a.actor_id, a.transport, a.segments, a.steps))
        .collect();
    assert_eq!(
        actors,
        vec![
            (1, "shm".to_string(), 8, 320),
            (7, "grpc".to_string(), 1, 25)
        ]
    );
    drop(publisher);
    service.stop().await;
}

#[tokio::test]
async fn bad_segments_sent_over_insert_are_rejected_with_their_reason_and_serving_goes_on() {
    logs();
    let service = Running::start(test_config("bad")).await;
    let mut c = service.client(None).await;
    let mut nan = segment(1, 0, 10, 0);
    nan.rewards[3] = f32::NAN;
    let mut short = segment(2, 0, 10, 0);
    short.obs.pop();
    let mut narrow: v1::Segment = segment(3, 0, 10, 0).into();
    let h = narrow.header.as_mut().unwrap();
    h.obs_dim = 10;
    narrow.obs.truncate(10 * 10);
    narrow.next_obs.truncate(10);
    let headless = v1::Segment {
        header: None,
        ..segment(4, 0, 10, 0).into()
    };
    let r = insert(
        &mut c,
        vec![
            segment(0, 0, 10, 0).into(),
            nan.into(),
            short.into(),
            narrow,
            headless,
            segment(0, 1, 10, 0).into(),
        ],
    )
    .await
    .unwrap();
    assert_eq!((r.accepted, r.rejected), (2, 4));
    let reasons: Vec<(u32, u32, &str)> = r
        .rejections
        .iter()
        .map(|j| (j.index, j.env_index, j.reason.as_str()))
        .collect();
    assert_eq!(reasons.len(), 4);
    assert_eq!((reasons[0].0, reasons[0].1), (1, 1));
    assert!(reasons[0].2.starts_with("malformed"), "{}", reasons[0].2);
    assert!(
        reasons[0]
            .2
            .contains("non-finite value in rewards at index 3")
    );
    assert_eq!(reasons[1].0, 2);
    assert!(
        reasons[1]
            .2
            .contains("bad shape: obs has 109 values, expected 110"),
        "{}",
        reasons[1].2
    );
    assert_eq!(reasons[2].0, 3);
    assert!(reasons[2].2.starts_with("dim_mismatch"), "{}", reasons[2].2);
    assert_eq!(reasons[3].0, 4);
    assert!(reasons[3].2.contains("missing field header"));
    use mscv_proto::v1::RejectCode;
    let codes: Vec<RejectCode> = r.rejections.iter().map(|j| j.code()).collect();
    assert_eq!(
        codes,
        [
            RejectCode::Malformed,
            RejectCode::Malformed,
            RejectCode::DimMismatch,
            RejectCode::Undecodable
        ]
    );

    let s = stats(&mut c).await;
    assert_eq!(
        (s.steps, s.accepted_segments, s.rejected_segments),
        (20, 2, 4)
    );
    assert_eq!(s.rejected_by_reason["malformed"], 2);
    assert_eq!(s.rejected_by_reason["dim_mismatch"], 1);
    assert_eq!(s.rejected_by_reason["undecodable"], 1);
    // still serving, and the good segments are usable
    let b = c
        .get_batch(get_batch(0, 20, Some(1000)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(b.rewards.len(), 20);
    let r = insert(&mut c, vec![segment(0, 2, 10, 0).into()])
        .await
        .unwrap();
    assert_eq!((r.accepted, r.rejected), (1, 0));
    service.stop().await;
}

#[tokio::test]
async fn compressed_inserts_are_taken_a_decompression_bomb_is_refused_and_each_actor_is_accounted()
{
    logs();
    let service = Running::start(test_config("zip")).await;
    for (i, c) in [client::Compression::Gzip, client::Compression::Zstd]
        .into_iter()
        .enumerate()
    {
        let mut z = service
            .client(None)
            .await
            .send_compressed(c.encoding().unwrap());
        let env = i as u32;
        let r = insert(
            &mut z,
            vec![segment(env, 0, 10, 0).into(), segment(env, 1, 10, 0).into()],
        )
        .await
        .unwrap();
        assert_eq!((r.accepted, r.rejected), (2, 0), "{c}");
        // a retried call: the same segments again are echoes, not stored twice
        let r = insert(&mut z, vec![segment(env, 1, 10, 0).into()])
            .await
            .unwrap();
        assert_eq!((r.accepted, r.rejected), (0, 1), "{c}");
    }
    // zeros compress ~1000:1: 40 MB of them travel as a few tens of kB, and the limit holds
    // on what they decompress to
    let mut bomb: v1::Segment = segment(9, 0, 10, 0).into();
    bomb.obs = vec![0.0; 10 << 20];
    let mut z = service
        .client(None)
        .await
        .send_compressed(client::Compression::Zstd.encoding().unwrap());
    let e = insert(&mut z, vec![bomb]).await.unwrap_err();
    assert!(
        matches!(e.code(), Code::OutOfRange | Code::ResourceExhausted),
        "{e:?}"
    );
    let mut c = service.client(None).await;
    let s = stats(&mut c).await;
    assert_eq!(s.accepted_segments, 4);
    let a: Vec<_> = s
        .actors
        .iter()
        .map(|a| {
            (
                a.actor_id,
                a.transport.as_str(),
                a.segments,
                a.echoed_segments,
            )
        })
        .collect();
    assert_eq!(a, [(1, "grpc", 4, 2)]);
    let r = insert(&mut c, vec![segment(0, 2, 10, 0).into()])
        .await
        .unwrap();
    assert_eq!((r.accepted, r.rejected), (1, 0), "still serving");
    service.stop().await;
}

#[tokio::test]
async fn insert_needs_the_token_when_one_is_configured() {
    logs();
    let config = ServiceConfig {
        token: Some(TOKEN.into()),
        ..test_config("token")
    };
    let service = Running::start(config).await;
    for token in [None, Some("wrong")] {
        let mut c = service.client(token).await;
        let e = insert(&mut c, vec![segment(0, 0, 10, 0).into()])
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated, "{token:?}");
        // reading stays open
        assert_eq!(stats(&mut c).await.accepted_segments, 0);
    }
    let mut c = service.client(Some(TOKEN)).await;
    let r = insert(&mut c, vec![segment(0, 0, 10, 0).into()])
        .await
        .unwrap();
    assert_eq!(r.accepted, 1);
    service.stop().await;
}

#[tokio::test]
async fn get_batch_answers_unavailable_at_its_timeout_or_deadline() {
    logs();
    let service = Running::start(test_config("timeout")).await;
    let mut c = service.client(None).await;
    insert(&mut c, vec![segment(0, 0, 30, 0).into()])
        .await
        .unwrap();
    let start = Instant::now();
    let e = c.get_batch(get_batch(0, 100, Some(300))).await.unwrap_err();
    let waited = start.elapsed();
    assert_eq!(e.code(), Code::Unavailable);
    assert!(e.message().contains("30 of 100 steps"), "{}", e.message());
    assert!(
        waited >= Duration::from_millis(300) && waited < Duration::from_secs(2),
        "{waited:?}"
    );
    // the same with only the call's deadline (grpc-timeout)
    let mut r = Request::new(get_batch(0, 100, None));
    r.set_timeout(Duration::from_millis(1000));
    let start = Instant::now();
    let e = c.get_batch(r).await.unwrap_err();
    assert_eq!(e.code(), Code::Unavailable, "{e:?}");
    assert!(
        start.elapsed() >= Duration::from_millis(800) && start.elapsed() < Duration::from_secs(3)
    );
    assert_eq!(
        c.get_batch(get_batch(0, 0, None)).await.unwrap_err().code(),
        Code::InvalidArgument
    );
    service.stop().await;
}

#[tokio::test]
async fn get_batch_waits_for_steps_that_arrive_during_the_call() {
    logs();
    let service = Running::start(test_config("wait")).await;
    let mut waiting = service.client(None).await;
    let call = tokio::spawn(async move {
        let r = waiting.get_batch(get_batch(0, 50, Some(5000))).await;
        (r, Instant::now())
    });
    let mut c = service.client(None).await;
    wait_until_stats(&mut c, "the call to wait", |s| s.batch_waits >= 1).await;
    insert(&mut c, vec![segment(0, 0, 30, 0).into()])
        .await
        .unwrap();
    // woken by the insert, it looks, and 30 of 50 steps are not enough: it waits again
    wait_until_stats(&mut c, "the call to wait again", |s| s.batch_waits >= 2).await;
    let second = Instant::now();
    insert(&mut c, vec![segment(0, 1, 30, 0).into()])
        .await
        .unwrap();
    let (r, answered) = call.await.unwrap();
    let b = r.unwrap().into_inner();
    assert_eq!(b.rewards.len(), 50);
    // the answer came after the second insert began, and well before the call's 5 s deadline
    // (the insert woke it)
    assert!(answered > second, "answered before the steps were there");
    assert!(answered - second < Duration::from_millis(2500));
    service.stop().await;
}

#[tokio::test]
async fn sampling_is_unavailable_until_replay_holds_the_minimum() {
    logs();
    let service = Running::start(test_config("sample")).await;
    let mut c = service.client(None).await;
    let transitions = |count| v1::SampleTransitionsRequest {
        count,
        seed: Some(1),
        min_policy_version: None,
    };
    let windows = |count, k| v1::SampleWindowsRequest {
        count,
        k,
        seed: Some(1),
        min_policy_version: None,
    };
    let e = c.sample_transitions(transitions(10)).await.unwrap_err();
    assert_eq!(e.code(), Code::Unavailable);
    assert!(
        e.message()
            .contains("replay holds 0 steps, sampling starts at 100"),
        "{}",
        e.message()
    );
    let e = c.sample_windows(windows(5, 4)).await.unwrap_err();
    assert_eq!(e.code(), Code::Unavailable);
    insert(
        &mut c,
        (0..3).map(|seq| segment(0, seq, 40, 0).into()).collect(),
    )
    .await
    .unwrap();
    let t = c
        .sample_transitions(transitions(10))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((t.rewards.len(), t.obs.len()), (10, 10 * OBS));
    let w = c.sample_windows(windows(5, 4)).await.unwrap().into_inner();
    assert_eq!((w.rewards.len(), w.obs.len()), (20, 5 * 5 * OBS));
    let e = c.sample_windows(windows(5, 41)).await.unwrap_err();
    assert_eq!(e.code(), Code::Unavailable, "no segment is 41 steps long");
    let e = c
        .sample_transitions(v1::SampleTransitionsRequest {
            min_policy_version: Some(3),
            ..transitions(1)
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unavailable, "no step of version 3 or newer");
    assert!(
        e.message().contains("of policy version 3 or newer"),
        "{}",
        e.message()
    );
    service.stop().await;
}

#[tokio::test]
async fn sampling_since_a_policy_version_leaves_older_steps_out() {
    logs();
    let learner = start_learner(2).await;
    let config = ServiceConfig {
        learner_addr: learner.addr.clone(),
        ..test_config("since")
    };
    let service = Running::start(config).await;
    let mut c = service.client(None).await;
    // versions 1, 2, 1, 2 on four streams, 40 steps each; `segment` puts env * 1000 into obs
    let segments: Vec<v1::Segment> = (0..4)
        .map(|env| segment(env, 0, 40, 1 + u64::from(env % 2)).into())
        .collect();
    let r = insert(&mut c, segments).await.unwrap();
    assert_eq!(r.accepted, 4, "{:?}", r.rejections);
    wait_for_steps(&mut c, 160).await;
    let t = c
        .sample_transitions(v1::SampleTransitionsRequest {
            count: 400,
            seed: Some(3),
            min_policy_version: Some(2),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(t.policy_version.len(), 400);
    assert!(t.policy_version.iter().all(|&v| v == 2));
    let w = c
        .sample_windows(v1::SampleWindowsRequest {
            count: 400,
            k: 4,
            seed: Some(3),
            min_policy_version: Some(2),
        })
        .await
        .unwrap()
        .into_inner();
    let envs: std::collections::BTreeSet<u32> = w
        .obs
        .chunks(5 * OBS)
        .map(|window| (window[0] / 1000.0) as u32)
        .collect();
    assert_eq!(envs, [1, 3].into(), "windows of the version-2 streams only");
    // without the filter both versions are drawn
    let t = c
        .sample_transitions(v1::SampleTransitionsRequest {
            count: 400,
            seed: Some(3),
            min_policy_version: None,
        })
        .await
        .unwrap()
        .into_inner();
    assert!(t.policy_version.contains(&1) && t.policy_version.contains(&2));
    service.stop().await;
    learner.stop().await;
}

fn snapshot(version: u64) -> PolicySnapshot {
    PolicySnapshot {
        version,
        weights: mscv_proto::Bytes::from_static(b"unused by replay"),
        obs_dim: OBS as u32,
        act_dim: ACT as u32,
        env_id: "Hopper-v5".into(),
        created_unix_ms: 0,
        incarnation: 1,
    }
}

/// A stand-in learner on a free port, serving `version`.
async fn start_learner(version: u64) -> RunningLearner {
    RunningLearner::start(server::bind(None, 0).await.unwrap(), snapshot(version))
}

#[tokio::test]
async fn a_batch_of_a_version_the_learner_left_behind_is_failed_precondition() {
    logs();
    let learner = start_learner(20).await;
    let config = ServiceConfig {
        learner_addr: learner.addr.clone(),
        max_staleness: 10,
        ..test_config("stale")
    };
    let service = Running::start(config).await;
    let mut c = service.client(None).await;
    let start = Instant::now();
    let code = loop {
        let code = c
            .get_batch(get_batch(0, 1, Some(20)))
            .await
            .unwrap_err()
            .code();
        if code != Code::Unavailable || start.elapsed() > Duration::from_secs(10) {
            break code;
        }
    };
    assert_eq!(code, Code::FailedPrecondition);
    // within the bound it waits as usual
    let e = c.get_batch(get_batch(10, 1, Some(20))).await.unwrap_err();
    assert_eq!(e.code(), Code::Unavailable);
    // and segments of version 20 are taken now
    let r = insert(&mut c, vec![segment(0, 0, 10, 20).into()])
        .await
        .unwrap();
    assert_eq!(r.accepted, 1);
    service.stop().await;
    learner.stop().await;
}

#[tokio::test]
async fn shm_segments_of_a_version_not_announced_yet_wait_for_it_and_other_streams_go_on() {
    logs();
    let learner = start_learner(0).await;
    let config = ServiceConfig {
        learner_addr: learner.addr.clone(),
        future_hold_ms: 10_000,
        ..test_config("hold")
    };
    let channel = channel_of(&config);
    let service = Running::start(config).await;
    let mut c = service.client(None).await;
    let publisher = tokio::task::spawn_blocking(move || {
        let p = SegmentPublisher::new(&channel).unwrap();
        p.wait_for_subscriber(Duration::from_secs(10)).unwrap();
        p
    })
    .await
    .unwrap();
    // env 0 acts with version 1 a moment before replay hears of it; env 1 is still on 0
    publisher.send(&segment(0, 0, 10, 1)).unwrap();
    publisher.send(&segment(0, 1, 10, 1)).unwrap();
    publisher.send(&segment(1, 0, 20, 0)).unwrap();
    let s = wait_until_stats(&mut c, "two held segments", |s| s.held_segments == 2).await;
    assert_eq!(s.steps, 20, "version 1 waits, version 0 goes in");
    learner.publish(snapshot(1));
    let s = wait_for_steps(&mut c, 40).await;
    assert_eq!((s.rejected_segments, s.lost_segments), (0, 0));
    let b = c
        .get_batch(get_batch(1, 20, Some(1000)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(b.rewards.len(), 20);
    drop(publisher);
    service.stop().await;
    learner.stop().await;
}

#[tokio::test]
async fn a_forged_sequence_jump_is_refused_and_an_oversized_sample_names_the_limit() {
    logs();
    let service = Running::start(test_config("forged")).await;
    let mut c = service.client(None).await;
    let r = insert(
        &mut c,
        (0..3).map(|seq| segment(0, seq, 40, 0).into()).collect(),
    )
    .await
    .unwrap();
    assert_eq!(r.accepted, 3, "{:?}", r.rejections);
    // one segment numbered 2^64 - 1 under the same stream: refused, and the stream goes on
    let r = insert(&mut c, vec![segment(0, u64::MAX, 40, 0).into()])
        .await
        .unwrap();
    assert_eq!(r.rejections.len(), 1);
    assert_eq!(r.rejections[0].code(), v1::RejectCode::SeqJump);
    assert!(
        r.rejections[0].reason.contains("max_seq_gap"),
        "{}",
        r.rejections[0].reason
    );
    let r = insert(
        &mut c,
        (3..6).map(|seq| segment(0, seq, 40, 0).into()).collect(),
    )
    .await
    .unwrap();
    assert_eq!(r.accepted, 3, "{:?}", r.rejections);
    let s = stats(&mut c).await;
    assert_eq!(s.lost_segments, 0, "{s:?}");
    assert_eq!(s.rejected_by_reason["seq_jump"], 1, "{s:?}");
    assert_eq!(s.rejected_by_reason["out_of_order"], 0, "{s:?}");

    // 2 million transitions of Hopper would be 200 MB: refused before anything is drawn
    let e = c
        .sample_transitions(v1::SampleTransitionsRequest {
            count: 2_000_000,
            seed: Some(1),
            min_policy_version: None,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(
        e.message().contains("sampling.max_answer_bytes"),
        "{}",
        e.message()
    );
    service.stop().await;
}
