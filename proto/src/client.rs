//! The client side: connecting, attaching the bearer token to every call, and opening the
//! snapshot streams that `mscv_runtime::follow` follows.
//!
//! ```no_run
//! # async fn example() -> Result<(), Box<dyn std::error::Error>> {
//! use mscv_proto::client::{self, BearerToken};
//! use mscv_proto::v1::GetPolicyRequest;
//!
//! let channel = client::connect("127.0.0.1:50051").await?;
//! let mut policy = client::policy_client(channel, BearerToken::new(Some("s3cret"))?);
//! let snapshot = policy.get_policy(GetPolicyRequest { version: None }).await?.into_inner();
//! # let _ = snapshot;
//! # Ok(())
//! # }
//! ```

use std::fmt;
use std::time::Duration;

use mscv_runtime::backoff::{error_chain, status_chain};
use mscv_runtime::follow::Versioned;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};
use tonic::{Request, Status};

use crate::MAX_MESSAGE_BYTES;
use crate::error::Error;
use crate::server::validate_token;
use crate::v1;
use crate::v1::model_service_client::ModelServiceClient;
use crate::v1::policy_service_client::PolicyServiceClient;
use crate::v1::replay_service_client::ReplayServiceClient;

/// Attaches `authorization: Bearer <token>` to every call, or nothing when there is no token.
///
/// Attaching it to read-only calls too is harmless (servers ignore it there) and keeps one
/// client per service.
#[derive(Clone, Default)]
pub struct BearerToken {
    header: Option<MetadataValue<Ascii>>,
}

impl fmt::Debug for BearerToken {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // Never print the token.
        f.debug_struct("BearerToken")
            .field("header", &self.header.as_ref().map(|_| "<redacted>"))
            .finish()
    }
}

impl BearerToken {
    /// The token to send, or `None` to send none. Refuses a token a server would refuse to
    /// configure (empty, or not printable ASCII without spaces).
    pub fn new(token: Option<&str>) -> Result<Self, Error> {
        let header = match token {
            None => None,
            Some(t) => {
                let t = validate_token(t)?;
                let mut value = MetadataValue::try_from(format!("Bearer {t}"))
                    .map_err(|_| Error::BadToken("not a header value"))?;
                // Keep it out of HPACK's dynamic table and of header dumps.
                value.set_sensitive(true);
                Some(value)
            }
        };
        Ok(BearerToken { header })
    }

    /// Attaches the token to one request.
    pub fn attach<T>(&self, request: &mut Request<T>) {
        if let Some(value) = &self.header {
            request
                .metadata_mut()
                .insert("authorization", value.clone());
        }
    }
}

impl Interceptor for BearerToken {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        self.attach(&mut request);
        Ok(request)
    }
}

/// HTTP/2 keepalive of a client connection: a PING every `interval`, also while no call is
/// open, and the connection counts as dead when the answer takes longer than `timeout`.
///
/// Without it a peer that vanished without closing the TCP connection (its machine lost power,
/// a network partition) leaves a `WatchPolicy` or `WatchModel` stream waiting forever: the
/// client sees neither an error nor a message, so it never reconnects. With it the call fails
/// within `interval + timeout` and the caller's reconnect loop takes over; the pings also keep
/// idle connections open through NATs and firewalls that drop silent ones.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Keepalive {
    pub interval: Duration,
    pub timeout: Duration,
}

/// Environment variable that sets the keepalive interval of [`connect`] in every process,
/// whole seconds; `0` turns keepalive off. Unset: [`Keepalive::DEFAULT`].
pub const KEEPALIVE_ENV: &str = "MSCV_GRPC_KEEPALIVE_SECS";

impl Keepalive {
    /// 20 s between pings, 10 s for the answer: a dead peer is noticed within 30 s, at a cost
    /// of one 17-byte frame each way per 20 s per connection.
    pub const DEFAULT: Keepalive = Keepalive {
        interval: Duration::from_secs(20),
        timeout: Duration::from_secs(10),
    };

    /// The keepalive [`connect`] uses: [`KEEPALIVE_ENV`] when set (its interval, the default
    /// timeout), else [`Keepalive::DEFAULT`]; `None` when the variable is `0`. A value that is
    /// not a whole number is an error, so that a typo does not silently keep the default.
    pub fn from_env() -> Result<Option<Keepalive>, Error> {
        match std::env::var(KEEPALIVE_ENV) {
            Err(_) => Ok(Some(Keepalive::DEFAULT)),
            Ok(v) => Keepalive::parse_secs(&v),
        }
    }

    fn parse_secs(v: &str) -> Result<Option<Keepalive>, Error> {
        let secs: u64 = v.trim().parse().map_err(|_| Error::BadSetting {
            name: KEEPALIVE_ENV,
            reason: format!("{v:?} is not a whole number of seconds"),
        })?;
        Ok((secs > 0).then(|| Keepalive {
            interval: Duration::from_secs(secs),
            ..Keepalive::DEFAULT
        }))
    }
}

/// How long one connection attempt of [`connect`] may take, name lookup included
/// ([`connect_lazy`] takes its own, for TCP only).
///
/// The name lookup counts because it can be the slow part: on a swarm worker whose link was
/// cut, the lookups of the service names failed for about 20 s after the link was back, each
/// after the resolver's 10 s timeout; a SYN to a service whose only task is restarting is not
/// answered either. An attempt that gives up after 5 s is retried (with the caller's backoff)
/// twice as often.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

/// Connects to `addr`, given as `host:port` (plain HTTP/2) or as a full `http://` URI, with
/// the keepalive of [`Keepalive::from_env`].
pub async fn connect(addr: &str) -> Result<Channel, Error> {
    connect_with(addr, Keepalive::from_env()?).await
}

/// As [`connect`], with the given keepalive (`None`: no pings).
pub async fn connect_with(addr: &str, keepalive: Option<Keepalive>) -> Result<Channel, Error> {
    let endpoint = endpoint(addr, keepalive)?;
    match tokio::time::timeout(CONNECT_TIMEOUT, endpoint.connect()).await {
        Ok(c) => Ok(c?),
        Err(_) => Err(Error::ConnectTimeout {
            addr: addr.to_string(),
            after: CONNECT_TIMEOUT,
        }),
    }
}

/// A channel that connects on first use and reconnects after a failure (so that a process may
/// start before the services it calls), with the keepalive of [`Keepalive::from_env`] and
/// `connect_timeout` for each attempt.
pub fn connect_lazy(addr: &str, connect_timeout: Duration) -> Result<Channel, Error> {
    Ok(endpoint(addr, Keepalive::from_env()?)?
        .connect_timeout(connect_timeout)
        .connect_lazy())
}

/// Checks `addr` as [`connect`] takes it (`host:port` or a URI with a host) without dialing,
/// so that a config can be refused at start.
pub fn check_address(addr: &str) -> Result<(), Error> {
    match with_scheme(addr).parse::<tonic::transport::Uri>() {
        Ok(u) if u.host().is_some() => Ok(()),
        _ => Err(Error::BadAddress {
            addr: addr.to_string(),
            reason: "not host:port or a URI with a host".into(),
        }),
    }
}

fn with_scheme(addr: &str) -> String {
    if addr.contains("://") {
        addr.to_string()
    } else if mscv_runtime::tls::client_enabled() {
        format!("https://{addr}")
    } else {
        format!("http://{addr}")
    }
}

fn endpoint(addr: &str, keepalive: Option<Keepalive>) -> Result<Endpoint, Error> {
    let uri = with_scheme(addr);
    let host = uri
        .parse::<tonic::transport::Uri>()
        .ok()
        .and_then(|u| u.host().map(|h| h.trim_matches(['[', ']']).to_string()))
        .unwrap_or_default();
    let endpoint = Endpoint::from_shared(uri).map_err(|e| Error::BadAddress {
        addr: addr.to_string(),
        reason: e.to_string(),
    })?;
    // a SYN into a dead link is retried by the kernel for minutes; a caller's own retries with
    // backoff do better
    let mut endpoint = endpoint.tcp_nodelay(true).connect_timeout(CONNECT_TIMEOUT);
    if let Some(tls) = mscv_runtime::tls::client_config(&host)? {
        endpoint = endpoint.tls_config(tls)?;
    }
    Ok(match keepalive {
        Some(k) => endpoint
            .http2_keep_alive_interval(k.interval)
            .keep_alive_timeout(k.timeout)
            .keep_alive_while_idle(true),
        None => endpoint,
    })
}

/// A `PolicyService` client that attaches the token.
pub type PolicyClient = PolicyServiceClient<InterceptedService<Channel, BearerToken>>;
/// A `ReplayService` client that attaches the token.
pub type ReplayClient = ReplayServiceClient<InterceptedService<Channel, BearerToken>>;
/// A `ModelService` client that attaches the token.
pub type ModelClient = ModelServiceClient<InterceptedService<Channel, BearerToken>>;

/// A `PolicyService` client on `channel` with the token and this crate's message size limits.
pub fn policy_client(channel: Channel, token: BearerToken) -> PolicyClient {
    PolicyServiceClient::with_interceptor(channel, token)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// How a client compresses the bodies of its calls. The replay service accepts all three on
/// `Insert`, so the choice is the sender's alone. A 1000-step Hopper segment is float data that
/// shrinks by only 6-8 % (docs/bench-transport.md), so `none` is the default: compression pays
/// only on links slower than the compressor.
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Compression {
    #[default]
    None,
    Gzip,
    Zstd,
}

impl Compression {
    /// tonic's encoding, `None` for no compression.
    pub fn encoding(self) -> Option<tonic::codec::CompressionEncoding> {
        match self {
            Compression::None => None,
            Compression::Gzip => Some(tonic::codec::CompressionEncoding::Gzip),
            Compression::Zstd => Some(tonic::codec::CompressionEncoding::Zstd),
        }
    }
}

impl fmt::Display for Compression {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Compression::None => "none",
            Compression::Gzip => "gzip",
            Compression::Zstd => "zstd",
        })
    }
}

/// A `ReplayService` client on `channel` with the token and this crate's message size limits.
pub fn replay_client(channel: Channel, token: BearerToken) -> ReplayClient {
    ReplayServiceClient::with_interceptor(channel, token)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// A `ModelService` client on `channel` with the token and this crate's message size limits.
pub fn model_client(channel: Channel, token: BearerToken) -> ModelClient {
    ModelServiceClient::with_interceptor(channel, token)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

impl Versioned for v1::PolicySnapshot {
    fn version(&self) -> u64 {
        self.version
    }
    fn incarnation(&self) -> u64 {
        self.incarnation
    }
}

impl Versioned for v1::ModelSnapshot {
    fn version(&self) -> u64 {
        self.version
    }
    fn incarnation(&self) -> u64 {
        self.incarnation
    }
}

/// Opens the learner's `WatchPolicy` stream at `addr` from `have_version` on: the `open` of
/// every policy follower ([`mscv_runtime::follow::follow`]).
pub async fn open_policies(
    addr: &str,
    token: BearerToken,
    have_version: Option<u64>,
) -> Result<tonic::Streaming<v1::PolicySnapshot>, String> {
    let channel = connect(addr).await.map_err(|e| error_chain(&e))?;
    policy_client(channel, token)
        .watch_policy(v1::WatchPolicyRequest { have_version })
        .await
        .map(|r| r.into_inner())
        .map_err(|s| status_chain(&s))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bearer_token_sets_the_authorization_header() {
        let token = BearerToken::new(Some("s3cret")).unwrap();
        let mut req = Request::new(());
        token.attach(&mut req);
        assert_eq!(
            req.metadata().get("authorization").unwrap(),
            "Bearer s3cret"
        );
        let mut req = Request::new(());
        BearerToken::new(None).unwrap().attach(&mut req);
        assert!(req.metadata().get("authorization").is_none());
        assert!(BearerToken::new(Some("")).is_err());
        assert!(!format!("{token:?}").contains("s3cret"));
    }

    #[test]
    fn keepalive_seconds_parse_and_zero_turns_it_off() {
        assert_eq!(
            Keepalive::parse_secs("5").unwrap(),
            Some(Keepalive {
                interval: Duration::from_secs(5),
                timeout: Keepalive::DEFAULT.timeout
            })
        );
        assert_eq!(Keepalive::parse_secs(" 0 ").unwrap(), None);
        assert!(Keepalive::parse_secs("1.5").is_err());
        assert!(Keepalive::parse_secs("").is_err());
    }
}
