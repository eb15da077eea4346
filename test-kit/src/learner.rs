//! A stand-in learner for the processes that follow one (actors, replay): it streams the newest
//! snapshot it holds to every watcher, answers `GetPolicy` with it, takes what is published, and
//! refuses the rest.

use std::pin::Pin;
use std::time::Duration;

use mscv_proto::server::{self, Services};
use mscv_proto::v1::policy_service_server::PolicyService;
use mscv_proto::v1::{self, PolicySnapshot};
use tokio::net::TcpListener;
use tokio::sync::{oneshot, watch};
use tokio::task::JoinHandle;
use tokio_stream::wrappers::WatchStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status};

struct Learner {
    current: watch::Sender<PolicySnapshot>,
}

type SnapshotStream = Pin<Box<dyn Stream<Item = Result<PolicySnapshot, Status>> + Send>>;

#[tonic::async_trait]
impl PolicyService for Learner {
    type WatchPolicyStream = SnapshotStream;

    async fn watch_policy(
        &self,
        request: Request<v1::WatchPolicyRequest>,
    ) -> Result<Response<SnapshotStream>, Status> {
        let have = request.into_inner().have_version;
        let stream = WatchStream::new(self.current.subscribe())
            .filter(move |s| have.is_none_or(|h| s.version > h))
            .map(Ok);
        Ok(Response::new(Box::pin(stream)))
    }

    async fn get_policy(
        &self,
        _: Request<v1::GetPolicyRequest>,
    ) -> Result<Response<PolicySnapshot>, Status> {
        Ok(Response::new(self.current.borrow().clone()))
    }

    async fn publish_policy(
        &self,
        request: Request<v1::PublishPolicyRequest>,
    ) -> Result<Response<v1::PublishPolicyResponse>, Status> {
        let s = request
            .into_inner()
            .snapshot
            .ok_or_else(|| Status::invalid_argument("no snapshot"))?;
        let version = s.version;
        self.current.send_replace(s);
        Ok(Response::new(v1::PublishPolicyResponse { version }))
    }

    async fn act(&self, _: Request<v1::ActRequest>) -> Result<Response<v1::ActResponse>, Status> {
        Err(Status::unimplemented("act"))
    }

    async fn status(
        &self,
        _: Request<v1::StatusRequest>,
    ) -> Result<Response<v1::LearnerStatus>, Status> {
        Err(Status::unimplemented("status"))
    }
}

/// A stand-in learner serving on its own task until [`RunningLearner::stop`].
pub struct RunningLearner {
    /// Where it listens, as a client dials it.
    pub addr: String,
    current: watch::Sender<PolicySnapshot>,
    stop: oneshot::Sender<()>,
    task: JoinHandle<Result<(), mscv_proto::Error>>,
}

impl RunningLearner {
    /// Serves `first` on `listener` (call it inside a tokio runtime).
    pub fn start(listener: TcpListener, first: PolicySnapshot) -> RunningLearner {
        let addr = listener.local_addr().unwrap().to_string();
        let (current, _) = watch::channel(first);
        let (stop, stopped) = oneshot::channel::<()>();
        let svc = Learner {
            current: current.clone(),
        };
        let task = tokio::spawn(server::serve(
            Services::new().add_service(server::policy_service(svc)),
            listener,
            async {
                let _ = stopped.await;
            },
        ));
        RunningLearner {
            addr,
            current,
            stop,
            task,
        }
    }

    /// Makes `s` the newest snapshot, as the learner's own publish would.
    pub fn publish(&self, s: PolicySnapshot) {
        self.current.send_replace(s);
    }

    /// Stops serving and waits (a few seconds at the most) for the task to end.
    pub async fn stop(self) {
        let _ = self.stop.send(());
        let _ = tokio::time::timeout(Duration::from_secs(6), self.task).await;
    }
}
