//! The learner's `PolicyService` (`proto/mscv/v1/policy.proto`): its policy snapshots, actions
//! computed with them, and its progress.
//!
//! [`PolicyState`] holds the newest snapshot in a `tokio::sync::watch` channel of
//! `Arc<`[`Published`]`>`: the encoded weights are one `Bytes` shared by every watcher and
//! every `GetPolicy` answer, never copied per client, and a slow watcher that missed several
//! versions wakes up to the newest only. The last `retain` versions stay available to
//! `GetPolicy` and to `Act` calls pinned to a version. [`serve`] runs the service until a
//! shutdown future resolves and ends every watch stream when it does.

use std::collections::VecDeque;
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use mscv_algo::probe::accept_policy;
use mscv_algo::{PolicyInference, PolicySnapshot};
use mscv_proto::server::{self, Auth, Services};
use mscv_proto::v1::policy_service_server::PolicyService;
use mscv_proto::{Bytes, v1};
use mscv_types::DataError;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::net::TcpListener;
use tokio::sync::{OwnedSemaphorePermit, Semaphore, watch};
use tokio_stream::wrappers::WatchStream;
use tokio_stream::{Stream, StreamExt};
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status};
use tracing::{debug, info};

use crate::error::Error;

/// Most observations one `Act` call may carry; larger batches are INVALID_ARGUMENT (split them).
pub const MAX_ACT_BATCH: usize = 16_384;

/// `Act` runs on the async runtime when `rows * policy parameters` is at most this, and on
/// Act's own threads above it ([`ActLimits`]). The forward pass measured 0.29 ns per parameter per row (a Hopper
/// 64x64 policy, 5123 parameters: 1.5 us per row, on a busy 2-core machine), so inline calls
/// stay under ~300 us, within the ~500 us an async task may block, while small batches skip the
/// blocking pool's hand-off. `cargo test -p mscv-learner --test policy_service -- --nocapture
/// act_cost` prints the measurement.
pub const INLINE_ACT_WORK: usize = 1_000_000;

/// How `Act` sheds load. At most `concurrency` calls compute at once (the large ones on a
/// pool of that many threads of its own, never training's threads nor the runtime's blocking
/// pool); up to `queue` more wait, each no longer than its deadline allows; a call beyond that
/// is refused at once with RESOURCE_EXHAUSTED. A learner's Act is for a few clients (evaluation,
/// a dashboard): load beyond it belongs on `policy-server` replicas, which scale out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ActLimits {
    pub concurrency: usize,
    pub queue: usize,
}

impl ActLimits {
    /// `concurrency` 0: one per core; `queue` 0: four per concurrent call.
    pub fn new(concurrency: usize, queue: usize) -> Self {
        let concurrency = match concurrency {
            0 => std::thread::available_parallelism().map_or(2, |n| n.get()),
            n => n,
        };
        let queue = match queue {
            0 => 4 * concurrency,
            n => n,
        };
        ActLimits { concurrency, queue }
    }
}

impl Default for ActLimits {
    fn default() -> Self {
        ActLimits::new(0, 0)
    }
}

/// How long an `Act` call without a deadline may wait for its turn (the server's bounds give
/// every call one; this is for a state served without them).
const ACT_QUEUE_WAIT: Duration = Duration::from_secs(10);

/// The concurrency limit, the queue and the threads of `Act` ([`ActLimits`]).
#[derive(Debug)]
struct ActGate {
    limits: ActLimits,
    permits: Arc<Semaphore>,
    waiting: Arc<AtomicUsize>,
    pool: rayon::ThreadPool,
}

/// A waiting call's place in the queue, given up however the wait ends.
struct Queued(Arc<AtomicUsize>);

impl Drop for Queued {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

impl ActGate {
    fn new(limits: ActLimits) -> Result<Self, Error> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(limits.concurrency)
            .thread_name(|i| format!("act-{i}"))
            .build()
            .map_err(|e| Error::Internal(format!("Act's thread pool: {e}")))?;
        Ok(ActGate {
            limits,
            permits: Arc::new(Semaphore::new(limits.concurrency)),
            waiting: Arc::new(AtomicUsize::new(0)),
            pool,
        })
    }

    /// A turn to compute: at once, after a wait in the queue within `deadline`, or refused.
    async fn admit(&self, deadline: Option<Duration>) -> Result<OwnedSemaphorePermit, Status> {
        if let Ok(permit) = self.permits.clone().try_acquire_owned() {
            return Ok(permit);
        }
        let ActLimits { concurrency, queue } = self.limits;
        let ahead = self.waiting.fetch_add(1, Ordering::SeqCst);
        let _place = Queued(self.waiting.clone());
        if ahead >= queue {
            metrics::counter!("mscv_policy_act_shed_total", "reason" => "queue_full").increment(1);
            return Err(Status::resource_exhausted(format!(
                "Act refused: {concurrency} calls compute and {queue} wait, as many as this server \
                 queues (act_concurrency {concurrency}, act_queue {queue}); send the load to \
                 policy-server replicas of this learner, or try again later"
            )));
        }
        // answer a little before the deadline, so that the caller reads why instead of the
        // transport's bare timeout
        let wait = deadline.map_or(ACT_QUEUE_WAIT, |d| {
            d.saturating_sub((d / 10).min(Duration::from_millis(100)))
        });
        let started = Instant::now();
        match tokio::time::timeout(wait, self.permits.clone().acquire_owned()).await {
            Ok(Ok(permit)) => {
                metrics::histogram!("mscv_policy_act_queued_seconds")
                    .record(started.elapsed().as_secs_f64());
                Ok(permit)
            }
            Ok(Err(_)) => Err(Error::from(mscv_proto::Error::ShuttingDown).into()),
            Err(_) => {
                metrics::counter!("mscv_policy_act_shed_total", "reason" => "deadline")
                    .increment(1);
                Err(Status::deadline_exceeded(format!(
                    "Act waited {} ms for one of this server's {concurrency} compute slots, all \
                     busy, {ahead} calls ahead of it, and its deadline ran out; send the load to \
                     policy-server replicas of this learner",
                    started.elapsed().as_millis()
                )))
            }
        }
    }
}

/// One published policy version: the message every reader shares, and the decoded policy
/// that `Act` clones (the clone holds its own scratch buffers).
#[derive(Debug)]
pub struct Published {
    message: v1::PolicySnapshot,
    inference: PolicyInference,
    params: usize,
}

impl Published {
    pub fn version(&self) -> u64 {
        self.message.version
    }

    /// The snapshot message, weights shared (cloning it copies no weights).
    pub fn message(&self) -> &v1::PolicySnapshot {
        &self.message
    }
}

/// What `Status` reports besides the version; the training loop keeps it current.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Progress {
    /// Policy updates completed.
    pub iteration: u64,
    /// Environment steps consumed by those updates.
    pub env_steps: u64,
    /// Mean return of the episodes that ended in the last batch.
    pub recent_return: Option<f64>,
    pub recent_episodes: u32,
}

/// How the run's checkpoints fare: failures since the last good one, why the newest failed,
/// and when the last good one was written.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CheckpointHealth {
    pub failures: u64,
    pub error: String,
    pub last_written: Option<Instant>,
}

/// The service's state: the newest snapshot and the retained ones, the progress, the clock.
#[derive(Debug)]
pub struct PolicyState {
    env_id: String,
    algo: String,
    obs_dim: usize,
    act_dim: usize,
    started: Instant,
    current: watch::Sender<Arc<Published>>,
    /// Newest last. Its lock also orders publications.
    retained: Mutex<VecDeque<Arc<Published>>>,
    retain: usize,
    progress: Mutex<Progress>,
    closing: CancellationToken,
    /// While a learner trains, it alone publishes: an external PublishPolicy would take the
    /// version its next update needs. Cleared when training ends (the learner then serves).
    training: std::sync::atomic::AtomicBool,
    /// What the training loop waits for, for Status.
    waiting: Mutex<String>,
    /// What collapsed on the newest fresh batch; empty while healthy.
    health: Mutex<String>,
    /// How the run's checkpoints fare, for Status.
    checkpoints: Mutex<CheckpointHealth>,
    models_refused: std::sync::atomic::AtomicU64,
    /// A serve-only replica's upstream (`policy-server`): it takes its versions from there
    /// alone and refuses PublishPolicy.
    follows: Mutex<Option<String>>,
    /// When the training loop last finished an iteration (or training began), and what health
    /// says: NOT_SERVING once that is longer ago than a configured time ([`watch_progress`]).
    last_progress: Mutex<Instant>,
    serving: watch::Sender<bool>,
    /// `Act`'s limits, and its gate, made at the first call with the limits set by then.
    act_limits: Mutex<ActLimits>,
    act: OnceLock<ActGate>,
    /// The publisher's incarnation, stamped on snapshots that leave without one: the learner's
    /// own run's ([`Self::set_incarnation`]); a replica keeps its upstream's on each message.
    incarnation: std::sync::atomic::AtomicU64,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // the data under these locks is replaced whole, never left half-updated
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn now_unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

fn invalid(field: &'static str, reason: impl Into<String>) -> mscv_proto::Error {
    mscv_proto::Error::Invalid {
        field,
        reason: reason.into(),
    }
}

/// Decodes and checks a snapshot: it must fit the task and act with finite numbers.
fn decode(snapshot: &PolicySnapshot, message: v1::PolicySnapshot) -> Result<Published, Error> {
    // by effect: finite numbers, log_std in bounds, finite actions across the normalizer's range
    snapshot.validate().map_err(|why| invalid("weights", why))?;
    let inference = PolicyInference::new(snapshot)?;
    let params = snapshot
        .mu
        .sizes
        .windows(2)
        .map(|w| w[0] * w[1] + w[1])
        .sum();
    Ok(Published {
        message,
        inference,
        params,
    })
}

impl PolicyState {
    /// A state serving `initial` for the task `env_id` (`obs_dim`/`act_dim` from the snapshot),
    /// keeping the newest `retain` versions.
    pub fn new(
        env_id: &str,
        algo: &str,
        initial: &PolicySnapshot,
        retain: usize,
    ) -> Result<Arc<Self>, Error> {
        let first = decode(initial, Self::message(env_id, initial))?;
        let first = Arc::new(first);
        let (current, _) = watch::channel(first.clone());
        let closing = CancellationToken::new();
        Ok(Arc::new(PolicyState {
            env_id: env_id.to_string(),
            algo: algo.to_string(),
            obs_dim: initial.obs_dim(),
            act_dim: initial.act_dim(),
            started: Instant::now(),
            current,
            retained: Mutex::new(VecDeque::from([first])),
            retain: retain.max(1),
            progress: Mutex::new(Progress::default()),
            closing,
            training: std::sync::atomic::AtomicBool::new(false),
            waiting: Mutex::new(String::new()),
            health: Mutex::new(String::new()),
            checkpoints: Mutex::new(CheckpointHealth::default()),
            models_refused: std::sync::atomic::AtomicU64::new(0),
            follows: Mutex::new(None),
            incarnation: std::sync::atomic::AtomicU64::new(0),
            last_progress: Mutex::new(Instant::now()),
            serving: watch::channel(true).0,
            act_limits: Mutex::new(ActLimits::default()),
            act: OnceLock::new(),
        }))
    }

    /// How `Act` sheds load ([`ActLimits`]); set before serving (the first call fixes them).
    pub fn set_act_limits(&self, limits: ActLimits) {
        if self.act.get().is_some_and(|g| g.limits != limits) {
            tracing::warn!(
                ?limits,
                "Act's limits are fixed once it has answered; the new ones are not used"
            );
        }
        *lock(&self.act_limits) = limits;
    }

    fn act_gate(&self) -> Result<&ActGate, Error> {
        if let Some(g) = self.act.get() {
            return Ok(g);
        }
        let gate = ActGate::new(*lock(&self.act_limits))?;
        // two first calls at once: one gate wins, the other's pool is dropped unused
        Ok(self.act.get_or_init(|| gate))
    }

    /// The incarnation of the learner's run ([`crate::checkpoint::Checkpoints::incarnation`]):
    /// every snapshot this state publishes says it comes from there.
    pub fn set_incarnation(&self, incarnation: u64) {
        self.incarnation
            .store(incarnation, std::sync::atomic::Ordering::SeqCst);
    }

    pub fn incarnation(&self) -> u64 {
        self.incarnation.load(std::sync::atomic::Ordering::SeqCst)
    }

    /// A snapshot as it leaves: with this publisher's incarnation unless it carries its own.
    fn outgoing(&self, p: &Published) -> v1::PolicySnapshot {
        let mut m = p.message().clone();
        if m.incarnation == 0 {
            m.incarnation = self.incarnation();
        }
        m
    }

    fn message(env_id: &str, s: &PolicySnapshot) -> v1::PolicySnapshot {
        v1::PolicySnapshot {
            version: s.version,
            weights: Bytes::from(s.to_bytes()),
            obs_dim: s.obs_dim() as u32,
            act_dim: s.act_dim() as u32,
            env_id: env_id.to_string(),
            created_unix_ms: now_unix_ms(),
            incarnation: 0,
        }
    }

    /// The newest snapshot.
    pub fn current(&self) -> Arc<Published> {
        self.current.borrow().clone()
    }

    pub fn version(&self) -> u64 {
        self.current.borrow().version()
    }

    /// The newest snapshot, or `version` while retained.
    pub fn get(&self, version: Option<u64>) -> Result<Arc<Published>, Error> {
        match version {
            None => Ok(self.current()),
            Some(v) => lock(&self.retained)
                .iter()
                .find(|p| p.version() == v)
                .cloned()
                .ok_or_else(|| {
                    mscv_proto::Error::UnknownVersion {
                        what: "policy",
                        version: v,
                    }
                    .into()
                }),
        }
    }

    /// Publishes the learner's own new version.
    pub fn publish(&self, snapshot: &PolicySnapshot) -> Result<u64, Error> {
        let published = decode(snapshot, Self::message(&self.env_id, snapshot))?;
        self.install(published)
    }

    /// Marks whether this learner is training (and so refuses external publications).
    pub fn set_training(&self, training: bool) {
        if training {
            // the wait for the first iteration counts from here
            *lock(&self.last_progress) = Instant::now();
        }
        self.training
            .store(training, std::sync::atomic::Ordering::SeqCst);
    }

    /// Makes this state a serve-only replica of `upstream`: [`Self::publish_followed`] brings
    /// its versions, and PublishPolicy is refused.
    pub fn set_follows(&self, upstream: impl Into<String>) {
        *lock(&self.follows) = Some(upstream.into());
    }

    /// Publishes a snapshot received from the upstream this replica follows, after the checks
    /// PublishPolicy makes (task, sizes, weights, version order).
    pub fn publish_followed(&self, m: v1::PolicySnapshot) -> Result<u64, Error> {
        self.check_and_install(m)
    }

    /// Publishes a snapshot that arrived over `PublishPolicy`, after checking it fits.
    fn publish_message(&self, mut m: v1::PolicySnapshot) -> Result<u64, Error> {
        // an external publisher continues this learner's numbering: the incarnation it names
        // cannot open a new one (and with it lower versions) here
        m.incarnation = 0;
        if let Some(upstream) = lock(&self.follows).as_ref() {
            return Err(mscv_proto::Error::Precondition(format!(
                "this policy server follows {upstream} and serves its versions only; \
                 publish to the learner there"
            ))
            .into());
        }
        self.check_and_install(m)
    }

    fn check_and_install(&self, m: v1::PolicySnapshot) -> Result<u64, Error> {
        if self.training.load(std::sync::atomic::Ordering::SeqCst) {
            return Err(mscv_proto::Error::Precondition(
                "this learner is training and publishes its own policies; PublishPolicy from \
                 elsewhere is accepted once training has ended and the learner only serves"
                    .into(),
            )
            .into());
        }
        // the one acceptance path of incoming policies; here every refusal is an
        // INVALID_ARGUMENT naming its field, and an unlabelled snapshot must be labelled
        if m.env_id != self.env_id {
            return Err(invalid(
                "env_id",
                format!("{:?}, this learner trains {}", m.env_id, self.env_id),
            )
            .into());
        }
        let s = accept_policy(
            m.wire(),
            Some(&self.env_id),
            Some((self.obs_dim, self.act_dim)),
        )
        .map_err(|r| Error::from(invalid(r.field(), r.to_string())))?;
        let published = decode(&s, m).map_err(|e| match e {
            Error::Algo(a) => invalid("weights", a.to_string()).into(),
            other => other,
        })?;
        self.install(published)
    }

    fn install(&self, p: Published) -> Result<u64, Error> {
        let v = p.version();
        let mut retained = lock(&self.retained);
        let (newest, had) = {
            let current = self.current.borrow();
            let had = match current.message().incarnation {
                0 => self.incarnation(),
                i => i,
            };
            (current.version(), had)
        };
        let from = p.message().incarnation;
        if from != 0 && had != 0 && from != had {
            // the upstream restarted without its run directory and counts from 0 again: its
            // versions name other weights than the retained ones of the same numbers
            mscv_proto::check_next_version("policy", 0, v)?;
            metrics::counter!("mscv_policy_incarnations_total").increment(1);
            tracing::warn!(
                version = v,
                had_version = newest,
                incarnation = from,
                had_incarnation = had,
                "a new incarnation of the upstream learner: serving its versions from {v} on"
            );
            retained.clear();
            let p = Arc::new(p);
            retained.push_back(p.clone());
            self.incarnation
                .store(from, std::sync::atomic::Ordering::SeqCst);
            self.current.send_replace(p);
            return Ok(v);
        }
        mscv_proto::check_next_version("policy", newest, v)?;
        if v == newest || retained.iter().any(|r| r.version() == v) {
            return Err(mscv_proto::Error::VersionExists {
                what: "policy",
                version: v,
            }
            .into());
        }
        if v < newest {
            return Err(mscv_proto::Error::Stale {
                what: "policy",
                version: v,
                newest,
            }
            .into());
        }
        let p = Arc::new(p);
        retained.push_back(p.clone());
        while retained.len() > self.retain {
            retained.pop_front();
        }
        // under the lock: watchers see versions in publication order
        self.current.send_replace(p);
        Ok(v)
    }

    pub fn set_progress(&self, p: Progress) {
        *lock(&self.progress) = p;
        *lock(&self.last_progress) = Instant::now();
    }

    /// Whether health reports SERVING, as it changes.
    pub fn serving(&self) -> watch::Receiver<bool> {
        self.serving.subscribe()
    }

    /// What the training loop waits for now ("" while it computes), as Status reports it.
    pub fn set_waiting(&self, what: impl Into<String>) {
        *lock(&self.waiting) = what.into();
    }

    /// What collapsed on the newest fresh batch ("" when healthy), as Status reports it.
    pub fn set_health(&self, what: impl Into<String>) {
        *lock(&self.health) = what.into();
    }

    /// How the run's checkpoints fare, as Status reports it.
    pub fn set_checkpoints(&self, c: CheckpointHealth) {
        *lock(&self.checkpoints) = c;
    }

    /// A model snapshot failed validation and was skipped.
    pub fn count_refused_model(&self) {
        self.models_refused
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }

    /// Ends every watch stream and refuses new ones; called when the server shuts down.
    pub fn close(&self) {
        self.closing.cancel();
    }

    fn status(&self) -> v1::LearnerStatus {
        let p = lock(&self.progress).clone();
        let checkpoints = lock(&self.checkpoints).clone();
        v1::LearnerStatus {
            iteration: p.iteration,
            policy_version: self.version(),
            env_id: self.env_id.clone(),
            algo: self.algo.clone(),
            uptime_ms: self.started.elapsed().as_millis() as u64,
            recent_return: p.recent_return,
            recent_episodes: p.recent_episodes,
            env_steps: p.env_steps,
            waiting_for: lock(&self.waiting).clone(),
            health: lock(&self.health).clone(),
            checkpoint_failures: checkpoints.failures,
            checkpoint_error: checkpoints.error,
            checkpoint_age_ms: checkpoints
                .last_written
                .map(|t| t.elapsed().as_millis() as u64),
            models_refused: self
                .models_refused
                .load(std::sync::atomic::Ordering::Relaxed),
        }
    }
}

/// Checks an `Act` request against the policy; the number of rows.
fn check_act(r: &v1::ActRequest, obs_dim: usize) -> Result<usize, mscv_proto::Error> {
    let rows = r.batch_size as usize;
    if rows == 0 {
        return Err(invalid("batch_size", "empty batch"));
    }
    if rows > MAX_ACT_BATCH {
        return Err(invalid(
            "batch_size",
            format!("{rows} observations, at most {MAX_ACT_BATCH} per call"),
        ));
    }
    let expected = rows * obs_dim;
    if r.obs.len() != expected {
        return Err(DataError::BadShape {
            field: "obs",
            got: r.obs.len(),
            expected,
        }
        .into());
    }
    if let Some(index) = r.obs.iter().position(|x| !x.is_finite()) {
        return Err(DataError::NonFinite {
            field: "obs",
            index,
        }
        .into());
    }
    Ok(rows)
}

/// The actions of a checked request. Sampling draws eps row by row from
/// `ChaCha8Rng::seed_from_u64(seed)`, exactly as an actor's [`PolicyInference::sample`] would.
fn act_with(p: &Published, r: &v1::ActRequest, rows: usize) -> v1::ActResponse {
    let mut policy = p.inference.clone();
    let (n, m) = (policy.obs_dim(), policy.act_dim());
    let mut actions = vec![0.0; rows * m];
    let mut noise = vec![0.0; rows * m];
    let mut logp = vec![0.0; rows];
    let rows_of = |i: usize| i * n..(i + 1) * n;
    if r.deterministic {
        for i in 0..rows {
            policy.mean(&r.obs[rows_of(i)], &mut actions[i * m..(i + 1) * m]);
        }
        // the density at the mean is the same for every row
        let at_mean = policy.log_prob(&r.obs[rows_of(0)], &actions[..m]);
        logp.fill(at_mean);
    } else {
        let seed = r.seed.unwrap_or_else(|| rand::rng().random());
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for (i, lp) in logp.iter_mut().enumerate() {
            *lp = policy.sample(
                &r.obs[rows_of(i)],
                &mut rng,
                &mut actions[i * m..(i + 1) * m],
                &mut noise[i * m..(i + 1) * m],
            );
        }
    }
    v1::ActResponse {
        actions,
        act_dim: m as u32,
        version: p.version(),
        noise,
        logp,
    }
}

/// The `PolicyService` implementation over a shared [`PolicyState`].
#[derive(Debug, Clone)]
pub struct PolicyServer {
    state: Arc<PolicyState>,
}

impl PolicyServer {
    pub fn new(state: Arc<PolicyState>) -> Self {
        PolicyServer { state }
    }
}

type SnapshotStream = Pin<Box<dyn Stream<Item = Result<v1::PolicySnapshot, Status>> + Send>>;

#[tonic::async_trait]
impl PolicyService for PolicyServer {
    type WatchPolicyStream = SnapshotStream;

    async fn watch_policy(
        &self,
        request: Request<v1::WatchPolicyRequest>,
    ) -> Result<Response<SnapshotStream>, Status> {
        let closing = self.state.closing.clone();
        if closing.is_cancelled() {
            return Err(Error::from(mscv_proto::Error::ShuttingDown).into());
        }
        // a watcher that holds a version this server never reached followed an earlier
        // incarnation (a learner that lost its run directory): it gets the current snapshot,
        // whose incarnation says so
        let newest = self.state.version();
        let mut last = request.into_inner().have_version.filter(|&h| h <= newest);
        debug!(have_version = ?last, "policy watcher joined");
        // the current snapshot first, then the newest after each change; the `None` that comes
        // once closing is cancelled ends the stream
        let snapshots = WatchStream::new(self.state.current.subscribe()).map(Some);
        let closed = tokio_stream::once(())
            .then(move |()| closing.clone().cancelled_owned())
            .map(|()| None);
        let state = self.state.clone();
        let stream = snapshots
            .merge(closed)
            .take_while(|p| p.is_some())
            .filter_map(move |p| {
                let p = p?;
                if last.is_some_and(|l| p.version() <= l) {
                    return None;
                }
                last = Some(p.version());
                Some(Ok(state.outgoing(&p)))
            });
        Ok(Response::new(Box::pin(stream)))
    }

    async fn get_policy(
        &self,
        request: Request<v1::GetPolicyRequest>,
    ) -> Result<Response<v1::PolicySnapshot>, Status> {
        let p = self.state.get(request.into_inner().version)?;
        Ok(Response::new(self.state.outgoing(&p)))
    }

    async fn publish_policy(
        &self,
        request: Request<v1::PublishPolicyRequest>,
    ) -> Result<Response<v1::PublishPolicyResponse>, Status> {
        let snapshot = request
            .into_inner()
            .snapshot
            .ok_or(Error::from(mscv_proto::Error::MissingField("snapshot")))?;
        let state = self.state.clone();
        // decoding and the probe forward pass are a few hundred microseconds on large policies
        let version = tokio::task::spawn_blocking(move || state.publish_message(snapshot))
            .await
            .map_err(|e| Error::Internal(e.to_string()))??;
        info!(version, "policy published by an external trainer");
        Ok(Response::new(v1::PublishPolicyResponse { version }))
    }

    async fn act(
        &self,
        request: Request<v1::ActRequest>,
    ) -> Result<Response<v1::ActResponse>, Status> {
        let start = std::time::Instant::now();
        let answer = self.act_inner(request).await;
        let outcome = match &answer {
            Ok(_) => "ok",
            Err(_) => "error",
        };
        metrics::counter!("mscv_policy_act_requests_total", "outcome" => outcome).increment(1);
        metrics::histogram!("mscv_policy_act_seconds").record(start.elapsed().as_secs_f64());
        answer
    }

    async fn status(
        &self,
        _request: Request<v1::StatusRequest>,
    ) -> Result<Response<v1::LearnerStatus>, Status> {
        Ok(Response::new(self.state.status()))
    }
}

impl PolicyServer {
    async fn act_inner(
        &self,
        request: Request<v1::ActRequest>,
    ) -> Result<Response<v1::ActResponse>, Status> {
        let deadline = mscv_proto::server::call_timeout(request.metadata());
        let r = request.into_inner();
        let p = self.state.get(r.version)?;
        let rows = check_act(&r, self.state.obs_dim).map_err(Error::from)?;
        let gate = self.state.act_gate()?;
        let permit = gate.admit(deadline).await?;
        let response = if rows.saturating_mul(p.params) <= INLINE_ACT_WORK {
            let response = act_with(&p, &r, rows);
            drop(permit);
            response
        } else {
            // the turn ends when the work does, whether or not the caller still waits for it
            let (tx, rx) = tokio::sync::oneshot::channel();
            gate.pool.spawn(move || {
                let response = act_with(&p, &r, rows);
                drop(permit);
                let _ = tx.send(response);
            });
            rx.await
                .map_err(|_| Error::Internal("an Act computation panicked".into()))?
        };
        Ok(Response::new(response))
    }
}

/// Turns health NOT_SERVING while `state` trains and has finished no iteration for `timeout`
/// (a stalled learner still answers every call, so only health can tell an orchestrator to
/// restart it), and SERVING again once one is done or training ends; until `stop`.
pub async fn watch_progress(state: Arc<PolicyState>, timeout: Duration, stop: CancellationToken) {
    let every = (timeout / 10).clamp(Duration::from_millis(100), Duration::from_secs(5));
    loop {
        let training = state.training.load(std::sync::atomic::Ordering::SeqCst);
        let idle = lock(&state.last_progress).elapsed();
        let stalled = training && idle >= timeout;
        let was = *state.serving.borrow();
        if stalled == was {
            state.serving.send_replace(!stalled);
            metrics::gauge!("mscv_learner_stalled").set(if stalled { 1.0 } else { 0.0 });
            if stalled {
                tracing::warn!(
                    idle_s = idle.as_secs(),
                    timeout_s = timeout.as_secs(),
                    waiting_for = %lock(&state.waiting),
                    "no iteration finished for longer than cluster.progress_timeout_secs: health \
                     reports NOT_SERVING"
                );
            } else {
                info!("training progresses again: health reports SERVING");
            }
        }
        tokio::select! {
            () = tokio::time::sleep(every) => {}
            () = stop.cancelled() => return,
        }
    }
}

/// Serves the `PolicyService` of `state` (with health and reflection, `auth` in front of
/// `PublishPolicy`) on `listener` until `shutdown` resolves; then ends the watch streams and
/// returns once open calls have finished (or the grace period passed).
pub async fn serve(
    state: Arc<PolicyState>,
    auth: Auth,
    listener: TcpListener,
    shutdown: impl Future<Output = ()>,
) -> Result<(), Error> {
    let closing = state.clone();
    let services = Services::new()
        .auth(auth)
        .health_follows(state.serving())
        .add_service(server::policy_service(PolicyServer::new(state)));
    server::serve(services, listener, async move {
        shutdown.await;
        closing.close();
    })
    .await?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(obs: Vec<f32>, batch_size: u32) -> v1::ActRequest {
        v1::ActRequest {
            obs,
            batch_size,
            deterministic: true,
            version: None,
            seed: None,
        }
    }

    #[test]
    fn act_requests_are_checked_before_any_indexing() {
        assert!(check_act(&request(vec![], 0), 3).is_err());
        assert!(check_act(&request(vec![0.0; 5], 2), 3).is_err());
        assert!(check_act(&request(vec![0.0; 6], 2), 3).is_ok());
        let mut nan = vec![0.0; 6];
        nan[4] = f32::NAN;
        let e = check_act(&request(nan, 2), 3).unwrap_err();
        assert_eq!(e.to_string(), "non-finite value in obs at index 4");
        let big = MAX_ACT_BATCH + 1;
        assert!(check_act(&request(vec![0.0; big], big as u32), 1).is_err());
        // a batch size whose product with obs_dim overflows 32 bits is a plain size mismatch
        assert!(check_act(&request(vec![0.0; 4], u32::MAX), 348).is_err());
    }
}
