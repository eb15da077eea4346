//! A small `PolicyService` served through `serve` on 127.0.0.1:0: health, reflection, the token
//! check on state-changing rpcs, and shutdown.

use std::pin::Pin;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use mscv_proto::client::{self, BearerToken};
use mscv_proto::server::{self, Auth, Services};
use mscv_proto::v1::policy_service_server::PolicyService;
use mscv_proto::v1::{
    ActRequest, ActResponse, GetPolicyRequest, LearnerStatus, PolicySnapshot, PublishPolicyRequest,
    PublishPolicyResponse, StatusRequest, WatchPolicyRequest,
};
use mscv_proto::{Bytes, Error, to_status};
use mscv_types::DataError;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tokio_stream::{Stream, StreamExt};
use tonic::transport::Channel;
use tonic::{Code, Request, Response, Status};
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

const OBS_DIM: usize = 3;
const ACT_DIM: usize = 2;
const TOKEN: &str = "s3cret-token";

/// Enough of a learner for the wire: holds the newest snapshot, acts with zeros.
struct TestPolicy {
    current: Mutex<PolicySnapshot>,
}

impl TestPolicy {
    fn new() -> Self {
        TestPolicy {
            current: Mutex::new(snapshot(0)),
        }
    }
}

fn snapshot(version: u64) -> PolicySnapshot {
    PolicySnapshot {
        version,
        weights: Bytes::from_static(b"not really safetensors"),
        obs_dim: OBS_DIM as u32,
        act_dim: ACT_DIM as u32,
        env_id: "Hopper-v5".into(),
        created_unix_ms: 1,
        incarnation: 0,
    }
}

type SnapshotStream = Pin<Box<dyn Stream<Item = Result<PolicySnapshot, Status>> + Send>>;

#[tonic::async_trait]
impl PolicyService for TestPolicy {
    type WatchPolicyStream = SnapshotStream;

    /// The current snapshot, then nothing: a stream that stays open, as a real one does between
    /// versions.
    async fn watch_policy(
        &self,
        _: Request<WatchPolicyRequest>,
    ) -> Result<Response<SnapshotStream>, Status> {
        let first = self.current.lock().unwrap().clone();
        let stream = tokio_stream::once(Ok(first)).chain(tokio_stream::pending());
        Ok(Response::new(Box::pin(stream)))
    }

    async fn get_policy(
        &self,
        request: Request<GetPolicyRequest>,
    ) -> Result<Response<PolicySnapshot>, Status> {
        let current = self.current.lock().unwrap().clone();
        match request.into_inner().version {
            Some(v) if v != current.version => Err(to_status(&Error::UnknownVersion {
                what: "policy",
                version: v,
            })),
            _ => Ok(Response::new(current)),
        }
    }

    /// Does no token check itself: `serve` guards it.
    async fn publish_policy(
        &self,
        request: Request<PublishPolicyRequest>,
    ) -> Result<Response<PublishPolicyResponse>, Status> {
        let snapshot = request
            .into_inner()
            .snapshot
            .ok_or(Error::MissingField("snapshot"))?;
        let mut current = self.current.lock().unwrap();
        if snapshot.version <= current.version {
            return Err(Error::VersionExists {
                what: "policy",
                version: snapshot.version,
            }
            .into());
        }
        *current = snapshot;
        Ok(Response::new(PublishPolicyResponse {
            version: current.version,
        }))
    }

    /// Zero actions of the right shape.
    async fn act(&self, request: Request<ActRequest>) -> Result<Response<ActResponse>, Status> {
        let req = request.into_inner();
        let n = req.batch_size as usize;
        if req.obs.len() != n * OBS_DIM {
            return Err(Error::from(DataError::BadShape {
                field: "obs",
                got: req.obs.len(),
                expected: n * OBS_DIM,
            })
            .into());
        }
        let version = self.current.lock().unwrap().version;
        Ok(Response::new(ActResponse {
            actions: vec![0.0; n * ACT_DIM],
            act_dim: ACT_DIM as u32,
            version,
            noise: vec![0.0; n * ACT_DIM],
            logp: vec![0.0; n],
        }))
    }

    async fn status(&self, _: Request<StatusRequest>) -> Result<Response<LearnerStatus>, Status> {
        let version = self.current.lock().unwrap().version;
        Ok(Response::new(LearnerStatus {
            iteration: version,
            policy_version: version,
            env_id: "Hopper-v5".into(),
            algo: "mscv".into(),
            ..Default::default()
        }))
    }
}

struct Running {
    addr: String,
    stop: Option<oneshot::Sender<()>>,
    server: JoinHandle<Result<(), Error>>,
}

impl Running {
    async fn channel(&self) -> Channel {
        client::connect(&self.addr).await.unwrap()
    }

    /// Triggers shutdown and waits for `serve` to return, failing after `limit`.
    async fn shut_down_within(mut self, limit: Duration) -> Duration {
        let start = Instant::now();
        let _ = self.stop.take().unwrap().send(());
        tokio::time::timeout(limit, self.server)
            .await
            .expect("serve did not return after shutdown")
            .unwrap()
            .unwrap();
        start.elapsed()
    }
}

async fn start(auth: Auth, grace: Duration) -> Running {
    let listener = server::bind(None, 0).await.unwrap();
    let local = listener.local_addr().unwrap();
    assert!(local.ip().is_loopback());
    let (stop, stopped) = oneshot::channel::<()>();
    let services = Services::new()
        .auth(auth)
        .grace(grace)
        .add_service(server::policy_service(TestPolicy::new()));
    let server = tokio::spawn(server::serve(services, listener, async {
        let _ = stopped.await;
    }));
    Running {
        addr: local.to_string(),
        stop: Some(stop),
        server,
    }
}

fn act_request(batch_size: u32) -> ActRequest {
    ActRequest {
        obs: vec![0.5; batch_size as usize * OBS_DIM],
        batch_size,
        deterministic: true,
        version: None,
        seed: None,
    }
}

fn publish(version: u64) -> PublishPolicyRequest {
    PublishPolicyRequest {
        snapshot: Some(snapshot(version)),
    }
}

#[tokio::test]
async fn health_reports_the_server_and_each_service_serving() {
    let running = start(Auth::open(), Duration::from_secs(5)).await;
    let mut health = HealthClient::new(running.channel().await);
    for service in ["", "mscv.v1.PolicyService"] {
        let reply = health
            .check(HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(reply.status(), ServingStatus::Serving, "{service:?}");
    }
    let err = health
        .check(HealthCheckRequest {
            service: "mscv.v1.ReplayService".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound, "a service this server lacks");
    running.shut_down_within(Duration::from_secs(10)).await;
}

#[tokio::test]
async fn health_is_not_serving_until_the_server_says_it_is_ready() {
    let listener = server::bind(None, 0).await.unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let (stop, stopped) = oneshot::channel::<()>();
    let (ready_tx, ready_rx) = oneshot::channel::<()>();
    let services = Services::new()
        .add_service(server::policy_service(TestPolicy::new()))
        .ready_after(async {
            let _ = ready_rx.await;
        });
    let server = tokio::spawn(server::serve(services, listener, async {
        let _ = stopped.await;
    }));
    let running = Running {
        addr,
        stop: Some(stop),
        server,
    };
    let health = HealthClient::new(running.channel().await);
    let status = |service: &'static str| {
        let mut health = health.clone();
        async move {
            health
                .check(HealthCheckRequest {
                    service: service.into(),
                })
                .await
                .unwrap()
                .into_inner()
                .status()
        }
    };
    for service in ["", "mscv.v1.PolicyService"] {
        assert_eq!(
            status(service).await,
            ServingStatus::NotServing,
            "{service:?}"
        );
    }
    ready_tx.send(()).unwrap();
    // the watch stream sees the change when it happens: no polling loop with a sleep
    let mut watch = health
        .clone()
        .watch(HealthCheckRequest {
            service: "mscv.v1.PolicyService".into(),
        })
        .await
        .unwrap()
        .into_inner();
    let serving = tokio::time::timeout(Duration::from_secs(10), async {
        while let Some(r) = watch.message().await.unwrap() {
            if r.status() == ServingStatus::Serving {
                return;
            }
        }
    });
    serving.await.expect("SERVING after ready");
    drop(watch);
    assert_eq!(status("").await, ServingStatus::Serving);
    running.shut_down_within(Duration::from_secs(10)).await;
}

#[tokio::test]
async fn reflection_v1_and_v1alpha_list_the_served_services() {
    use tonic_reflection::pb::{v1, v1alpha};

    let running = start(Auth::open(), Duration::from_secs(5)).await;
    let expected = [
        "grpc.health.v1.Health",
        "grpc.reflection.v1.ServerReflection",
        "grpc.reflection.v1alpha.ServerReflection",
        "mscv.v1.PolicyService",
    ];

    let mut client =
        v1::server_reflection_client::ServerReflectionClient::new(running.channel().await);
    let request = v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(v1::server_reflection_request::MessageRequest::ListServices(
            String::new(),
        )),
    };
    let mut replies = client
        .server_reflection_info(tokio_stream::once(request))
        .await
        .unwrap()
        .into_inner();
    let reply = replies.message().await.unwrap().unwrap();
    let Some(v1::server_reflection_response::MessageResponse::ListServicesResponse(list)) =
        reply.message_response
    else {
        panic!("not a service list: {reply:?}");
    };
    let mut names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    names.sort();
    assert_eq!(names, expected);

    // The schema itself is there too: a client can describe the service without the protos.
    let request = v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(
            v1::server_reflection_request::MessageRequest::FileContainingSymbol(
                "mscv.v1.PolicyService".into(),
            ),
        ),
    };
    let mut replies = client
        .server_reflection_info(tokio_stream::once(request))
        .await
        .unwrap()
        .into_inner();
    let reply = replies.message().await.unwrap().unwrap();
    assert!(
        matches!(
            reply.message_response,
            Some(v1::server_reflection_response::MessageResponse::FileDescriptorResponse(ref f))
                if !f.file_descriptor_proto.is_empty()
        ),
        "{reply:?}"
    );

    let mut client =
        v1alpha::server_reflection_client::ServerReflectionClient::new(running.channel().await);
    let request = v1alpha::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(
            v1alpha::server_reflection_request::MessageRequest::ListServices(String::new()),
        ),
    };
    let mut replies = client
        .server_reflection_info(tokio_stream::once(request))
        .await
        .unwrap()
        .into_inner();
    let reply = replies.message().await.unwrap().unwrap();
    let Some(v1alpha::server_reflection_response::MessageResponse::ListServicesResponse(list)) =
        reply.message_response
    else {
        panic!("not a service list: {reply:?}");
    };
    let mut names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    names.sort();
    assert_eq!(names, expected);

    running.shut_down_within(Duration::from_secs(10)).await;
}

#[tokio::test]
async fn publishing_needs_the_token_and_reading_does_not() {
    let running = start(Auth::with_token(TOKEN).unwrap(), Duration::from_secs(5)).await;
    let channel = running.channel().await;

    let mut anonymous = client::policy_client(channel.clone(), BearerToken::new(None).unwrap());
    let err = anonymous.publish_policy(publish(1)).await.unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    assert!(
        err.message().contains("missing or unknown bearer token"),
        "{}",
        err.message()
    );

    let mut wrong = client::policy_client(
        channel.clone(),
        BearerToken::new(Some("s3cret-tokem")).unwrap(),
    );
    let err = wrong.publish_policy(publish(1)).await.unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);

    // Nothing was published by the refused calls.
    let current = anonymous
        .get_policy(GetPolicyRequest { version: None })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(current.version, 0);

    let mut trusted =
        client::policy_client(channel.clone(), BearerToken::new(Some(TOKEN)).unwrap());
    let reply = trusted
        .publish_policy(publish(1))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(reply.version, 1);

    // Read-only rpcs stay open.
    let acted = anonymous.act(act_request(4)).await.unwrap().into_inner();
    assert_eq!(
        (acted.actions.len(), acted.act_dim, acted.version),
        (8, 2, 1)
    );
    let status = anonymous
        .status(StatusRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(status.policy_version, 1);
    let mut watch = anonymous
        .watch_policy(WatchPolicyRequest { have_version: None })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(watch.message().await.unwrap().unwrap().version, 1);
    let err = anonymous
        .get_policy(GetPolicyRequest { version: Some(7) })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    assert_eq!(err.message(), "unknown policy version 7");

    // Errors from the service come back with the crate's codes and messages.
    let mut bad = act_request(2);
    bad.obs.pop();
    let err = anonymous.act(bad).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert_eq!(err.message(), "bad shape: obs has 5 values, expected 6");
    let err = trusted.publish_policy(publish(1)).await.unwrap_err();
    assert_eq!(err.code(), Code::AlreadyExists);

    drop(watch);
    running.shut_down_within(Duration::from_secs(10)).await;
}

#[tokio::test]
async fn without_a_configured_token_publishing_is_open() {
    let running = start(Auth::open(), Duration::from_secs(5)).await;
    let mut client = client::policy_client(running.channel().await, BearerToken::default());
    let reply = client
        .publish_policy(publish(3))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(reply.version, 3);
    running.shut_down_within(Duration::from_secs(10)).await;
}

#[tokio::test]
async fn shutdown_ends_serve_promptly_when_no_call_is_open() {
    // A long grace: returning quickly proves the server drained, not that the grace ran out.
    let running = start(Auth::open(), Duration::from_secs(60)).await;
    let channel = running.channel().await;
    let mut client = client::policy_client(channel.clone(), BearerToken::default());
    client.act(act_request(1)).await.unwrap();
    let took = running.shut_down_within(Duration::from_secs(10)).await;
    assert!(took < Duration::from_secs(5), "took {took:?}");
    // The listener is gone with the server.
    assert!(client.act(act_request(1)).await.is_err());
}

#[tokio::test]
async fn shutdown_reports_not_serving_and_ends_serve_despite_open_streams() {
    let grace = Duration::from_millis(300);
    let running = start(Auth::open(), grace).await;
    let channel = running.channel().await;

    let mut policy = client::policy_client(channel.clone(), BearerToken::default());
    let mut snapshots = policy
        .watch_policy(WatchPolicyRequest { have_version: None })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(snapshots.message().await.unwrap().unwrap().version, 0);

    let mut health = HealthClient::new(channel);
    let mut statuses = health
        .watch(HealthCheckRequest {
            service: "mscv.v1.PolicyService".into(),
        })
        .await
        .unwrap()
        .into_inner();
    let first = statuses.message().await.unwrap().unwrap();
    assert_eq!(first.status(), ServingStatus::Serving);

    let stop = running.stop;
    let server = running.server;
    let _ = stop.unwrap().send(());
    let next = tokio::time::timeout(Duration::from_secs(5), statuses.message())
        .await
        .expect("no health update on shutdown")
        .unwrap()
        .unwrap();
    assert_eq!(next.status(), ServingStatus::NotServing);

    // Both streams are still open; serve returns once the grace period is over.
    tokio::time::timeout(grace + Duration::from_secs(5), server)
        .await
        .expect("serve did not return after the grace period")
        .unwrap()
        .unwrap();
}

/// Sends raw bytes as a request body, and reads the answer as raw bytes.
#[derive(Clone, Default)]
struct RawCodec;

struct RawEncoder;
struct RawDecoder;

impl tonic::codec::Encoder for RawEncoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(
        &mut self,
        item: Vec<u8>,
        buf: &mut tonic::codec::EncodeBuf<'_>,
    ) -> Result<(), tonic::Status> {
        use prost::bytes::BufMut;
        buf.put_slice(&item);
        Ok(())
    }
}

impl tonic::codec::Decoder for RawDecoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn decode(
        &mut self,
        buf: &mut tonic::codec::DecodeBuf<'_>,
    ) -> Result<Option<Vec<u8>>, tonic::Status> {
        use prost::bytes::Buf;
        let mut out = vec![0; buf.remaining()];
        buf.copy_to_slice(&mut out);
        Ok(Some(out))
    }
}

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawEncoder;
    type Decoder = RawDecoder;
    fn encoder(&mut self) -> RawEncoder {
        RawEncoder
    }
    fn decoder(&mut self) -> RawDecoder {
        RawDecoder
    }
}

#[tokio::test]
async fn a_malformed_request_is_invalid_argument_and_the_server_keeps_answering() {
    let running = start(Auth::open(), Duration::from_secs(5)).await;
    let mut grpc = tonic::client::Grpc::new(running.channel().await);
    for garbage in [
        vec![0xff, 0xff, 0xff, 0xff],
        vec![0x0a, 0x7f, 0x01],
        vec![0x0b; 17],
    ] {
        grpc.ready().await.unwrap();
        let status = grpc
            .unary(
                Request::new(garbage.clone()),
                tonic::codegen::http::uri::PathAndQuery::from_static("/mscv.v1.PolicyService/Act"),
                RawCodec,
            )
            .await
            .unwrap_err();
        assert_eq!(
            status.code(),
            Code::InvalidArgument,
            "{garbage:?}: {status:?}"
        );
        assert!(status.message().contains("malformed"), "{status:?}");
    }
    let mut policy =
        client::policy_client(running.channel().await, BearerToken::new(None).unwrap());
    policy.act(act_request(1)).await.unwrap();
    running.shut_down_within(Duration::from_secs(10)).await;
}

#[tokio::test]
async fn an_act_request_over_the_rpcs_limit_is_refused_before_it_is_buffered() {
    let running = start(Auth::open(), Duration::from_secs(5)).await;
    let mut policy =
        client::policy_client(running.channel().await, BearerToken::new(None).unwrap());
    let limit = server::method_bounds("/mscv.v1.PolicyService/Act")
        .max_request_bytes
        .unwrap() as usize;
    // Act's own limit is under the service's, which PublishPolicy's snapshots need
    assert!(limit < mscv_proto::POLICY_REQUEST_BYTES);
    for bytes in [limit, mscv_proto::POLICY_REQUEST_BYTES] {
        let rows = (bytes / (4 * OBS_DIM)) as u32 + 1;
        let status = policy.act(act_request(rows)).await.unwrap_err();
        assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
        assert!(
            status.message().contains("/mscv.v1.PolicyService/Act")
                && status.message().contains(&limit.to_string()),
            "{status:?}"
        );
    }
    policy.act(act_request(1)).await.unwrap();
    running.shut_down_within(Duration::from_secs(10)).await;
}

async fn start_with(services: Services) -> Running {
    let listener = server::bind(None, 0).await.unwrap();
    let local = listener.local_addr().unwrap();
    let (stop, stopped) = oneshot::channel::<()>();
    let services = services.add_service(server::policy_service(TestPolicy::new()));
    let server = tokio::spawn(server::serve(services, listener, async {
        let _ = stopped.await;
    }));
    Running {
        addr: local.to_string(),
        stop: Some(stop),
        server,
    }
}

#[tokio::test]
async fn publishing_needs_the_learners_credential_and_another_role_is_denied() {
    use mscv_proto::server::{Credential, Role};
    let auth = Auth::roles()
        .grant(Role::Learner, Credential::of_token("learner-t").unwrap())
        .actor(
            "0-3".parse().unwrap(),
            Credential::parse(&Credential::of_token("actor-t").unwrap().digest_text()).unwrap(),
        );
    let running = start_with(Services::new().auth(auth)).await;
    let channel = running.channel().await;
    let with = |t: &str| client::policy_client(channel.clone(), BearerToken::new(Some(t)).unwrap());
    let err = with("actor-t")
        .publish_policy(publish(1))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::PermissionDenied, "{err:?}");
    assert!(err.message().contains("learner's"), "{}", err.message());
    let err = with("nobody").publish_policy(publish(1)).await.unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated, "{err:?}");
    assert_eq!(
        with("learner-t")
            .publish_policy(publish(1))
            .await
            .unwrap()
            .into_inner()
            .version,
        1
    );
    // reads stay open, to anyone
    client::policy_client(channel.clone(), BearerToken::default())
        .status(StatusRequest {})
        .await
        .unwrap();
    running.shut_down_within(Duration::from_secs(10)).await;
}

/// Whether the server closed `stream` (end of file or a reset) within `within`.
async fn closed_by_server(stream: &mut tokio::net::TcpStream, within: Duration) -> bool {
    use tokio::io::AsyncReadExt;
    let mut buf = [0u8; 64];
    let deadline = Instant::now() + within;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match tokio::time::timeout(left, stream.read(&mut buf)).await {
            Err(_) => return false,
            Ok(Ok(0)) | Ok(Err(_)) => return true,
            // the server's HTTP/2 settings: it spoke, keep reading
            Ok(Ok(_)) => continue,
        }
    }
}

#[tokio::test]
async fn a_peer_over_its_share_of_connections_is_closed_and_the_rest_are_served() {
    let limits = server::ServerLimits {
        max_connections_per_peer: 2,
        ..server::ServerLimits::default()
    };
    let running = start_with(Services::new().limits(limits)).await;
    let (a, b) = (running.channel().await, running.channel().await);
    for ch in [&a, &b] {
        client::policy_client(ch.clone(), BearerToken::default())
            .status(StatusRequest {})
            .await
            .unwrap();
    }
    // a third from the same address is closed as soon as it is accepted
    let mut third = tokio::net::TcpStream::connect(&running.addr).await.unwrap();
    assert!(closed_by_server(&mut third, Duration::from_secs(5)).await);
    // and the two it has go on being served
    client::policy_client(a.clone(), BearerToken::default())
        .status(StatusRequest {})
        .await
        .unwrap();
    // once one closes, a new one is welcome
    drop(b);
    let addr = running.addr.clone();
    mscv_test_kit::wait_for_async(
        "a free connection slot",
        Duration::from_secs(10),
        async || {
            let ch = client::connect(&addr).await.map_err(|e| e.to_string())?;
            client::policy_client(ch, BearerToken::default())
                .status(StatusRequest {})
                .await
                .map_err(|s| s.to_string())
        },
    )
    .await;
    running.shut_down_within(Duration::from_secs(10)).await;
}

#[tokio::test]
async fn a_connection_that_says_nothing_is_closed_after_the_first_byte_timeout() {
    let limits = server::ServerLimits {
        first_byte_timeout: Duration::from_millis(300),
        ..server::ServerLimits::default()
    };
    let running = start_with(Services::new().limits(limits)).await;
    let mut silent = tokio::net::TcpStream::connect(&running.addr).await.unwrap();
    let start = Instant::now();
    assert!(closed_by_server(&mut silent, Duration::from_secs(10)).await);
    assert!(
        start.elapsed() >= Duration::from_millis(250),
        "{:?}",
        start.elapsed()
    );
    // one that speaks stays: a channel that waits past the timeout between calls
    let ch = running.channel().await;
    let mut p = client::policy_client(ch, BearerToken::default());
    p.status(StatusRequest {}).await.unwrap();
    tokio::time::sleep(Duration::from_millis(600)).await;
    p.status(StatusRequest {}).await.unwrap();
    running.shut_down_within(Duration::from_secs(10)).await;
}

#[test]
fn every_rpc_of_the_schema_is_in_the_access_table() {
    use prost::Message;
    let set = prost_types::FileDescriptorSet::decode(mscv_proto::v1::FILE_DESCRIPTOR_SET).unwrap();
    let mut paths = Vec::new();
    for file in &set.file {
        for service in &file.service {
            for method in &service.method {
                paths.push(format!(
                    "/{}.{}/{}",
                    file.package(),
                    service.name(),
                    method.name()
                ));
            }
        }
    }
    assert!(paths.len() >= 14, "{paths:?}");
    for p in &paths {
        assert!(
            server::METHODS.iter().any(|(m, _)| m == p),
            "{p} is served but not in mscv_proto::server::METHODS: it would be refused to all"
        );
    }
    assert_eq!(paths.len(), server::METHODS.len(), "{paths:?}");
}
