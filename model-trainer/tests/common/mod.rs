//! What the model trainer talks to, real but small: a learner that serves policy snapshots over
//! `PolicyService`, and a replay that serves windows and transitions over `ReplayService` from a
//! real `mscv_replay::Replay` filled with real Hopper rollouts of those policies.

#![allow(dead_code)]

use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use candle_core::DType;
use mscv_actor::RolloutWorker;
use mscv_algo::AlgoConfig;
use mscv_algo::policy::{GaussianPolicy, PolicyInference, PolicySnapshot};
use mscv_envs::{EnvBuilder, EnvId};
use mscv_model_trainer::{Config, Error};
use mscv_proto::Bytes;
use mscv_proto::client::{self, BearerToken, ModelClient};
use mscv_proto::server::{self, Services};
use mscv_proto::v1::policy_service_server::PolicyService;
use mscv_proto::v1::replay_service_server::ReplayService;
use mscv_proto::v1::{self, ModelSnapshot, WatchModelRequest};
use mscv_replay::{Replay, ReplayConfig};
use mscv_types::Segment;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio::sync::{mpsc, oneshot, watch};
use tokio::task::JoinHandle;
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status, Streaming};

pub const OBS: usize = 11;
pub const ACT: usize = 3;

/// Small networks so that a test trains hundreds of updates in a few seconds on two cores.
pub fn tiny_algo() -> AlgoConfig {
    let mut a = AlgoConfig::default();
    a.policy.hidden = vec![16, 16];
    a.model.hidden = vec![32, 32];
    a.model.minibatch = 64;
    a.model.window = 4;
    a.model.pretrain_steps = 40;
    a.value.hidden = vec![16, 16];
    a.value.minibatch = 64;
    a
}

pub fn tiny_config(learner: &str, replay: &str) -> Config {
    Config {
        learner: learner.into(),
        replay: replay.into(),
        min_replay_steps: 500,
        batch_steps: 500,
        min_model_updates: 20,
        // a few, so that the split of a sampled batch into value steps is exercised
        value_steps_per_model_step: 3,
        publish_every: 25,
        retain_snapshots: 64,
        log_every_secs: 1.0,
        algorithm: tiny_algo(),
        ..Config::default()
    }
}

/// A Hopper policy: version 0 is the initialisation from `seed`, later versions move its weights.
pub fn policy(version: u64, seed: u64) -> PolicySnapshot {
    let cfg = tiny_algo();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let p = GaussianPolicy::new(&cfg.policy, OBS, ACT, DType::F32, &mut rng).unwrap();
    if version > 0 {
        let theta: Vec<f64> = p
            .flat()
            .unwrap()
            .iter()
            .enumerate()
            .map(|(i, x)| x + 0.05 * version as f64 * ((i as f64 * 0.7).sin()))
            .collect();
        p.set_flat(&theta).unwrap();
    }
    p.snapshot(version).unwrap()
}

pub fn wire_policy(p: &PolicySnapshot, env: &str) -> v1::PolicySnapshot {
    v1::PolicySnapshot {
        version: p.version,
        weights: Bytes::from(p.to_bytes()),
        obs_dim: p.obs_dim() as u32,
        act_dim: p.act_dim() as u32,
        env_id: env.into(),
        created_unix_ms: 1,
        incarnation: 0,
    }
}

/// Real Hopper-v5 segments acted by `p`: at least `steps` steps over 4 environments.
pub fn rollouts(p: &PolicySnapshot, steps: usize, seed: u64, actor: u32) -> Vec<Segment> {
    let mut w = RolloutWorker::new(&EnvBuilder::new(EnvId::Hopper), 4, 1, seed, actor, 64).unwrap();
    let mut acting = PolicyInference::new(p).unwrap();
    let mut out = Vec::new();
    while (w.total_steps() as usize) < steps {
        w.step(&mut acting, &mut |s| out.push(s)).unwrap();
    }
    w.flush(&mut |s| out.push(s));
    out
}

/// The replay service over a real `Replay`.
#[derive(Clone)]
pub struct TestReplay {
    pub replay: Arc<Mutex<Replay>>,
    pub window_calls: Arc<AtomicUsize>,
    pub unavailable: Arc<AtomicUsize>,
    pub stats_calls: Arc<AtomicUsize>,
}

impl TestReplay {
    pub fn new() -> Self {
        TestReplay {
            replay: Arc::new(Mutex::new(
                Replay::new(ReplayConfig::new(OBS, ACT)).unwrap(),
            )),
            window_calls: Arc::new(AtomicUsize::new(0)),
            unavailable: Arc::new(AtomicUsize::new(0)),
            stats_calls: Arc::new(AtomicUsize::new(0)),
        }
    }

    pub fn insert(&self, version: u64, segments: Vec<Segment>) {
        let mut r = self.replay.lock().unwrap();
        r.set_latest_version(version);
        for s in segments {
            r.insert(s).unwrap();
        }
    }

    pub fn steps(&self) -> usize {
        self.replay.lock().unwrap().len()
    }
}

impl TestReplay {
    /// A sample as the answer; none yet is Unavailable, and counted.
    fn answer<T, W: From<T>>(&self, sample: Option<T>, none: &str) -> Result<Response<W>, Status> {
        match sample {
            Some(s) => Ok(Response::new(s.into())),
            None => {
                self.unavailable.fetch_add(1, Ordering::Relaxed);
                Err(Status::unavailable(none))
            }
        }
    }
}

fn rng(seed: Option<u64>) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed.unwrap_or(0))
}

#[tonic::async_trait]
impl ReplayService for TestReplay {
    async fn insert(
        &self,
        _: Request<Streaming<v1::Segment>>,
    ) -> Result<Response<v1::InsertResponse>, Status> {
        Err(Status::unimplemented("tests insert in-process"))
    }

    async fn get_batch(
        &self,
        _: Request<v1::GetBatchRequest>,
    ) -> Result<Response<v1::Batch>, Status> {
        Err(Status::unimplemented("the model trainer takes no batches"))
    }

    async fn sample_windows(
        &self,
        request: Request<v1::SampleWindowsRequest>,
    ) -> Result<Response<v1::WindowBatch>, Status> {
        self.window_calls.fetch_add(1, Ordering::Relaxed);
        let q = request.into_inner();
        let w = self.replay.lock().unwrap().sample_windows_since(
            q.k as usize,
            q.count as usize,
            q.min_policy_version.unwrap_or(0),
            &mut rng(q.seed),
        );
        self.answer(w, "no window yet")
    }

    async fn sample_transitions(
        &self,
        request: Request<v1::SampleTransitionsRequest>,
    ) -> Result<Response<v1::TransitionBatch>, Status> {
        let q = request.into_inner();
        let t = self
            .replay
            .lock()
            .unwrap()
            .sample_transitions(q.count as usize, &mut rng(q.seed));
        self.answer(t, "no transition yet")
    }

    async fn stats(
        &self,
        _: Request<v1::ReplayStatsRequest>,
    ) -> Result<Response<v1::ReplayStats>, Status> {
        self.stats_calls.fetch_add(1, Ordering::Relaxed);
        let s = self.replay.lock().unwrap().stats();
        Ok(Response::new(v1::ReplayStats {
            segments: s.segments as u64,
            steps: s.steps as u64,
            accepted_segments: s.inserts,
            versions: mscv_replay_service::version_steps(&s),
            ..Default::default()
        }))
    }
}

/// The learner's policy stream: the newest published snapshot, to every watcher.
#[derive(Clone)]
pub struct TestLearner {
    newest: Arc<watch::Sender<Option<v1::PolicySnapshot>>>,
    closing: CancellationToken,
}

impl TestLearner {
    pub fn new() -> Self {
        TestLearner {
            newest: Arc::new(watch::channel(None).0),
            closing: CancellationToken::new(),
        }
    }

    pub fn publish(&self, p: v1::PolicySnapshot) {
        self.newest.send_replace(Some(p));
    }

    /// Ends every watch stream, as a learner does when it shuts down.
    pub fn close_streams(&self) {
        self.closing.cancel();
    }
}

type PolicyStream = Pin<Box<dyn Stream<Item = Result<v1::PolicySnapshot, Status>> + Send>>;

#[tonic::async_trait]
impl PolicyService for TestLearner {
    type WatchPolicyStream = PolicyStream;

    async fn watch_policy(
        &self,
        request: Request<v1::WatchPolicyRequest>,
    ) -> Result<Response<PolicyStream>, Status> {
        let mut have = request.into_inner().have_version;
        let mut rx = self.newest.subscribe();
        let closing = self.closing.clone();
        let (tx, out) = mpsc::channel(1);
        tokio::spawn(async move {
            loop {
                let current = rx.borrow_and_update().clone();
                if let Some(p) = current
                    && have.is_none_or(|h| p.version > h)
                {
                    have = Some(p.version);
                    if tx.send(Ok(p)).await.is_err() {
                        return;
                    }
                    continue;
                }
                tokio::select! {
                    changed = rx.changed() => if changed.is_err() { return },
                    () = closing.cancelled() => return,
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(out))))
    }

    async fn get_policy(
        &self,
        _: Request<v1::GetPolicyRequest>,
    ) -> Result<Response<v1::PolicySnapshot>, Status> {
        self.newest
            .borrow()
            .clone()
            .map(Response::new)
            .ok_or_else(|| Status::unavailable("no policy"))
    }

    async fn publish_policy(
        &self,
        _: Request<v1::PublishPolicyRequest>,
    ) -> Result<Response<v1::PublishPolicyResponse>, Status> {
        Err(Status::unimplemented("tests publish in-process"))
    }

    async fn act(&self, _: Request<v1::ActRequest>) -> Result<Response<v1::ActResponse>, Status> {
        Err(Status::unimplemented("not needed"))
    }

    async fn status(
        &self,
        _: Request<v1::StatusRequest>,
    ) -> Result<Response<v1::LearnerStatus>, Status> {
        Err(Status::unimplemented("not needed"))
    }
}

/// A server on 127.0.0.1:0 that stops when dropped.
pub struct Served {
    pub addr: String,
    _stop: oneshot::Sender<()>,
}

pub async fn serve_learner(learner: TestLearner) -> Served {
    serve(Services::new().add_service(server::policy_service(learner))).await
}

/// The learner on a given port, as a restarted learner process would be.
pub async fn serve_learner_on(learner: TestLearner, port: u16) -> Served {
    serve_on(
        Services::new().add_service(server::policy_service(learner)),
        port,
    )
    .await
}

pub async fn serve_replay(replay: TestReplay) -> Served {
    serve(Services::new().add_service(server::replay_service(replay))).await
}

async fn serve(services: Services) -> Served {
    serve_on(services, 0).await
}

async fn serve_on(services: Services, port: u16) -> Served {
    let listener = server::bind(None, port).await.unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let (stop, stopped) = oneshot::channel::<()>();
    tokio::spawn(server::serve(
        services.grace(Duration::from_millis(100)),
        listener,
        async {
            let _ = stopped.await;
        },
    ));
    Served { addr, _stop: stop }
}

/// A learner that serves `p0` as a Hopper policy and an empty replay, each on a server of its
/// own (the servers stop when their [`Served`] drop).
pub async fn serve_stand_ins(p0: &PolicySnapshot) -> (TestLearner, TestReplay, Served, Served) {
    let learner = TestLearner::new();
    learner.publish(wire_policy(p0, "Hopper-v5"));
    let replay = TestReplay::new();
    let (l, r) = (
        serve_learner(learner.clone()).await,
        serve_replay(replay.clone()).await,
    );
    (learner, replay, l, r)
}

/// An address nothing listens on.
pub async fn dead_addr() -> String {
    let l = server::bind(None, 0).await.unwrap();
    let a = l.local_addr().unwrap().to_string();
    drop(l);
    a
}

/// A running model trainer.
pub struct Trainer {
    pub addr: String,
    stop: Option<oneshot::Sender<()>>,
    pub handle: JoinHandle<Result<(), Error>>,
}

/// Logs go to the test's captured output (shown when it fails); `RUST_LOG` filters them.
pub fn init_logs() {
    mscv_test_kit::logs::init_logs("info,h2=warn,tower=warn");
}

pub async fn start_trainer(config: Config) -> Trainer {
    init_logs();
    let listener = server::bind(None, 0).await.unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let (stop, stopped) = oneshot::channel::<()>();
    let handle = tokio::spawn(mscv_model_trainer::run(config, listener, async {
        let _ = stopped.await;
    }));
    Trainer {
        addr,
        stop: Some(stop),
        handle,
    }
}

impl Trainer {
    pub async fn client(&self, token: Option<&str>) -> ModelClient {
        let ch = client::connect(&self.addr).await.unwrap();
        client::model_client(ch, BearerToken::new(token).unwrap())
    }

    /// Asks it to stop and waits for `run` to return; fails after `limit`.
    pub async fn shut_down_within(mut self, limit: Duration) -> Result<(), Error> {
        let _ = self.stop.take().unwrap().send(());
        tokio::time::timeout(limit, self.handle)
            .await
            .expect("run did not return after shutdown")
            .unwrap()
    }

    /// Shuts it down and checks that `run` returns cleanly within 10 s.
    pub async fn shut_down(self) {
        self.shut_down_within(Duration::from_secs(10))
            .await
            .unwrap();
    }
}

/// Receives snapshots from WatchModel until `done` says enough, failing after `limit`.
pub async fn watch_until(
    client: &mut ModelClient,
    limit: Duration,
    mut done: impl FnMut(&[ModelSnapshot]) -> bool,
) -> Vec<ModelSnapshot> {
    let start = Instant::now();
    let mut stream = client
        .watch_model(WatchModelRequest { have_version: None })
        .await
        .unwrap()
        .into_inner();
    let mut got = Vec::new();
    while !done(&got) {
        let left = limit.saturating_sub(start.elapsed());
        let msg = tokio::time::timeout(left, stream.message())
            .await
            .unwrap_or_else(|_| panic!("timed out after {} snapshots", got.len()))
            .unwrap()
            .expect("the stream ended early");
        got.push(msg);
    }
    got
}

/// Polls `cond` until it holds, failing after `limit` with `what`.
pub async fn until(what: &str, limit: Duration, mut cond: impl FnMut() -> bool) {
    mscv_test_kit::wait_until_async(what, limit, async || cond()).await;
}

/// A fresh directory of the test's own, named after `tag` (error messages that name the path
/// then name the case), removed when the guard drops: keep it alive for the whole test.
pub fn temp_dir(tag: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("mscv-model-trainer-{tag}-"))
        .tempdir()
        .unwrap()
}
