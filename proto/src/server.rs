//! What every `mscv.v1` server shares: binding, health, reflection, the bearer-token check, and
//! graceful shutdown.
//!
//! A process builds its services, hands them to [`serve`] with a listener from [`bind`] and a
//! shutdown future, and awaits it:
//!
//! ```no_run
//! # async fn example<P: mscv_proto::v1::policy_service_server::PolicyService>(
//! #     policy: P,
//! #     token: Option<String>,
//! # ) -> Result<(), mscv_proto::Error> {
//! use mscv_proto::server::{self, Auth, Services};
//!
//! let listener = server::bind(None, 50051).await?; // 127.0.0.1:50051
//! let services = Services::new()
//!     .auth(Auth::new(token)?)
//!     .add_service(server::policy_service(policy));
//! server::serve(services, listener, async {
//!     let _ = tokio::signal::ctrl_c().await;
//! })
//! .await
//! # }
//! ```

use std::convert::Infallible;
use std::fmt;
use std::future::Future;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use subtle::ConstantTimeEq;
use tokio::net::TcpListener;
use tonic::body::Body;
use tonic::codegen::Service;
use tonic::codegen::http;
use tonic::server::NamedService;
use tonic::service::RoutesBuilder;
use tonic::transport::Server;
use tonic::transport::server::TcpIncoming;
use tonic::{Request, Status};
use tonic_health::ServingStatus;
use tracing::{info, warn};

use crate::error::Error;
use crate::v1::model_service_server::{ModelService, ModelServiceServer};
use crate::v1::policy_service_server::{PolicyService, PolicyServiceServer};
use crate::v1::replay_service_server::{ReplayService, ReplayServiceServer};
use crate::{MAX_MESSAGE_BYTES, v1};

/// Where servers listen unless told otherwise: the services are unauthenticated for reads, so
/// exposing them beyond the machine is an explicit choice.
pub const DEFAULT_HOST: IpAddr = IpAddr::V4(Ipv4Addr::LOCALHOST);

/// The state-changing rpcs, as HTTP/2 paths. [`Auth`] guards these; every other rpc is
/// read-only and open.
pub const STATE_CHANGING_METHODS: &[&str] = &[
    "/mscv.v1.PolicyService/PublishPolicy",
    "/mscv.v1.ReplayService/Insert",
    "/mscv.v1.ModelService/PublishModel",
];

/// How long [`serve`] waits after shutdown for open calls to finish, by default.
pub const DEFAULT_GRACE: Duration = Duration::from_secs(5);

/// The address [`bind`] listens on: `host`, or [`DEFAULT_HOST`] (loopback) when `None`.
pub fn listen_addr(host: Option<IpAddr>, port: u16) -> SocketAddr {
    SocketAddr::new(host.unwrap_or(DEFAULT_HOST), port)
}

/// Binds a listener on `127.0.0.1:port`, or on `host:port` when a host is given (e.g.
/// `0.0.0.0` to accept remote actors). Port 0 picks a free port; ask the listener which.
pub async fn bind(host: Option<IpAddr>, port: u16) -> Result<TcpListener, Error> {
    let addr = listen_addr(host, port);
    TcpListener::bind(addr)
        .await
        .map_err(|source| Error::Bind { addr, source })
}

/// Refuses to serve state-changing rpcs without a token on an address beyond loopback, unless
/// `allow_open` says that is meant: anyone who can reach the port could otherwise publish
/// policies, insert segments or publish models. The reason, for the config error.
pub fn check_exposure(host: IpAddr, token: Option<&str>, allow_open: bool) -> Result<(), String> {
    if host.is_loopback() || token.is_some_and(|t| !t.is_empty()) || allow_open {
        return Ok(());
    }
    Err(format!(
        "listening on {host} (beyond loopback) without a token would let anyone who reaches \
         it change state: set a token (MSCV_TOKEN or --token), listen on loopback, or set \
         allow_open = true (--allow-open) to run open on purpose"
    ))
}

/// The file descriptor a supervisor hands a child's listening socket on (`--listen-fd`).
pub const INHERITED_LISTENER_FD: i32 = 3;

/// The listening TCP socket this process inherited as file descriptor `fd` (`--listen-fd`).
///
/// The local cluster's supervisor binds each child's port itself and passes the socket down, so
/// that a port 0 has no race between choosing it and listening on it, a restarted child serves
/// on the same port, and clients that dial it while the child restarts wait in the socket's
/// backlog instead of being refused. The descriptor is checked to be a listening stream socket
/// before it is taken over: a number that names something else (nothing was passed, and the
/// runtime opened that descriptor for itself) is an error, not a stolen file.
pub fn inherited_listener(fd: i32) -> Result<TcpListener, Error> {
    use std::os::fd::FromRawFd;
    let bad = |reason: String| Error::InheritedListener { fd, reason };
    let flag = |opt: libc::c_int| -> Result<libc::c_int, Error> {
        let mut value: libc::c_int = 0;
        let mut len = std::mem::size_of::<libc::c_int>() as libc::socklen_t;
        // SAFETY: getsockopt writes at most `len` bytes into `value`, which lives on this stack
        // frame; on a descriptor that is not a socket it fails and writes nothing.
        let rc = unsafe {
            libc::getsockopt(
                fd,
                libc::SOL_SOCKET,
                opt,
                (&mut value as *mut libc::c_int).cast(),
                &mut len,
            )
        };
        if rc == 0 {
            Ok(value)
        } else {
            Err(bad(std::io::Error::last_os_error().to_string()))
        }
    };
    if fd < 0 {
        return Err(bad("a descriptor is never negative".into()));
    }
    if flag(libc::SO_TYPE)? != libc::SOCK_STREAM {
        return Err(bad("not a stream socket".into()));
    }
    let domain = flag(libc::SO_DOMAIN)?;
    if domain != libc::AF_INET && domain != libc::AF_INET6 {
        return Err(bad("not a TCP socket".into()));
    }
    if flag(libc::SO_ACCEPTCONN)? == 0 {
        return Err(bad("the socket does not listen".into()));
    }
    // SAFETY: `fd` is an open listening TCP socket (checked above) that nothing in this process
    // owns: it was inherited across exec, and this function is called once, at start-up.
    let std_listener = unsafe { std::net::TcpListener::from_raw_fd(fd) };
    std_listener
        .set_nonblocking(true)
        .map_err(|e| bad(e.to_string()))?;
    TcpListener::from_std(std_listener).map_err(|e| bad(e.to_string()))
}

/// The listener a server binary serves on: the inherited socket `listen_fd` when a supervisor
/// passed one (`--listen-fd`), else a new one bound on `addr`.
pub async fn listen(addr: SocketAddr, listen_fd: Option<i32>) -> Result<TcpListener, Error> {
    match listen_fd {
        Some(fd) => {
            let listener = inherited_listener(fd)?;
            if let Ok(got) = listener.local_addr()
                && got != addr
            {
                info!(%got, configured = %addr, "serving on the inherited socket, not the configured address");
            }
            Ok(listener)
        }
        None => TcpListener::bind(addr)
            .await
            .map_err(|source| Error::Bind { addr, source }),
    }
}

/// A server's answer on the gRPC health service.
pub use tonic_health::pb::health_check_response::ServingStatus as HealthStatus;

/// What the gRPC health service at `addr` says of `service` ("" for the whole server); an
/// error (NotReady, with the status or transport failure) when it does not answer.
pub async fn health_status(addr: &str, service: &str) -> Result<HealthStatus, Error> {
    use tonic_health::pb::HealthCheckRequest;
    use tonic_health::pb::health_client::HealthClient;
    let channel = crate::connect(addr).await?;
    let reply = HealthClient::new(channel)
        .check(HealthCheckRequest {
            service: service.to_string(),
        })
        .await
        .map_err(|s| {
            Error::NotReady(format!(
                "health check: {}: {}",
                s.code(),
                crate::backoff::status_chain(&s)
            ))
        })?;
    Ok(reply.into_inner().status())
}

/// `PolicyServiceServer` with this crate's message size limits ([`crate::POLICY_REQUEST_BYTES`]
/// in, [`MAX_MESSAGE_BYTES`] out); a larger request is answered OUT_OF_RANGE (tonic's code).
pub fn policy_service<T: PolicyService>(svc: T) -> PolicyServiceServer<T> {
    PolicyServiceServer::new(svc)
        .max_decoding_message_size(crate::POLICY_REQUEST_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// `ReplayServiceServer` with this crate's message size limits (on the decompressed message),
/// taking `Insert` bodies plain or compressed with gzip or zstd
/// ([`crate::client::Compression`]).
pub fn replay_service<T: ReplayService>(svc: T) -> ReplayServiceServer<T> {
    ReplayServiceServer::new(svc)
        .accept_compressed(tonic::codec::CompressionEncoding::Gzip)
        .accept_compressed(tonic::codec::CompressionEncoding::Zstd)
        .max_decoding_message_size(crate::REPLAY_REQUEST_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// `ModelServiceServer` with this crate's message size limits.
pub fn model_service<T: ModelService>(svc: T) -> ModelServiceServer<T> {
    ModelServiceServer::new(svc)
        .max_decoding_message_size(crate::MODEL_REQUEST_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// The bearer-token check in front of the state-changing rpcs.
///
/// Without a token ([`Auth::open`], the default) every rpc is open, which suits a single machine
/// where the servers listen on loopback. With one, a call to a path in
/// [`STATE_CHANGING_METHODS`] (or one added with [`Auth::protect`]) must carry the metadata
/// `authorization: Bearer <token>`, or it is answered UNAUTHENTICATED before the service sees it.
#[derive(Clone, Default)]
pub struct Auth {
    token: Option<Arc<[u8]>>,
    extra_protected: Vec<Arc<str>>,
}

impl fmt::Debug for Auth {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // Never print the token.
        f.debug_struct("Auth")
            .field("token", &self.token.as_ref().map(|_| "<redacted>"))
            .field("extra_protected", &self.extra_protected)
            .finish()
    }
}

impl Auth {
    /// No token: every rpc is open.
    pub fn open() -> Self {
        Self::default()
    }

    /// A token when `Some`, open when `None`; the shape of an optional `token` config field.
    pub fn new(token: Option<String>) -> Result<Self, Error> {
        match token {
            Some(t) => Self::with_token(t),
            None => Ok(Self::open()),
        }
    }

    /// Requires `token` on the state-changing rpcs. The token must be non-empty printable ASCII
    /// without spaces, so that it travels in a header unchanged.
    pub fn with_token(token: impl AsRef<str>) -> Result<Self, Error> {
        let token = validate_token(token.as_ref())?;
        Ok(Auth {
            token: Some(Arc::from(token.as_bytes())),
            extra_protected: Vec::new(),
        })
    }

    /// Also guards `path` (`/package.Service/Method`), for services defined outside this crate.
    pub fn protect(mut self, path: impl Into<Arc<str>>) -> Self {
        self.extra_protected.push(path.into());
        self
    }

    /// Whether a token is configured.
    pub fn is_enabled(&self) -> bool {
        self.token.is_some()
    }

    /// Whether calls to `path` need the token (when one is configured).
    pub fn is_protected(&self, path: &str) -> bool {
        STATE_CHANGING_METHODS.contains(&path) || self.extra_protected.iter().any(|p| **p == *path)
    }

    /// Checks an `authorization` header value; `Ok` when no token is configured.
    ///
    /// The token comparison is constant-time in the token's content, so response timing does not
    /// reveal how much of a guess was right. (A guess of the wrong length fails at once: the
    /// length is not the secret.)
    pub fn check_authorization(&self, value: Option<&[u8]>) -> Result<(), Error> {
        let Some(token) = &self.token else {
            return Ok(());
        };
        let presented = value.and_then(|v| {
            // The scheme name is case-insensitive (RFC 7235, section 2.1).
            let (scheme, rest) = v.split_at_checked(7)?;
            scheme.eq_ignore_ascii_case(b"bearer ").then_some(rest)
        });
        match presented {
            Some(p) if bool::from(p.ct_eq(token)) => Ok(()),
            _ => Err(Error::Unauthenticated),
        }
    }

    /// Checks a request's metadata, for services that authenticate inside a handler (e.g. when
    /// wired in-process without [`serve`]).
    pub fn check<T>(&self, request: &Request<T>) -> Result<(), Status> {
        let value = request
            .metadata()
            .get("authorization")
            .map(|v| v.as_bytes());
        self.check_authorization(value).map_err(Status::from)
    }
}

/// A token must fit in an HTTP header value untouched: visible ASCII, no spaces.
pub(crate) fn validate_token(token: &str) -> Result<&str, Error> {
    if token.is_empty() {
        return Err(Error::BadToken("empty"));
    }
    if !token.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(Error::BadToken("not printable ascii without spaces"));
    }
    Ok(token)
}

/// Wraps a service so that calls to the paths [`Auth`] guards are answered UNAUTHENTICATED
/// unless they carry the token. [`serve`] puts it in front of all routes, so a service cannot be
/// added unguarded; it is public for servers that assemble their own stack.
#[derive(Clone, Debug)]
pub struct RequireToken<S> {
    inner: S,
    auth: Auth,
}

impl<S> RequireToken<S> {
    pub fn new(inner: S, auth: Auth) -> Self {
        RequireToken { inner, auth }
    }
}

impl<S, B> Service<http::Request<B>> for RequireToken<S>
where
    S: Service<http::Request<B>, Response = http::Response<Body>>,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
{
    type Response = http::Response<Body>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        if self.auth.is_enabled() && self.auth.is_protected(req.uri().path()) {
            let value = req
                .headers()
                .get(http::header::AUTHORIZATION)
                .map(|v| v.as_bytes());
            if let Err(err) = self.auth.check_authorization(value) {
                warn!(path = req.uri().path(), "refusing unauthenticated call");
                let response = Status::from(err).into_http();
                return Box::pin(std::future::ready(Ok(response)));
            }
        }
        Box::pin(self.inner.call(req))
    }
}

/// The services one server serves, and how: the builder [`serve`] takes.
pub struct Services {
    routes: RoutesBuilder,
    names: Vec<&'static str>,
    descriptors: Vec<&'static [u8]>,
    auth: Auth,
    grace: Duration,
    ready: Option<Pin<Box<dyn Future<Output = ()> + Send>>>,
}

impl Default for Services {
    fn default() -> Self {
        Self::new()
    }
}

impl fmt::Debug for Services {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Services")
            .field("names", &self.names)
            .field("auth", &self.auth)
            .field("grace", &self.grace)
            .finish_non_exhaustive()
    }
}

impl Services {
    /// No services yet, no token, [`DEFAULT_GRACE`].
    pub fn new() -> Self {
        Services {
            routes: RoutesBuilder::default(),
            names: Vec::new(),
            descriptors: vec![
                v1::FILE_DESCRIPTOR_SET,
                tonic_health::pb::FILE_DESCRIPTOR_SET,
            ],
            auth: Auth::open(),
            grace: DEFAULT_GRACE,
            ready: None,
        }
    }

    /// Health reports the services NOT_SERVING until `ready` resolves, then SERVING: for a
    /// server that listens before it can do its job (a model trainer pretraining), so that an
    /// orchestrator's readiness probe does not route to it early.
    pub fn ready_after(mut self, ready: impl Future<Output = ()> + Send + 'static) -> Self {
        self.ready = Some(Box::pin(ready));
        self
    }

    /// Adds a generated server (e.g. [`policy_service`]`(impl)`); health reports it SERVING and
    /// reflection lists it.
    pub fn add_service<S>(mut self, svc: S) -> Self
    where
        S: Service<http::Request<Body>, Response = http::Response<Body>, Error = Infallible>
            + NamedService
            + Clone
            + Send
            + Sync
            + 'static,
        S::Future: Send + 'static,
    {
        self.routes.add_service(svc);
        self.names.push(S::NAME);
        self
    }

    /// The token check for the state-changing rpcs; applies to every service of the server.
    pub fn auth(mut self, auth: Auth) -> Self {
        self.auth = auth;
        self
    }

    /// How long [`serve`] lets open calls (typically watch streams) run after shutdown before it
    /// returns anyway.
    pub fn grace(mut self, grace: Duration) -> Self {
        self.grace = grace;
        self
    }

    /// Registers the encoded `FileDescriptorSet` of services defined outside this crate, so that
    /// reflection can describe them.
    pub fn file_descriptor_set(mut self, encoded: &'static [u8]) -> Self {
        self.descriptors.push(encoded);
        self
    }

    /// The names of the added services, as health and reflection know them.
    pub fn names(&self) -> &[&'static str] {
        &self.names
    }
}

fn name_of<S: NamedService>(_: &S) -> &'static str {
    S::NAME
}

/// Serves `services` on `listener` until `shutdown` resolves.
///
/// Every server also gets the gRPC health service (`grpc.health.v1.Health`: the server, named
/// "", and each added service SERVING; NOT_SERVING once shutdown begins) and reflection (v1 and
/// v1alpha, listing the added services, health and reflection). State-changing rpcs go through
/// the services' [`Auth`].
///
/// On shutdown the server stops accepting, lets open calls finish for the grace period
/// ([`Services::grace`]), and returns. Watch streams never finish by themselves: services should
/// end them on shutdown; the grace period bounds the wait when they do not.
pub async fn serve(
    services: Services,
    listener: TcpListener,
    shutdown: impl Future<Output = ()>,
) -> Result<(), Error> {
    let Services {
        mut routes,
        names,
        descriptors,
        auth,
        grace,
        ready,
    } = services;

    let (reporter, health) = tonic_health::server::health_reporter();
    let ready_task: Option<tokio::task::JoinHandle<()>> = match ready {
        // tonic-health reports the whole server ("") SERVING from the start
        None => {
            set_health(&reporter, &names, ServingStatus::Serving, false).await;
            None
        }
        Some(ready) => {
            set_health(&reporter, &names, ServingStatus::NotServing, true).await;
            let (reporter, names) = (reporter.clone(), names.clone());
            Some(tokio::spawn(async move {
                ready.await;
                info!("ready: health reports SERVING");
                set_health(&reporter, &names, ServingStatus::Serving, true).await;
            }))
        }
    };
    // never SERVING after shutdown began, nor a task left waiting after serve returns
    struct AbortGuard(Option<tokio::task::AbortHandle>);
    impl Drop for AbortGuard {
        fn drop(&mut self) {
            if let Some(h) = &self.0 {
                h.abort();
            }
        }
    }
    let ready_abort = ready_task.as_ref().map(|t| t.abort_handle());
    let _ready_guard = AbortGuard(ready_abort.clone());

    let mut v1_builder = tonic_reflection::server::Builder::configure();
    let mut v1alpha_builder = tonic_reflection::server::Builder::configure();
    for encoded in &descriptors {
        v1_builder = v1_builder.register_encoded_file_descriptor_set(encoded);
        v1alpha_builder = v1alpha_builder.register_encoded_file_descriptor_set(encoded);
    }
    // List what this server serves, not every service the descriptors happen to define.
    let health_name = name_of(&health);
    let (v1_name, v1alpha_name) = (
        "grpc.reflection.v1.ServerReflection",
        "grpc.reflection.v1alpha.ServerReflection",
    );
    for name in names
        .iter()
        .copied()
        .chain([health_name, v1_name, v1alpha_name])
    {
        v1_builder = v1_builder.with_service_name(name);
        v1alpha_builder = v1alpha_builder.with_service_name(name);
    }
    let reflection_v1 = v1_builder.build_v1()?;
    let reflection_v1alpha = v1alpha_builder.build_v1alpha()?;
    debug_assert_eq!(name_of(&reflection_v1), v1_name);
    debug_assert_eq!(name_of(&reflection_v1alpha), v1alpha_name);
    routes
        .add_service(health)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha);

    let local = listener.local_addr().ok();
    info!(
        addr = ?local,
        services = ?names,
        auth = auth.is_enabled(),
        "serving"
    );
    let service = RequireToken::new(routes.routes(), auth);
    // Small messages (Act, status) must not wait for Nagle's algorithm.
    let incoming = TcpIncoming::from(listener).with_nodelay(Some(true));

    let (stopping_tx, stopping_rx) = tokio::sync::oneshot::channel::<()>();
    let signal = async move {
        shutdown.await;
        info!("shutting down");
        if let Some(h) = &ready_abort {
            h.abort();
        }
        // Health watchers and load balancers learn first, while connections still drain.
        set_health(&reporter, &names, ServingStatus::NotServing, true).await;
        let _ = stopping_tx.send(());
    };
    let mut builder = Server::builder();
    if let Some(tls) = crate::tls::server_config()? {
        builder = builder.tls_config(tls)?;
        info!("serving TLS (MSCV_TLS_CERT)");
    }
    let server = builder.serve_with_incoming_shutdown(service, incoming, signal);
    tokio::pin!(server);
    let grace_over = async {
        match stopping_rx.await {
            Ok(()) => tokio::time::sleep(grace).await,
            // The server ended without a shutdown; the other branch has its result.
            Err(_) => std::future::pending().await,
        }
    };
    tokio::select! {
        result = &mut server => result.map_err(Error::from),
        () = grace_over => {
            warn!(grace_ms = grace.as_millis() as u64, "calls still open after the grace period, returning");
            Ok(())
        }
    }
}

/// Sets the health status of every named service, and of the whole server ("") too when
/// `whole` is set.
async fn set_health(
    reporter: &tonic_health::server::HealthReporter,
    names: &[&'static str],
    status: ServingStatus,
    whole: bool,
) {
    if whole {
        reporter.set_service_status("", status).await;
    }
    for name in names {
        reporter.set_service_status(*name, status).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn beyond_loopback_needs_a_token_or_an_explicit_open() {
        let any: IpAddr = "0.0.0.0".parse().unwrap();
        let lan: IpAddr = "10.1.2.3".parse().unwrap();
        let v6: IpAddr = "::1".parse().unwrap();
        assert!(check_exposure(DEFAULT_HOST, None, false).is_ok());
        assert!(check_exposure(v6, None, false).is_ok());
        for host in [any, lan] {
            let e = check_exposure(host, None, false).unwrap_err();
            assert!(e.contains("token") && e.contains("allow_open"), "{e}");
            assert!(check_exposure(host, Some(""), false).is_err());
            assert!(check_exposure(host, Some("s3cret"), false).is_ok());
            assert!(check_exposure(host, None, true).is_ok());
        }
    }

    #[tokio::test]
    async fn an_inherited_listener_serves_and_anything_else_is_refused() {
        use std::os::fd::{AsRawFd, IntoRawFd};
        let std_listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = std_listener.local_addr().unwrap();
        let listener = inherited_listener(std_listener.into_raw_fd()).unwrap();
        assert_eq!(listener.local_addr().unwrap(), addr);
        let (accepted, dialed) =
            tokio::join!(listener.accept(), tokio::net::TcpStream::connect(addr));
        accepted.unwrap();
        let dialed = dialed.unwrap();

        // a connected socket, a file, a closed descriptor and a negative one: errors, and the
        // descriptor stays its owner's
        let file = std::fs::File::open("/proc/self/status").unwrap();
        let connected = dialed.into_std().unwrap();
        for (fd, why) in [
            (connected.as_raw_fd(), "does not listen"),
            (file.as_raw_fd(), "non-socket"),
            (1_000_000, "Bad file descriptor"),
            (-1, "negative"),
        ] {
            let err = inherited_listener(fd).unwrap_err().to_string();
            assert!(err.contains(why), "fd {fd}: {err}");
        }
        let udp = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let err = inherited_listener(udp.as_raw_fd()).unwrap_err().to_string();
        assert!(err.contains("not a stream socket"), "{err}");
        // still usable by their owners
        assert!(file.metadata().is_ok());
        assert!(connected.local_addr().is_ok());
    }

    #[test]
    fn listen_addr_defaults_to_loopback() {
        assert_eq!(
            listen_addr(None, 7000),
            "127.0.0.1:7000".parse::<SocketAddr>().unwrap()
        );
        let any: IpAddr = "0.0.0.0".parse().unwrap();
        assert_eq!(listen_addr(Some(any), 7000).ip(), any);
    }

    #[test]
    fn auth_accepts_only_the_exact_bearer_token() {
        let auth = Auth::with_token("s3cret").unwrap();
        assert!(auth.check_authorization(Some(b"Bearer s3cret")).is_ok());
        assert!(auth.check_authorization(Some(b"bearer s3cret")).is_ok());
        for bad in [
            &b"Bearer s3cre"[..],
            b"Bearer s3cret2",
            b"Bearer S3cret",
            b"Basic s3cret",
            b"s3cret",
            b"Bearer",
            b"",
        ] {
            assert!(
                matches!(
                    auth.check_authorization(Some(bad)),
                    Err(Error::Unauthenticated)
                ),
                "{bad:?}"
            );
        }
        assert!(auth.check_authorization(None).is_err());
        assert!(Auth::open().check_authorization(None).is_ok());
    }

    #[test]
    fn auth_guards_only_state_changing_paths() {
        let auth = Auth::with_token("t").unwrap().protect("/x.Y/Z");
        assert!(auth.is_protected("/mscv.v1.PolicyService/PublishPolicy"));
        assert!(auth.is_protected("/mscv.v1.ReplayService/Insert"));
        assert!(auth.is_protected("/mscv.v1.ModelService/PublishModel"));
        assert!(auth.is_protected("/x.Y/Z"));
        assert!(!auth.is_protected("/mscv.v1.PolicyService/Act"));
        assert!(!auth.is_protected("/grpc.health.v1.Health/Check"));
    }

    #[test]
    fn tokens_that_cannot_travel_in_a_header_are_refused() {
        assert!(matches!(Auth::with_token(""), Err(Error::BadToken(_))));
        assert!(matches!(Auth::with_token("a b"), Err(Error::BadToken(_))));
        assert!(matches!(Auth::with_token("é"), Err(Error::BadToken(_))));
        assert!(Auth::new(None).unwrap().check_authorization(None).is_ok());
    }

    #[test]
    fn debug_never_prints_the_token() {
        let auth = Auth::with_token("s3cret").unwrap();
        assert!(!format!("{auth:?}").contains("s3cret"));
    }
}
