//! The learner's `PolicyService` over real gRPC on 127.0.0.1:0.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use mscv_algo::{AlgoConfig, Learner, PolicyInference, PolicySnapshot};
use mscv_learner::service::{self, INLINE_ACT_WORK, MAX_ACT_BATCH, PolicyState, Progress};
use mscv_proto::client::{self, BearerToken, PolicyClient};
use mscv_proto::v1;
use mscv_test_kit::wait_until_async;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio::sync::oneshot;
use tonic::Code;

const ENV: &str = "Hopper-v5";
const OBS: usize = 11;
const ACT: usize = 3;

fn snapshot(version: u64, seed: u64) -> PolicySnapshot {
    let learner = Learner::new(AlgoConfig::default(), OBS, ACT, seed).unwrap();
    let mut s = learner.snapshot().unwrap();
    s.version = version;
    s
}

struct Server {
    addr: SocketAddr,
    state: Arc<PolicyState>,
    stop: Option<oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), mscv_learner::Error>>,
}

impl Server {
    async fn start(token: Option<&str>) -> Server {
        Self::start_on(token, 0).await
    }

    /// On `port` of 127.0.0.1 (0: any free one).
    async fn start_on(token: Option<&str>, port: u16) -> Server {
        let state = PolicyState::new(ENV, "mscv", &snapshot(0, 1), 4).unwrap();
        let listener = mscv_proto::bind(None, port).await.unwrap();
        let addr = listener.local_addr().unwrap();
        let auth = mscv_proto::Auth::new(token.map(String::from)).unwrap();
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(service::serve(state.clone(), auth, listener, async move {
            let _ = stopped.await;
        }));
        Server {
            addr,
            state,
            stop: Some(stop),
            task,
        }
    }

    async fn client(&self, token: Option<&str>) -> PolicyClient {
        let channel = client::connect(&self.addr.to_string()).await.unwrap();
        client::policy_client(channel, BearerToken::new(token).unwrap())
    }

    async fn stop(mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        tokio::time::timeout(Duration::from_secs(10), self.task)
            .await
            .expect("server stops")
            .unwrap()
            .unwrap();
    }
}

fn observations(rows: usize) -> Vec<f32> {
    (0..rows * OBS).map(|i| ((i as f32) * 0.37).sin()).collect()
}

fn act(obs: Vec<f32>, rows: u32, deterministic: bool, seed: Option<u64>) -> v1::ActRequest {
    v1::ActRequest {
        obs,
        batch_size: rows,
        deterministic,
        version: None,
        seed,
    }
}

#[tokio::test]
async fn act_returns_the_mean_for_deterministic_requests_with_the_right_shapes() {
    let server = Server::start(None).await;
    let mut c = server.client(None).await;
    let rows = 7;
    let obs = observations(rows);
    let r = c
        .act(act(obs.clone(), rows as u32, true, None))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((r.act_dim, r.version), (ACT as u32, 0));
    assert_eq!(r.actions.len(), rows * ACT);
    assert_eq!(r.noise, vec![0.0; rows * ACT]);
    assert_eq!(r.logp.len(), rows);
    let mut policy = PolicyInference::new(&snapshot(0, 1)).unwrap();
    let mut mean = vec![0.0; ACT];
    for i in 0..rows {
        policy.mean(&obs[i * OBS..(i + 1) * OBS], &mut mean);
        assert_eq!(&r.actions[i * ACT..(i + 1) * ACT], &mean[..], "row {i}");
        let at_mean = policy.log_prob(&obs[i * OBS..(i + 1) * OBS], &mean);
        assert_eq!(r.logp[i], at_mean);
    }
    server.stop().await;
}

#[tokio::test]
async fn sampled_actions_with_a_seed_are_reproducible_and_match_an_actors_sampling() {
    let server = Server::start(None).await;
    let mut c = server.client(None).await;
    let rows = 5;
    let obs = observations(rows);
    let a = c
        .act(act(obs.clone(), rows as u32, false, Some(42)))
        .await
        .unwrap()
        .into_inner();
    let b = c
        .act(act(obs.clone(), rows as u32, false, Some(42)))
        .await
        .unwrap()
        .into_inner();
    let other = c
        .act(act(obs.clone(), rows as u32, false, Some(43)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(a, b);
    assert_ne!(a.actions, other.actions);
    // what an actor with the same seed records: a, eps and log pi row by row
    let mut policy = PolicyInference::new(&snapshot(0, 1)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let (mut action, mut noise) = (vec![0.0; ACT], vec![0.0; ACT]);
    for i in 0..rows {
        let logp = policy.sample(
            &obs[i * OBS..(i + 1) * OBS],
            &mut rng,
            &mut action,
            &mut noise,
        );
        assert_eq!(&a.actions[i * ACT..(i + 1) * ACT], &action[..]);
        assert_eq!(&a.noise[i * ACT..(i + 1) * ACT], &noise[..]);
        assert_eq!(a.logp[i], logp);
    }
    // without a seed, two calls differ
    let x = c
        .act(act(obs.clone(), rows as u32, false, None))
        .await
        .unwrap();
    let y = c.act(act(obs, rows as u32, false, None)).await.unwrap();
    assert_ne!(x.into_inner().noise, y.into_inner().noise);
    server.stop().await;
}

#[tokio::test]
async fn bad_act_requests_are_refused_and_the_server_keeps_answering() {
    let server = Server::start(None).await;
    let mut c = server.client(None).await;
    let mut nan = observations(2);
    nan[13] = f32::NAN;
    let mut inf = observations(2);
    inf[0] = f32::INFINITY;
    let too_many = MAX_ACT_BATCH + 1;
    let cases = [
        ("empty", act(vec![], 0, true, None), "empty batch"),
        (
            "short",
            act(observations(2)[1..].to_vec(), 2, true, None),
            "obs has 21",
        ),
        ("long", act(observations(3), 2, false, None), "obs has 33"),
        ("nan", act(nan, 2, true, None), "obs at index 13"),
        ("inf", act(inf, 2, false, Some(1)), "obs at index 0"),
        (
            "huge",
            act(vec![0.0; too_many * OBS], too_many as u32, true, None),
            "at most",
        ),
        (
            "lying size",
            act(observations(1), u32::MAX, true, None),
            "at most",
        ),
    ];
    for (name, request, message) in cases {
        let status = c.act(request).await.expect_err(name);
        assert_eq!(status.code(), Code::InvalidArgument, "{name}: {status:?}");
        assert!(
            status.message().contains(message),
            "{name}: {}",
            status.message()
        );
    }
    let pinned = v1::ActRequest {
        version: Some(9),
        ..act(observations(1), 1, true, None)
    };
    assert_eq!(c.act(pinned).await.unwrap_err().code(), Code::NotFound);
    // still serving
    let ok = c.act(act(observations(3), 3, true, None)).await.unwrap();
    assert_eq!(ok.into_inner().actions.len(), 3 * ACT);
    // a batch large enough to run on a blocking thread gives the same numbers as inline rows
    let rows = 2000;
    let obs = observations(rows);
    let big = c
        .act(act(obs.clone(), rows as u32, true, None))
        .await
        .unwrap()
        .into_inner();
    let last = c
        .act(act(obs[(rows - 1) * OBS..].to_vec(), 1, true, None))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(&big.actions[(rows - 1) * ACT..], &last.actions[..]);
    server.stop().await;
}

#[tokio::test]
async fn an_act_call_pinned_to_a_retained_version_uses_that_version() {
    let server = Server::start(None).await;
    let mut c = server.client(None).await;
    server.state.publish(&snapshot(1, 2)).unwrap();
    let obs = observations(1);
    let old = c
        .act(v1::ActRequest {
            version: Some(0),
            ..act(obs.clone(), 1, true, None)
        })
        .await
        .unwrap()
        .into_inner();
    let new = c.act(act(obs, 1, true, None)).await.unwrap().into_inner();
    assert_eq!((old.version, new.version), (0, 1));
    assert_ne!(old.actions, new.actions);
    server.stop().await;
}

async fn next(stream: &mut tonic::Streaming<v1::PolicySnapshot>) -> Option<v1::PolicySnapshot> {
    tokio::time::timeout(Duration::from_secs(10), stream.message())
        .await
        .expect("a message or the end in time")
        .unwrap()
}

#[tokio::test]
async fn watch_policy_delivers_increasing_versions_and_a_late_watcher_gets_the_current_first() {
    let server = Server::start(None).await;
    let mut c = server.client(None).await;
    let mut early = c
        .watch_policy(v1::WatchPolicyRequest { have_version: None })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(next(&mut early).await.unwrap().version, 0);
    for v in 1..=5 {
        server.state.publish(&snapshot(v, 1)).unwrap();
    }
    // a watcher that was not reading may skip versions, but never goes back
    let mut seen = vec![];
    while seen.last() != Some(&5) {
        let m = next(&mut early).await.unwrap();
        assert_eq!(m.env_id, ENV);
        assert_eq!(
            PolicySnapshot::from_bytes(&m.weights).unwrap().version,
            m.version
        );
        seen.push(m.version);
    }
    assert!(seen.windows(2).all(|w| w[0] < w[1]), "{seen:?}");

    let mut late = c
        .watch_policy(v1::WatchPolicyRequest { have_version: None })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(next(&mut late).await.unwrap().version, 5);
    // a client that holds the current version starts with the next one
    let mut holder = c
        .watch_policy(v1::WatchPolicyRequest {
            have_version: Some(5),
        })
        .await
        .unwrap()
        .into_inner();
    server.state.publish(&snapshot(6, 1)).unwrap();
    assert_eq!(next(&mut holder).await.unwrap().version, 6);
    assert_eq!(next(&mut late).await.unwrap().version, 6);
    assert_eq!(next(&mut early).await.unwrap().version, 6);

    // every stream ends when the server shuts down
    server.stop().await;
    for s in [&mut early, &mut late, &mut holder] {
        let end = tokio::time::timeout(Duration::from_secs(10), s.message())
            .await
            .expect("stream ends");
        assert!(matches!(end, Ok(None) | Err(_)), "{end:?}");
    }
}

fn publish(s: &PolicySnapshot, env: &str) -> v1::PublishPolicyRequest {
    v1::PublishPolicyRequest {
        snapshot: Some(v1::PolicySnapshot {
            version: s.version,
            weights: s.to_bytes().into(),
            obs_dim: OBS as u32,
            act_dim: ACT as u32,
            env_id: env.into(),
            created_unix_ms: 0,
            incarnation: 0,
        }),
    }
}

#[tokio::test]
async fn publish_policy_needs_the_token_and_a_newer_version_that_fits() {
    let server = Server::start(Some("s3cret")).await;
    let mut anonymous = server.client(None).await;
    let mut wrong = server.client(Some("guess")).await;
    let mut trainer = server.client(Some("s3cret")).await;
    let s1 = snapshot(1, 5);
    for c in [&mut anonymous, &mut wrong] {
        let status = c.publish_policy(publish(&s1, ENV)).await.unwrap_err();
        assert_eq!(status.code(), Code::Unauthenticated);
    }
    assert_eq!(server.state.version(), 0);
    // reads stay open
    anonymous
        .act(act(observations(1), 1, true, None))
        .await
        .unwrap();

    let r = trainer.publish_policy(publish(&s1, ENV)).await.unwrap();
    assert_eq!(r.into_inner().version, 1);
    let got = anonymous
        .get_policy(v1::GetPolicyRequest { version: None })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(PolicySnapshot::from_bytes(&got.weights).unwrap(), s1);

    let code = |r: Result<tonic::Response<v1::PublishPolicyResponse>, tonic::Status>| {
        r.unwrap_err().code()
    };
    assert_eq!(
        code(trainer.publish_policy(publish(&s1, ENV)).await),
        Code::AlreadyExists
    );
    assert_eq!(
        code(trainer.publish_policy(publish(&snapshot(0, 5), ENV)).await),
        Code::AlreadyExists
    );
    server.state.publish(&snapshot(3, 5)).unwrap();
    assert_eq!(
        code(trainer.publish_policy(publish(&snapshot(2, 5), ENV)).await),
        Code::FailedPrecondition
    );
    // a version whose successor wraps, or one no learner counts to from 3: refused, named
    for v in [u64::MAX, 4 + (1 << 32)] {
        let status = trainer
            .publish_policy(publish(&snapshot(v, 5), ENV))
            .await
            .unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{v}: {status:?}");
        assert!(status.message().contains(&v.to_string()), "{v}: {status:?}");
    }
    let s4 = snapshot(4, 5);
    assert_eq!(
        code(trainer.publish_policy(publish(&s4, "Walker2d-v5")).await),
        Code::InvalidArgument
    );
    let mut garbage = publish(&s4, ENV);
    garbage.snapshot.as_mut().unwrap().weights = vec![1, 2, 3].into();
    assert_eq!(
        code(trainer.publish_policy(garbage).await),
        Code::InvalidArgument
    );
    let mut mislabeled = publish(&s4, ENV);
    mislabeled.snapshot.as_mut().unwrap().version = 5;
    assert_eq!(
        code(trainer.publish_policy(mislabeled).await),
        Code::InvalidArgument
    );
    let other_task = Learner::new(AlgoConfig::default(), 17, 6, 0).unwrap();
    let mut s = other_task.snapshot().unwrap();
    s.version = 4;
    let mut wrong_dims = publish(&s, ENV);
    wrong_dims.snapshot.as_mut().unwrap().obs_dim = OBS as u32;
    assert_eq!(
        code(trainer.publish_policy(wrong_dims).await),
        Code::InvalidArgument
    );
    assert_eq!(
        code(
            trainer
                .publish_policy(v1::PublishPolicyRequest { snapshot: None })
                .await
        ),
        Code::InvalidArgument
    );
    // well-formed, checksummed, and absurd: refused by effect, naming what failed
    for (what, poison) in [
        (
            "log_std 1e30",
            (|s: &mut PolicySnapshot| s.log_std[0] = 1e30) as fn(&mut _),
        ),
        ("log_std -1e30", |s| s.log_std[1] = -1e30),
        ("NaN weight", |s| s.mu.weights[0][0] = f32::NAN),
        ("overflowing weights", |s| {
            s.mu.weights.iter_mut().flatten().for_each(|w| *w = 1e38)
        }),
    ] {
        let mut bad = s4.clone();
        poison(&mut bad);
        let status = trainer
            .publish_policy(publish(&bad, ENV))
            .await
            .unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{what}: {status:?}");
        assert!(status.message().contains("weights"), "{what}: {status:?}");
    }
    // while the learner trains, it alone publishes
    server.state.set_training(true);
    let status = trainer.publish_policy(publish(&s4, ENV)).await.unwrap_err();
    assert_eq!(status.code(), Code::FailedPrecondition, "{status:?}");
    assert!(status.message().contains("training"), "{status:?}");
    server.state.set_training(false);
    assert_eq!(server.state.version(), 3);
    trainer.publish_policy(publish(&s4, ENV)).await.unwrap();

    // GetPolicy by version: retained ones (4 kept), NOT_FOUND otherwise
    let get = |v| v1::GetPolicyRequest { version: Some(v) };
    assert_eq!(
        anonymous
            .get_policy(get(1))
            .await
            .unwrap()
            .into_inner()
            .version,
        1
    );
    assert_eq!(
        anonymous.get_policy(get(2)).await.unwrap_err().code(),
        Code::NotFound
    );
    assert_eq!(
        anonymous
            .get_policy(get(0))
            .await
            .unwrap()
            .into_inner()
            .version,
        0
    );
    server.state.publish(&snapshot(5, 5)).unwrap();
    assert_eq!(
        anonymous.get_policy(get(0)).await.unwrap_err().code(),
        Code::NotFound
    );
    server.stop().await;
}

#[tokio::test]
async fn status_reports_progress_and_version() {
    let server = Server::start(None).await;
    let mut c = server.client(None).await;
    let s = c.status(v1::StatusRequest {}).await.unwrap().into_inner();
    assert_eq!(
        (
            s.iteration,
            s.policy_version,
            s.env_id.as_str(),
            s.algo.as_str()
        ),
        (0, 0, ENV, "mscv")
    );
    assert_eq!(s.recent_return, None);
    server.state.publish(&snapshot(1, 1)).unwrap();
    server.state.set_progress(Progress {
        iteration: 1,
        env_steps: 5000,
        recent_return: Some(12.5),
        recent_episodes: 3,
    });
    tokio::time::sleep(Duration::from_millis(5)).await;
    let s = c.status(v1::StatusRequest {}).await.unwrap().into_inner();
    assert_eq!((s.iteration, s.policy_version, s.env_steps), (1, 1, 5000));
    assert_eq!((s.recent_return, s.recent_episodes), (Some(12.5), 3));
    assert!(s.uptime_ms >= 5);
    server.stop().await;
}

/// Measures what `INLINE_ACT_WORK` is based on: the forward pass's cost per row.
#[test]
fn act_cost() {
    let s = snapshot(0, 1);
    let params: usize = s.mu.sizes.windows(2).map(|w| w[0] * w[1] + w[1]).sum();
    let mut policy = PolicyInference::new(&s).unwrap();
    let obs = observations(1000);
    let mut out = vec![0.0; ACT];
    let mut best = f64::MAX;
    for _ in 0..5 {
        let t = Instant::now();
        for i in 0..1000 {
            policy.mean(&obs[i * OBS..(i + 1) * OBS], &mut out);
        }
        best = best.min(t.elapsed().as_secs_f64() / 1000.0);
    }
    let inline_rows = INLINE_ACT_WORK / params;
    println!(
        "act_cost: {params} parameters, {:.2} us per row, {:.2} ns per parameter; inline up to {inline_rows} rows = {:.0} us",
        best * 1e6,
        best * 1e9 / params as f64,
        best * 1e6 * inline_rows as f64
    );
    assert!(best.is_finite() && inline_rows > 0);
}

/// A serve-only replica (`policy-server`) of the server at `upstream`.
async fn replica(
    upstream: SocketAddr,
) -> (
    SocketAddr,
    oneshot::Sender<()>,
    tokio::task::JoinHandle<Result<(), mscv_learner::Error>>,
) {
    let listener = mscv_proto::bind(None, 0).await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (stop, stopped) = oneshot::channel::<()>();
    let replica = mscv_learner::follower::Replica {
        upstream: upstream.to_string(),
        retain_versions: 4,
        backoff: mscv_runtime::backoff::BackoffConfig {
            initial_ms: 20,
            max_ms: 200,
        },
        act: service::ActLimits::default(),
    };
    let task = tokio::spawn(mscv_learner::follower::run(replica, listener, async move {
        let _ = stopped.await;
    }));
    (addr, stop, task)
}

async fn version_of(c: &mut PolicyClient) -> u64 {
    c.get_policy(v1::GetPolicyRequest { version: None })
        .await
        .unwrap()
        .into_inner()
        .version
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_policy_server_replica_follows_its_upstream_answers_alike_and_refuses_publishing() {
    let server = Server::start(Some("s3cret")).await;
    let (addr, stop, task) = replica(server.addr).await;
    let channel = client::connect_lazy(&addr.to_string(), Duration::from_secs(5)).unwrap();
    let mut rc = client::policy_client(channel, BearerToken::default());
    let mut uc = server.client(None).await;

    // the upstream's version and its actions, bit for bit
    wait_until_async(
        "the replica to serve",
        Duration::from_secs(20),
        async || {
            rc.get_policy(v1::GetPolicyRequest { version: None })
                .await
                .is_ok()
        },
    )
    .await;
    assert_eq!(version_of(&mut rc).await, 0);
    let req = act(observations(3), 3, true, None);
    let (a, b) = (
        uc.act(req.clone()).await.unwrap().into_inner(),
        rc.act(req).await.unwrap().into_inner(),
    );
    assert_eq!(a.actions, b.actions);

    // a new upstream version reaches the replica
    server.state.publish(&snapshot(1, 7)).unwrap();
    wait_until_async(
        "version 1 to reach the replica",
        Duration::from_secs(20),
        async || version_of(&mut rc).await >= 1,
    )
    .await;
    let req = act(observations(2), 2, true, None);
    assert_eq!(
        uc.act(req.clone()).await.unwrap().into_inner().actions,
        rc.act(req).await.unwrap().into_inner().actions
    );

    // versions come from upstream only, token or not
    let mut with_token = client::policy_client(
        client::connect(&addr.to_string()).await.unwrap(),
        BearerToken::new(Some("s3cret")).unwrap(),
    );
    let refused = with_token
        .publish_policy(publish(&snapshot(5, 3), ENV))
        .await
        .unwrap_err();
    assert_eq!(refused.code(), Code::FailedPrecondition, "{refused:?}");
    assert!(refused.message().contains("follows"), "{refused:?}");
    assert_eq!(version_of(&mut rc).await, 1);

    stop.send(()).unwrap();
    tokio::time::timeout(Duration::from_secs(10), task)
        .await
        .expect("the replica stops")
        .unwrap()
        .unwrap();
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replica_follows_an_upstream_that_restarted_without_its_run_from_version_0_again() {
    let first = Server::start(None).await;
    first.state.set_incarnation(1);
    for v in 1..=3 {
        first.state.publish(&snapshot(v, 7)).unwrap();
    }
    let (addr, stop, task) = replica(first.addr).await;
    let channel = client::connect_lazy(&addr.to_string(), Duration::from_secs(5)).unwrap();
    let mut rc = client::policy_client(channel, BearerToken::default());
    wait_until_async(
        "version 3 to reach the replica",
        Duration::from_secs(20),
        async || {
            rc.get_policy(v1::GetPolicyRequest { version: None })
                .await
                .is_ok_and(|p| p.get_ref().version == 3)
        },
    )
    .await;
    let held = rc
        .get_policy(v1::GetPolicyRequest { version: None })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(held.incarnation, 1);

    // the learner comes back on the same address without its run directory: version 0 and 1
    // again, of another incarnation
    let port = first.addr.port();
    first.stop().await;
    wait_until_async(
        "the first upstream's port to be free",
        Duration::from_secs(10),
        async || std::net::TcpListener::bind(("127.0.0.1", port)).is_ok(),
    )
    .await;
    let second = Server::start_on(None, port).await;
    second.state.set_incarnation(2);
    second.state.publish(&snapshot(1, 9)).unwrap();
    let got = mscv_test_kit::wait_for_async(
        "the new incarnation to reach the replica",
        Duration::from_secs(20),
        async || match rc.get_policy(v1::GetPolicyRequest { version: None }).await {
            Ok(p) if p.get_ref().incarnation == 2 => Ok(p.into_inner()),
            other => Err(other.map(|p| (p.get_ref().version, p.get_ref().incarnation))),
        },
    )
    .await;
    assert_eq!(got.version, 1);
    assert_eq!(
        PolicySnapshot::from_bytes(&got.weights).unwrap(),
        snapshot(1, 9)
    );
    // the old incarnation's versions are gone: 3 named other weights
    let gone = rc
        .get_policy(v1::GetPolicyRequest { version: Some(3) })
        .await
        .unwrap_err();
    assert_eq!(gone.code(), Code::NotFound);
    // a watcher that held version 3 of the old incarnation gets the current one at once
    let mut watcher = rc
        .watch_policy(v1::WatchPolicyRequest {
            have_version: Some(3),
        })
        .await
        .unwrap()
        .into_inner();
    let first_seen = next(&mut watcher).await.unwrap();
    assert_eq!((first_seen.version, first_seen.incarnation), (1, 2));

    stop.send(()).unwrap();
    tokio::time::timeout(Duration::from_secs(10), task)
        .await
        .expect("the replica stops")
        .unwrap()
        .unwrap();
    second.stop().await;
}

/// The names of this process's threads.
fn thread_names() -> Vec<String> {
    std::fs::read_dir("/proc/self/task")
        .map(|rd| {
            rd.filter_map(|e| std::fs::read_to_string(e.ok()?.path().join("comm")).ok())
                .map(|n| n.trim().to_string())
                .collect()
        })
        .unwrap_or_default()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_act_flood_is_shed_and_a_queued_call_ends_within_its_deadline() {
    let server = Server::start(None).await;
    server.state.set_act_limits(service::ActLimits::new(1, 2));
    let c = server.client(None).await;
    // each call is the largest batch: tens of milliseconds of work on Act's own threads
    let big = act(
        observations(MAX_ACT_BATCH),
        MAX_ACT_BATCH as u32,
        false,
        Some(1),
    );
    let calls: Vec<_> = (0..30)
        .map(|_| {
            let (mut c, r) = (c.clone(), big.clone());
            tokio::spawn(async move { c.act(r).await })
        })
        .collect();
    let (mut ok, mut shed) = (0, 0);
    for call in calls {
        match call.await.unwrap() {
            Ok(_) => ok += 1,
            Err(s) => {
                assert_eq!(s.code(), Code::ResourceExhausted, "{s:?}");
                assert!(s.message().contains("policy-server"), "{s:?}");
                shed += 1;
            }
        }
    }
    assert!(ok >= 1 && shed >= 1, "{ok} answered, {shed} shed");
    // the work ran on Act's threads, not the runtime's blocking pool
    assert!(
        thread_names().iter().any(|n| n.starts_with("act-")),
        "{:?}",
        thread_names()
    );
    server.stop().await;

    // a long queue: a call behind it that cannot get its turn in time hears why before its
    // deadline, instead of hanging
    let server = Server::start(None).await;
    server.state.set_act_limits(service::ActLimits::new(1, 100));
    let mut clients = [server.client(None).await, server.client(None).await];
    let ahead: Vec<_> = (0..60)
        .map(|i| {
            let (mut c, r) = (clients[i % 2].clone(), big.clone());
            tokio::spawn(async move { c.act(r).await })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(100)).await;
    // small, on a connection of its own: its deadline is spent in the queue, not in transfer
    let mut late = tonic::Request::new(act(observations(1), 1, true, None));
    late.set_timeout(Duration::from_millis(500));
    let started = Instant::now();
    let status = server.client(None).await.act(late).await.unwrap_err();
    assert_eq!(status.code(), Code::DeadlineExceeded, "{status:?}");
    assert!(
        status.message().contains("waited") && status.message().contains("policy-server"),
        "{status:?}"
    );
    assert!(
        started.elapsed() < Duration::from_secs(2),
        "{:?}",
        started.elapsed()
    );
    for call in ahead {
        call.await.unwrap().unwrap();
    }
    // and the server goes on answering
    clients[1]
        .act(act(observations(1), 1, true, None))
        .await
        .unwrap();
    server.stop().await;
}
