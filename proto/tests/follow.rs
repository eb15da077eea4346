//! `follow`, the one loop every process follows a snapshot stream with: it reconnects from the
//! newest version it has seen, never hands a version twice, ends on the handler's error, stops
//! when told, also while its peer is unreachable, and drops a silent stream when asked to.

use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use mscv_proto::client;
use mscv_proto::server::{self, Services};
use mscv_proto::v1::policy_service_server::PolicyService;
use mscv_proto::v1::{
    ActRequest, ActResponse, GetPolicyRequest, LearnerStatus, PolicySnapshot, PublishPolicyRequest,
    PublishPolicyResponse, StatusRequest, WatchPolicyRequest,
};
use mscv_proto::{BearerToken, Bytes};
use mscv_runtime::backoff::BackoffConfig;
use mscv_runtime::follow::{self, Follow};
use mscv_test_kit::wait_until_async;
use tokio_stream::Stream;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status};

fn snapshot(version: u64) -> PolicySnapshot {
    PolicySnapshot {
        version,
        weights: Bytes::from_static(b"weights"),
        obs_dim: 3,
        act_dim: 2,
        env_id: "Hopper-v5".into(),
        created_unix_ms: 1,
        incarnation: 0,
    }
}

/// Each WatchPolicy resends the newest version the caller says it has (or 0), then the next
/// two, then ends the stream, as a restarting learner would; or, `stalling`, sends the version
/// after the caller's and then stays open and silent, as a stream whose connection stalled.
#[derive(Default)]
struct Restarting {
    asked: Arc<Mutex<Vec<Option<u64>>>>,
    stalling: bool,
}

type SnapshotStream = Pin<Box<dyn Stream<Item = Result<PolicySnapshot, Status>> + Send>>;

#[tonic::async_trait]
impl PolicyService for Restarting {
    type WatchPolicyStream = SnapshotStream;

    async fn watch_policy(
        &self,
        request: Request<WatchPolicyRequest>,
    ) -> Result<Response<SnapshotStream>, Status> {
        use tokio_stream::StreamExt;
        let have = request.into_inner().have_version;
        self.asked.lock().unwrap().push(have);
        if self.stalling {
            let next = have.map_or(0, |h| h + 1);
            let items = tokio_stream::iter([Ok(snapshot(next))]).chain(tokio_stream::pending());
            return Ok(Response::new(Box::pin(items)));
        }
        let from = have.unwrap_or(0);
        let items: Vec<_> = (from..=from + 2).map(|v| Ok(snapshot(v))).collect();
        Ok(Response::new(Box::pin(tokio_stream::iter(items))))
    }

    async fn get_policy(
        &self,
        _: Request<GetPolicyRequest>,
    ) -> Result<Response<PolicySnapshot>, Status> {
        Err(Status::unimplemented("not in this test"))
    }

    async fn publish_policy(
        &self,
        _: Request<PublishPolicyRequest>,
    ) -> Result<Response<PublishPolicyResponse>, Status> {
        Err(Status::unimplemented("not in this test"))
    }

    async fn act(&self, _: Request<ActRequest>) -> Result<Response<ActResponse>, Status> {
        Err(Status::unimplemented("not in this test"))
    }

    async fn status(&self, _: Request<StatusRequest>) -> Result<Response<LearnerStatus>, Status> {
        Err(Status::unimplemented("not in this test"))
    }
}

/// A [`Restarting`] service on a free loopback port: its address, the versions its callers
/// asked for, and the serving task (abort it to stop).
async fn serve_restarting(
    stalling: bool,
) -> (
    String,
    Arc<Mutex<Vec<Option<u64>>>>,
    tokio::task::JoinHandle<Result<(), mscv_proto::Error>>,
) {
    let asked = Arc::new(Mutex::new(Vec::new()));
    let listener = server::bind(None, 0).await.unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let services = Services::new().add_service(server::policy_service(Restarting {
        asked: asked.clone(),
        stalling,
    }));
    let server = tokio::spawn(server::serve(services, listener, std::future::pending()));
    (addr, asked, server)
}

const FAST: BackoffConfig = BackoffConfig {
    initial_ms: 5,
    max_ms: 20,
};

#[tokio::test]
async fn a_follower_reconnects_from_what_it_has_sees_each_version_once_and_ends_on_its_handlers_error()
 {
    let (addr, asked, server) = serve_restarting(false).await;

    let seen = Mutex::new(Vec::new());
    let how = Follow::new("policy", addr.clone(), FAST);
    let result = tokio::time::timeout(
        Duration::from_secs(20),
        follow::follow(
            &how,
            None,
            |have| client::open_policies(&addr, BearerToken::new(None).unwrap(), have),
            |m: PolicySnapshot| {
                seen.lock().unwrap().push(m.version);
                std::future::ready(if m.version == 6 {
                    Err(m.version)
                } else {
                    Ok(())
                })
            },
        ),
    )
    .await
    .expect("the follower ends on its handler's error");
    assert_eq!(result, Err(6));
    assert_eq!(*seen.lock().unwrap(), vec![0, 1, 2, 3, 4, 5, 6]);
    assert_eq!(*asked.lock().unwrap(), vec![None, Some(2), Some(4)]);
    server.abort();
}

#[tokio::test]
async fn a_follower_stops_when_told_while_its_peer_is_unreachable() {
    // a port nothing listens on: bound, then released
    let addr = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().to_string()
    };
    let stop = CancellationToken::new();
    let how = Follow::new("policy", addr.clone(), FAST);
    let attempts = Arc::new(AtomicUsize::new(0));
    let counted = attempts.clone();
    let stop_follower = stop.clone();
    let following = tokio::spawn(async move {
        follow::follow(
            &how,
            Some(stop_follower),
            |have| {
                counted.fetch_add(1, Ordering::SeqCst);
                let addr = addr.clone();
                async move { client::open_policies(&addr, BearerToken::new(None).unwrap(), have).await }
            },
            |_: PolicySnapshot| std::future::ready(Ok::<(), ()>(())),
        )
        .await
    });
    wait_until_async(
        "the follower to keep retrying (3 attempts)",
        Duration::from_secs(10),
        async || attempts.load(Ordering::SeqCst) >= 3,
    )
    .await;
    assert!(!following.is_finished(), "it keeps retrying");
    stop.cancel();
    let r = tokio::time::timeout(Duration::from_secs(5), following)
        .await
        .expect("stops promptly")
        .unwrap();
    assert_eq!(r, Ok(()));
}

async fn first(seen: &mut tokio::sync::mpsc::UnboundedReceiver<u64>) -> u64 {
    tokio::time::timeout(Duration::from_secs(10), seen.recv())
        .await
        .expect("a version arrives")
        .expect("the follower runs")
}

#[tokio::test]
async fn a_follower_asked_to_redial_drops_a_silent_stream_and_opens_it_again_from_what_it_has() {
    let (addr, asked, server) = serve_restarting(true).await;

    let redial = Arc::new(tokio::sync::Notify::new());
    let how = Follow::new("policy", addr.clone(), FAST).with_redial(redial.clone());
    let (seen_tx, mut seen) = tokio::sync::mpsc::unbounded_channel();
    let following = tokio::spawn(async move {
        follow::follow(
            &how,
            None,
            |have| client::open_policies(&addr, BearerToken::new(None).unwrap(), have),
            |m: PolicySnapshot| {
                let _ = seen_tx.send(m.version);
                std::future::ready(Ok::<(), ()>(()))
            },
        )
        .await
    });
    assert_eq!(first(&mut seen).await, 0);
    // the stream stays silent: nothing comes without a redial
    assert!(
        tokio::time::timeout(Duration::from_millis(300), seen.recv())
            .await
            .is_err()
    );
    for want in 1..=2 {
        // a notification finds the follower waiting, or (while it hands a message over) is
        // missed, as the actor's repeated requests allow: ask until it is heard
        let mut got = None;
        for _ in 0..50 {
            redial.notify_waiters();
            if let Ok(v) = tokio::time::timeout(Duration::from_millis(200), seen.recv()).await {
                got = v;
                break;
            }
        }
        assert_eq!(got, Some(want), "redial {want}");
    }
    let asked = asked.lock().unwrap().clone();
    assert_eq!(asked[..3], [None, Some(0), Some(1)], "{asked:?}");
    following.abort();
    server.abort();
}
