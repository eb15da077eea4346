//! Hostile clients: what a client on the cluster's network can try against a training
//! `learner --actors N`, each attack a function that runs it against the cluster's addresses
//! and says how every call of it was answered. The hostile-client tests (`tests/hostile.rs`)
//! assert on the answers and on training going on; `hostile-bench` runs the floods beside a
//! training run and measures what they cost it (docs/bench-hostile.md).
//!
//! The credentials an attack holds are the cluster's own files (`cluster/secrets/`): a remote
//! actor's token is what a compromised actor machine holds; none at all is a stranger.

use std::collections::BTreeMap;
use std::net::{IpAddr, SocketAddr};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use mscv_proto::client::{self, BearerToken};
use mscv_proto::v1;
use tonic::Code;
use tonic::transport::{Channel, Endpoint};

/// The addresses and credential files of a running local cluster.
#[derive(Debug, Clone)]
pub struct Cluster {
    pub learner: String,
    pub replay: String,
    pub model: Option<String>,
    /// `<run>/cluster/secrets`
    pub secrets: PathBuf,
    /// The learner's own token when its user gave one (else `secrets/learner.token`).
    pub learner_token: Option<String>,
}

/// A credential an attack presents, by where it came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Holder {
    /// No token at all.
    Stranger,
    /// A token nobody issued.
    Forger,
    /// A remote actor's token (actor ids from N on).
    RemoteActor,
    /// Local actor 0's token.
    LocalActor,
    /// The model trainer's token.
    Trainer,
    /// The learner's token.
    Learner,
}

impl Holder {
    pub const ALL: [Holder; 6] = [
        Holder::Stranger,
        Holder::Forger,
        Holder::RemoteActor,
        Holder::LocalActor,
        Holder::Trainer,
        Holder::Learner,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Holder::Stranger => "none",
            Holder::Forger => "forged",
            Holder::RemoteActor => "remote actor",
            Holder::LocalActor => "actor 0",
            Holder::Trainer => "model trainer",
            Holder::Learner => "learner",
        }
    }
}

fn read_token(path: &Path) -> String {
    std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()))
        .trim()
        .to_string()
}

impl Cluster {
    /// The cluster of a run directory started with these ports on loopback.
    pub fn local(run_dir: &Path, learner: u16, replay: u16, model: Option<u16>) -> Cluster {
        Cluster {
            learner: format!("127.0.0.1:{learner}"),
            replay: format!("127.0.0.1:{replay}"),
            model: model.map(|p| format!("127.0.0.1:{p}")),
            secrets: run_dir.join("cluster/secrets"),
            learner_token: None,
        }
    }

    /// The token `holder` presents, if any.
    pub fn token(&self, holder: Holder) -> Option<String> {
        match holder {
            Holder::Stranger => None,
            Holder::Forger => Some("f0rged-t0ken-of-nobody".into()),
            Holder::RemoteActor => Some(read_token(&self.secrets.join("remote-actors.token"))),
            Holder::LocalActor => Some(read_token(&self.secrets.join("actor-0.token"))),
            Holder::Trainer => Some(read_token(&self.secrets.join("trainer.token"))),
            Holder::Learner => Some(
                self.learner_token
                    .clone()
                    .unwrap_or_else(|| read_token(&self.secrets.join("learner.token"))),
            ),
        }
    }

    pub fn bearer(&self, holder: Holder) -> BearerToken {
        BearerToken::new(self.token(holder).as_deref()).expect("a token that fits a header")
    }
}

/// How the calls of one attack were answered: counts by gRPC code name.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct Answers {
    pub by_code: BTreeMap<String, u64>,
    /// One message per code, for the report.
    pub messages: BTreeMap<String, String>,
}

impl Answers {
    pub fn add(&mut self, r: Result<(), tonic::Status>) {
        let (code, message) = match r {
            Ok(()) => (Code::Ok, String::new()),
            Err(s) => (s.code(), s.message().to_string()),
        };
        let name = format!("{code:?}");
        *self.by_code.entry(name.clone()).or_insert(0) += 1;
        self.messages.entry(name).or_insert(message);
    }

    pub fn total(&self) -> u64 {
        self.by_code.values().sum()
    }

    pub fn count(&self, code: Code) -> u64 {
        self.by_code.get(&format!("{code:?}")).copied().unwrap_or(0)
    }

    /// Whether every call got `code`.
    pub fn only(&self, code: Code) -> bool {
        self.total() > 0 && self.count(code) == self.total()
    }

    /// Calls that ended because the server closed the connection under them (a server may
    /// close an abusive connection: h2 sends GOAWAY after too many streams it had to reset).
    pub fn closed(&self) -> u64 {
        self.by_code.get(CLOSED).copied().unwrap_or(0)
    }

    /// Every call answered `code`, or lost to a connection the server closed, and at least one
    /// answered `code`.
    pub fn only_or_closed(&self, code: Code) -> bool {
        self.count(code) > 0 && self.count(code) + self.closed() == self.total()
    }

    fn add_closed(&mut self, message: String) {
        *self.by_code.entry(CLOSED.to_string()).or_insert(0) += 1;
        self.messages.entry(CLOSED.to_string()).or_insert(message);
    }
}

/// The name under which [`Answers`] counts calls lost to a closed connection.
const CLOSED: &str = "ConnectionClosed";

/// Whether a call failed because its connection went away, not with an answer of the server.
fn connection_lost(s: &tonic::Status) -> bool {
    // a GOAWAY with ENHANCE_YOUR_CALM reaches the client as RESOURCE_EXHAUSTED "h2 protocol error"
    (matches!(s.code(), Code::Unknown | Code::Unavailable)
        && (s.message().contains("transport error") || s.message().contains("connection")))
        || s.message().contains("h2 protocol error")
}

/// A channel to `addr`, from the local address `from` when given (a second loopback address
/// stands for another machine: the servers' limits per peer address see it apart).
pub async fn channel(addr: &str, from: Option<IpAddr>) -> Result<Channel, tonic::transport::Error> {
    Endpoint::from_shared(format!("http://{addr}"))?
        .local_address(from)
        .connect_timeout(Duration::from_secs(5))
        .connect()
        .await
}

/// The learner's newest policy version and iteration, from its Status.
pub async fn status(c: &Cluster) -> Option<v1::LearnerStatus> {
    let ch = channel(&c.learner, None).await.ok()?;
    client::policy_client(ch, BearerToken::default())
        .status(v1::StatusRequest {})
        .await
        .ok()
        .map(|r| r.into_inner())
}

/// Replay's Stats, read with the learner's credential.
pub async fn replay_stats(c: &Cluster) -> Option<v1::ReplayStats> {
    let ch = channel(&c.replay, None).await.ok()?;
    client::replay_client(ch, c.bearer(Holder::Learner))
        .stats(v1::ReplayStatsRequest {})
        .await
        .ok()
        .map(|r| r.into_inner())
}

/// An rpc that changes or consumes state, called the harmless way (no steps, an empty
/// snapshot, an empty stream): the answer is the access check's, or for the right role the
/// service's own refusal of an empty request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Guarded {
    Insert,
    GetBatch,
    SampleWindows,
    PublishPolicy,
    PublishModel,
    RollBack,
}

impl Guarded {
    pub const ALL: [Guarded; 6] = [
        Guarded::Insert,
        Guarded::GetBatch,
        Guarded::SampleWindows,
        Guarded::PublishPolicy,
        Guarded::PublishModel,
        Guarded::RollBack,
    ];

    /// The holders whose credentials the server of this rpc knows: replay checks every role,
    /// the model trainer its own and the learner's, the learner only its own. Another known
    /// role is PERMISSION_DENIED; an unknown credential is UNAUTHENTICATED, as a forged one.
    pub fn known_to_server(self) -> &'static [Holder] {
        match self {
            Guarded::Insert | Guarded::GetBatch | Guarded::SampleWindows => &[
                Holder::RemoteActor,
                Holder::LocalActor,
                Holder::Trainer,
                Holder::Learner,
            ],
            Guarded::PublishModel | Guarded::RollBack => &[Holder::Trainer, Holder::Learner],
            Guarded::PublishPolicy => &[Holder::Learner],
        }
    }

    /// The holders this rpc is for.
    pub fn for_holders(self) -> &'static [Holder] {
        match self {
            Guarded::Insert => &[Holder::RemoteActor, Holder::LocalActor],
            Guarded::GetBatch | Guarded::PublishPolicy | Guarded::RollBack => &[Holder::Learner],
            Guarded::SampleWindows => &[Holder::Trainer, Holder::Learner],
            Guarded::PublishModel => &[Holder::Trainer],
        }
    }
}

/// Calls `rpc` as `holder`, the harmless way.
pub async fn call_guarded(c: &Cluster, rpc: Guarded, holder: Holder) -> Result<(), tonic::Status> {
    let bearer = c.bearer(holder);
    let dial = |addr: String| async move {
        channel(&addr, None)
            .await
            .map_err(|e| tonic::Status::unavailable(e.to_string()))
    };
    match rpc {
        Guarded::Insert => {
            let mut r = client::replay_client(dial(c.replay.clone()).await?, bearer);
            r.insert(tokio_stream::iter(Vec::<v1::Segment>::new()))
                .await
                .map(|_| ())
        }
        Guarded::GetBatch => {
            let mut r = client::replay_client(dial(c.replay.clone()).await?, bearer);
            r.get_batch(v1::GetBatchRequest {
                policy_version: 0,
                steps: 0,
                timeout_ms: Some(1),
            })
            .await
            .map(|_| ())
        }
        Guarded::SampleWindows => {
            let mut r = client::replay_client(dial(c.replay.clone()).await?, bearer);
            r.sample_windows(v1::SampleWindowsRequest {
                count: 1,
                k: 1,
                seed: Some(1),
                min_policy_version: None,
            })
            .await
            .map(|_| ())
        }
        Guarded::PublishPolicy => {
            let mut p = client::policy_client(dial(c.learner.clone()).await?, bearer);
            p.publish_policy(v1::PublishPolicyRequest { snapshot: None })
                .await
                .map(|_| ())
        }
        Guarded::PublishModel | Guarded::RollBack => {
            let Some(model) = c.model.clone() else {
                return Err(tonic::Status::unimplemented("no model trainer"));
            };
            let mut m = client::model_client(dial(model).await?, bearer);
            if rpc == Guarded::PublishModel {
                m.publish_model(v1::PublishModelRequest { snapshot: None })
                    .await
                    .map(|_| ())
            } else {
                m.roll_back(v1::RollBackRequest {
                    snapshot: None,
                    reason: "a hostile client".into(),
                })
                .await
                .map(|_| ())
            }
        }
    }
}

/// The model trainer's own newest model published again as `holder`, numbered `version`
/// (2^64 - 1: the next version would wrap to 0): how it was answered.
pub async fn republish_model(
    c: &Cluster,
    holder: Holder,
    version: u64,
) -> Result<(), tonic::Status> {
    let Some(addr) = c.model.clone() else {
        return Err(tonic::Status::unimplemented("no model trainer"));
    };
    let ch = channel(&addr, None)
        .await
        .map_err(|e| tonic::Status::unavailable(e.to_string()))?;
    let mut m = client::model_client(ch, c.bearer(holder));
    let mut snapshot = m
        .get_model(v1::GetModelRequest { version: None })
        .await?
        .into_inner();
    snapshot.version = version;
    m.publish_model(v1::PublishModelRequest {
        snapshot: Some(snapshot),
    })
    .await
    .map(|_| ())
}

/// Every guarded rpc with every credential: the code each got.
pub async fn role_matrix(c: &Cluster) -> Vec<(Guarded, Holder, Code, String)> {
    let mut out = Vec::new();
    for rpc in Guarded::ALL {
        if c.model.is_none() && matches!(rpc, Guarded::PublishModel | Guarded::RollBack) {
            continue;
        }
        for holder in Holder::ALL {
            let (code, message) = match call_guarded(c, rpc, holder).await {
                Ok(()) => (Code::Ok, String::new()),
                Err(s) => (s.code(), s.message().to_string()),
            };
            out.push((rpc, holder, code, message));
        }
    }
    out
}

/// GetBatch of the learner's current version in a loop for `duration`, as `holder`: what a
/// client that wants to starve the learner of its batches does.
pub async fn getbatch_flood(c: &Cluster, holder: Holder, duration: Duration) -> Answers {
    let mut answers = Answers::default();
    let Ok(ch) = channel(&c.replay, None).await else {
        return answers;
    };
    let mut r = client::replay_client(ch, c.bearer(holder));
    let end = Instant::now() + duration;
    let mut version = status(c).await.map_or(0, |s| s.policy_version);
    let mut calls = 0u64;
    while Instant::now() < end {
        // the current version now and then: asking the learner every call would be a
        // connection flood of its own
        calls += 1;
        if calls.is_multiple_of(100) {
            version = status(c).await.map_or(version, |s| s.policy_version);
        }
        let res = r
            .get_batch(v1::GetBatchRequest {
                policy_version: version,
                steps: 500,
                timeout_ms: Some(200),
            })
            .await
            .map(|_| ());
        match res {
            // the attacker dials again, as a real one would
            Err(s) if connection_lost(&s) => {
                answers.add_closed(s.message().to_string());
                match channel(&c.replay, None).await {
                    Ok(ch) => r = client::replay_client(ch, c.bearer(holder)),
                    Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
                }
            }
            other => answers.add(other),
        }
    }
    answers
}

/// A well-formed 8-step Hopper-sized segment of `version` under (`actor_id`, env 0) with
/// sequence number `seq`.
pub fn segment(version: u64, actor_id: u32, seq: u64, n: usize, m: usize) -> v1::Segment {
    let mut s = crate::poison::absurd_segment(version, n, m);
    s.header.actor_id = actor_id;
    s.header.seq = seq;
    s.header.flags = if seq == 0 {
        mscv_types::flags::EPISODE_START
    } else {
        0
    };
    s.rewards.iter_mut().for_each(|r| *r = 1.0);
    v1::Segment::from(&s)
}

/// Inserts one segment as `holder`: the answer, and the segments accepted.
pub async fn insert_one(
    c: &Cluster,
    holder: Holder,
    segment: v1::Segment,
) -> Result<v1::InsertResponse, tonic::Status> {
    let ch = channel(&c.replay, None)
        .await
        .map_err(|e| tonic::Status::unavailable(e.to_string()))?;
    client::replay_client(ch, c.bearer(holder))
        .insert(tokio_stream::iter(vec![segment]))
        .await
        .map(|r| r.into_inner())
}

/// Opens `n` TCP connections to `addr` from `from` and holds them without a word: how many the
/// server still held open after `hold` (the rest it closed: over its limits, or silent past
/// its first-byte timeout).
pub async fn silent_connections(
    addr: &str,
    from: IpAddr,
    n: usize,
    hold: Duration,
) -> (usize, usize) {
    use tokio::io::AsyncReadExt;
    let target: SocketAddr = addr.parse().expect("host:port");
    let mut open = Vec::new();
    let mut refused = 0;
    for _ in 0..n {
        let socket = match tokio::net::TcpSocket::new_v4() {
            Ok(s) => s,
            Err(_) => break,
        };
        if socket.bind(SocketAddr::new(from, 0)).is_err() {
            break;
        }
        match socket.connect(target).await {
            Ok(s) => open.push(s),
            Err(_) => refused += 1,
        }
    }
    tokio::time::sleep(hold).await;
    let mut held = 0;
    for mut s in open {
        let mut buf = [0u8; 1];
        // a closed connection reads end of file (or a reset) at once; an open one has nothing
        match tokio::time::timeout(Duration::from_millis(20), s.read(&mut buf)).await {
            Err(_) => held += 1,
            Ok(_) => refused += 1,
        }
    }
    (held, refused)
}

/// `n` WatchPolicy streams on `connections` connections from `from`, each kept open until
/// `hold` passes: how their opening was answered.
pub async fn watch_flood(
    c: &Cluster,
    from: Option<IpAddr>,
    connections: usize,
    n: usize,
    hold: Duration,
) -> Answers {
    let mut channels = Vec::new();
    for _ in 0..connections.max(1) {
        if let Ok(ch) = channel(&c.learner, from).await {
            channels.push(ch);
        }
    }
    let mut answers = Answers::default();
    if channels.is_empty() {
        answers.add(Err(tonic::Status::unavailable("no connection")));
        return answers;
    }
    let mut streams = Vec::new();
    let mut opening = tokio::task::JoinSet::new();
    for i in 0..n {
        let mut p =
            client::policy_client(channels[i % channels.len()].clone(), BearerToken::default());
        opening.spawn(async move {
            let r = tokio::time::timeout(
                Duration::from_secs(5),
                p.watch_policy(v1::WatchPolicyRequest { have_version: None }),
            )
            .await;
            match r {
                Ok(Ok(s)) => Ok(s.into_inner()),
                Ok(Err(s)) => Err(s),
                Err(_) => Err(tonic::Status::deadline_exceeded("no answer in 5 s")),
            }
        });
    }
    while let Some(r) = opening.join_next().await {
        match r.expect("joined") {
            Ok(s) => {
                answers.add(Ok(()));
                streams.push(s);
            }
            Err(s) => answers.add(Err(s)),
        }
    }
    tokio::time::sleep(hold).await;
    drop(streams);
    answers
}

/// `concurrency` clients from `from` sampling `count` windows of length `k` as `holder`, in a
/// loop for `duration`.
pub async fn sampling_flood(
    c: &Cluster,
    holder: Holder,
    from: Option<IpAddr>,
    concurrency: usize,
    count: u32,
    k: u32,
    duration: Duration,
) -> Answers {
    let mut tasks = tokio::task::JoinSet::new();
    for i in 0..concurrency {
        let (addr, bearer) = (c.replay.clone(), c.bearer(holder));
        tasks.spawn(async move {
            let mut answers = Answers::default();
            let Ok(ch) = channel(&addr, from).await else {
                return answers;
            };
            let mut r = client::replay_client(ch, bearer);
            let end = Instant::now() + duration;
            let mut seed = i as u64;
            while Instant::now() < end {
                seed += 1000;
                let res = r
                    .sample_windows(v1::SampleWindowsRequest {
                        count,
                        k,
                        seed: Some(seed),
                        min_policy_version: None,
                    })
                    .await
                    .map(|_| ());
                answers.add(res);
            }
            answers
        });
    }
    merge(tasks).await
}

/// One rpc as raw HTTP/2 sends it: the server, the rpc's full path
/// (`/mscv.v1.ReplayService/SampleWindows`) and the encoded request message.
#[derive(Debug, Clone)]
pub struct RawCall<'a> {
    pub addr: &'a str,
    pub path: &'a str,
    pub request: Vec<u8>,
}

/// Opens `n` calls of `path` with `request` (a protobuf message) on one HTTP/2 connection from
/// `from`, as `holder`, and never reads an answer: the server keeps what it has not sent (flow
/// control lets 64 KiB through) as long as the streams stay open. Returns how the calls were
/// answered by the time their headers came: `Ok` for the ones the server took (their status
/// would come in the trailers, never read), the trailers-only refusals by their code. The
/// streams stay open for `hold`.
pub async fn slow_readers(
    c: &Cluster,
    call: RawCall<'_>,
    holder: Holder,
    from: Option<IpAddr>,
    n: usize,
    hold: Duration,
) -> Answers {
    let RawCall {
        addr,
        path,
        request,
    } = call;
    let mut answers = Answers::default();
    let target: SocketAddr = addr.parse().expect("host:port");
    let socket = tokio::net::TcpSocket::new_v4().expect("a socket");
    if let Some(ip) = from {
        socket
            .bind(SocketAddr::new(ip, 0))
            .expect("bind the source address");
    }
    let tcp = match socket.connect(target).await {
        Ok(t) => t,
        Err(e) => {
            answers.add(Err(tonic::Status::unavailable(e.to_string())));
            return answers;
        }
    };
    let (mut client, connection) = match h2::client::handshake(tcp).await {
        Ok(x) => x,
        Err(e) => {
            answers.add(Err(tonic::Status::unavailable(e.to_string())));
            return answers;
        }
    };
    let driver = tokio::spawn(async move {
        let _ = connection.await;
    });
    let mut framed = Vec::with_capacity(request.len() + 5);
    framed.push(0u8);
    framed.extend_from_slice(&(request.len() as u32).to_be_bytes());
    framed.extend_from_slice(&request);
    let framed = bytes::Bytes::from(framed);
    let token = c.token(holder);
    let mut open = Vec::new();
    for _ in 0..n {
        let mut req = http::Request::post(format!("http://{addr}{path}"))
            .header("content-type", "application/grpc")
            .header("te", "trailers");
        if let Some(t) = &token {
            req = req.header("authorization", format!("Bearer {t}"));
        }
        let req = req.body(()).expect("a request");
        let sent = async {
            client = client.clone().ready().await?;
            let (response, mut body) = client.send_request(req, false)?;
            body.send_data(framed.clone(), true)?;
            Ok::<_, h2::Error>(response)
        };
        let response = match sent.await {
            Ok(r) => r,
            Err(e) => {
                answers.add(Err(tonic::Status::unavailable(e.to_string())));
                continue;
            }
        };
        match tokio::time::timeout(Duration::from_secs(30), response).await {
            Ok(Ok(r)) => {
                let code = r
                    .headers()
                    .get("grpc-status")
                    .and_then(|v| v.to_str().ok())
                    .and_then(|v| v.parse::<i32>().ok());
                match code {
                    None | Some(0) => answers.add(Ok(())),
                    Some(code) => {
                        let message = r
                            .headers()
                            .get("grpc-message")
                            .and_then(|v| v.to_str().ok())
                            .unwrap_or("")
                            .to_string();
                        answers.add(Err(tonic::Status::new(Code::from(code), message)));
                    }
                }
                // the body is kept, never read: its unread data keeps the window shut
                open.push(r);
            }
            Ok(Err(e)) => answers.add(Err(tonic::Status::unavailable(e.to_string()))),
            Err(_) => answers.add(Err(tonic::Status::deadline_exceeded("no headers in 30 s"))),
        }
    }
    tokio::time::sleep(hold).await;
    drop(open);
    drop(client);
    driver.abort();
    answers
}

/// `concurrency` clients calling Act with `rows` observations of `obs_dim` in a loop for
/// `duration`.
pub async fn act_flood(
    c: &Cluster,
    concurrency: usize,
    rows: u32,
    obs_dim: usize,
    duration: Duration,
) -> Answers {
    let mut tasks = tokio::task::JoinSet::new();
    for _ in 0..concurrency {
        let addr = c.learner.clone();
        tasks.spawn(async move {
            let mut answers = Answers::default();
            let Ok(ch) = channel(&addr, None).await else {
                return answers;
            };
            let mut p = client::policy_client(ch, BearerToken::default());
            let obs = vec![0.1f32; rows as usize * obs_dim];
            let end = Instant::now() + duration;
            while Instant::now() < end {
                let res = p
                    .act(v1::ActRequest {
                        obs: obs.clone(),
                        batch_size: rows,
                        deterministic: false,
                        version: None,
                        seed: None,
                    })
                    .await
                    .map(|_| ());
                answers.add(res);
            }
            answers
        });
    }
    merge(tasks).await
}

async fn merge(mut tasks: tokio::task::JoinSet<Answers>) -> Answers {
    let mut all = Answers::default();
    while let Some(a) = tasks.join_next().await {
        let a = a.expect("joined");
        for (k, v) in a.by_code {
            *all.by_code.entry(k).or_insert(0) += v;
        }
        for (k, v) in a.messages {
            all.messages.entry(k).or_insert(v);
        }
    }
    all
}

/// The resident memory of process `pid`, bytes (Linux's VmRSS).
pub fn resident_bytes(pid: u32) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = text.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}
