//! `actor::run` in-process against a tiny in-test learner (`PolicyService` serving snapshots of a
//! freshly initialised policy) and the real replay service, over real iceoryx2 shared memory,
//! real gRPC on 127.0.0.1 and real MuJoCo. Every test uses its own run name and resource prefix.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use candle_core::DType;
use mscv_actor::backoff::BackoffConfig;
use mscv_actor::{ActorConfig, ActorError, Transport};
use mscv_algo::config::PolicyConfig;
use mscv_algo::policy::GaussianPolicy;
use mscv_proto::client::{self, BearerToken, ReplayClient};
use mscv_proto::v1::{self, PolicySnapshot};
use mscv_replay_service::ServiceConfig;
use mscv_test_kit::learner::RunningLearner;
use mscv_test_kit::replay::{stats, wait_until_stats};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

const TOKEN: &str = "actor-test-token";

static COUNTER: AtomicUsize = AtomicUsize::new(0);

/// Log lines of the code under test, shown for failing tests (`RUST_LOG` filters, default info).
fn logs() {
    mscv_test_kit::logs::init_logs("info");
}

/// A snapshot of a freshly initialised Hopper policy (`obs`/`act` may lie, for refusal tests).
fn snapshot(version: u64, obs: usize, act: usize) -> PolicySnapshot {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let p = GaussianPolicy::new(&PolicyConfig::default(), obs, act, DType::F32, &mut rng).unwrap();
    PolicySnapshot {
        version,
        weights: p.snapshot(version).unwrap().to_bytes().into(),
        obs_dim: obs as u32,
        act_dim: act as u32,
        env_id: if obs == 11 {
            "Hopper-v5"
        } else {
            "Walker2d-v5"
        }
        .into(),
        created_unix_ms: 0,
        incarnation: 0,
    }
}

struct RunningReplay {
    addr: String,
    stop: oneshot::Sender<()>,
    task: JoinHandle<Result<(), mscv_replay_service::ServiceError>>,
    /// The run's iceoryx2 files (replay's and its actor's, one prefix) go with it, also when
    /// the test fails.
    _shm: Option<mscv_replay::shm::PrefixCleanup>,
}

impl RunningReplay {
    async fn start(config: ServiceConfig) -> RunningReplay {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap().to_string();
        let (stop, stopped) = oneshot::channel::<()>();
        let shm = config
            .shm_prefix
            .clone()
            .map(mscv_replay::shm::PrefixCleanup);
        let task = tokio::spawn(mscv_replay_service::run(config, listener, async {
            let _ = stopped.await;
        }));
        RunningReplay {
            addr,
            stop,
            task,
            _shm: shm,
        }
    }

    async fn client(&self) -> ReplayClient {
        let channel = client::connect(&self.addr).await.unwrap();
        client::replay_client(channel, BearerToken::default())
    }

    async fn stop(self) {
        let _ = self.stop.send(());
        tokio::time::timeout(Duration::from_secs(6), self.task)
            .await
            .expect("replay stops")
            .unwrap()
            .unwrap();
    }
}

/// Matching replay and actor configs of one run no other test uses.
fn configs(tag: &str, learner_addr: &str) -> (ServiceConfig, ActorConfig) {
    mscv_replay::shm::remove_dead_prefix_files("ac");
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let pid = std::process::id();
    let (run, prefix) = (
        format!("test-{tag}-{pid}-{n}"),
        Some(format!("iox2_ac{pid}x{n}_")),
    );
    let reconnect = BackoffConfig {
        initial_ms: 50,
        max_ms: 400,
    };
    let replay = ServiceConfig {
        run: run.clone(),
        shm_prefix: prefix.clone(),
        learner_addr: learner_addr.into(),
        stats_interval_secs: 1,
        reconnect: mscv_replay_service::backoff::BackoffConfig {
            initial_ms: 50,
            max_ms: 400,
        },
        ..Default::default()
    };
    let actor = ActorConfig {
        actor_id: 3,
        num_envs: 2,
        threads: 1,
        seed: 11,
        segment_len: 1000,
        learner_addr: learner_addr.into(),
        run,
        shm_prefix: prefix,
        log_interval_secs: 1,
        drain_timeout_ms: 3000,
        reconnect,
        ..Default::default()
    };
    (replay, actor)
}

async fn bind() -> (TcpListener, String) {
    let l = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = l.local_addr().unwrap().to_string();
    (l, addr)
}

fn spawn_actor(config: ActorConfig) -> (oneshot::Sender<()>, JoinHandle<Result<(), ActorError>>) {
    let (stop, stopped) = oneshot::channel::<()>();
    let task = tokio::spawn(mscv_actor::run(config, async {
        let _ = stopped.await;
    }));
    (stop, task)
}

/// The learner (serving version 0) and the replay service of a run no other test uses, and the
/// config of its actor.
async fn start_run(tag: &str) -> (RunningLearner, RunningReplay, ActorConfig) {
    logs();
    let (listener, learner_addr) = bind().await;
    let learner = RunningLearner::start(listener, snapshot(0, 11, 3));
    let (replay_config, actor) = configs(tag, &learner_addr);
    let replay = RunningReplay::start(replay_config).await;
    (learner, replay, actor)
}

/// What the actor's task returned, once it ended by itself within `secs` (else fails with
/// `what`).
async fn ended(
    task: JoinHandle<Result<(), ActorError>>,
    secs: u64,
    what: &str,
) -> Result<(), ActorError> {
    tokio::time::timeout(Duration::from_secs(secs), task)
        .await
        .expect(what)
        .unwrap()
}

/// Shuts the actor down and checks that it stops cleanly within 10 s.
async fn shut_down(
    stop: oneshot::Sender<()>,
    task: JoinHandle<Result<(), ActorError>>,
    what: &str,
) {
    let _ = stop.send(());
    ended(task, 10, what).await.unwrap();
}

fn steps_of(s: &v1::ReplayStats, version: u64) -> u64 {
    s.versions
        .iter()
        .find(|v| v.policy_version == version)
        .map_or(0, |v| v.steps)
}

/// Polls replay's stats until `done` holds, for at most 15 s (the test kit's wait, with the
/// last stats in its failure message).
async fn wait_until(
    c: &mut ReplayClient,
    what: &str,
    done: impl Fn(&v1::ReplayStats) -> bool,
) -> v1::ReplayStats {
    wait_until_stats(c, what, Duration::from_secs(15), done).await
}

/// No refusal, no gap, no duplicate: every segment the actor closed arrived, in order.
fn assert_gapless(s: &v1::ReplayStats) {
    assert_eq!(s.rejected_segments, 0, "{:?}", s.rejected_by_reason);
    assert_eq!(s.lost_segments, 0);
}

async fn whole_batch(c: &mut ReplayClient, version: u64, steps: u64) -> mscv_types::Batch {
    let b = c
        .get_batch(v1::GetBatchRequest {
            policy_version: version,
            steps: steps as u32,
            timeout_ms: Some(2000),
        })
        .await
        .unwrap()
        .into_inner();
    // the conversion checks every size and value
    mscv_types::Batch::try_from(b).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn delivers_gapless_valid_segments_of_the_policy_version_to_replay() {
    let (learner, replay, mut actor) = start_run("gapless").await;
    actor.max_steps = 400;
    let (_stop, task) = spawn_actor(actor);
    ended(task, 15, "the actor stops after max_steps")
        .await
        .unwrap();

    let mut c = replay.client().await;
    // every step, the open segments flushed at the end included
    let s = wait_until(&mut c, "400 steps", |s| s.steps >= 400).await;
    assert_eq!(s.steps, 400);
    assert_gapless(&s);
    assert_eq!(s.versions.len(), 1);
    assert_eq!(steps_of(&s, 0), 400);
    let b = whole_batch(&mut c, 0, 400).await;
    assert_eq!((b.len(), b.policy_version), (400, 0));
    assert!(!b.episode_returns.is_empty(), "random Hopper falls");
    // with 1000-step segments, only the flush at the end cuts an episode short
    let cuts = b
        .ends
        .iter()
        .filter(|e| e.boundary && !e.terminated)
        .count();
    assert!((1..=2).contains(&cuts), "{cuts} cuts");
    replay.stop().await;
    learner.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn publishing_a_new_version_mid_run_makes_later_segments_carry_it() {
    let (learner, replay, mut actor) = start_run("switch").await;
    actor.segment_len = 32;
    let (stop, task) = spawn_actor(actor);
    let mut c = replay.client().await;
    wait_until(&mut c, "version 0 steps", |s| steps_of(s, 0) >= 300).await;

    learner.publish(snapshot(1, 11, 3));
    wait_until(&mut c, "version 1 steps", |s| steps_of(s, 1) >= 300).await;
    // the switch cuts every open segment of version 0 in the same step; after that, none: the
    // actor goes on for 300 more steps of version 1 (its cut segments are in by then), and for
    // 300 more after that, and the count of version 0 stays where it was
    let at = steps_of(&stats(&mut c).await, 1);
    wait_until(&mut c, "300 more steps", |s| steps_of(s, 1) >= at + 300).await;
    let v0 = steps_of(&stats(&mut c).await, 0);
    wait_until(&mut c, "300 more steps", |s| steps_of(s, 1) >= at + 600).await;

    shut_down(stop, task, "the actor stops at shutdown").await;
    let s = stats(&mut c).await;
    assert_gapless(&s);
    assert_eq!(steps_of(&s, 0), v0, "no version 0 steps after the switch");
    let v1 = steps_of(&s, 1);
    assert!(v1 >= 300);
    let b = whole_batch(&mut c, 1, v1).await;
    assert_eq!(b.len() as u64, v1);
    replay.stop().await;
    learner.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_actor_steps_a_version_up_to_its_cap_delivers_it_all_and_waits_for_the_next() {
    let (learner, replay, mut actor) = start_run("cap").await;
    actor.max_steps_per_version = 300;
    let (stop, task) = spawn_actor(actor);
    let mut c = replay.client().await;
    // the open 1000-step segments are flushed at the cap: all 300 steps arrive
    wait_until(&mut c, "version 0's 300 steps", |s| steps_of(s, 0) >= 300).await;
    // an actor without the cap would step on (random Hopper falls every few dozen steps, and
    // each fall delivers a segment): give it the time to
    tokio::time::sleep(Duration::from_millis(300)).await;
    learner.publish(snapshot(1, 11, 3));
    wait_until(&mut c, "version 1's 300 steps", |s| steps_of(s, 1) >= 300).await;
    shut_down(
        stop,
        task,
        "the actor stops at shutdown, also while waiting",
    )
    .await;
    let s = stats(&mut c).await;
    assert_gapless(&s);
    assert_eq!(steps_of(&s, 0), 300, "no version 0 step past the cap");
    assert_eq!(steps_of(&s, 1), 300, "the next version gets its own 300");
    replay.stop().await;
    learner.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_snapshot_that_does_not_fit_the_environment_is_refused_and_the_old_policy_acts_on() {
    let (learner, replay, mut actor) = start_run("refuse").await;
    actor.segment_len = 32;
    let (stop, task) = spawn_actor(actor);
    let mut c = replay.client().await;
    wait_until(&mut c, "version 0 steps", |s| steps_of(s, 0) >= 200).await;

    // Walker2d's sizes: refused, the actor keeps acting with version 0
    learner.publish(snapshot(1, 17, 6));
    let before = steps_of(&stats(&mut c).await, 0);
    wait_until(&mut c, "more version 0 steps", |s| {
        steps_of(s, 0) >= before + 300
    })
    .await;
    assert_eq!(steps_of(&stats(&mut c).await, 1), 0);
    assert!(!task.is_finished());

    learner.publish(snapshot(2, 11, 3));
    wait_until(&mut c, "version 2 steps", |s| steps_of(s, 2) >= 100).await;
    shut_down(stop, task, "the actor stops at shutdown").await;
    let s = stats(&mut c).await;
    assert_gapless(&s);
    assert_eq!(steps_of(&s, 1), 0);
    replay.stop().await;
    learner.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_actor_started_before_the_learner_waits_and_then_connects() {
    logs();
    // the learner's address: nothing serves there yet, and every dial is hung up on
    let (dialed, learner_addr) = bind().await;
    let (replay_config, mut actor) = configs("late", &learner_addr);
    let replay = RunningReplay::start(replay_config).await;
    actor.max_steps = 100;
    let (_stop, task) = spawn_actor(actor);
    for dial in 0..3 {
        let (hung_up, _) = tokio::time::timeout(Duration::from_secs(30), dialed.accept())
            .await
            .unwrap_or_else(|_| panic!("the actor stopped dialing after {dial} tries"))
            .unwrap();
        drop(hung_up);
    }
    assert!(!task.is_finished(), "the actor waits for the learner");
    drop(dialed);
    let mut c = replay.client().await;
    assert_eq!(stats(&mut c).await.steps, 0);

    let learner = RunningLearner::start(
        TcpListener::bind(&learner_addr).await.unwrap(),
        snapshot(0, 11, 3),
    );
    ended(task, 10, "the actor connects and finishes")
        .await
        .unwrap();
    let s = wait_until(&mut c, "100 steps", |s| s.steps >= 100).await;
    assert_eq!(s.steps, 100);
    assert_gapless(&s);
    replay.stop().await;
    learner.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn over_grpc_with_a_token_every_segment_arrives() {
    logs();
    let (listener, learner_addr) = bind().await;
    let learner = RunningLearner::start(listener, snapshot(0, 11, 3));
    let (mut replay_config, mut actor) = configs("grpc", &learner_addr);
    replay_config.token = Some(TOKEN.into());
    let replay = RunningReplay::start(replay_config).await;
    actor.transport = Transport::Grpc;
    actor.replay_addr = replay.addr.clone();
    actor.token = Some(TOKEN.into());
    actor.segment_len = 16;
    actor.insert_batch = 4;
    actor.insert_buffer = 4;
    actor.max_steps = 600;
    let (_stop, task) = spawn_actor(actor.clone());
    ended(task, 15, "the actor stops after max_steps")
        .await
        .unwrap();
    let mut c = replay.client().await;
    let s = stats(&mut c).await;
    assert_eq!(s.steps, 600, "the actor returns after replay answered");
    assert_gapless(&s);

    // a wrong token is an error of the run, not a retry loop
    actor.token = Some("wrong".into());
    actor.actor_id = 4;
    let (_stop, task) = spawn_actor(actor);
    let r = ended(task, 15, "the actor gives up").await;
    assert!(matches!(r, Err(ActorError::Unauthenticated(_))), "{r:?}");
    replay.stop().await;
    learner.stop().await;
}
