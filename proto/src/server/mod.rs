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
//!
//! # Layout
//! - `listen`: where a server listens (loopback by default, an inherited socket under a
//!   supervisor) and the check that refuses an open server beyond loopback.
//! - `auth`: access by role: which credential may call which rpc, and the check in front of
//!   every route.
//! - `credentials`: where credentials come from (files, environment, config) and what a
//!   process makes of them.
//! - `bounds`: what one client can take: connections, streams, deadlines, request sizes.
//! - `limits`: the generated servers with this crate's message size limits.
//! - `health`: the gRPC health service, as servers set it and clients ask it.
//! - `serving`: [`Services`] and [`serve`], with reflection and graceful shutdown.

mod auth;
mod bounds;
mod credentials;
mod health;
mod in_flight;
mod limits;
mod listen;
mod serving;

pub(crate) use auth::validate_token;
pub use auth::{
    ActorIds, Auth, Caller, Credential, DIGEST_PREFIX, METHODS, Need, Refusal, RequireToken, Role,
    STATE_CHANGING_METHODS, need,
};
pub use bounds::{
    Bounded, MAX_CONNECTIONS_ENV, MAX_CONNECTIONS_PER_PEER_ENV, MAX_STREAMS_ENV, MethodBounds,
    ServerLimits, Tracked, accept, call_timeout, method_bounds,
};
pub use credentials::{
    AccessArgs, AccessConfig, Credentials, new_token, parse_actor_tokens, read_secret_file,
};
pub use health::{HealthStatus, health_status};
pub use in_flight::{InFlight, Limited, Place};
pub use limits::{model_service, policy_service, replay_service};
pub use listen::{
    DEFAULT_HOST, INHERITED_LISTENER_FD, bind, check_exposure, inherited_listener, listen,
    listen_addr,
};
pub use serving::{DEFAULT_GRACE, Services, serve};
