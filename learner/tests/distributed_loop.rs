//! The distributed learner loop against stand-ins for replay and the model trainer, over real
//! gRPC on 127.0.0.1:0: what it waits for, what it publishes, what it writes, and `--resume`.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use candle_core::DType;
use mscv_algo::{AlgoConfig, GaussianPolicy, ModelTrainer, PolicySnapshot, ValueTrainer};
use mscv_learner::checkpoint::RunDirMode;
use mscv_learner::distributed::{self, Launch};
use mscv_learner::report::RunReport;
use mscv_learner::{AlgoKind, TrainConfig};
use mscv_proto::client::{self, BearerToken};
use mscv_proto::server::{self, Services};
use mscv_proto::v1::{
    self, model_service_server::ModelService, replay_service_server::ReplayService,
};
use tokio::sync::{oneshot, watch};
use tokio::task::JoinHandle;
use tokio_stream::wrappers::WatchStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status};

const OBS: usize = 11;
const ACT: usize = 3;
const STEPS: usize = 300;

/// Replay stand-in: synthetic on-policy batches of the learner's current policy, each version
/// answered "not ready" once first.
#[derive(Clone)]
struct FakeReplay {
    learner: String,
    asked: Arc<Mutex<Vec<u64>>>,
}

#[tonic::async_trait]
impl ReplayService for FakeReplay {
    async fn insert(
        &self,
        _: Request<tonic::Streaming<v1::Segment>>,
    ) -> Result<Response<v1::InsertResponse>, Status> {
        Err(Status::unimplemented("insert"))
    }

    async fn get_batch(
        &self,
        request: Request<v1::GetBatchRequest>,
    ) -> Result<Response<v1::Batch>, Status> {
        let r = request.into_inner();
        let first = {
            let mut asked = self.asked.lock().unwrap();
            let first = !asked.contains(&r.policy_version);
            asked.push(r.policy_version);
            first
        };
        if first {
            return Err(Status::unavailable("0 steps ready"));
        }
        let channel = client::connect(&self.learner).await.unwrap();
        let mut policy = client::policy_client(channel, BearerToken::default());
        let snapshot = policy
            .get_policy(v1::GetPolicyRequest {
                version: Some(r.policy_version),
            })
            .await?
            .into_inner();
        let s = PolicySnapshot::from_bytes(&snapshot.weights).unwrap();
        let p = GaussianPolicy::from_snapshot(&s, DType::F32).unwrap();
        let batch =
            mscv_algo::data::synthetic_batch(&p, r.policy_version, r.steps as usize, 7).unwrap();
        Ok(Response::new(batch.into()))
    }

    async fn sample_windows(
        &self,
        _: Request<v1::SampleWindowsRequest>,
    ) -> Result<Response<v1::WindowBatch>, Status> {
        Err(Status::unimplemented("sample_windows"))
    }

    async fn sample_transitions(
        &self,
        _: Request<v1::SampleTransitionsRequest>,
    ) -> Result<Response<v1::TransitionBatch>, Status> {
        Err(Status::unimplemented("sample_transitions"))
    }

    async fn stats(
        &self,
        _: Request<v1::ReplayStatsRequest>,
    ) -> Result<Response<v1::ReplayStats>, Status> {
        Err(Status::unimplemented("stats"))
    }
}

/// Model-trainer stand-in: streams whatever the test publishes, and records rollbacks,
/// answering each with [`ROLLED_BACK_AS`].
#[derive(Clone)]
struct FakeModels {
    newest: watch::Receiver<Option<v1::ModelSnapshot>>,
    rollbacks: Arc<Mutex<Vec<v1::RollBackRequest>>>,
}

/// The version the stand-in says a rollback was published under.
const ROLLED_BACK_AS: u64 = 10;

type ModelStream = std::pin::Pin<Box<dyn Stream<Item = Result<v1::ModelSnapshot, Status>> + Send>>;

#[tonic::async_trait]
impl ModelService for FakeModels {
    type WatchModelStream = ModelStream;

    async fn watch_model(
        &self,
        _: Request<v1::WatchModelRequest>,
    ) -> Result<Response<ModelStream>, Status> {
        let s = WatchStream::new(self.newest.clone()).filter_map(|m| m.map(Ok));
        Ok(Response::new(Box::pin(s)))
    }

    async fn get_model(
        &self,
        _: Request<v1::GetModelRequest>,
    ) -> Result<Response<v1::ModelSnapshot>, Status> {
        Err(Status::unimplemented("get_model"))
    }

    async fn publish_model(
        &self,
        _: Request<v1::PublishModelRequest>,
    ) -> Result<Response<v1::PublishModelResponse>, Status> {
        Err(Status::unimplemented("publish_model"))
    }

    async fn roll_back(
        &self,
        request: Request<v1::RollBackRequest>,
    ) -> Result<Response<v1::RollBackResponse>, Status> {
        self.rollbacks.lock().unwrap().push(request.into_inner());
        Ok(Response::new(v1::RollBackResponse {
            version: ROLLED_BACK_AS,
        }))
    }
}

fn model_snapshot(version: u64, policy_version: u64, updates: u64) -> v1::ModelSnapshot {
    let value = ValueTrainer::new(&AlgoConfig::default(), OBS, DType::F32, 4).unwrap();
    v1::ModelSnapshot {
        version,
        policy_version_trained_against: policy_version,
        updates_since_batch: updates,
        model: model_weights(version).to_bytes().into(),
        value: value.value().snapshot(version).unwrap().to_bytes().into(),
        obs_dim: OBS as u32,
        act_dim: ACT as u32,
        created_unix_ms: 0,
        model_loss: Some(snapshot_loss(version, 0)),
        value_loss: Some(snapshot_loss(version, 1)),
        batch_steps_in_replay: STEPS as u64,
        value_ess_fraction: Some(0.5),
        converged: false,
        incarnation: 0,
    }
}

/// [`model_snapshot`] with a value function whose outputs swing wildly from state to state, yet
/// stay within the data's range: it passes every check at the door, and explains nothing of
/// the returns.
fn collapsed_snapshot(version: u64, policy_version: u64) -> v1::ModelSnapshot {
    let a = AlgoConfig::default();
    let mut v = ValueTrainer::new(&a, OBS, DType::F32, 4)
        .unwrap()
        .value()
        .snapshot(version)
        .unwrap();
    for w in v.net.weights.last_mut().unwrap() {
        *w *= 1e4;
    }
    let mut collapsed = model_snapshot(version, policy_version, 100);
    collapsed.value = v.to_bytes().into();
    collapsed
}

/// Losses a test snapshot reports, distinct per version and per net.
fn snapshot_loss(version: u64, net: u64) -> f64 {
    0.5 + version as f64 + 0.25 * net as f64
}

struct Cluster {
    learner: String,
    listener: Option<tokio::net::TcpListener>,
    replay: FakeReplay,
    models: watch::Sender<Option<v1::ModelSnapshot>>,
    rollbacks: Arc<Mutex<Vec<v1::RollBackRequest>>>,
    stops: Vec<oneshot::Sender<()>>,
}

impl Cluster {
    async fn start(cfg: &mut TrainConfig) -> Cluster {
        let listener = mscv_proto::bind(None, 0).await.unwrap();
        let learner = listener.local_addr().unwrap().to_string();
        let replay = FakeReplay {
            learner: learner.clone(),
            asked: Arc::default(),
        };
        let (models, newest) = watch::channel(None);
        let rollbacks = Arc::<Mutex<Vec<v1::RollBackRequest>>>::default();
        let mut stops = vec![];
        for services in [
            Services::new().add_service(server::replay_service(replay.clone())),
            Services::new().add_service(server::model_service(FakeModels {
                newest,
                rollbacks: rollbacks.clone(),
            })),
        ] {
            let l = mscv_proto::bind(None, 0).await.unwrap();
            let addr = l.local_addr().unwrap().to_string();
            if cfg.cluster.replay_addr.is_none() {
                cfg.cluster.replay_addr = Some(addr);
            } else {
                cfg.cluster.model_addr = Some(addr);
            }
            let (tx, rx) = oneshot::channel::<()>();
            stops.push(tx);
            tokio::spawn(server::serve(
                services.grace(Duration::from_millis(100)),
                l,
                async {
                    let _ = rx.await;
                },
            ));
        }
        Cluster {
            learner,
            listener: Some(listener),
            replay,
            models,
            rollbacks,
            stops,
        }
    }

    /// Runs the distributed learner on the cluster's listener, until it ends by itself.
    fn spawn_run(
        &mut self,
        cfg: &TrainConfig,
    ) -> JoinHandle<Result<RunReport, mscv_learner::Error>> {
        let listener = self.listener.take().unwrap();
        tokio::spawn(distributed::run(
            cfg.clone(),
            Launch::default(),
            listener,
            std::future::pending(),
        ))
    }

    /// Stops the stand-ins.
    fn stop(&mut self) {
        for s in self.stops.drain(..) {
            let _ = s.send(());
        }
    }

    async fn status(&self) -> v1::LearnerStatus {
        status_of(&self.learner)
            .await
            .expect("the learner answers Status")
    }
}

/// What a run returned, once it ended by itself within 60 s.
async fn finished(run: JoinHandle<Result<RunReport, mscv_learner::Error>>) -> RunReport {
    tokio::time::timeout(Duration::from_secs(60), run)
        .await
        .unwrap()
        .unwrap()
        .unwrap()
}

/// The weights of a fresh model (seed 3), as its snapshot of `version`.
fn model_weights(version: u64) -> mscv_algo::ModelSnapshot {
    ModelTrainer::new(&AlgoConfig::default(), OBS, ACT, DType::F32, 3)
        .unwrap()
        .model()
        .snapshot(version)
        .unwrap()
}

/// The learner's Status at `addr`; `None` while it does not answer.
async fn status_of(addr: &str) -> Option<v1::LearnerStatus> {
    let channel = client::connect(addr).await.ok()?;
    let s = client::policy_client(channel, BearerToken::default())
        .status(v1::StatusRequest {})
        .await
        .ok()?;
    Some(s.into_inner())
}

/// Polls the learner's Status at `addr` until `cond` holds; fails after 30 s with `what` and
/// the last Status.
async fn until_status(
    addr: &str,
    what: &str,
    cond: impl Fn(&v1::LearnerStatus) -> bool,
) -> v1::LearnerStatus {
    mscv_test_kit::wait_for_async(what, Duration::from_secs(30), async || {
        match status_of(addr).await {
            Some(s) if cond(&s) => Ok(s),
            last => Err(last),
        }
    })
    .await
}

fn config(dir: &Path, algo: AlgoKind, iterations: usize) -> TrainConfig {
    let mut cfg = TrainConfig {
        algo,
        iterations,
        batch_steps: STEPS,
        run_dir: Some(dir.to_path_buf()),
        checkpoint_every: 1,
        eval_every: 0,
        ..TrainConfig::default()
    };
    cfg.cluster.min_model_updates = Some(10);
    cfg.cluster.batch_poll_ms = 200;
    cfg
}

/// A scratch directory of the test's own, removed when the guard drops (keep it alive for the
/// whole test), and the run directory `name` in it, which does not exist yet: the run makes it.
fn run_dir(name: &str) -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::Builder::new()
        .prefix("mscv-loop-")
        .tempdir()
        .unwrap();
    let dir = tmp.path().join(name);
    (tmp, dir)
}

fn csv_rows(dir: &Path) -> (Vec<String>, usize) {
    let (header, rows) = mscv_metrics::read_csv(&dir.join("metrics.csv")).unwrap();
    (header, rows.len())
}

fn latest(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("checkpoints/LATEST")).unwrap()
}

/// The `health/collapsed` column of the run's csv, one value per iteration.
fn collapsed_flags(dir: &Path) -> Vec<f64> {
    let (header, rows) = mscv_metrics::read_csv(&dir.join("metrics.csv")).unwrap();
    let col = header.iter().position(|h| h == "health/collapsed").unwrap();
    rows.iter().map(|r| r[col]).collect()
}

/// Waits until the learner's Status says it waits for something that contains `what`.
async fn wait_for_waiting(c: &Cluster, what: &str) -> v1::LearnerStatus {
    until_status(&c.learner, what, |s| s.waiting_for.contains(what)).await
}

async fn wait_for_version(c: &Cluster, v: u64) {
    until_status(&c.learner, "the policy version", |s| s.policy_version >= v).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mscv_waits_for_a_model_trained_for_the_batch_then_publishes_the_next_version() {
    let (_tmp, dir) = run_dir("mscv");
    let mut cfg = config(&dir, AlgoKind::Mscv, 2);
    let mut c = Cluster::start(&mut cfg).await;
    let run = c.spawn_run(&cfg);

    // a snapshot for the right policy with too few updates, and one for another policy: not used
    // (the learner's Status says which snapshot it weighed and why it waits on)
    c.models.send_replace(Some(model_snapshot(1, 0, 9)));
    wait_for_waiting(&c, "newest is version 1 for policy 0 after 9 updates").await;
    c.models.send_replace(Some(model_snapshot(2, 5, 100)));
    wait_for_waiting(&c, "newest is version 2 for policy 5 after 100 updates").await;
    let s = c.status().await;
    assert_eq!((s.policy_version, s.iteration), (0, 0));
    assert!(
        c.replay
            .asked
            .lock()
            .unwrap()
            .iter()
            .filter(|&&v| v == 0)
            .count()
            >= 2
    );

    // enough updates for policy 0, but counted before batch 0 was in replay: not used
    let mut early = model_snapshot(3, 0, 100);
    early.batch_steps_in_replay = 0;
    c.models.send_replace(Some(early));
    wait_for_waiting(&c, "counted from 0 of its steps in replay").await;
    assert_eq!(c.status().await.policy_version, 0);

    // the trainer's word that its model stopped improving, to a learner with a fixed budget:
    // not enough
    let mut converged = model_snapshot(4, 0, 5);
    converged.converged = true;
    c.models.send_replace(Some(converged));
    wait_for_waiting(&c, "newest is version 4 for policy 0 after 5 updates").await;

    c.models.send_replace(Some(model_snapshot(5, 0, 10)));
    wait_for_version(&c, 1).await;
    let s = c.status().await;
    assert_eq!((s.iteration, s.env_steps), (1, STEPS as u64));
    c.models.send_replace(Some(model_snapshot(6, 1, 12)));
    let report = finished(run).await;
    assert_eq!((report.iterations, report.env_steps), (2, 2 * STEPS as u64));
    let asked = c.replay.asked.lock().unwrap().clone();
    assert!(
        asked.windows(2).all(|w| w[0] <= w[1]) && asked.contains(&1),
        "{asked:?}"
    );
    let (header, rows) = csv_rows(&dir);
    assert_eq!(rows, 2);
    for col in [
        "charts/episode_return",
        "time/update_s",
        "mscv/corr_k2",
        "losses/value",
    ] {
        assert!(header.iter().any(|h| h == col), "{col} in {header:?}");
    }
    // the losses of the snapshots each update used: versions 5 and 6
    let (header, values) = mscv_metrics::read_csv(&dir.join("metrics.csv")).unwrap();
    let column = |name: &str| {
        let i = header.iter().position(|h| h == name).unwrap();
        values.iter().map(|r| r[i]).collect::<Vec<f64>>()
    };
    assert_eq!(
        column("losses/model"),
        vec![snapshot_loss(5, 0), snapshot_loss(6, 0)]
    );
    assert_eq!(
        column("losses/value"),
        vec![snapshot_loss(5, 1), snapshot_loss(6, 1)]
    );
    assert_eq!(latest(&dir), "iter-000002");
    assert!(
        dir.join("checkpoints/iter-000002/learner.safetensors")
            .exists()
    );
    assert!(dir.join("summary.json").exists() && dir.join("learning_curve.png").exists());
    c.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_model_trainer_that_lost_its_checkpoints_is_followed_from_version_1_again() {
    let (_tmp, dir) = run_dir("reincarnated");
    let mut cfg = config(&dir, AlgoKind::Mscv, 2);
    let mut c = Cluster::start(&mut cfg).await;
    let run = c.spawn_run(&cfg);
    let mut old = model_snapshot(40, 0, 10);
    old.incarnation = 11;
    c.models.send_replace(Some(old));
    wait_for_version(&c, 1).await;
    // the same trainer's older version, for the new policy: skipped as old
    let mut stale = model_snapshot(39, 1, 12);
    stale.incarnation = 11;
    c.models.send_replace(Some(stale));
    wait_for_waiting(&c, "newest is version 40 for policy 0").await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let s = c.status().await;
    assert_eq!(s.policy_version, 1, "{s:?}");
    assert!(s.waiting_for.contains("newest is version 40"), "{s:?}");
    // the trainer came back without its checkpoints: version 1 of another incarnation, which the
    // learner follows instead of waiting for a version past 40 that never comes
    let mut fresh = model_snapshot(1, 1, 12);
    fresh.incarnation = 12;
    c.models.send_replace(Some(fresh));
    let report = finished(run).await;
    assert_eq!(report.iterations, 2);
    c.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_learner_whose_budget_follows_the_need_takes_a_converged_snapshot_past_its_floor() {
    let (_tmp, dir) = run_dir("need");
    let mut cfg = config(&dir, AlgoKind::Mscv, 1);
    cfg.model_trainer.until_converged = Some(mscv_replay::Convergence {
        min_updates: 4,
        ..Default::default()
    });
    let mut c = Cluster::start(&mut cfg).await;
    let run = c.spawn_run(&cfg);
    // under the floor, converged or not; past it but not converged: still the fixed 10
    let mut under = model_snapshot(1, 0, 3);
    under.converged = true;
    c.models.send_replace(Some(under));
    wait_for_waiting(&c, "newest is version 1 for policy 0 after 3 updates").await;
    c.models.send_replace(Some(model_snapshot(2, 0, 6)));
    wait_for_waiting(&c, "newest is version 2 for policy 0 after 6 updates").await;
    assert_eq!(c.status().await.policy_version, 0);
    let mut open = model_snapshot(3, 0, 6);
    open.converged = true;
    c.models.send_replace(Some(open));
    let report = finished(run).await;
    assert_eq!(report.iterations, 1);
    let (header, values) = mscv_metrics::read_csv(&dir.join("metrics.csv")).unwrap();
    let age = header
        .iter()
        .position(|h| h == "model/updates_since_batch")
        .unwrap();
    assert_eq!(
        values[0][age], 6.0,
        "the converged snapshot was the one used"
    );
    c.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn trpo_needs_no_model_trainer_and_resume_continues_from_the_checkpoint() {
    let (_tmp, dir) = run_dir("trpo");
    let mut cfg = config(&dir, AlgoKind::Trpo, 2);
    cfg.cluster.model_addr = Some("127.0.0.1:1".into());
    let mut c = Cluster::start(&mut cfg).await;
    let listener = c.listener.take().unwrap();
    let report = tokio::time::timeout(
        Duration::from_secs(60),
        distributed::run(
            cfg.clone(),
            Launch::default(),
            listener,
            std::future::pending(),
        ),
    )
    .await
    .unwrap()
    .unwrap();
    assert_eq!(report.iterations, 2);
    assert!(
        dir.join("checkpoints/iter-000002/value.safetensors")
            .exists()
    );
    let (_, rows) = csv_rows(&dir);
    assert_eq!(rows, 2);

    // a second run resumes at iteration and version 2 and appends to the csv
    cfg.iterations = 3;
    let resumed = Resumed::start(&mut c, &mut cfg).await;
    let report = finished(resumed.run).await;
    assert_eq!(report.iterations, 3);
    assert!(c.replay.asked.lock().unwrap().contains(&2));
    assert_eq!(csv_rows(&dir).1, 3);
    assert_eq!(latest(&dir), "iter-000003");
    let _ = resumed.replay_stop.send(());
    c.stop();
}

/// A `--resume` run on the run directory of an earlier one, with a fresh listener and the
/// cluster's replay stand-in served again (on a new address) for it.
struct Resumed {
    learner: String,
    run: JoinHandle<Result<RunReport, mscv_learner::Error>>,
    replay_stop: oneshot::Sender<()>,
}

impl Resumed {
    async fn start(c: &mut Cluster, cfg: &mut TrainConfig) -> Resumed {
        let listener = mscv_proto::bind(None, 0).await.unwrap();
        let learner = listener.local_addr().unwrap().to_string();
        c.replay.learner = learner.clone();
        c.replay.asked.lock().unwrap().clear();
        let l = mscv_proto::bind(None, 0).await.unwrap();
        cfg.cluster.replay_addr = Some(l.local_addr().unwrap().to_string());
        let (replay_stop, rx) = oneshot::channel::<()>();
        tokio::spawn(server::serve(
            Services::new().add_service(server::replay_service(c.replay.clone())),
            l,
            async {
                let _ = rx.await;
            },
        ));
        let launch = Launch {
            mode: RunDirMode::Resume,
            ..Launch::default()
        };
        let run = tokio::spawn(distributed::run(
            cfg.clone(),
            launch,
            listener,
            std::future::pending(),
        ));
        Resumed {
            learner,
            run,
            replay_stop,
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_learner_killed_between_checkpoints_resumes_past_every_version_it_published() {
    let (_tmp, dir) = run_dir("between");
    let mut cfg = config(&dir, AlgoKind::Trpo, 3);
    cfg.checkpoint_every = 2;
    cfg.cluster.model_addr = Some("127.0.0.1:1".into());
    let mut c = Cluster::start(&mut cfg).await;
    let run = c.spawn_run(&cfg);
    assert_eq!(finished(run).await.iterations, 3);
    // killed after publishing version 3, before its checkpoint: the final one never written
    std::fs::remove_dir_all(dir.join("checkpoints/iter-000003")).unwrap();
    assert_eq!(
        std::fs::read_to_string(dir.join("checkpoints/PUBLISHED")).unwrap(),
        "3"
    );
    let saved = std::fs::read(dir.join("checkpoints/iter-000002/learner.safetensors")).unwrap();
    let saved = mscv_algo::Learner::from_checkpoint(AlgoConfig::default(), &saved, DType::F32)
        .unwrap()
        .snapshot()
        .unwrap();
    assert_eq!(saved.version, 2);

    cfg.iterations = 4;
    let resumed = Resumed::start(&mut c, &mut cfg).await;
    // an actor that outlived the killed learner follows with version 3, and switches to the
    // checkpoint's policy, renamed 4
    let mut follower = mscv_test_kit::wait_for_async(
        "the resumed learner's policy stream",
        Duration::from_secs(30),
        async || client::open_policies(&resumed.learner, BearerToken::default(), Some(3)).await,
    )
    .await;
    let first = tokio::time::timeout(Duration::from_secs(30), follower.message())
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    assert_eq!(first.version, 4);
    let got = PolicySnapshot::from_bytes(&first.weights).unwrap();
    // (not assert_eq: the weights' Debug is thousands of numbers)
    assert!(
        PolicySnapshot { version: 2, ..got } == saved,
        "version 4 does not carry the weights of the checkpoint resumed from"
    );
    let report = finished(resumed.run).await;
    assert_eq!(report.iterations, 4);
    let asked = c.replay.asked.lock().unwrap().clone();
    assert!(
        asked.contains(&4) && asked.contains(&5) && !asked.iter().any(|&v| v <= 3),
        "the batches asked for after the resume: {asked:?}"
    );
    // the iterations count on from the checkpoint, each once
    let (header, rows) = mscv_metrics::read_csv(&dir.join("metrics.csv")).unwrap();
    let col = header.iter().position(|h| h == "step").unwrap();
    let iterations: Vec<f64> = rows.iter().map(|r| r[col]).collect();
    assert_eq!(iterations, vec![1.0, 2.0, 3.0, 4.0]);
    assert_eq!(
        std::fs::read_to_string(dir.join("checkpoints/PUBLISHED")).unwrap(),
        "6"
    );
    let _ = resumed.replay_stop.send(());
    c.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_while_waiting_for_a_batch_ends_the_run_with_the_report() {
    let (_tmp, dir) = run_dir("stop");
    let mut cfg = config(&dir, AlgoKind::Trpo, 5);
    // nothing listens there: the learner keeps retrying until told to stop
    cfg.cluster.replay_addr = Some("127.0.0.1:1".into());
    let listener = mscv_proto::bind(None, 0).await.unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let (tx, rx) = oneshot::channel::<()>();
    let run = tokio::spawn(distributed::run(cfg, Launch::default(), listener, async {
        let _ = rx.await;
    }));
    // stopped while it waits for the batch, not before the loop began
    until_status(&addr, "the wait for a batch", |s| {
        s.waiting_for.contains("a batch of")
    })
    .await;
    tx.send(()).unwrap();
    let report = tokio::time::timeout(Duration::from_secs(20), run)
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    assert_eq!(report.iterations, 0);
    assert!(dir.join("summary.json").exists());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_poisoned_model_snapshot_is_skipped_and_the_run_goes_on() {
    let (_tmp, dir) = run_dir("poison");
    let mut cfg = config(&dir, AlgoKind::Mscv, 1);
    let mut c = Cluster::start(&mut cfg).await;
    let run = c.spawn_run(&cfg);
    // checksummed and fresh for batch 0, but NaN inside: used, it would end the run
    let mut m = model_weights(1);
    m.delta.weights[0][0] = f32::NAN;
    let mut bad = model_snapshot(1, 0, 100);
    bad.model = m.to_bytes().into();
    c.models.send_replace(Some(bad));
    let s = until_status(&c.learner, "the refusal", |s| s.models_refused > 0).await;
    assert_eq!(s.models_refused, 1, "the learner refuses the snapshot");
    // never handed to the loop: once it has its batch it waits with no snapshot at all
    let s = wait_for_waiting(&c, "no snapshot yet").await;
    assert!(
        !run.is_finished(),
        "the learner must not stop on a bad snapshot"
    );
    assert_eq!(s.policy_version, 0, "nor use it");
    c.models.send_replace(Some(model_snapshot(2, 0, 100)));
    let report = finished(run).await;
    assert_eq!(report.iterations, 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_finite_but_absurd_model_is_refused_against_the_batch_and_a_newer_one_used() {
    let (_tmp, dir) = run_dir("absurd");
    let mut cfg = config(&dir, AlgoKind::Mscv, 1);
    let mut c = Cluster::start(&mut cfg).await;
    let run = c.spawn_run(&cfg);
    // every number finite, so it passes validation by effect; its imagined rewards are ~1e38
    let mut m = model_weights(1);
    m.reward.biases.last_mut().unwrap()[0] = 1e38;
    let mut absurd = model_snapshot(1, 0, 100);
    absurd.model = m.to_bytes().into();
    c.models.send_replace(Some(absurd));
    let s = wait_for_waiting(&c, "refused against the batch").await;
    assert_eq!(s.models_refused, 1, "{s:?}");
    assert_eq!(s.policy_version, 0, "the absurd model is not used");
    c.models.send_replace(Some(model_snapshot(2, 0, 100)));
    let report = finished(run).await;
    assert_eq!(report.iterations, 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_collapsed_value_function_is_reported_in_status_and_the_metrics() {
    let (_tmp, dir) = run_dir("collapse");
    let mut cfg = config(&dir, AlgoKind::Mscv, 2);
    let mut c = Cluster::start(&mut cfg).await;
    let learner = c.learner.clone();
    let run = c.spawn_run(&cfg);
    c.models.send_replace(Some(collapsed_snapshot(1, 0)));
    let s = until_status(&learner, "the collapse reported", |s| !s.health.is_empty()).await;
    assert!(s.health.contains("value function collapsed"), "{s:?}");
    assert!(s.health.contains("no healthy iteration yet"), "{s:?}");
    assert!(c.rollbacks.lock().unwrap().is_empty());
    // a healthy snapshot for the next batch clears it
    c.models.send_replace(Some(model_snapshot(2, 1, 100)));
    let report = finished(run).await;
    assert_eq!(report.iterations, 2);
    assert_eq!(collapsed_flags(&dir), [1.0, 0.0]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_collapse_rolls_the_model_trainer_back_to_the_last_healthy_snapshot() {
    let (_tmp, dir) = run_dir("rollback");
    let mut cfg = config(&dir, AlgoKind::Mscv, 3);
    let mut c = Cluster::start(&mut cfg).await;
    let learner = c.learner.clone();
    let run = c.spawn_run(&cfg);
    let healthy = model_snapshot(1, 0, 100);
    c.models.send_replace(Some(healthy.clone()));
    wait_for_version(&c, 1).await;
    // iteration 2's snapshot explains nothing
    c.models.send_replace(Some(collapsed_snapshot(2, 1)));
    let s = until_status(&learner, "the rollback reported", |s| {
        s.health.contains("rolled back")
    })
    .await;
    assert!(s.health.contains("value function collapsed"), "{s:?}");
    assert!(s.health.contains("model version 1"), "{s:?}");
    {
        let sent = c.rollbacks.lock().unwrap();
        assert_eq!(sent.len(), 1);
        assert_eq!(
            sent[0].snapshot.as_ref(),
            Some(&healthy),
            "the last healthy snapshot is sent back as it was received"
        );
        assert!(sent[0].reason.contains("value function collapsed"));
    }
    // what the model trainer published before the rollback is not used, even when it is for
    // the right batch
    c.models
        .send_replace(Some(model_snapshot(ROLLED_BACK_AS - 1, 2, 100)));
    let s = wait_for_waiting(&c, "replaced by a rollback").await;
    assert_eq!(s.policy_version, 2, "{s:?}");
    c.models
        .send_replace(Some(model_snapshot(ROLLED_BACK_AS, 2, 100)));
    let report = finished(run).await;
    assert_eq!(report.iterations, 3);
    assert_eq!(collapsed_flags(&dir), [0.0, 1.0, 0.0]);
    assert_eq!(
        c.rollbacks.lock().unwrap().len(),
        1,
        "one collapse, one rollback"
    );
}

/// A tmpfs of `size` mounted at `dir` for the life of the guard (root only).
struct SmallDisk {
    dir: PathBuf,
}

impl SmallDisk {
    /// `None`, with the reason printed, where mounting is not allowed; the test then passes
    /// without running, unless `MSCV_REQUIRE_NETNS` says this machine must run it (CI, as root).
    fn mount(dir: &Path, size: &str) -> Option<SmallDisk> {
        std::fs::create_dir_all(dir).unwrap();
        let out = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir)
            .output();
        match out {
            Ok(o) if o.status.success() => Some(SmallDisk {
                dir: dir.to_path_buf(),
            }),
            other => {
                let why = match other {
                    Ok(o) => String::from_utf8_lossy(&o.stderr).trim().to_string(),
                    Err(e) => e.to_string(),
                };
                assert!(
                    std::env::var_os("MSCV_REQUIRE_NETNS").is_none(),
                    "MSCV_REQUIRE_NETNS is set, and a tmpfs cannot be mounted: {why}"
                );
                eprintln!("skipped: a full disk needs a tmpfs, and mounting one failed: {why}");
                None
            }
        }
    }

    /// Writes a file until the disk is full; its path.
    fn fill(&self) -> PathBuf {
        use std::io::Write;
        let path = self.dir.join("filler");
        let mut f = std::fs::File::create(&path).unwrap();
        let block = vec![7u8; 64 << 10];
        while f.write_all(&block).and_then(|()| f.sync_data()).is_ok() {}
        path
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg("-l")
            .arg(&self.dir)
            .status();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_fails_checkpoints_without_ending_the_run_and_they_resume_once_space_returns() {
    let (tmp, _) = run_dir("unused");
    let Some(disk) = SmallDisk::mount(&tmp.path().join("disk"), "16M") else {
        return;
    };
    let dir = disk.dir.join("run");
    let mut cfg = config(&dir, AlgoKind::Trpo, 40);
    cfg.cluster.model_addr = Some("127.0.0.1:1".into());
    let mut c = Cluster::start(&mut cfg).await;
    let run = c.spawn_run(&cfg);
    let before = until_status(&c.learner, "two iterations", |s| s.iteration >= 2).await;
    assert_eq!(before.checkpoint_failures, 0, "{before:?}");
    assert!(before.checkpoint_age_ms.is_some(), "{before:?}");

    let filler = disk.fill();
    let good = latest(&dir);
    // training and serving go on; Status says the checkpoints fail, and why
    let full = until_status(&c.learner, "failed checkpoints", |s| {
        s.checkpoint_failures >= 2 && s.iteration >= before.iteration + 4
    })
    .await;
    assert!(full.checkpoint_error.contains("No space left"), "{full:?}");
    // the last good checkpoint is untouched and still loads
    assert_eq!(latest(&dir), good);
    let state = std::fs::read(dir.join("checkpoints").join(&good).join("state.json")).unwrap();
    assert!(serde_json::from_slice::<serde_json::Value>(&state).is_ok());

    // space returns: the next retry writes a checkpoint, and the run ends as configured
    std::fs::remove_file(filler).unwrap();
    let back = until_status(&c.learner, "a checkpoint written again", |s| {
        s.checkpoint_failures == 0 && s.iteration > full.iteration
    })
    .await;
    assert!(back.checkpoint_error.is_empty(), "{back:?}");
    assert_ne!(latest(&dir), good);
    let report = finished(run).await;
    assert_eq!(report.iterations, 40);
    assert_eq!(latest(&dir), "iter-000040");
    c.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_turns_not_serving_while_no_iteration_finishes_and_serving_once_one_does() {
    use mscv_proto::server::{HealthStatus, health_status};
    let (_tmp, dir) = run_dir("stalled");
    let mut cfg = config(&dir, AlgoKind::Mscv, 2);
    cfg.cluster.progress_timeout_secs = 2;
    let mut c = Cluster::start(&mut cfg).await;
    let run = c.spawn_run(&cfg);
    // no model snapshot comes: the learner answers every call, and waits
    wait_for_waiting(&c, "no snapshot yet").await;
    let health = async |want: HealthStatus| {
        mscv_test_kit::wait_for_async(
            &format!("health {want:?}"),
            Duration::from_secs(20),
            async || match health_status(&c.learner, "").await {
                Ok(s) if s == want => Ok(()),
                other => Err(other.map_err(|e| e.to_string())),
            },
        )
        .await
    };
    health(HealthStatus::NotServing).await;
    assert_eq!(c.status().await.iteration, 0);
    // the snapshot arrives, the iteration finishes: serving again
    c.models.send_replace(Some(model_snapshot(1, 0, 10)));
    wait_for_version(&c, 1).await;
    health(HealthStatus::Serving).await;
    c.models.send_replace(Some(model_snapshot(2, 1, 10)));
    let report = finished(run).await;
    assert_eq!(report.iterations, 2);
    c.stop();
}
