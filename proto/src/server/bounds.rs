//! What one client can take from a server: connections (in all and per peer address), streams
//! per connection, time before it says anything, how long each rpc may run and how large its
//! request may be ([`ServerLimits`], [`method_bounds`]), and the two pieces that enforce them
//! before a service sees a call: [`accept`], the connections a listener hands the server, and
//! [`Bounded`], the tower service in front of every route.
//!
//! A refused call is answered with a status that says which limit it hit; a refused connection
//! is closed at once (the client sees UNAVAILABLE), never left waiting.

use std::collections::HashMap;
use std::future::Future;
use std::io;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::time::Sleep;
use tonic::body::Body;
use tonic::codegen::Service;
use tonic::codegen::http;
use tonic::transport::server::{Connected, TcpConnectInfo};
use tracing::warn;

use crate::error::Error;

/// What a server lets its clients take, whatever they ask. Defaults fit the cluster's own
/// traffic many times over (a learner's replay channel holds 2-3 calls; an actor one
/// connection per service) and keep a flood from one address from taking the rest.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServerLimits {
    /// Open connections in all; beyond, a new one is closed at once.
    pub max_connections: usize,
    /// Open connections from one peer address.
    pub max_connections_per_peer: usize,
    /// HTTP/2 streams (calls) open at once on one connection (SETTINGS_MAX_CONCURRENT_STREAMS:
    /// a client queues beyond it).
    pub max_streams_per_connection: u32,
    /// Calls being handled at once on one connection; beyond, RESOURCE_EXHAUSTED at once.
    pub max_calls_per_connection: usize,
    /// How long a new connection may stay silent before it is closed (a client that opens a TCP
    /// connection and never speaks must not hold a slot).
    pub first_byte_timeout: Duration,
    /// The server pings each connection this often and closes it when the answer takes longer
    /// than `keepalive_timeout`: a vanished peer's calls and slots are freed.
    pub keepalive_interval: Duration,
    pub keepalive_timeout: Duration,
    /// Largest HTTP/2 header block a request may send.
    pub max_header_bytes: u32,
}

impl Default for ServerLimits {
    fn default() -> Self {
        ServerLimits {
            max_connections: 1024,
            max_connections_per_peer: 128,
            max_streams_per_connection: 64,
            max_calls_per_connection: 64,
            first_byte_timeout: Duration::from_secs(10),
            keepalive_interval: Duration::from_secs(30),
            keepalive_timeout: Duration::from_secs(10),
            max_header_bytes: 64 << 10,
        }
    }
}

/// Environment variables that change [`ServerLimits`] in every server (whole numbers).
pub const MAX_CONNECTIONS_ENV: &str = "MSCV_GRPC_MAX_CONNECTIONS";
pub const MAX_CONNECTIONS_PER_PEER_ENV: &str = "MSCV_GRPC_MAX_CONNECTIONS_PER_PEER";
pub const MAX_STREAMS_ENV: &str = "MSCV_GRPC_MAX_STREAMS_PER_CONNECTION";

impl ServerLimits {
    /// The defaults, with the environment's overrides; a value that is not a positive whole
    /// number is an error naming the variable.
    pub fn from_env() -> Result<Self, Error> {
        let mut l = ServerLimits::default();
        let read = |name: &'static str| -> Result<Option<u64>, Error> {
            match std::env::var(name) {
                Err(_) => Ok(None),
                Ok(v) => match v.trim().parse::<u64>() {
                    Ok(n) if n > 0 => Ok(Some(n)),
                    _ => Err(Error::BadSetting {
                        name,
                        reason: format!("{v:?} is not a positive whole number"),
                    }),
                },
            }
        };
        if let Some(n) = read(MAX_CONNECTIONS_ENV)? {
            l.max_connections = n as usize;
        }
        if let Some(n) = read(MAX_CONNECTIONS_PER_PEER_ENV)? {
            l.max_connections_per_peer = n as usize;
        }
        if let Some(n) = read(MAX_STREAMS_ENV)? {
            l.max_streams_per_connection = n.min(u32::MAX as u64) as u32;
            l.max_calls_per_connection = n as usize;
        }
        Ok(l)
    }
}

/// How long one rpc may run and how large its request may be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MethodBounds {
    /// The deadline of a call that gives none (grpc-timeout); `None` for streams of answers,
    /// whose handler returns at once and whose stream runs until the client or server ends it.
    pub default_deadline: Option<Duration>,
    /// The longest deadline a call may ask for; a longer grpc-timeout is cut to this.
    pub max_deadline: Option<Duration>,
    /// Request body bytes, all messages together; `None`: only the per-message limit of the
    /// service ([`crate::REPLAY_REQUEST_BYTES`] for Insert, whose calls replay bounds itself).
    pub max_request_bytes: Option<u64>,
}

const fn secs(s: u64) -> Option<Duration> {
    Some(Duration::from_secs(s))
}

/// A small request: a version, a count, nothing that grows with the data.
const SMALL: Option<u64> = Some(64 << 10);

/// Each rpc's bounds: sized to what it needs (an Act batch of observations, a snapshot for the
/// publishing rpcs, a few numbers for the rest).
pub fn method_bounds(path: &str) -> MethodBounds {
    let b = |default_deadline, max_deadline, max_request_bytes| MethodBounds {
        default_deadline,
        max_deadline,
        max_request_bytes,
    };
    let method = path.rsplit('/').next().unwrap_or("");
    match (path.starts_with("/mscv.v1."), method) {
        (true, "Act") => b(secs(10), secs(60), Some(8 << 20)),
        (true, "PublishPolicy") => b(
            secs(60),
            secs(300),
            Some(crate::POLICY_REQUEST_BYTES as u64),
        ),
        (true, "PublishModel" | "RollBack") => b(
            secs(120),
            secs(600),
            Some(crate::MODEL_REQUEST_BYTES as u64),
        ),
        // the learner long-polls for its batch; a call that gives no deadline still ends
        (true, "GetBatch") => b(secs(30), secs(300), SMALL),
        (true, "SampleWindows" | "SampleTransitions") => b(secs(30), secs(120), SMALL),
        (true, "Insert") => b(secs(120), secs(600), None),
        (true, "WatchPolicy" | "WatchModel") => b(None, None, SMALL),
        (true, _) => b(secs(30), secs(120), SMALL),
        // health, reflection
        (false, _) => b(secs(10), secs(60), SMALL),
    }
}

/// The connections of `listener`, each counted against `limits` until it closes: beyond the
/// total or the peer's share a connection is closed as soon as it is accepted, counted and
/// logged (at most once a second). Ends when the receiving side is dropped.
pub fn accept(
    listener: TcpListener,
    limits: ServerLimits,
) -> tokio_stream::wrappers::ReceiverStream<io::Result<Tracked>> {
    let (tx, rx) = tokio::sync::mpsc::channel(16);
    let table = Arc::new(Mutex::new(Table::default()));
    tokio::spawn(async move {
        let mut last_warning: Option<tokio::time::Instant> = None;
        loop {
            let accepted = tokio::select! {
                () = tx.closed() => return,
                a = listener.accept() => a,
            };
            let (stream, peer) = match accepted {
                Ok(a) => a,
                Err(e) => {
                    // out of descriptors and the like: wait a moment instead of spinning
                    warn!(error = %e, "accepting a connection failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            };
            let admitted = table
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .admit(peer.ip(), &limits);
            if let Err(why) = admitted {
                metrics::counter!("mscv_grpc_connections_refused_total", "reason" => why)
                    .increment(1);
                let now = tokio::time::Instant::now();
                if last_warning.is_none_or(|t| now - t > Duration::from_secs(1)) {
                    last_warning = Some(now);
                    warn!(%peer, why, "closing a new connection: over the server's limit");
                }
                drop(stream);
                continue;
            }
            let _ = stream.set_nodelay(true);
            let tracked = Tracked {
                inner: stream,
                peer,
                table: table.clone(),
                silent_until: Some(Box::pin(tokio::time::sleep(limits.first_byte_timeout))),
            };
            if tx.send(Ok(tracked)).await.is_err() {
                return;
            }
        }
    });
    tokio_stream::wrappers::ReceiverStream::new(rx)
}

/// Open connections, in all and per peer address.
#[derive(Debug, Default)]
struct Table {
    total: usize,
    per_peer: HashMap<IpAddr, usize>,
}

impl Table {
    fn admit(&mut self, ip: IpAddr, limits: &ServerLimits) -> Result<(), &'static str> {
        if self.total >= limits.max_connections {
            return Err("max_connections");
        }
        let n = self.per_peer.entry(ip).or_insert(0);
        if *n >= limits.max_connections_per_peer {
            return Err("max_connections_per_peer");
        }
        *n += 1;
        self.total += 1;
        Ok(())
    }

    fn release(&mut self, ip: IpAddr) {
        self.total = self.total.saturating_sub(1);
        if let Some(n) = self.per_peer.get_mut(&ip) {
            *n -= 1;
            if *n == 0 {
                self.per_peer.remove(&ip);
            }
        }
    }
}

/// An accepted connection, counted until it is dropped, and closed when it stays silent past
/// the first-byte timeout.
pub struct Tracked {
    inner: TcpStream,
    peer: SocketAddr,
    table: Arc<Mutex<Table>>,
    silent_until: Option<Pin<Box<Sleep>>>,
}

impl Drop for Tracked {
    fn drop(&mut self) {
        self.table
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .release(self.peer.ip());
    }
}

impl Connected for Tracked {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> TcpConnectInfo {
        self.inner.connect_info()
    }
}

impl AsyncRead for Tracked {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let before = buf.filled().len();
        let me = &mut *self;
        match Pin::new(&mut me.inner).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                if buf.filled().len() > before {
                    me.silent_until = None;
                }
                Poll::Ready(Ok(()))
            }
            Poll::Pending => {
                let timed_out = me
                    .silent_until
                    .as_mut()
                    .is_some_and(|sleep| sleep.as_mut().poll(cx).is_ready());
                if timed_out {
                    Poll::Ready(Err(io::Error::new(
                        io::ErrorKind::TimedOut,
                        "the client said nothing within the first-byte timeout",
                    )))
                } else {
                    Poll::Pending
                }
            }
            other => other,
        }
    }
}

impl AsyncWrite for Tracked {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}

/// The deadline a call runs under: its own grpc-timeout cut to the method's longest, or the
/// method's default when it gives none. Written back into the header, so that tonic enforces
/// it and handlers that wait (GetBatch's long poll) see it.
fn bounded_timeout(headers: &mut http::HeaderMap, bounds: &MethodBounds) {
    const HEADER: &str = "grpc-timeout";
    let asked = headers
        .get(HEADER)
        .and_then(|v| v.to_str().ok())
        .and_then(parse_grpc_timeout);
    let deadline = match (asked, bounds.default_deadline, bounds.max_deadline) {
        (Some(a), _, Some(max)) => Some(a.min(max)),
        (Some(_), _, None) => None,
        (None, default, _) => default,
    };
    if let Some(d) = deadline {
        // milliseconds, at most 8 digits as the gRPC spec allows (27 hours)
        let ms = d.as_millis().clamp(1, 99_999_999);
        if let Ok(v) = http::HeaderValue::from_str(&format!("{ms}m")) {
            headers.insert(HEADER, v);
        }
    }
}

/// The deadline a call gave in its `grpc-timeout` header, if it gave one. Behind [`Bounded`]
/// every call has one (its own, cut to the rpc's longest, or the rpc's default), so handlers
/// that wait (GetBatch's long poll, Act's queue) read their time from here.
pub fn call_timeout(metadata: &tonic::metadata::MetadataMap) -> Option<Duration> {
    parse_grpc_timeout(metadata.get("grpc-timeout")?.to_str().ok()?)
}

/// A grpc-timeout value (`<digits><unit>`, unit one of H M S m u n).
fn parse_grpc_timeout(v: &str) -> Option<Duration> {
    let (digits, unit) = v.split_at(v.len().checked_sub(1)?);
    if digits.is_empty() || digits.len() > 8 {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

/// A request body that fails once it has brought more than `limit` bytes, with a status that
/// names the rpc and the limit (tonic hands a body error's status to the handler's decode).
struct CapBody {
    inner: Body,
    limit: u64,
    seen: u64,
    path: Arc<str>,
}

impl http_body::Body for CapBody {
    type Data = tonic::codegen::Bytes;
    type Error = tonic::Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        let me = &mut *self;
        match Pin::new(&mut me.inner).poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(data) = frame.data_ref() {
                    // a gRPC message opens with a flag byte and its length: a first message
                    // that says it is over the limit is refused before its bytes arrive
                    let declared = if me.seen == 0 && data.len() >= 5 {
                        5 + u64::from(u32::from_be_bytes([data[1], data[2], data[3], data[4]]))
                    } else {
                        0
                    };
                    me.seen = me.seen.saturating_add(data.len() as u64);
                    if me.seen.max(declared) > me.limit {
                        metrics::counter!("mscv_grpc_refused_total", "reason" => "request_too_large")
                            .increment(1);
                        return Poll::Ready(Some(Err(tonic::Status::resource_exhausted(format!(
                            "{}: the request is over this rpc's {} bytes",
                            me.path, me.limit
                        )))));
                    }
                }
                Poll::Ready(Some(Ok(frame)))
            }
            other => other,
        }
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// Puts each rpc's [`MethodBounds`] on its calls: the deadline, and the request's size.
#[derive(Clone, Debug)]
pub struct Bounded<S> {
    inner: S,
}

impl<S> Bounded<S> {
    pub fn new(inner: S) -> Self {
        Bounded { inner }
    }
}

impl<S> Service<http::Request<Body>> for Bounded<S>
where
    S: Service<http::Request<Body>>,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = S::Future;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<Body>) -> Self::Future {
        let path = req.uri().path().to_string();
        let bounds = method_bounds(&path);
        let (mut parts, body) = req.into_parts();
        bounded_timeout(&mut parts.headers, &bounds);
        let body = match bounds.max_request_bytes {
            Some(limit) => {
                // a declared length over the limit is refused by the body on its first frame;
                // counting the frames catches the bodies that declare none
                Body::new(CapBody {
                    inner: body,
                    limit,
                    seen: 0,
                    path: path.into(),
                })
            }
            None => body,
        };
        self.inner.call(http::Request::from_parts(parts, body))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_peer_gets_its_share_of_connections_and_the_total_holds() {
        let limits = ServerLimits {
            max_connections: 3,
            max_connections_per_peer: 2,
            ..ServerLimits::default()
        };
        let (a, b): (IpAddr, IpAddr) = ("10.0.0.1".parse().unwrap(), "10.0.0.2".parse().unwrap());
        let mut t = Table::default();
        assert!(t.admit(a, &limits).is_ok());
        assert!(t.admit(a, &limits).is_ok());
        assert_eq!(t.admit(a, &limits), Err("max_connections_per_peer"));
        assert!(t.admit(b, &limits).is_ok());
        assert_eq!(t.admit(b, &limits), Err("max_connections"));
        t.release(a);
        assert!(t.admit(b, &limits).is_ok());
        t.release(a);
        t.release(b);
        t.release(b);
        assert_eq!(t.total, 0);
        assert!(t.per_peer.is_empty());
    }

    #[test]
    fn deadlines_default_and_are_cut_to_the_methods_longest() {
        let act = method_bounds("/mscv.v1.PolicyService/Act");
        let mut h = http::HeaderMap::new();
        bounded_timeout(&mut h, &act);
        assert_eq!(h["grpc-timeout"], "10000m");
        h.insert("grpc-timeout", "5H".parse().unwrap());
        bounded_timeout(&mut h, &act);
        assert_eq!(h["grpc-timeout"], "60000m");
        h.insert("grpc-timeout", "250m".parse().unwrap());
        bounded_timeout(&mut h, &act);
        assert_eq!(h["grpc-timeout"], "250m");
        // a watch stream keeps whatever it asked, and gets none by default
        let watch = method_bounds("/mscv.v1.PolicyService/WatchPolicy");
        let mut h = http::HeaderMap::new();
        bounded_timeout(&mut h, &watch);
        assert!(h.get("grpc-timeout").is_none());
        // an unparsable value is replaced by the default
        let mut h = http::HeaderMap::new();
        h.insert("grpc-timeout", "soon".parse().unwrap());
        bounded_timeout(&mut h, &method_bounds("/mscv.v1.ReplayService/GetBatch"));
        assert_eq!(h["grpc-timeout"], "30000m");
    }

    #[test]
    fn grpc_timeouts_parse_in_every_unit() {
        assert_eq!(parse_grpc_timeout("2S"), Some(Duration::from_secs(2)));
        assert_eq!(parse_grpc_timeout("3M"), Some(Duration::from_secs(180)));
        assert_eq!(parse_grpc_timeout("1H"), Some(Duration::from_secs(3600)));
        assert_eq!(parse_grpc_timeout("7m"), Some(Duration::from_millis(7)));
        assert_eq!(parse_grpc_timeout("9u"), Some(Duration::from_micros(9)));
        assert_eq!(parse_grpc_timeout("9n"), Some(Duration::from_nanos(9)));
        for bad in ["", "S", "1x", "123456789S", "-1S"] {
            assert_eq!(parse_grpc_timeout(bad), None, "{bad}");
        }
    }

    #[test]
    fn every_rpc_of_the_schema_has_a_size_bound_but_insert() {
        for (path, _) in super::super::METHODS {
            let b = method_bounds(path);
            if path.ends_with("/Insert") {
                assert!(b.max_request_bytes.is_none());
            } else {
                assert!(b.max_request_bytes.is_some(), "{path}");
            }
            if !path.contains("/Watch") {
                assert!(
                    b.default_deadline.is_some() && b.max_deadline.is_some(),
                    "{path}"
                );
            }
        }
    }
}
