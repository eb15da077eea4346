//! `ModelService`: the published snapshots, and the rpcs that read and add them.
//!
//! [`SnapshotStore`] holds the newest snapshot in a `watch` channel (every watcher reads the
//! newest; a slow one skips versions) and the last few in a ring for `GetModel` by version.
//! Versions are assigned under one lock, so they only grow, whoever publishes.
//!
//! `RollBack` hands networks to the training thread ([`RollBack`], over a channel) and answers
//! with the version the thread published them under.

use std::collections::VecDeque;
use std::pin::Pin;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use candle_core::DType;
use mscv_algo::model::ModelSnapshot as ModelWeights;
use mscv_algo::probe::{Steps, judge_against_steps};
use mscv_algo::value::ValueSnapshot as ValueWeights;
use mscv_algo::{AlgoConfig, DynamicsModel, ValueFunction};
use mscv_proto::Error as WireError;
use mscv_proto::v1::model_service_server::ModelService;
use mscv_proto::v1::{
    GetModelRequest, ModelSnapshot, PublishModelRequest, PublishModelResponse, RollBackRequest,
    RollBackResponse, WatchModelRequest,
};
use mscv_types::TransitionBatch;
use tokio::sync::{mpsc, oneshot, watch};
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status};
use tracing::{debug, info, warn};

/// How long `RollBack` waits for the training thread to take the networks: one update, unless
/// it is blocked waiting for replay.
const ROLLBACK_TIMEOUT: Duration = Duration::from_secs(30);

/// A snapshot's networks, decoded and checked by [`SnapshotStore::check_external`].
#[derive(Debug)]
pub struct Networks {
    pub model: DynamicsModel,
    /// `None` only where the trainer fits no value function.
    pub value: Option<ValueFunction>,
}

/// Networks for the training thread to train on from, and where its answer goes: the version
/// it published them under, or why it could not take them.
#[derive(Debug)]
pub struct RollBack {
    pub networks: Networks,
    pub reason: String,
    pub reply: oneshot::Sender<Result<u64, WireError>>,
}

/// The published snapshots.
#[derive(Debug)]
pub struct SnapshotStore {
    obs_dim: usize,
    act_dim: usize,
    retain: usize,
    /// The trainer fits a value function, and snapshots from outside must carry one too: the
    /// learners it serves (MSCV) cannot use a model without it.
    value_required: bool,
    inner: Mutex<Inner>,
    newest: watch::Sender<Option<ModelSnapshot>>,
    /// Stamped on every snapshot published here ([`crate::checkpoint::State::incarnation`]).
    incarnation: u64,
    /// The steps of the trainer's newest update and the discount: snapshots from outside are
    /// judged against them (none before the first update).
    data: Mutex<Option<Arc<TransitionBatch>>>,
    gamma: f64,
}

#[derive(Debug)]
struct Inner {
    /// Oldest first, at most `retain`.
    retained: VecDeque<ModelSnapshot>,
    /// The newest version published, by this process or (restored from the checkpoint state)
    /// by an earlier run; the next one is greater.
    newest_version: u64,
}

impl SnapshotStore {
    /// An empty store whose first publication gets version `floor + 1`.
    pub fn new(obs_dim: usize, act_dim: usize, retain: usize, floor: u64) -> Self {
        SnapshotStore {
            obs_dim,
            act_dim,
            retain: retain.max(1),
            value_required: false,
            inner: Mutex::new(Inner {
                retained: VecDeque::new(),
                newest_version: floor,
            }),
            newest: watch::channel(None).0,
            incarnation: 0,
            data: Mutex::new(None),
            gamma: AlgoConfig::default().gamma,
        }
    }

    /// Every snapshot published here says it comes from `incarnation`.
    pub fn of_incarnation(mut self, incarnation: u64) -> Self {
        self.incarnation = incarnation;
        self
    }

    pub fn incarnation(&self) -> u64 {
        self.incarnation
    }

    /// Snapshots from outside are judged with this discount (the values' horizon).
    pub fn judging_with(mut self, gamma: f64) -> Self {
        self.gamma = gamma;
        self
    }

    /// The steps of the trainer's newest update: what snapshots from outside are judged
    /// against from now on.
    pub fn set_data(&self, steps: Arc<TransitionBatch>) {
        *self.data.lock().unwrap_or_else(|p| p.into_inner()) = Some(steps);
    }

    /// Snapshots from outside must carry a value function.
    pub fn requiring_value(mut self, required: bool) -> Self {
        self.value_required = required;
        self
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        // a panic while holding the lock leaves consistent data: every update is one push
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn push(&self, inner: &mut Inner, mut snapshot: ModelSnapshot) {
        // one numbering, whoever published: followers tell restarts apart by it
        snapshot.incarnation = self.incarnation;
        inner.newest_version = snapshot.version;
        if inner.retained.len() == self.retain {
            inner.retained.pop_front();
        }
        inner.retained.push_back(snapshot.clone());
        // sent under the lock, so watchers see versions in publication order
        self.newest.send_replace(Some(snapshot));
    }

    /// Publishes the trainer's own snapshot under the next version; returns it.
    pub fn publish_next(&self, mut snapshot: ModelSnapshot) -> u64 {
        let mut inner = self.lock();
        snapshot.version = inner.newest_version + 1;
        let v = snapshot.version;
        self.push(&mut inner, snapshot);
        v
    }

    /// Publishes a snapshot under its own version, which must be newer than every published one
    /// and plausible after it ([`mscv_proto::check_next_version`]): a version whose successor
    /// wraps would leave every later publication of this trainer looking old to its followers.
    pub fn publish(&self, snapshot: ModelSnapshot) -> Result<u64, WireError> {
        let mut inner = self.lock();
        let (v, newest) = (snapshot.version, inner.newest_version);
        mscv_proto::check_next_version("model", newest, v)?;
        if v <= newest {
            if v == newest || inner.retained.iter().any(|s| s.version == v) {
                return Err(WireError::VersionExists {
                    what: "model",
                    version: v,
                });
            }
            return Err(WireError::Stale {
                what: "model",
                version: v,
                newest,
            });
        }
        self.push(&mut inner, snapshot);
        Ok(v)
    }

    /// The newest snapshot, or `version` while retained.
    pub fn get(&self, version: Option<u64>) -> Result<ModelSnapshot, WireError> {
        let inner = self.lock();
        let Some(newest) = inner.retained.back() else {
            return Err(WireError::NotReady("no model published yet".into()));
        };
        match version {
            None => Ok(newest.clone()),
            Some(v) => inner
                .retained
                .iter()
                .find(|s| s.version == v)
                .cloned()
                .ok_or(WireError::UnknownVersion {
                    what: "model",
                    version: v,
                }),
        }
    }

    /// The newest version published (or restored as published), 0 if none.
    pub fn newest_version(&self) -> u64 {
        self.lock().newest_version
    }

    /// The newest snapshot as it changes.
    pub fn subscribe(&self) -> watch::Receiver<Option<ModelSnapshot>> {
        self.newest.subscribe()
    }

    /// Checks that a snapshot from outside fits this trainer: dimensions, model and value bytes
    /// that decode to networks of those dimensions and pass validation by effect, and, once the
    /// trainer has trained on data, networks whose imagined states, rewards and values stay
    /// within 1000x of that data's scale ([`judge_against_steps`]); the decoded networks.
    /// Decoding and judging are CPU work; call it off the async threads.
    pub fn check_external(&self, s: &ModelSnapshot) -> Result<Networks, WireError> {
        let (n, m) = (self.obs_dim, self.act_dim);
        if (s.obs_dim as usize, s.act_dim as usize) != (n, m) {
            return Err(WireError::Invalid {
                field: "obs_dim",
                reason: format!(
                    "snapshot has obs_dim {}, act_dim {}; this trainer has {n}, {m}",
                    s.obs_dim, s.act_dim
                ),
            });
        }
        let model = ModelWeights::from_bytes(&s.model).map_err(|e| WireError::Invalid {
            field: "model",
            reason: e.to_string(),
        })?;
        if model.delta.output_dim() != n || model.delta.input_dim() != n + m {
            return Err(WireError::Invalid {
                field: "model",
                reason: "network sizes do not match obs_dim and act_dim".into(),
            });
        }
        // by effect: a well-formed model with 1e30 weights imagines infinities downstream
        model.validate().map_err(|reason| WireError::Invalid {
            field: "model",
            reason,
        })?;
        if s.value.is_empty() && self.value_required {
            return Err(WireError::Invalid {
                field: "value",
                reason: "empty: this model trainer fits a value function, and the MSCV \
                         learner it serves cannot use a snapshot without one"
                    .into(),
            });
        }
        let mut checked = None;
        if !s.value.is_empty() {
            let value = ValueWeights::from_bytes(&s.value).map_err(|e| WireError::Invalid {
                field: "value",
                reason: e.to_string(),
            })?;
            if value.net.input_dim() != n {
                return Err(WireError::Invalid {
                    field: "value",
                    reason: "network input size does not match obs_dim".into(),
                });
            }
            value.validate().map_err(|reason| WireError::Invalid {
                field: "value",
                reason,
            })?;
            checked = Some(value);
        }
        let built = |e: mscv_algo::AlgoError| WireError::Invalid {
            field: "snapshot",
            reason: e.to_string(),
        };
        let model = DynamicsModel::from_snapshot(&model, DType::F32).map_err(built)?;
        let value = checked
            .as_ref()
            .map(|v| ValueFunction::from_snapshot(v, DType::F32))
            .transpose()
            .map_err(built)?;
        let data = self.data.lock().unwrap_or_else(|p| p.into_inner()).clone();
        if let Some(steps) = data {
            judge_against_steps(
                &model,
                value.as_ref(),
                Steps::of_transitions(&steps),
                self.gamma,
                "replayed data",
            )
            .map_err(|reason| WireError::Invalid {
                field: "snapshot",
                reason,
            })?;
        }
        Ok(Networks { model, value })
    }
}

/// The `ModelService` implementation over a [`SnapshotStore`].
#[derive(Debug, Clone)]
pub struct ModelServer {
    store: Arc<SnapshotStore>,
    /// Cancelled at shutdown: watch streams end then, so that the server can drain.
    stop: CancellationToken,
    /// The training thread, for `RollBack`; `None`: nothing trains behind this store.
    trainer: Option<mpsc::Sender<RollBack>>,
}

impl ModelServer {
    pub fn new(store: Arc<SnapshotStore>, stop: CancellationToken) -> Self {
        ModelServer {
            store,
            stop,
            trainer: None,
        }
    }

    /// `RollBack` hands networks to `trainer`.
    pub fn rolling_back_to(mut self, trainer: mpsc::Sender<RollBack>) -> Self {
        self.trainer = Some(trainer);
        self
    }
}

type SnapshotStream = Pin<Box<dyn Stream<Item = Result<ModelSnapshot, Status>> + Send>>;

/// Sends the newest snapshot whenever it is newer than what the client holds, until the client
/// goes away or the server stops. A slow client is at most one message behind: while a send
/// waits, newer versions replace each other in the watch channel.
async fn forward(
    mut newest: watch::Receiver<Option<ModelSnapshot>>,
    mut have: Option<u64>,
    tx: mpsc::Sender<Result<ModelSnapshot, Status>>,
    stop: CancellationToken,
) {
    loop {
        let current = newest.borrow_and_update().clone();
        if let Some(s) = current
            && have.is_none_or(|h| s.version > h)
        {
            let v = s.version;
            tokio::select! {
                sent = tx.send(Ok(s)) => if sent.is_err() { return },
                () = stop.cancelled() => return,
            }
            have = Some(v);
            continue;
        }
        tokio::select! {
            changed = newest.changed() => if changed.is_err() { return },
            () = stop.cancelled() => return,
            () = tx.closed() => return,
        }
    }
}

#[tonic::async_trait]
impl ModelService for ModelServer {
    type WatchModelStream = SnapshotStream;

    async fn watch_model(
        &self,
        request: Request<WatchModelRequest>,
    ) -> Result<Response<SnapshotStream>, Status> {
        // a watcher that holds a version this trainer never reached followed an earlier
        // incarnation (checkpoints lost): it gets the current snapshot, whose incarnation says so
        let newest = self.store.newest_version();
        let have = request.into_inner().have_version.filter(|&h| h <= newest);
        debug!(?have, "watcher connected");
        let (tx, rx) = mpsc::channel(1);
        tokio::spawn(forward(self.store.subscribe(), have, tx, self.stop.clone()));
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn get_model(
        &self,
        request: Request<GetModelRequest>,
    ) -> Result<Response<ModelSnapshot>, Status> {
        Ok(Response::new(self.store.get(request.into_inner().version)?))
    }

    /// The token check is `serve`'s (PublishModel is a state-changing rpc).
    async fn publish_model(
        &self,
        request: Request<PublishModelRequest>,
    ) -> Result<Response<PublishModelResponse>, Status> {
        let snapshot = request
            .into_inner()
            .snapshot
            .ok_or(WireError::MissingField("snapshot"))?;
        let store = self.store.clone();
        let version = tokio::task::spawn_blocking(move || {
            store.check_external(&snapshot)?;
            store.publish(snapshot)
        })
        .await
        .map_err(|_| Status::internal("snapshot check panicked"))??;
        info!(version, "model published from outside");
        Ok(Response::new(PublishModelResponse { version }))
    }

    /// The token check is `serve`'s (RollBack is a state-changing rpc).
    async fn roll_back(
        &self,
        request: Request<RollBackRequest>,
    ) -> Result<Response<RollBackResponse>, Status> {
        let RollBackRequest { snapshot, reason } = request.into_inner();
        let snapshot = snapshot.ok_or(WireError::MissingField("snapshot"))?;
        let Some(trainer) = self.trainer.clone() else {
            return Err(
                WireError::Precondition("no training thread behind this service".into()).into(),
            );
        };
        if self.store.newest_version() == 0 {
            return Err(WireError::Precondition(
                "nothing published yet (still pretraining): nothing to roll back".into(),
            )
            .into());
        }
        let store = self.store.clone();
        let networks = tokio::task::spawn_blocking(move || store.check_external(&snapshot))
            .await
            .map_err(|_| Status::internal("snapshot check panicked"))??;
        let (reply, answer) = oneshot::channel();
        trainer
            .send(RollBack {
                networks,
                reason: reason.clone(),
                reply,
            })
            .await
            .map_err(|_| WireError::ShuttingDown)?;
        let version = match tokio::time::timeout(ROLLBACK_TIMEOUT, answer).await {
            Ok(Ok(r)) => r?,
            Ok(Err(_)) => return Err(WireError::ShuttingDown.into()),
            Err(_) => {
                return Err(WireError::NotReady(format!(
                    "the training thread did not take the networks within {} s",
                    ROLLBACK_TIMEOUT.as_secs()
                ))
                .into());
            }
        };
        warn!(version, reason = %reason, "rolled back by request");
        Ok(Response::new(RollBackResponse { version }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn snap(version: u64) -> ModelSnapshot {
        ModelSnapshot {
            version,
            obs_dim: 2,
            act_dim: 1,
            ..Default::default()
        }
    }

    #[test]
    fn own_versions_count_from_the_floor_and_retention_is_bounded() {
        let store = SnapshotStore::new(2, 1, 2, 5);
        assert!(matches!(store.get(None), Err(WireError::NotReady(_))));
        assert_eq!(store.publish_next(snap(0)), 6);
        assert_eq!(store.publish_next(snap(0)), 7);
        assert_eq!(store.publish_next(snap(0)), 8);
        assert_eq!(store.get(None).unwrap().version, 8);
        assert_eq!(store.get(Some(7)).unwrap().version, 7);
        assert!(matches!(
            store.get(Some(6)),
            Err(WireError::UnknownVersion { version: 6, .. })
        ));
    }

    #[test]
    fn publishing_an_existing_or_older_version_is_refused() {
        let store = SnapshotStore::new(2, 1, 2, 0);
        for _ in 0..3 {
            store.publish_next(snap(0));
        }
        assert!(matches!(
            store.publish(snap(3)),
            Err(WireError::VersionExists { .. })
        ));
        assert!(matches!(
            store.publish(snap(2)),
            Err(WireError::VersionExists { .. })
        ));
        assert!(matches!(
            store.publish(snap(1)),
            Err(WireError::Stale { .. })
        ));
        assert_eq!(store.publish(snap(10)).unwrap(), 10);
        assert_eq!(store.publish_next(snap(0)), 11);
    }

    #[test]
    fn a_version_whose_successor_wraps_or_that_jumps_past_2_32_is_refused() {
        let store = SnapshotStore::new(2, 1, 2, 0).of_incarnation(77);
        store.publish_next(snap(0));
        for v in [u64::MAX, 2 + (1 << 32)] {
            match store.publish(snap(v)) {
                Err(
                    e @ WireError::Invalid {
                        field: "version", ..
                    },
                ) => {
                    assert_eq!(e.code(), tonic::Code::InvalidArgument);
                    assert!(e.to_string().contains(&v.to_string()), "{e}");
                }
                other => panic!("version {v}: {other:?}"),
            }
        }
        // the trainer's own count goes on, and every snapshot names its incarnation
        assert_eq!(store.publish(snap(1 + (1 << 32))).unwrap(), 1 + (1 << 32));
        assert_eq!(store.publish_next(snap(0)), 2 + (1 << 32));
        assert_eq!(store.get(None).unwrap().incarnation, 77);
    }
}
