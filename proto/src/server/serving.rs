//! Serving: [`Services`], the builder of one server's services, and [`serve`], which adds
//! health and reflection, puts the token check in front, and runs until shutdown with a
//! bounded grace period.
//!
//! The lifecycle of a server, from its first SERVING to its last open call; the pieces it
//! assembles (auth, health, limits, the listener) live beside it.

use std::convert::Infallible;
use std::fmt;
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio_util::task::AbortOnDropHandle;
use tonic::body::Body;
use tonic::codegen::Service;
use tonic::codegen::http;
use tonic::server::NamedService;
use tonic::service::RoutesBuilder;
use tonic::transport::Server;
use tonic_health::ServingStatus;
use tracing::{info, warn};

use super::auth::{Auth, RequireToken};
use super::bounds::{self, Bounded, ServerLimits};
use super::health::set_health;
use super::in_flight::{InFlight, Limited};
use crate::error::Error;
use crate::v1;

/// How long [`serve`] waits after shutdown for open calls to finish, by default.
pub const DEFAULT_GRACE: Duration = Duration::from_secs(5);

/// The services one server serves, and how: the builder [`serve`] takes.
pub struct Services {
    routes: RoutesBuilder,
    names: Vec<&'static str>,
    descriptors: Vec<&'static [u8]>,
    auth: Auth,
    grace: Duration,
    limits: Option<ServerLimits>,
    in_flight: Vec<(String, Arc<InFlight>)>,
    ready: Option<Pin<Box<dyn Future<Output = ()> + Send>>>,
    serving: Option<tokio::sync::watch::Receiver<bool>>,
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
            limits: None,
            in_flight: Vec::new(),
            ready: None,
            serving: None,
        }
    }

    /// Health reports the services NOT_SERVING until `ready` resolves, then SERVING: for a
    /// server that listens before it can do its job (a model trainer pretraining), so that an
    /// orchestrator's readiness probe does not route to it early.
    pub fn ready_after(mut self, ready: impl Future<Output = ()> + Send + 'static) -> Self {
        self.ready = Some(Box::pin(ready));
        self
    }

    /// Health reports the services SERVING while `serving` holds true and NOT_SERVING while
    /// it holds false (after `ready_after`'s future, when there is one): for a server that
    /// can stop doing its job while it still answers (a learner whose training stalled), so
    /// that a liveness probe restarts it.
    pub fn health_follows(mut self, serving: tokio::sync::watch::Receiver<bool>) -> Self {
        self.serving = Some(serving);
        self
    }

    /// Adds a generated server (e.g. [`policy_service`](super::policy_service)`(impl)`); health
    /// reports it SERVING and reflection lists it.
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

    /// What one client may take ([`ServerLimits`]); unset: [`ServerLimits::from_env`].
    pub fn limits(mut self, limits: ServerLimits) -> Self {
        self.limits = Some(limits);
        self
    }

    /// Bounds the calls in flight of the rpcs at `paths` (full paths,
    /// `/mscv.v1.ReplayService/SampleWindows`) by `bound`, from admission (after the token
    /// check) until the answer has been sent: beyond it a call is answered RESOURCE_EXHAUSTED.
    pub fn limit_in_flight(mut self, paths: &[&str], bound: Arc<InFlight>) -> Self {
        for p in paths {
            self.in_flight.push(((*p).to_string(), bound.clone()));
        }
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
        limits,
        in_flight,
        ready,
        serving,
    } = services;
    let limits = match limits {
        Some(l) => l,
        None => ServerLimits::from_env()?,
    };

    let (reporter, health) = tonic_health::server::health_reporter();
    // aborted when shutdown begins and when serve returns: never SERVING after shutdown began,
    // nor a task left waiting after serve returns
    let ready_task: Option<AbortOnDropHandle<()>> = match (ready, serving) {
        // tonic-health reports the whole server ("") SERVING from the start
        (None, None) => {
            set_health(&reporter, &names, ServingStatus::Serving, false).await;
            None
        }
        (ready, serving) => {
            set_health(&reporter, &names, ServingStatus::NotServing, true).await;
            let (reporter, names) = (reporter.clone(), names.clone());
            Some(AbortOnDropHandle::new(tokio::spawn(async move {
                if let Some(ready) = ready {
                    ready.await;
                    info!("ready");
                }
                let Some(mut serving) = serving else {
                    info!("health reports SERVING");
                    set_health(&reporter, &names, ServingStatus::Serving, true).await;
                    return;
                };
                loop {
                    let up = *serving.borrow_and_update();
                    let status = if up {
                        ServingStatus::Serving
                    } else {
                        ServingStatus::NotServing
                    };
                    info!(serving = up, "health reports {status:?}");
                    set_health(&reporter, &names, status, true).await;
                    if serving.changed().await.is_err() {
                        return;
                    }
                }
            })))
        }
    };
    let ready_abort = ready_task.as_ref().map(|t| t.abort_handle());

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
    let service = Bounded::new(RequireToken::new(
        Limited::new(routes.routes(), in_flight),
        auth,
    ));
    // connections counted against the limits; small messages (Act, status) must not wait for
    // Nagle's algorithm (set on each accepted socket)
    let incoming = bounds::accept(listener, limits);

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
    let mut builder = Server::builder()
        .max_concurrent_streams(limits.max_streams_per_connection)
        .concurrency_limit_per_connection(limits.max_calls_per_connection)
        // beyond the per-connection limit a call is answered RESOURCE_EXHAUSTED, not queued
        .load_shed(true)
        .http2_keepalive_interval(Some(limits.keepalive_interval))
        .http2_keepalive_timeout(Some(limits.keepalive_timeout))
        .http2_max_header_list_size(limits.max_header_bytes)
        .tcp_keepalive(Some(Duration::from_secs(60)));
    if let Some(tls) = mscv_runtime::tls::server_config()? {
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
