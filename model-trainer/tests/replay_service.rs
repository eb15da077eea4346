//! The model trainer against the real replay service (`mscv-replay-service`), which watches the
//! same learner for policy versions and rate-limits sampling until it holds enough steps.

mod common;

use std::time::{Duration, Instant};

use common::*;
use mscv_proto::client::{self, BearerToken};
use mscv_proto::v1;
use mscv_replay_service::ServiceConfig;
use tokio::sync::oneshot;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn trains_from_the_replay_service_and_follows_new_policies() {
    init_logs();
    let learner = TestLearner::new();
    let p0 = policy(0, 9);
    learner.publish(wire_policy(&p0, "Hopper-v5"));
    let l = serve_learner(learner.clone()).await;

    let pid = std::process::id();
    // declared first, dropped last: after the replay service is gone, even on a panic
    let _cleanup = mscv_replay::shm::PrefixCleanup(format!("iox2_mt{pid}_"));
    let replay_config = ServiceConfig {
        run: format!("test-mt-{pid}"),
        shm_prefix: Some(format!("iox2_mt{pid}_")),
        learner_addr: l.addr.clone(),
        // sampling is refused until 1000 steps are stored
        rate_limiter: mscv_replay::RateLimiterConfig::MinSize { min_size: 1000 },
        stats_interval_secs: 1,
        ..Default::default()
    };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let replay_addr = listener.local_addr().unwrap().to_string();
    let (stop_replay, replay_stopped) = oneshot::channel::<()>();
    let replay = tokio::spawn(mscv_replay_service::run(replay_config, listener, async {
        let _ = replay_stopped.await;
    }));
    let mut inserter = client::replay_client(
        client::connect(&replay_addr).await.unwrap(),
        BearerToken::new(None).unwrap(),
    );
    let insert = |segments: Vec<mscv_types::Segment>| {
        let messages: Vec<v1::Segment> = segments.into_iter().map(Into::into).collect();
        tokio_stream::iter(messages)
    };

    // the trainer starts at 200 stored steps, before replay allows sampling: it backs off
    let mut config = tiny_config(&l.addr, &replay_addr);
    config.min_replay_steps = 200;
    let trainer = start_trainer(config).await;
    let mut client = trainer.client(None).await;
    let mut segments = rollouts(&p0, 1600, 51, 0).into_iter();
    let mut first = Vec::new();
    let mut steps = 0;
    while steps < 500 {
        let s = segments.next().unwrap();
        steps += s.len();
        first.push(s);
    }
    assert!(steps < 1000);
    let r = inserter.insert(insert(first)).await.unwrap();
    assert_eq!(r.into_inner().rejected, 0);
    // the trainer asks and replay's rate limiter says no, twice, and there is still no model
    until_stats(&mut inserter, "two refused samples", |s| {
        s.samples_refused >= 2
    })
    .await;
    let err = client
        .get_model(v1::GetModelRequest { version: None })
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::Unavailable, "nothing trained yet");
    let r = inserter.insert(insert(segments.collect())).await.unwrap();
    assert_eq!(r.into_inner().rejected, 0);
    let got = watch_until(&mut client, Duration::from_secs(30), |g| g.len() >= 2).await;
    assert!(got.iter().all(|s| s.policy_version_trained_against == 0));

    // policy 1: replay hears of it from the learner, the trainer too
    let p1 = policy(1, 9);
    learner.publish(wire_policy(&p1, "Hopper-v5"));
    until_stats(&mut inserter, "replay to hear of policy 1", |s| {
        s.latest_policy_version >= 1
    })
    .await;
    let r = inserter
        .insert(insert(rollouts(&p1, 600, 52, 1)))
        .await
        .unwrap();
    assert_eq!(r.into_inner().rejected, 0);
    let got = watch_until(&mut client, Duration::from_secs(30), |g| {
        g.iter()
            .any(|s| s.policy_version_trained_against == 1 && s.updates_since_batch >= 20)
    })
    .await;
    for pair in got.windows(2) {
        assert!(pair[1].version > pair[0].version);
    }

    trainer.shut_down().await;
    let _ = stop_replay.send(());
    tokio::time::timeout(Duration::from_secs(10), replay)
        .await
        .unwrap()
        .unwrap()
        .unwrap();
}

/// Polls replay's Stats until `cond` holds, failing after 30 s with `what`.
async fn until_stats(
    client: &mut client::ReplayClient,
    what: &str,
    cond: impl Fn(&v1::ReplayStats) -> bool,
) {
    let start = Instant::now();
    loop {
        let s = client
            .stats(v1::ReplayStatsRequest {})
            .await
            .unwrap()
            .into_inner();
        if cond(&s) {
            return;
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "timed out waiting for {what}: {s:?}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}
